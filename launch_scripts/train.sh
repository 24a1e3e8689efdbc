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
. launch_scripts/common.sh

"$bin/fql_sim" --env "$task" --mode lockstep --seed "$seed" &
sim=$!
"$bin/fql_agent" --env "$task" --mode train --seed "$seed" "${args[@]}" &
agent=$!
# The agent ends a --steps run by itself; then the simulator is stopped too.
run_pair "$agent" "$sim"
