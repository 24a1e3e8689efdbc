#!/usr/bin/env bash
# Issue 40, item 10: the Hopper-v4 and Walker2d-v4 baselines (TD3, SAC, DDPG, 3 seeds x 100 000 steps) by the
# frozen build 4c68bfc that made the FQL rows; resumable (run again to go on).
cd "$(dirname "$0")"
nice -n 19 ./fql bench learn paper-100k-baselines.toml --jobs "${JOBS:-2}" >> log 2>&1
