# Sourced by train.sh and serve.sh: the environment both node pairs start in, and how a pair is stopped.

# Loopback only unless the caller chose otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# Where cargo puts the build: CARGO_TARGET_DIR when the caller set one (relative to the checkout, as cargo reads it here).
bin="${CARGO_TARGET_DIR:-./target}/release"
# A binary is stale when a file it was built from (cargo's dep-info beside it lists them: sources, the
# config and msg files it embeds, the git HEAD it records) or Cargo.toml/Cargo.lock is newer than it, as make
# judges; a `git pull` then rebuilds before anything runs. Cargo is asked only then, not every time: under
# `cargo test` the environment is not a shell's (CARGO_MANIFEST_DIR is set, and ring's build script watches
# it), so a script started by a test that asked cargo would rebuild what the test had just built.
stale_input() {
  [ -x "$1" ] && [ -f "$1.d" ] || { echo "$1"; return; }
  local f
  while IFS= read -r f; do
    [ -z "$f" ] || { [ -e "$f" ] && [ ! "$f" -nt "$1" ]; } || { echo "$f"; return; }
  done < <(sed -e 's/^[^:]*: *//' -e 's/\([^\\]\) /\1\n/g' -e 's/\\ / /g' "$1.d"; printf '%s\n' Cargo.toml Cargo.lock)
}
ensure_built() {
  local b changed=""
  for b in fql fql_sim fql_agent; do
    [ -n "$changed" ] || changed="$(stale_input "$bin/$b")"
  done
  [ -n "$changed" ] || return 0
  if command -v cargo >/dev/null; then
    cargo build --release --bins
  elif [ -x "$bin/fql" ] && [ -x "$bin/fql_sim" ] && [ -x "$bin/fql_agent" ]; then
    echo "$0: $changed is newer than the binaries in $bin, and cargo is not installed to rebuild them: running them as they are" >&2
  else
    echo "$0: cargo is not installed and $bin holds no built fql, fql_sim and fql_agent (launch_scripts/setup.sh installs cargo)" >&2
    exit 1
  fi
}

# fql_agent's options that take no value; every other --option takes one (--opt VALUE or --opt=VALUE). The
# scripts read their own options and the task from anywhere on the line, and pass the rest on in order.
is_flag() { case "$1" in --move-aside | --follow | --json | --help | -h | --version | -V | --standard-topics) return 0 ;; *) return 1 ;; esac; }

# A signal interrupts `wait`; wait again until the process has really gone, then return its status.
reap() { while kill -0 "$1" 2>/dev/null; do wait "$1" || true; done; wait "$1"; }

# run_pair MAY_END NAME_A PID_A NAME_B PID_B: runs until either node ends, then stops the other; a signal
# (Ctrl-C, SIGTERM) stops both. Exits 0 only when the pair ended as asked: the node MAY_END ("" for none)
# ended by itself with status 0, or a signal stopped both cleanly. A node that dies takes the other down
# with it, and the script exits non-zero naming it.
run_pair() {
  local may_end="$1" name_a="$2" a="$3" name_b="$4" b="$5" stopping=0 ended="" status=0 other other_name
  trap 'stopping=1; kill -INT "$a" "$b" 2>/dev/null || true' INT TERM
  # Polled rather than `wait -n`, which misses a node that ended before it was called; the short waits let a
  # trapped signal through at once. Bash reaps an ended child at once, so `kill -0` fails for it.
  while kill -0 "$a" 2>/dev/null && kill -0 "$b" 2>/dev/null; do
    sleep 0.2 &
    wait $! || true
  done
  if kill -0 "$a" 2>/dev/null; then ended="$b"; else ended="$a"; fi
  wait "$ended" && status=0 || status=$?
  if [ "$ended" = "$a" ]; then other="$b"; other_name="$name_b"; ended_name="$name_a"; else other="$a"; other_name="$name_a"; ended_name="$name_b"; fi
  kill -INT "$other" 2>/dev/null || true
  local other_status=0
  reap "$other" || other_status=$?
  if [ "$stopping" = 1 ]; then
    [ "$status" = 0 ] && [ "$other_status" = 0 ] && exit 0
    echo "launch: stopped; $ended_name exited with status $status, $other_name with $other_status" >&2
    exit 1
  fi
  if [ "$ended_name" = "$may_end" ] && [ "$status" = 0 ]; then
    exit "$other_status"
  fi
  echo "launch: $ended_name ended (status $status) while $other_name was running; $other_name stopped" >&2
  [ "$status" = 0 ] && exit 1
  exit "$status"
}
