#!/usr/bin/env bash
# Trains FQL online over ROS 2: fql_sim (lockstep) and fql_agent (train) on this host.
#   launch_scripts/train.sh [TASK] [fql_agent options...]     e.g. train.sh Hopper-v4 --steps 50000 --seed 1
# Loopback-only unless ROS_AUTOMATIC_DISCOVERY_RANGE is already set. The run directory is runs/ros-TASK-sSEED
# (override with --out). Ctrl-C stops both nodes cleanly; the agent checkpoints on the way out.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-Hopper-v4}"
[ $# -gt 0 ] && shift
seed=0
out=""
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  case "${args[$i]}" in
    --seed) seed="${args[$((i + 1))]}" ;;
    --out) out="${args[$((i + 1))]}" ;;
  esac
done
[ -n "$out" ] || args+=(--out "runs/ros-$task-s$seed")
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bin=./target/release
[ -x "$bin/fql_sim" ] && [ -x "$bin/fql_agent" ] || cargo build --release --bins

"$bin/fql_sim" --env "$task" --mode lockstep --seed "$seed" &
sim=$!
"$bin/fql_agent" --env "$task" --mode train --seed "$seed" "${args[@]}" &
agent=$!
stop() { kill -INT "$agent" "$sim" 2>/dev/null || true; }
trap stop INT TERM
# A signal interrupts `wait`; wait again until the process has really gone, then return its status.
reap() { while kill -0 "$1" 2>/dev/null; do wait "$1" || true; done; wait "$1"; }
status=0
reap "$agent" || status=$?
kill -INT "$sim" 2>/dev/null || true
reap "$sim" || true
exit "$status"
