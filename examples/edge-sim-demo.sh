#!/usr/bin/env bash
# The edge agent on simulated EPOS4 drives, end to end, on loopback: a torqued serve, the agent
# (examples/edge-sim.toml, real time at 500 Hz), an arm, DEMO_SECONDS (default 3) of holding
# the arm against gravity, the agent's status and metrics, a stop. No hardware.
#   bash examples/edge-sim-demo.sh [path/to/torqued]
#   DEMO_SECONDS=10 bash examples/edge-sim-demo.sh   # the figures in docs/edge.md
#   MAX_MISSES=25 bash examples/edge-sim-demo.sh      # ride through more missed periods (CI)
#   RT_PRIORITY=80 bash examples/edge-sim-demo.sh     # the cycle thread under SCHED_FIFO 80, the
#                                                     # link's at 79 (where the process may;
#                                                     # refused: a warning, runs on)
#   UNIX=1 bash examples/edge-sim-demo.sh             # server and agent over a Unix socket
#                                                     # (the co-located transport), not TCP: the
#                                                     # agent's stream is framed (docs/frames.md)
#   UNIX=1 STREAM=grpc bash examples/edge-sim-demo.sh # the same over gRPC on the socket
#   FLOOR=1 bash examples/edge-sim-demo.sh            # also cyclictest (rt-tests) over the armed
#                                                     # seconds, at RT_PRIORITY + 1: the host's own
#                                                     # wake-up floor in the same window
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-target/release/torqued}"
[ -x "$bin" ] || cargo build --release --locked
dir="$(mktemp -d)"
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$dir"' EXIT

listen="127.0.0.1:0"
[ -z "${UNIX:-}" ] || listen="unix:$dir/torqued.sock"
"$bin" serve --listen "$listen" --log warn >"$dir/serve.out" 2>"$dir/serve.err" &
for _ in $(seq 100); do grep -q "listening on" "$dir/serve.out" && break; sleep 0.1; done
server="$(sed -n 's/^torqued serve: listening on //p' "$dir/serve.out")"
# The agent's [server] url: http://HOST:PORT, or the socket's unix:PATH as it is.
url="http://$server"
case "$server" in unix:*) url="$server" ;; esac
# MAX_MISSES: a shared CI machine without real-time scheduling may stall the loop for a few
# periods; the misses are counted below either way (the stop itself is tested in edge::cycle).
stream=""
[ -z "${STREAM:-}" ] || stream="\nstream = \"$STREAM\""
sed -e "s|url = \"http://127.0.0.1:50051\"|url = \"$url\"$stream|" \
    -e 's|control_listen = "127.0.0.1:9310"|control_listen = "127.0.0.1:0"|' \
    -e "s|^max_misses = 5 |max_misses = ${MAX_MISSES:-5} |" \
    -e "s|^rt_priority = 0 |rt_priority = ${RT_PRIORITY:-0} |" \
    examples/edge-sim.toml >"$dir/edge.toml"
"$bin" edge run --config "$dir/edge.toml" --log warn >"$dir/edge.out" 2>"$dir/edge.err" &
for _ in $(seq 300); do grep -q "control endpoint on" "$dir/edge.out" && break; sleep 0.1; done
agent="$(sed -n 's/.*control endpoint on //p' "$dir/edge.out")"
[ -n "$agent" ] || { cat "$dir/edge.err"; exit 1; }
echo "agent up at $agent, server at $server"
for _ in $(seq 100); do "$bin" edge status --agent "$agent" | grep -q '"link_up":true' && break; sleep 0.1; done
"$bin" edge arm --agent "$agent" >/dev/null
seconds="${DEMO_SECONDS:-3}"
if [ -n "${FLOOR:-}" ]; then
  command -v cyclictest >/dev/null || { echo "FLOOR=1: cyclictest not found (apt-get install rt-tests)"; exit 1; }
  cyclictest -m -p "$(( ${RT_PRIORITY:-0} + 1 ))" -i 2000 -t 1 -D "$seconds" -q -h 50000 >"$dir/floor.out" 2>&1 &
  floor_pid=$!
fi
sleep "$seconds"
status="$("$bin" edge status --agent "$agent")"
echo "status after $seconds s armed: $status"
curl -s "http://$agent/metrics" 2>/dev/null \
  | grep -E '^torqued_edge_(cycles|misses|stops|overruns)_total|_seconds_(sum|count|max)|le="(2e-4|5e-4|1e-3|2e-3)"|longest_miss_streak' || true
if [ -n "${FLOOR:-}" ]; then
  wait "$floor_pid" || true
  echo "host wake-up floor (cyclictest, 500 Hz, same window): $(grep -E '^# (Max|Avg) Latencies' "$dir/floor.out" | tr '\n' ' ')µs;" \
    "wake-ups >= 1 ms: $(awk '/^[0-9]/ && $1 >= 1000 {n += $2} END {print n + 0}' "$dir/floor.out")," \
    ">= 5 ms: $(awk '/^[0-9]/ && $1 >= 5000 {n += $2} END {print n + 0}' "$dir/floor.out")"
fi
"$bin" edge stop --agent "$agent" >/dev/null
grep -q '"phase":"running"' <<<"$status" || { echo "not running after the arm"; cat "$dir/edge.err"; exit 1; }
echo "ok: the simulated arm ran under the server's torques, then stopped"
