#!/usr/bin/env bash
# One-machine teleoperation session: patient-side, netem-relay and master-console over Zenoh
# on loopback (peer mode, multicast scouting off, explicit endpoints), a scenario with bursty
# loss and an outage, a clean stop, and a summary.
#
#   deploy/local-session.sh [--duration SECONDS] [--out DIR] [--profile FILE]
#                           [--source SPEC] [--timing rate|recorded] [--rate-hz HZ]
#                           [--port-base PORT] [--no-build]
#                           [--bin-dir DIR]
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: deploy/local-session.sh [options]

Runs a whole teleoperation session on this machine and prints its summary.

  --duration SECONDS   how long the console streams (default 60)
  --out DIR            where the session's files go (default: runs/<timestamp>)
  --profile FILE       netem impairment profile (default configs/netem/default-session.toml:
                       bursty Markov/Lomax loss and a 4 s outage at 20 s)
  --source SPEC        console source: scripted | synthetic[:SEED] | compass:PATH |
                       console-csv:FILE | netfi-log:FILE | mcap:FILE | keyboard | gamepad
                       (default scripted; keyboard and gamepad: a person drives the arms
                       from this terminal, keys in `master-console stream --help`)
  --timing T           rate: the source sampled at --rate-hz (default); recorded: one packet
                       per recorded sample at its own time (a recorded source's cadence and
                       bunching, e.g. a netfi-log's receive times)
  --rate-hz HZ         console send rate (default 500)
  --config FILE        patient config (default configs/patient.toml)
  --port-base PORT     first of three loopback TCP ports (default: picked free ports)
  --reset-after S      the console sends the reset S seconds after it sees E-Stop (default 2)
  --no-build           use the binaries already in target/release
  --bin-dir DIR        use the binaries in DIR (e.g. target/debug, as the tests and CI do);
                       no build
  --no-report          skip DIR/report.html (patient-side report DIR)
  -h, --help           this text

Writes DIR/session.mcap (patient recording), DIR/console.mcap, DIR/relay.mcap,
DIR/summary.json, DIR/report.html with its PNG figures, and the three nodes' logs; prints the
summary.
USAGE
}

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=deploy/lib/finish-session.sh
source "$root/deploy/lib/finish-session.sh"
# shellcheck source=deploy/lib/session-args.sh
source "$root/deploy/lib/session-args.sh"
session_defaults "$root"
rate_hz=500
port_base=""

while [[ $# -gt 0 ]]; do
  if session_option "$@"; then shift "$session_shift"; continue; fi
  case "$1" in
    --rate-hz) rate_hz="$2"; shift 2 ;;
    --port-base) port_base="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "local-session: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done

session_check local-session
session_make_out "$root" ""
session_binaries local-session "$root"

# Three free loopback ports (or consecutive ones from --port-base).
if [[ -n "$port_base" ]]; then
  p_patient=$port_base; p_relay=$((port_base + 1)); p_console=$((port_base + 2))
else
  read -r p_patient p_relay p_console < <(python3 - <<'PY'
import socket
socks = []
for _ in range(3):
    s = socket.socket(); s.bind(("127.0.0.1", 0)); socks.append(s)
print(*[s.getsockname()[1] for s in socks])
PY
)
fi
ep() { echo "tcp/127.0.0.1:$1"; }

pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT INT TERM

echo "local-session: out=$out ports patient=$p_patient relay=$p_relay console=$p_console" >&2
"$bin/patient-side" run --config "$config" --listen "$(ep $p_patient)" \
  --record "$out/session.mcap" --summary-out "$out/patient-summary.json" \
  >"$out/patient.stdout" 2>"$out/patient.log" &
pid_patient=$!; pids+=("$pid_patient")
"$bin/netem-relay" run --profile "$profile" --listen "$(ep $p_relay)" --connect "$(ep $p_patient)" \
  --stats-out "$out/relay-stats.json" --record "$out/relay.mcap" >"$out/relay.stdout" 2>"$out/relay.log" &
pid_relay=$!; pids+=("$pid_relay")
sleep 1
console_args=(stream --source "$source_spec" --timing "$timing" --rate-hz "$rate_hz" --duration-s "$duration"
  --reset-after-estop-s "$reset_after" --listen "$(ep $p_console)"
  --connect "$(ep $p_relay)" --connect "$(ep $p_patient)"
  --record "$out/console.mcap" --stats-out "$out/console-stats.json")
case "$source_spec" in
  # A person drives: the keys come from this terminal and the status lines go back to it.
  keyboard|gamepad)
    "$bin/master-console" "${console_args[@]}" >"$out/console.stdout" 2> >(tee "$out/console.log" >&2) ;;
  *)
    "$bin/master-console" "${console_args[@]}" >"$out/console.stdout" 2>"$out/console.log" ;;
esac
console_rc=$?

# Stop relay and patient cleanly (SIGTERM: they flush, close their recordings, report).
kill -TERM "$pid_relay" 2>/dev/null || true
wait "$pid_relay" || true
kill -TERM "$pid_patient" 2>/dev/null || true
wait "$pid_patient" || true
pids=()

if [[ $console_rc -ne 0 ]]; then
  echo "local-session: the console failed (rc $console_rc); see $out/console.log" >&2
  exit 1
fi
finish_session "$bin" "$out" "$report"
