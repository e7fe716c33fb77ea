#!/usr/bin/env bash
# Real time with every role started by hand, as across machines: one zenohd, then
# `simulator --realtime --until arrived` and one `agent --id i` process per robot, all its clients.
# The probe behind docs/design.md "Real time" and docs/operations.md's 64-process figures.
#
#   scripts/realtime_by_hand.sh SCENARIO N          # N = the scenario's robot count
#
# Environment (all optional):
#   SIM_ARGS="--max-stretch-ms 300"  flags for the simulator (e.g. a fixed stretch)
#   AGENT_ARGS="..."                 flags for every agent
#   FREEZE=2 FREEZE_AT=4 FREEZE_FOR=3  SIGSTOP agent 2 at 4 s for 3 s (default: no freeze)
#   WALL=900                         stop the simulator (SIGINT: it still writes its summary) after
#                                    this many seconds of wall time
#   OUT=out/by-hand                  logs and summary.json go here
# Prints the summary's figures on one line. Builds nothing but zenohd when it is missing
# (scripts/install-zenohd); run `cargo test --workspace --locked --no-run` first, as the demo does.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
scenario=$1 n=$2
bin="$CARGO_TARGET_DIR/debug"
zenohd=${ZENOHD:-$(scripts/install-zenohd)}
out=${OUT:-out/by-hand}
rm -rf "$out" && mkdir -p "$out"
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
endpoint="tcp/127.0.0.1:$port"
client=(-m client -e "$endpoint" --no-multicast-scouting)
fleet="by-hand-$$"
pids=()
cleanup() { kill "${pids[@]}" 2>/dev/null || true; wait 2>/dev/null || true; }
trap cleanup EXIT

"$zenohd" -l "$endpoint" --no-multicast-scouting >"$out/zenohd.log" 2>&1 &
pids+=($!)
for _ in $(seq 100); do (echo >"/dev/tcp/127.0.0.1/$port") 2>/dev/null && break; sleep 0.1; done
# shellcheck disable=SC2086 # SIM_ARGS and AGENT_ARGS are lists of flags
"$bin/simulator" --scenario "$scenario" --fleet "$fleet" --realtime --until arrived "${client[@]}" \
  ${SIM_ARGS:-} --summary "$out/summary.json" >"$out/simulator.log" 2>&1 &
sim=$!
agents=()
for i in $(seq 0 $((n - 1))); do
  # shellcheck disable=SC2086
  RUST_LOG=${RUST_LOG:-warn} "$bin/agent" --id "$i" --fleet "$fleet" "${client[@]}" ${AGENT_ARGS:-} \
    >"$out/agent$i.log" 2>&1 &
  agents+=($!)
done
pids+=("${agents[@]}")
if [ -n "${FREEZE:-}" ]; then
  sleep "${FREEZE_AT:-4}"
  kill -STOP "${agents[$FREEZE]}"
  sleep "${FREEZE_FOR:-3}"
  kill -CONT "${agents[$FREEZE]}"
fi
if ! timeout "${WALL:-900}" tail --pid="$sim" -f /dev/null; then
  kill -INT "$sim"
fi
wait "$sim" || true
python3 - "$out/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"arrived {s['arrived']}/{s['agents']}  collisions {s['collisions']}  "
      f"min_distance {s['min_distance']:.3f} m  makespan {s['makespan_s']:.1f} s  "
      f"wall {s['wall_s']:.1f} s  held {s['watchdog_holds']}  barrier_timeouts {s['barrier_timeouts']}  "
      f"missing_plans {s['missing_plans']}  fallbacks {s['fallbacks']}  "
      f"stretched {s['stretched_ticks']} ticks (+{s['stretch_s']:.1f} s)  "
      f"peak_stretch {s.get('peak_stretch_ms', 0)} ms")
PY
