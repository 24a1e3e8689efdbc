#!/usr/bin/env bash
# Serves a trained policy: fql_sim in real time and fql_agent serving CHECKPOINT (no noise, no learning).
#   launch_scripts/serve.sh CHECKPOINT [TASK] [--standard-topics] [--record-sim FILE] [fql_agent options...]
#   e.g. serve.sh runs/ros-Hopper-v4-s0
# CHECKPOINT is a run directory, its checkpoint/, or one step-N/ in it; the task is the checkpoint's own (a
# TASK given must be it).
# --standard-topics: the loop runs on standard messages only, as on a robot: the agent builds observations
# from /joint_states (and /odom for a floating base) and commands the simulator with
# std_msgs/msg/Float64MultiArray on /forward_effort_controller/commands at the task's control rate.
# --record-sim FILE: the simulator records what it publishes and takes (/joint_states, observations with their
# rewards, actions) as MCAP (FILE.mcap) or a rosbag2 bag (a directory); docs/served_video.sh renders it.
# Watch it with `ros2 topic echo /fql/action` or `/joint_states`. Loopback-only unless
# ROS_AUTOMATIC_DISCOVERY_RANGE is already set. Ctrl-C stops both nodes cleanly; if either node dies, the
# other is stopped and the script exits non-zero.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 1 ]; then
  echo "usage: $0 CHECKPOINT [TASK] [fql_agent options...]" >&2
  exit 2
fi
checkpoint="$1"
shift
. launch_scripts/common.sh
task="$("$bin/fql" info "$checkpoint" | awk '$1 == "task" { print $2 }')"
[ -n "$task" ] || { echo "serve.sh: cannot tell the task of $checkpoint" >&2; exit 1; }
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then
  [ "$1" = "$task" ] || { echo "serve.sh: $checkpoint was trained on $task, not $1" >&2; exit 2; }
  shift
fi

agent_args=()
sim_args=()
if [ $# -gt 0 ] && [ "$1" = "--standard-topics" ]; then
  shift
  commands=/forward_effort_controller/commands
  agent_args=(--joint-states /joint_states --command-topic "$commands")
  case "$task" in Ant-v4) agent_args+=(--odometry /odom) ;; esac
  sim_args=(--command-topic "$commands")
fi
if [ $# -gt 1 ] && [ "$1" = "--record-sim" ]; then
  sim_args+=(--record "$2")
  shift 2
fi

"$bin/fql_agent" --env "$task" --mode serve --checkpoint "$checkpoint" "${agent_args[@]}" "$@" &
agent=$!
"$bin/fql_sim" --env "$task" --mode realtime "${sim_args[@]}" &
sim=$!
run_pair "" fql_agent "$agent" fql_sim "$sim"
