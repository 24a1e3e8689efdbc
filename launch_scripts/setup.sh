#!/usr/bin/env bash
# Installs what fql needs on a Debian machine, then builds it. Safe to run again: it only does what is missing.
#   launch_scripts/setup.sh          system packages, Gymnasium's model files, release build
#   launch_scripts/setup.sh --test   the same, plus Slurm (slurm-wlm, for the cluster tests) and the Python
#                                    venvs the reference tests compare against: .venv (Gymnasium),
#                                    .venv-readers (Rerun SDK, mcap, rosbags), .venv-ros (rclpy, with
#                                    fql_msgs built from msg/) and .venv-colcon (colcon, cargo-ament-build)
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0
for arg in "$@"; do
  case "$arg" in
    --test) want_test=1 ;;
    *) echo "setup.sh: unknown option $arg" >&2; exit 2 ;;
  esac
done

say() { echo "setup: $*" >&2; }
as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }

# 1. System packages: MuJoCo 2.2.2, oneDNN 2.6 (bf16 matrix products on AMX; loaded at run time, f32 without
#    it), libclang for bindgen, fontconfig/freetype and a font for the report's plots, iproute2 for the tests'
#    private network namespaces.
packages=(libmujoco-dev libdnnl-dev libclang-dev pkg-config libfontconfig1-dev libfreetype-dev fonts-dejavu-core iproute2)
# The tests' one-node Slurm cluster (fql bench learn --slurm against the real thing).
[ $want_test = 1 ] && packages+=(slurm-wlm)
missing=()
for p in "${packages[@]}"; do
  [[ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null)" == *"install ok installed"* ]] || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]}"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# 2. Gymnasium's MJCF files, from the pinned wheel, checked against models/SHA256SUMS.
models="${FQL_MODELS:-${XDG_CACHE_HOME:-$HOME/.cache}/fql/models}"
if ! (cd "$models" 2>/dev/null && sha256sum --status -c "$OLDPWD/models/SHA256SUMS"); then
  requirement="$(tr -d '[:space:]' < models/SOURCE)"
  say "installing model files from $requirement into $models"
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$tmp" "$requirement"
  python3 - "$tmp" models/SHA256SUMS <<'PY'
import glob, sys, zipfile
tmp, sums = sys.argv[1], sys.argv[2]
wheel = glob.glob(f"{tmp}/gymnasium-*.whl")[0]
names = [line.split()[1] for line in open(sums) if line.strip()]
with zipfile.ZipFile(wheel) as z:
    for n in names:
        with open(f"{tmp}/{n}", "wb") as out:
            out.write(z.read(f"gymnasium/envs/mujoco/assets/{n}"))
PY
  (cd "$tmp" && sha256sum --quiet -c "$OLDPWD/models/SHA256SUMS")
  mkdir -p "$models"
  (cd "$tmp" && cp $(awk '{print $2}' "$OLDPWD/models/SHA256SUMS") "$models/")
fi

# 3. The reference venv: Gymnasium on MuJoCo 2.3.2, which simulates these models bit-identically to 2.2.2.
if [ $want_test = 1 ] && ! .venv/bin/python -c "import gymnasium, mujoco" 2>/dev/null; then
  say "creating .venv with $(tr '\n' ' ' < tests/reference/requirements.txt)"
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check -r tests/reference/requirements.txt
fi

# 4. The independent readers of recordings and telemetry: the Rerun SDK, mcap and mcap-ros2-support.
if [ $want_test = 1 ] && ! .venv-readers/bin/python -c "import rerun, mcap_ros2, rosbags" 2>/dev/null; then
  say "creating .venv-readers with $(tr '\n' ' ' < tests/reference/readers-requirements.txt)"
  python3 -m venv .venv-readers
  .venv-readers/bin/pip install --quiet --disable-pip-version-check -r tests/reference/readers-requirements.txt
fi

# 5. The interop tests' independent ROS 2 peer: rclpy from PyPI, and fql_msgs built from msg/ for it.
if [ $want_test = 1 ]; then
  tests/reference/ros_setup.sh .venv-ros >/dev/null
fi

# 6. colcon with its Rust extensions, which build this checkout as a ROS 2 package in the package tests.
if [ $want_test = 1 ] && ! .venv-colcon/bin/python -c "import colcon_ros_cargo, colcon_package_selection, colcon_bash, yaml" 2>/dev/null; then
  say "creating .venv-colcon with $(grep -v '^#' tests/reference/colcon-requirements.txt | tr '\n' ' ')"
  python3 -m venv .venv-colcon
  .venv-colcon/bin/pip install --quiet --disable-pip-version-check -r tests/reference/colcon-requirements.txt
fi

# 7. The build: one release profile serves binaries, tests and benchmarks.
say "building (release)"
cargo build --release --bins
