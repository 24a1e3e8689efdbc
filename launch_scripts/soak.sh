#!/usr/bin/env bash
# Soak test: MINUTES (default 30) of lockstep training through fql_sim + fql_agent, with both nodes' resident
# memory sampled every 10 s. Runs inside its own network namespace (needs root); prints the samples as CSV
# (seconds, sim RSS kB, agent RSS kB, agent env steps) and a last line with the first and last RSS.
#   launch_scripts/soak.sh [MINUTES] [TASK]
set -euo pipefail
cd "$(dirname "$0")/.."
minutes="${1:-30}"
task="${2:-Hopper-v4}"
case "$minutes" in
  '' | *[!0-9]* | 0) echo "soak: MINUTES must be a whole number of at least 1, not '$minutes'" >&2; exit 2 ;;
esac
# $bin and ensure_built, as train.sh and serve.sh have them.
. launch_scripts/common.sh
ensure_built
ns="fql-soak-$$"
out="$(mktemp -d)"
ip netns add "$ns"
cleanup() { kill -INT "${agent:-}" "${sim:-}" 2>/dev/null || true; sleep 2; ip netns del "$ns" 2>/dev/null || true; rm -rf "$out"; }
trap cleanup EXIT
ip -n "$ns" link set lo up
ip netns exec "$ns" "$bin/fql_sim" --env "$task" >/dev/null 2>"$out/sim.log" &
sim=$!
ip netns exec "$ns" "$bin/fql_agent" --env "$task" --out "$out/run" --set common.learning_starts=1000 >/dev/null 2>"$out/agent.log" &
agent=$!
rss() { awk '/^VmRSS/ { print $2 }' "/proc/$1/status" 2>/dev/null || echo 0; }
echo "seconds,sim_rss_kb,agent_rss_kb,agent_steps"
start=$(date +%s)
first=""
while [ $(( $(date +%s) - start )) -lt $(( minutes * 60 )) ]; do
  sleep 10
  kill -0 "$agent" 2>/dev/null && kill -0 "$sim" 2>/dev/null || { echo "soak: a node died" >&2; tail -5 "$out"/*.log >&2; exit 1; }
  # progress.json is rewritten every 2 s (losses.jsonl only every 1000 steps).
  steps=$(grep -o '"step": *[0-9]*' "$out/run/progress.json" 2>/dev/null | grep -o '[0-9]*$' || true)
  line="$(( $(date +%s) - start )),$(rss "$sim"),$(rss "$agent"),${steps:-0}"
  echo "$line"
  [ -n "$first" ] || first="$line"
done
echo "soak: first sample $first, last sample $line"
