#!/usr/bin/env bash
# A served policy, seen: launch_scripts/serve.sh CHECKPOINT with the simulator recording for two episodes (the
# first may begin before the agent is discovered), then docs/render_episode.py draws the second with MuJoCo's
# off-screen renderer (EGL on Mesa's software rasteriser) into a GIF and prints that episode's return.
#   docs/served_video.sh CHECKPOINT OUT.gif [render_episode.py options]     e.g. --every 2 --size 480x320
# SERVED_RECORDING=FILE.mcap keeps the recording (else it goes with a temporary directory). DDS stays on
# loopback (serve.sh's default). Installs once: Mesa's EGL (Debian) and .venv-render (MuJoCo's
# Python bindings, the MCAP readers, imageio).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: $0 CHECKPOINT OUT.gif [render_episode.py options]" >&2; exit 2; }
checkpoint="$1"; out="$(realpath -m "$2")"; shift 2

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }
missing=()
for p in libegl1 libegl-mesa0 libgl1-mesa-dri libgles2; do
  [[ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null)" == *"install ok installed"* ]] || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
venv=.venv-render
if ! "$venv/bin/python" -c "import mujoco, mcap_ros2, imageio, OpenGL" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check mujoco==2.3.2 "numpy<2" mcap==1.6.0 \
    mcap-ros2-support==0.6.0 imageio pillow PyOpenGL
fi

bin=./target/release
[ -x "$bin/fql" ] || cargo build --release --bins
task="$("$bin/fql" info "$checkpoint" | awk '$1 == "task" { print $2 }')"
# Gymnasium v4's model file and control step (frame skip · timestep) per task.
case "$task" in
  Hopper-v4) xml=hopper.xml; dt=0.008 ;;
  Walker2d-v4) xml=walker2d.xml; dt=0.008 ;;
  HalfCheetah-v4) xml=half_cheetah.xml; dt=0.05 ;;
  Ant-v4) xml=ant.xml; dt=0.05 ;;
  Humanoid-v4) xml=humanoid.xml; dt=0.015 ;;
  *) echo "served_video.sh: cannot tell the task of $checkpoint" >&2; exit 1 ;;
esac
models="${FQL_MODELS:-${XDG_CACHE_HOME:-$HOME/.cache}/fql/models}"

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
# Two 1000-step episodes in real time, and a few seconds for discovery.
seconds="$(awk -v dt="$dt" 'BEGIN { printf "%d", 2 * 1000 * dt + 8 }')"
echo "served_video.sh: serving $checkpoint ($task) for ${seconds} s" >&2
recording="${SERVED_RECORDING:-$tmp/served.mcap}"
rm -f "$recording"
launch_scripts/serve.sh "$checkpoint" --record-sim "$recording" > "$tmp/serve.log" 2>&1 &
serve=$!
sleep "$seconds"
# A background job of a script ignores SIGINT; serve.sh stops both nodes cleanly on SIGTERM too.
kill -TERM "$serve"
wait "$serve" || { cat "$tmp/serve.log" >&2; echo "served_video.sh: serve.sh failed" >&2; exit 1; }
grep -h "steps in" "$tmp/serve.log" >&2 || true
"$venv/bin/python" docs/render_episode.py "$recording" "$models/$xml" "$out" "$@"
