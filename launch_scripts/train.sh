#!/usr/bin/env bash
# Trains FQL online over ROS 2: fql_sim (lockstep) and fql_agent (train) on this host.
#   launch_scripts/train.sh TASK [fql_agent options...]     e.g. train.sh Hopper-v4 --steps 50000 --seed 1
# TASK is a shipped task (Hopper-v4, ...) or a task file (PATH.toml, docs/tasks.md). TASK and the options may
# come in any order; with --resume DIR the task is the run's own and may be left out.
# Loopback-only unless ROS_AUTOMATIC_DISCOVERY_RANGE is already set. The run directory is runs/ros-TASK-sSEED
# (override with --out). A run directory that already holds a checkpoint is resumed from it by the same
# command: its task, seed and config are the run's own, and --algo, --config, --set given again must equal them
# (--move-aside starts anew instead, keeping the old run as DIR.old-N). Ctrl-C stops both nodes cleanly; the
# agent checkpoints on the way out. Exits non-zero if either node dies.
set -euo pipefail
caller="$PWD"
cd "$(dirname "$0")/.."
. launch_scripts/common.sh
usage="usage: $0 TASK [fql_agent options...], e.g. $0 Hopper-v4 --steps 50000"
task=""
seed=""
out=""
resume=""
move_aside=0
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --*=*)
      case "$1" in --seed=*) seed="${1#*=}" ;; --out=*) out="${1#*=}" ;; --resume=*) resume="${1#*=}" ;; --env=*) task="${1#*=}"; shift; continue ;; esac
      args+=("$1") ;;
    -*)
      if is_flag "$1"; then
        [ "$1" = --move-aside ] && move_aside=1
        args+=("$1")
      else
        [ $# -ge 2 ] || { echo "train.sh: $1 needs a value; $usage" >&2; exit 2; }
        case "$1" in --seed) seed="$2" ;; --out) out="$2" ;; --resume) resume="$2" ;; --env) task="$2"; shift 2; continue ;; esac
        args+=("$1" "$2")
        shift
      fi ;;
    *)
      [ -z "$task" ] || { echo "train.sh: two tasks given, $task and $1; $usage" >&2; exit 2; }
      task="$1" ;;
  esac
  shift
done
# A task file is named from where the script was called.
case "$task" in *.toml) [[ "$task" = /* ]] || task="$caller/$task" ;; esac
ensure_built
if [ -n "$resume" ]; then
  # The simulator steps the run's own task with the run's own seed.
  own="$("$bin/fql" info "$resume")" || { echo "train.sh: --resume $resume: not a run with a checkpoint" >&2; exit 2; }
  own_task="$(awk '$1 == "task" { print $2 }' <<< "$own")"
  case "$task" in
    *.toml) ;;  # The agent compares a task file with the run's own and names any difference.
    *) [ -z "$task" ] || [ "$task" = "$own_task" ] || { echo "train.sh: $resume is a run on $own_task, not $task" >&2; exit 2; } ;;
  esac
  task="${task:-$(awk '$1 == "env" { print $2 }' <<< "$own")}"
  seed="${seed:-$(awk '$1 == "seed" { print $2 }' <<< "$own")}"
fi
[ -n "$task" ] || { echo "train.sh: no task given; $usage" >&2; exit 2; }
seed="${seed:-0}"

if [ -z "$out" ] && [ -z "$resume" ]; then
  name="$("$bin/fql" info "$task" | awk '$1 == "task" { print $2 }')"
  [ -n "$name" ] || { echo "train.sh: cannot open the task $task" >&2; exit 2; }
  out="runs/ros-$name-s$seed"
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
