#!/usr/bin/env bash
# Issue 25, session 8: the remaining runs of the comparison in two lanes of one run each, Hopper's first
# (so that one task's comparison is complete early), each lane resuming its runs; same frozen build (./fql).
# TD3 runs take minutes, FQL runs most of an hour, so each lane holds about half the FQL time. A lane waits for
# a run of its own that an earlier copy of this script left running. After both lanes, run-all.sh takes the
# perturbation variant and the rest of paper-100k.
set -u
cd "$(dirname "$0")"
# One run per grid: a one-task, one-seed copy of its grid with the same `out`, so that the run is the grid's own.
mkdir -p lanes
one() { sed -e "s/^tasks = .*/tasks = [\"$3\"]/" -e "s/^seeds = .*/seeds = [$4]/" "$2.toml" > "lanes/$1.toml"; }
for s in 0 1 2; do
  one "wH$s" 100k-working Hopper-v4 "$s"; one "wW$s" 100k-working Walker2d-v4 "$s"
  one "tH$s" td3-fql-starts-hopper-100k Hopper-v4 "$s"; one "tW$s" td3-fql-starts-walker2d-100k Walker2d-v4 "$s"
done
lane() { for g in "$@"; do
  while pgrep -f "fql bench learn lanes/$g.toml" > /dev/null; do sleep 20; done
  echo "== lane $g $(date -u)" >> log
  nice -n 19 ./fql bench learn "lanes/$g.toml" --jobs 1 >> log 2>&1 || echo "== $g stopped: $?" >> log
done; }
lane wH0 tH0 tH1 tH2 wW0 wW2 &
lane wH1 wH2 wW1 tW0 tW1 tW2 &
wait
exec ./run-all.sh
