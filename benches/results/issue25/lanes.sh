#!/usr/bin/env bash
# Issue 25, session 8: the remaining runs of the comparison in two lanes of one run each, Hopper's first
# (so that one task's comparison is complete early), each lane resuming its runs; same frozen build (./fql).
# After both lanes, run-all.sh takes the perturbation variant and the rest of paper-100k.
set -u
cd "$(dirname "$0")"
lane() { for g in "$@"; do echo "== lane $g $(date -u)" >> log; nice -n 19 ./fql bench learn "lanes/$g.toml" --jobs 1 >> log 2>&1 || echo "== $g stopped: $?" >> log; done; }
lane wH0 tH0 tH1 tH2 wW0 tW0 tW1 tW2 &
lane wH1 wH2 wW1 wW2 &
wait
exec ./run-all.sh
