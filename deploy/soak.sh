#!/usr/bin/env bash
# Soak: a long local session (deploy/local-session.sh) with the three nodes' resident memory
# sampled over time and cyclictest timing a thread at the same period on the same machine in
# the same run; then deploy/soak-analyze.py writes soak.json and soak.md (RSS slopes after
# warm-up, the loops' and the relay's deadline misses beside cyclictest's, packet accounting).
#
#   deploy/soak.sh [--duration S] [--rate-hz HZ] [--control-period-us US] [--out DIR] ...
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: deploy/soak.sh [options]

Runs a long session on this machine and measures what it leaks and how it keeps time.

  --duration S           how long the console streams (default 1800)
  --rate-hz HZ           console send rate (default 500, the live rate)
  --control-period-us US patient control loop period (default: configs/patient.toml's, 1000);
                         cyclictest runs at this interval too
  --profile FILE         netem profile (default configs/netem/default-session.toml)
  --sample-s S           RSS sampling interval (default 10)
  --warmup-s S           RSS samples before this are warm-up, left out of the slope
                         (default: the larger of 120 s and a sixth of the duration)
  --out DIR              where everything goes (default runs/soak-<timestamp>)
  --no-build             use the binaries already in target/release
  -h, --help             this text

Needs cyclictest (Debian package rt-tests); without it the soak runs and says so.
Writes DIR/session/ (the local session's files), DIR/rss.csv, DIR/cyclictest.json,
DIR/soak.json and DIR/soak.md.
USAGE
}

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
duration=1800
rate_hz=500
period_us=""
profile="$root/configs/netem/default-session.toml"
sample_s=10
warmup_s=""
out=""
build_flag=()

while [[ $# -gt 0 ]]; do
  case "$1" in
    --duration) duration="$2"; shift 2 ;;
    --rate-hz) rate_hz="$2"; shift 2 ;;
    --control-period-us) period_us="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    --sample-s) sample_s="$2"; shift 2 ;;
    --warmup-s) warmup_s="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --no-build) build_flag=(--no-build); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "soak: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
for v in duration rate_hz sample_s; do
  [[ "${!v}" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "soak: --${v//_/-} must be a number, got '${!v}'" >&2; exit 2; }
done
[[ -n "$out" ]] || out="$root/runs/soak-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$out"
out="$(cd "$out" && pwd)"

config="$root/configs/patient.toml"
if [[ -n "$period_us" ]]; then
  [[ "$period_us" =~ ^[0-9]+$ && "$period_us" -gt 0 ]] || { echo "soak: --control-period-us must be a positive integer, got '$period_us'" >&2; exit 2; }
  sed "s/^control_period_us = .*/control_period_us = $period_us/" "$root/configs/patient.toml" > "$out/patient.toml"
  grep -q "^control_period_us = $period_us\$" "$out/patient.toml" || { echo "soak: could not set control_period_us in configs/patient.toml" >&2; exit 1; }
  config="$out/patient.toml"
else
  period_us="$(sed -n 's/^control_period_us = \([0-9]*\).*/\1/p' "$config")"
fi

pids=()
cleanup() { for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done; }
trap cleanup EXIT INT TERM

echo "soak: ${duration} s at ${rate_hz} Hz, control period ${period_us} us, out=$out" >&2
"$root/deploy/local-session.sh" "${build_flag[@]}" --no-report --duration "$duration" --rate-hz "$rate_hz" \
  --profile "$profile" --config "$config" --out "$out/session" > "$out/session.txt" 2> "$out/session.log" &
session_pid=$!; pids+=("$session_pid")

if command -v cyclictest >/dev/null; then
  # One thread at the loop's period, normal priority like the nodes' loops, for the whole run.
  cyclictest -q -t1 -i "$period_us" -D "$(printf '%.0f' "$duration")" -h 20000 \
    --json="$out/cyclictest.json" > "$out/cyclictest.hist" 2> "$out/cyclictest.log" &
  pids+=("$!")
else
  echo "soak: cyclictest not found (apt-get install rt-tests): no reference figure" >&2
fi

# Resident memory of each node (its command and recording path name it), every sample_s seconds.
echo "t_s,patient_kb,relay_kb,console_kb" > "$out/rss.csv"
rss_of() {
  local pid; pid="$(pgrep -f -- "$1" | head -1 || true)"
  [[ -n "$pid" && -r "/proc/$pid/status" ]] && awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" || echo ""
}
t0=$(date +%s.%N)
while kill -0 "$session_pid" 2>/dev/null; do
  now=$(date +%s.%N)
  echo "$(awk -v a="$now" -v b="$t0" "BEGIN {printf \"%.1f\", a - b}"),$(rss_of "patient-side run .*$out/session/session.mcap"),$(rss_of "netem-relay run .*$out/session/relay.mcap"),$(rss_of "master-console stream .*$out/session/console.mcap")" >> "$out/rss.csv"
  sleep "$sample_s"
done
wait "$session_pid" || { echo "soak: the session failed; see $out/session.log" >&2; exit 1; }
wait || true
pids=()

[[ -n "$warmup_s" ]] || warmup_s="$(python3 -c "print(max(120.0, $duration / 6))")"
python3 "$root/deploy/soak-analyze.py" --dir "$out" --warmup-s "$warmup_s" --period-us "$period_us" --rate-hz "$rate_hz"
