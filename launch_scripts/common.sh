# Sourced by train.sh and serve.sh: the environment both node pairs start in, and how a pair is stopped.

# Loopback only unless the caller chose otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bin=./target/release
[ -x "$bin/fql_sim" ] && [ -x "$bin/fql_agent" ] || cargo build --release --bins

# A signal interrupts `wait`; wait again until the process has really gone, then return its status.
reap() { while kill -0 "$1" 2>/dev/null; do wait "$1" || true; done; wait "$1"; }

# Waits for the pair's MAIN process, then stops OTHER; a signal (Ctrl-C, SIGTERM) stops both.
# Exits with MAIN's status.
run_pair() {
  local main="$1" other="$2" status=0
  trap "kill -INT $main $other 2>/dev/null || true" INT TERM
  reap "$main" || status=$?
  kill -INT "$other" 2>/dev/null || true
  reap "$other" || true
  exit "$status"
}
