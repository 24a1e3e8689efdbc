#!/usr/bin/env bash
# Serves a trained policy: fql_sim in real time and fql_agent serving CHECKPOINT (no noise, no learning).
#   launch_scripts/serve.sh CHECKPOINT [TASK]      e.g. serve.sh runs/Hopper-v4-s0/checkpoint Hopper-v4
# Watch it with `ros2 topic echo /fql/action` or `/joint_states`. Loopback-only unless
# ROS_AUTOMATIC_DISCOVERY_RANGE is already set. Ctrl-C stops both nodes cleanly.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 1 ]; then
  echo "usage: $0 CHECKPOINT [TASK]" >&2
  exit 2
fi
checkpoint="$1"
task="${2:-$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["task"])' "$(dirname "$checkpoint")/run.json" 2>/dev/null || echo Hopper-v4)}"
. launch_scripts/common.sh

"$bin/fql_agent" --env "$task" --mode serve --checkpoint "$checkpoint" &
agent=$!
"$bin/fql_sim" --env "$task" --mode realtime &
sim=$!
run_pair "$sim" "$agent"
