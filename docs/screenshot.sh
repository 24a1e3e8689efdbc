#!/usr/bin/env bash
# The README's screenshot of the Rerun viewer, taken headless (software Vulkan) from a run's .rrd with the
# layout of docs/rerun_blueprint.py.
#   apt-get install mesa-vulkan-drivers libvulkan1     # once: the software renderer
#   docs/screenshot.sh RUN.rrd OUT.png [BLUEPRINT OPTIONS, e.g. --figure5 17]
set -euo pipefail
cd "$(dirname "$0")/.."
rrd="$(realpath "$1")"; out="$(realpath -m "$2")"; shift 2
py="${RERUN_PYTHON:-.venv-readers/bin/python}"
rerun="$(dirname "$py")/rerun"
port="${RERUN_PORT:-19877}"
blueprint="$(mktemp --suffix .rbl)"
"$py" docs/rerun_blueprint.py "$blueprint" "fql train" "$@" >/dev/null
WGPU_BACKEND=vulkan "$rerun" --headless --bind 127.0.0.1 --port "$port" --window-size 1800x1100 "$rrd" "$blueprint" >/dev/null 2>&1 &
viewer=$!
trap 'kill $viewer 2>/dev/null; rm -f "$blueprint"' EXIT
# Loading, then the viewer's start-up notifications fade.
sleep 25
"$py" -c "from rerun.experimental import ViewerClient; ViewerClient('rerun+http://127.0.0.1:$port/proxy').save_screenshot('$out')"
echo "$out"
