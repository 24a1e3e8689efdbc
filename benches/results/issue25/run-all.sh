#!/usr/bin/env bash
# Issue 25, step 4: every grid of the comparison, one frozen build (./fql, commit in ./COMMIT), two runs at a
# time, in order of need (FQL defaults, the chosen variant, TD3 with FQL's warm-up, the perturbation variant,
# then paper-100k's other learners); each grid resumes where it stopped. Waits for the Ant grid first.
set -u
cd "$(dirname "$0")"
while pgrep -f 'fql bench learn paper-100k-ant.toml' > /dev/null; do sleep 60; done
for g in paper-100k-fql.toml 100k-working.toml td3-fql-starts-hopper-100k.toml td3-fql-starts-walker2d-100k.toml 100k-perturbation.toml paper-100k.toml; do
  echo "== $g $(date -u)" >> log
  nice -n 19 ./fql bench learn "$g" --jobs 2 >> log 2>&1 || echo "== $g stopped: $?" >> log
done
