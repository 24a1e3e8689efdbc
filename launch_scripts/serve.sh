#!/usr/bin/env bash
# Serves a trained policy: fql_sim in real time and fql_agent serving CHECKPOINT (no noise, no learning).
#   launch_scripts/serve.sh CHECKPOINT [TASK] [--standard-topics] [--record-sim FILE] [--perturb FILE] [fql_agent options...]
#   e.g. serve.sh runs/ros-Hopper-v4-s0 (the options, TASK among them, may come in any order after CHECKPOINT)
# CHECKPOINT is a run directory, its checkpoint/, or one step-N/ in it; the task is the checkpoint's own (a
# TASK given, a shipped name or a task file, must be it: the agent names any difference).
# --standard-topics: the loop runs on standard messages only, as on a robot: the agent builds observations
# from /joint_states (and /odom for a floating base) and commands the simulator with
# std_msgs/msg/Float64MultiArray on /forward_effort_controller/commands at the task's control rate.
# --record-sim FILE: the simulator records what it publishes and takes (/joint_states, observations with their
# rewards, actions) as MCAP (FILE.mcap) or a rosbag2 bag (a directory); docs/served_video.sh renders it.
# --perturb FILE: the simulator perturbs every episode as FILE says (pushes, masses, ...; docs/perturbations.md).
# Watch it with `ros2 topic echo /fql/action` or `/joint_states`. Loopback-only unless
# ROS_AUTOMATIC_DISCOVERY_RANGE is already set. Ctrl-C stops both nodes cleanly; if either node dies, the
# other is stopped and the script exits non-zero.
set -euo pipefail
caller="$PWD"
cd "$(dirname "$0")/.."
. launch_scripts/common.sh
usage="usage: $0 CHECKPOINT [TASK] [--standard-topics] [--record-sim FILE] [--perturb FILE] [fql_agent options...]"
checkpoint=""
given_task=""
standard=0
record=""
perturb=""
agent_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --standard-topics) standard=1 ;;
    --record-sim=*) record="${1#*=}" ;;
    --record-sim)
      [ $# -ge 2 ] || { echo "serve.sh: --record-sim needs a FILE; $usage" >&2; exit 2; }
      record="$2"
      shift ;;
    --perturb=*) perturb="${1#*=}" ;;
    --perturb)
      [ $# -ge 2 ] || { echo "serve.sh: --perturb needs a FILE; $usage" >&2; exit 2; }
      perturb="$2"
      shift ;;
    --env=*) given_task="${1#*=}" ;;
    --env)
      [ $# -ge 2 ] || { echo "serve.sh: --env needs a task; $usage" >&2; exit 2; }
      given_task="$2"
      shift ;;
    --*=*) agent_args+=("$1") ;;
    -*)
      if is_flag "$1"; then
        agent_args+=("$1")
      else
        [ $# -ge 2 ] || { echo "serve.sh: $1 needs a value; $usage" >&2; exit 2; }
        agent_args+=("$1" "$2")
        shift
      fi ;;
    *)
      if [ -z "$checkpoint" ]; then checkpoint="$1"
      elif [ -z "$given_task" ]; then given_task="$1"
      else echo "serve.sh: one CHECKPOINT and one TASK at most, not also $1; $usage" >&2; exit 2
      fi ;;
  esac
  shift
done
[ -n "$checkpoint" ] || { echo "serve.sh: no checkpoint given; $usage" >&2; exit 2; }
# Paths are named from where the script was called.
[[ "$checkpoint" = /* ]] || checkpoint="$caller/$checkpoint"
[ -z "$record" ] || [[ "$record" = /* ]] || record="$caller/$record"
[ -z "$perturb" ] || [[ "$perturb" = /* ]] || perturb="$caller/$perturb"
ensure_built
own="$("$bin/fql" info "$checkpoint")" || { echo "serve.sh: cannot tell the task of $checkpoint" >&2; exit 1; }
name="$(awk '$1 == "task" { print $2 }' <<< "$own")"
task="$(awk '$1 == "env" { print $2 }' <<< "$own")"
case "$given_task" in
  "") ;;
  *.toml) [[ "$given_task" = /* ]] || given_task="$caller/$given_task"; task="$given_task" ;;
  *) [ "$given_task" = "$name" ] || { echo "serve.sh: $checkpoint was trained on $name, not $given_task" >&2; exit 2; } ;;
esac

sim_args=()
if [ $standard = 1 ]; then
  commands=/forward_effort_controller/commands
  agent_args+=(--joint-states /joint_states --command-topic "$commands")
  # A floating base's pose and velocity are not joints: they come on /odom.
  # Read whole before grepping: `info | grep -q` under pipefail fails whenever grep, done early, cuts the pipe.
  task_info="$("$bin/fql" info "$task")"
  if grep -qx 'floating_base true' <<< "$task_info"; then agent_args+=(--odometry /odom); fi
  sim_args+=(--command-topic "$commands")
fi
[ -z "$record" ] || sim_args+=(--record "$record")
[ -z "$perturb" ] || sim_args+=(--perturb "$perturb")

"$bin/fql_agent" --env "$task" --mode serve --checkpoint "$checkpoint" "${agent_args[@]}" &
agent=$!
"$bin/fql_sim" --env "$task" --mode realtime "${sim_args[@]}" &
sim=$!
run_pair "" fql_agent "$agent" fql_sim "$sim"
