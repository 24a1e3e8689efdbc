#!/usr/bin/env bash
# Issue 40, item 10: the Hopper-v4 and Walker2d-v4 baselines not yet run by the frozen build 4c68bfc, from the
# grid files that name only them; resumable (a finished run is kept, so run it again to go on).
cd "$(dirname "$0")"
for g in hopper-sac hopper-ddpg walker2d; do
  nice -n 19 ./fql bench learn $g.toml --jobs "${JOBS:-2}" >> log 2>&1
done
