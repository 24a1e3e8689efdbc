#!/usr/bin/env bash
# Issue 40, item 10 (second part): Hopper DDPG and the nine Walker2d runs, side by side; resumable.
cd "$(dirname "$0")"
while pgrep -f "bench learn hopper-sac.toml" > /dev/null; do sleep 10; done
nice -n 19 ./fql bench learn hopper-ddpg.toml --jobs 1 >> log 2>&1 &
nice -n 19 ./fql bench learn walker2d.toml --jobs 2 >> log-walker2d 2>&1 &
wait
