#!/usr/bin/env bash
# Builds the interop tests' ROS 2 peer: a venv (default .venv-ros) with rclpy from PyPI, and fql_msgs (from
# msg/) and tf2_msgs (tests/reference/tf2_msgs) built with the ament/rosidl wheels, installed into VENV/fql_msgs. Prints the environment to use it:
#   eval "$(tests/reference/ros_setup.sh)"      then  python tests/reference/ros_peer.py echo 3
# Safe to run again: it does only what is missing.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv="$(realpath -m "${1:-.venv-ros}")"
say() { echo "ros_setup: $*" >&2; }
if ! "$venv/bin/python" -c "import rclpy, diagnostic_msgs, nav_msgs, lifecycle_msgs" 2>/dev/null; then
  say "creating $venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/reference/ros-requirements.txt >&2
  # The wheels' exported CMake files name the Python of the machine that built them; point them at ours.
  py_include="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
  np_include="$("$venv/bin/python" -c 'import numpy; print(numpy.get_include())')"
  py_prefix="$(dirname "$(dirname "$py_include")")"
  grep -rl "/opt/python/cp311-cp311" --include='*.cmake' "$venv" | while read -r f; do
    sed -i "s#/opt/python/cp311-cp311/include/python3.11#$py_include#g; s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$np_include#g; s#/opt/python/cp311-cp311#$py_prefix#g" "$f"
  done
fi
install="$venv/fql_msgs"
# Each interface package the peer needs beyond the wheels: fql_msgs from msg/, and tf2_msgs (no wheel).
build_interfaces() {
  local name="$1" src="$2"
  local stamp="$install/.built-from-$name"
  local want
  want="$(cat "$src/package.xml" "$src/CMakeLists.txt" "$src"/msg/*.msg $(ls "$src"/srv/*.srv 2>/dev/null) | sha256sum | cut -d' ' -f1)"
  [ "$(cat "$stamp" 2>/dev/null)" = "$want" ] && return 0
  say "building $name into $install"
  local build
  build="$(mktemp -d)"
  (cd "$build" && PATH="$venv/bin:$PATH" AMENT_PREFIX_PATH="$install:$venv" CMAKE_PREFIX_PATH="$install:$venv" \
    cmake "$src" -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$venv/bin/python" -DCMAKE_INSTALL_PREFIX="$install" >cmake.log 2>&1 \
    && PATH="$venv/bin:$PATH" make -j2 install >make.log 2>&1) || { cat "$build"/*.log >&2; rm -rf "$build"; exit 1; }
  rm -rf "$build"
  echo "$want" > "$stamp"
}
build_interfaces fql_msgs "$PWD/msg"
build_interfaces tf2_msgs "$PWD/tests/reference/tf2_msgs"
site="$(echo "$install"/lib/python3*/site-packages)"
echo "export AMENT_PREFIX_PATH='$install:$venv' PYTHONPATH='$site' LD_LIBRARY_PATH='$install/lib' ROS_PYTHON='$venv/bin/python'"
