#!/usr/bin/env bash
# Trains FQL online over ROS 2: fql_sim (lockstep) and fql_agent (train) on this host.
#   launch_scripts/train.sh [TASK] [fql_agent options...]     e.g. train.sh Hopper-v4 --steps 50000 --seed 1
# Loopback-only unless ROS_AUTOMATIC_DISCOVERY_RANGE is already set. The run directory is runs/ros-TASK-sSEED
# (override with --out). A run directory that already holds a checkpoint is resumed from it (its task, seed
# and config are the run's own; --move-aside starts anew instead, keeping the old run as DIR.old-N). Ctrl-C
# stops both nodes cleanly; the agent checkpoints on the way out. Exits non-zero if either node dies.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-Hopper-v4}"
[ $# -gt 0 ] && shift
seed=0
out=""
resume=0
move_aside=0
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  case "${args[$i]}" in
    --seed) seed="${args[$((i + 1))]}" ;;
    --out) out="${args[$((i + 1))]}" ;;
    --resume) resume=1 ;;
    --move-aside) move_aside=1 ;;
  esac
done
. launch_scripts/common.sh

if [ -z "$out" ] && [ $resume = 0 ]; then
  out="runs/ros-$task-s$seed"
  if [ $move_aside = 0 ] && [ -f "$out/checkpoint/LATEST" ]; then
    echo "train.sh: $out holds a run checkpointed at $(cat "$out/checkpoint/LATEST"): resuming it (--move-aside starts anew)" >&2
    args+=(--resume "$out")
  else
    args+=(--out "$out")
  fi
fi

"$bin/fql_sim" --env "$task" --mode lockstep --seed "$seed" &
sim=$!
"$bin/fql_agent" --env "$task" --mode train "${args[@]}" &
agent=$!
# The agent ends a --steps run by itself; then the simulator is stopped too.
run_pair fql_agent fql_agent "$agent" fql_sim "$sim"
