#!/usr/bin/env bash
# Two-site teleoperation session in network namespaces, over mutual TLS and the routers'
# access-control list: a console site and a patient site joined by veth through a WAN
# namespace, where the relay runs.
#
#   deploy/two-site.sh [--duration S] [--out DIR] [options]
#
#   console site (ns …-con)        WAN (ns …-wan)              patient site (ns …-pat)
#   10.77.1.2                      10.77.1.1 | 10.77.2.1       10.77.2.2
#   master-console ─┐                                          ┌─ patient-side
#                   router-console ──quic── (routed) ──quic── router-patient
#                   └────quic──── netem-relay (client of router-console)
#
# Every link is quic/ (TLS 1.3) with client certificates (deploy/dev-ca.sh); each site's router is
# `netem-relay router` with configs/zenoh/router-*.json5 and the default-deny list made from
# the keys module; the nodes are clients with configs/zenoh/<node>.json5. Needs root (ip netns).
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: deploy/two-site.sh [options]

Runs a teleoperation session between two sites emulated in network namespaces (needs root
and `ip netns`; where namespaces are not permitted it says so and exits 77, skipped).

  --duration SECONDS   how long the console streams (default 60)
  --out DIR            where the session's files go (default: runs/two-site-<timestamp>)
  --profile FILE       netem impairment profile (default configs/netem/default-session.toml)
  --source SPEC        console source, as deploy/local-session.sh (default scripted)
  --timing T           rate (default) or recorded, as deploy/local-session.sh
  --config FILE        patient config (default configs/patient.toml)
  --reset-after S      the console sends the reset S seconds after it sees E-Stop (default 2)
  --no-build           use the binaries already in target/release
  --bin-dir DIR        use the binaries in DIR (e.g. target/debug, as the tests do); no build
  --no-report          skip DIR/report.html
  --no-acl             routers without the access-control list (mTLS stays): to compare
  --fault SPEC         inject a fault (repeatable), T seconds after the console starts:
                         link-down@T+D   the patient site's WAN link down (ip link set down)
                                         for D seconds, then up again
                         kill@T:NODE[+R] kill -9 of NODE (console, relay, patient,
                                         router-console, router-patient), started again R s
                                         later (default 1): the patient with
                                         --start-in-estop, the console for the rest of
                                         --duration
                       T must be before the end of --duration.
                       A restarted node's files get ".N" (session.1.mcap, patient.1.log, ...);
                       faults.jsonl says what was done when; summary.json covers the
                       patient's first run and summary.N.json each restart (no report).
  -h, --help           this text

Writes what deploy/local-session.sh writes (session.mcap, console.mcap, relay.mcap,
summary.json, report.html, the nodes' logs) plus the routers' logs and exit statistics
(router-console.json, router-patient.json: endpoints, ACL denials) and DIR/certs (the
session's dev CA). summary.json gains "tls": true when every router listened and connected
over quic/ only (QUIC: TLS 1.3 with client certificates), so that every link of the session
was mutually authenticated.
USAGE
}

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=deploy/lib/finish-session.sh
source "$root/deploy/lib/finish-session.sh"
# shellcheck source=deploy/lib/session-args.sh
source "$root/deploy/lib/session-args.sh"
session_defaults "$root"
router_flags=()
fault_events=()

# --fault SPEC: link-down@T+D (the patient site's WAN link down at T s for D s) or
# kill@T:NODE[+R] (kill -9 at T s, started again R s later, default 1), T from the
# console's start.
add_fault() {
  local num='[0-9]+([.][0-9]+)?'
  if [[ "$1" =~ ^link-down@($num)\+($num)$ ]]; then
    local at="${BASH_REMATCH[1]}" for_s="${BASH_REMATCH[3]}"
    fault_events+=("$at link-down" "$(awk -v a="$at" -v d="$for_s" 'BEGIN { print a + d }') link-up")
  elif [[ "$1" =~ ^kill@($num):(console|relay|patient|router-console|router-patient)(\+($num))?$ ]]; then
    local at="${BASH_REMATCH[1]}" node="${BASH_REMATCH[3]}" after="${BASH_REMATCH[5]:-1}"
    fault_events+=("$at kill $node" "$(awk -v a="$at" -v r="$after" 'BEGIN { print a + r }') restart $node")
  else
    echo "two-site: bad --fault '$1': link-down@T+D or kill@T:NODE[+R] (NODE: console, relay, patient, router-console, router-patient)" >&2
    exit 2
  fi
}

while [[ $# -gt 0 ]]; do
  if session_option "$@"; then shift "$session_shift"; continue; fi
  case "$1" in
    --no-acl) router_flags+=(--no-acl); shift ;;
    --fault) add_fault "$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "two-site: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
session_check two-site
# A fault at or after the end of the stream would act on a session that has ended.
for event in "${fault_events[@]}"; do
  read -r at what _ <<<"$event"
  [[ "$what" == link-down || "$what" == kill ]] || continue
  awk -v a="$at" -v d="$duration" 'BEGIN { exit !(a < d) }' \
    || { echo "two-site: --fault at $at s is not before the end of the session (--duration $duration)" >&2; exit 2; }
done

# Namespaces need root and a kernel and container that permit them: try before anything else.
id=$(( $$ % 100000 ))
ns_con="teleop-$id-con" ns_wan="teleop-$id-wan" ns_pat="teleop-$id-pat"
probe_err="$( { [[ $EUID -eq 0 ]] || echo "not root"; } ; ip netns add "$ns_con" 2>&1 || true)"
if [[ -n "$probe_err" ]]; then
  echo "two-site: skipped: network namespaces are not permitted here ($probe_err); run as root on Linux with iproute2" >&2
  exit 77
fi
cleanup() {
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
  for ns in "$ns_con" "$ns_wan" "$ns_pat"; do ip netns del "$ns" 2>/dev/null || true; done
}
pids=()
trap cleanup EXIT INT TERM

session_make_out "$root" "two-site-"
session_binaries two-site "$root"

# The network: console site — WAN — patient site, the WAN namespace routing between them.
ip netns add "$ns_wan"
ip netns add "$ns_pat"
ip link add "c$id" netns "$ns_con" type veth peer name "wc$id" netns "$ns_wan"
ip link add "p$id" netns "$ns_pat" type veth peer name "wp$id" netns "$ns_wan"
ip -n "$ns_con" addr add 10.77.1.2/24 dev "c$id"
ip -n "$ns_wan" addr add 10.77.1.1/24 dev "wc$id"
ip -n "$ns_wan" addr add 10.77.2.1/24 dev "wp$id"
ip -n "$ns_pat" addr add 10.77.2.2/24 dev "p$id"
for ns in "$ns_con" "$ns_wan" "$ns_pat"; do ip -n "$ns" link set lo up; done
ip -n "$ns_con" link set "c$id" up
ip -n "$ns_wan" link set "wc$id" up
ip -n "$ns_wan" link set "wp$id" up
ip -n "$ns_pat" link set "p$id" up
ip -n "$ns_con" route add default via 10.77.1.1
ip -n "$ns_pat" route add default via 10.77.2.1
ip netns exec "$ns_wan" sysctl -qw net.ipv4.ip_forward=1

# The session's CA; the nodes run in $out, where configs/zenoh/*.json5 find certs/.
"$root/deploy/dev-ca.sh" --out "$out/certs" --san IP:10.77.1.2 --san IP:10.77.2.2 2>/dev/null
cd "$out"
zc="$root/configs/zenoh"

# Waits until something listens on UDP port 7447 (QUIC) in namespace $1.
wait_listening() {
  local i
  for i in $(seq 1 100); do
    ip netns exec "$1" ss -Hlun 'sport = :7447' | grep -q . && return 0
    sleep 0.1
  done
  echo "two-site: nothing listens on 7447 in $1; see $out/*.log" >&2
  exit 1
}

# The end of a session with faults: a summary per run of the patient (summary.json for the
# first, summary.N.json for restart N), from its recording, which a kill cuts at its last
# flush; the console's and relay's counts are their last runs' (a killed node writes none),
# and there is no path error or report (the intended path spans several console runs).
finish_fault_session() {
  local g s args
  for (( g = 0; g <= ${gen[patient]:-0}; g++ )); do
    s=""; (( g == 0 )) || s=".$g"
    [[ -s "$out/session$s.mcap" ]] || { echo "two-site: $out/session$s.mcap missing; see $out/patient$s.log" >&2; exit 1; }
    args=(--patient-mcap "$out/session$s.mcap" --out "$out/summary$s.json")
    [[ -s "$out/patient-summary$s.json" ]] && args+=(--patient-summary "$out/patient-summary$s.json")
    [[ -s "$out/console-stats$(sfx console).json" ]] && args+=(--console-summary "$out/console-stats$(sfx console).json")
    [[ -s "$out/relay-stats$(sfx relay).json" ]] && args+=(--relay-stats "$out/relay-stats$(sfx relay).json")
    "$bin/patient-side" summarize "${args[@]}" >/dev/null
  done
  python3 - "$out" "${gen[patient]:-0}" <<'PY'
import json, sys
out, last = sys.argv[1], int(sys.argv[2])
print(f"session with faults ({out}/faults.jsonl):")
for line in open(f"{out}/faults.jsonl"):
    f = json.loads(line)
    print(f"  {f['at_s']:8.3f} s  {f['fault']} {f['node']}")
for g in range(last + 1):
    name = "summary.json" if g == 0 else f"summary.{g}.json"
    s = json.load(open(f"{out}/{name}"))
    tr = [t for t in s["mode_transitions"] if "e_stop" in (t["from"], t["to"])]
    print(f"  patient run {g} ({name}): " + "; ".join(f"{t['time_s']:.1f} s {t['from']} -> {t['to']} ({t['reason']})" for t in tr))
    print(f"    E-Stop left only by reset: {s['reset']['estop_left_only_by_reset']}")
PY
}

echo "two-site: out=$out namespaces $ns_con, $ns_wan, $ns_pat" >&2
declare -A pid=() gen=()
# A node's files: its first run's named as deploy/local-session.sh names them, a restart's
# with ".N" before the extension (session.1.mcap, relay-stats.1.json, patient.1.log, ...).
sfx() { if (( ${gen[$1]:-0} == 0 )); then echo ""; else echo ".${gen[$1]}"; fi; }
# start_node NAME [ARG]: starts (or starts again) one node in its namespace; ARG is the
# console's duration, or the patient's extra flag.
start_node() {
  local name="$1" s
  s="$(sfx "$name")"
  case "$name" in
    router-patient|router-console)
      local ns="$ns_pat"; [[ "$name" == router-console ]] && ns="$ns_con"
      ip netns exec "$ns" "$bin/netem-relay" router "${router_flags[@]}" --zenoh-config "$zc/$name.json5" \
        --stats-out "$out/$name$s.json" >"$out/$name$s.stdout" 2>"$out/$name$s.log" </dev/null & ;;
    patient)
      ip netns exec "$ns_pat" "$bin/patient-side" run --config "$config" --zenoh-config "$zc/patient.json5" ${2:+"$2"} \
        --record "$out/session$s.mcap" --summary-out "$out/patient-summary$s.json" \
        >"$out/patient$s.stdout" 2>"$out/patient$s.log" </dev/null & ;;
    relay)
      ip netns exec "$ns_wan" "$bin/netem-relay" run --profile "$profile" --zenoh-config "$zc/relay.json5" \
        --stats-out "$out/relay-stats$s.json" --record "$out/relay$s.mcap" >"$out/relay$s.stdout" 2>"$out/relay$s.log" </dev/null & ;;
    console)
      ip netns exec "$ns_con" "$bin/master-console" stream --source "$source_spec" --timing "$timing" --duration-s "$2" \
        --reset-after-estop-s "$reset_after" --zenoh-config "$zc/console.json5" \
        --record "$out/console$s.mcap" --stats-out "$out/console-stats$s.json" \
        >"$out/console$s.stdout" 2>"$out/console$s.log" </dev/null & ;;
  esac
  pid[$name]=$!; pids+=("$!")
}

start_node router-patient
wait_listening "$ns_pat"
start_node router-console
wait_listening "$ns_con"
start_node patient
start_node relay
sleep 1
t0_ns="$(date +%s%N)"
elapsed() { local ms=$(( ($(date +%s%N) - t0_ns) / 1000000 )); printf '%d.%03d' $((ms / 1000)) $((ms % 1000)); }
start_node console "$duration"

# The faults, in time order; each is logged to faults.jsonl with the time it was done.
run_fault() {
  local what="$1" node="${2:-}" was_running=true
  case "$what" in
    link-down) ip -n "$ns_wan" link set "wp$id" down ;;
    link-up) ip -n "$ns_wan" link set "wp$id" up ;;
    kill)
      # A node that had already exited is said so in faults.jsonl (was_running: false).
      kill -KILL "${pid[$node]}" 2>/dev/null || was_running=false
      wait "${pid[$node]}" 2>/dev/null || true ;;
    restart)
      gen[$node]=$(( ${gen[$node]:-0} + 1 ))
      case "$node" in
        patient) start_node patient --start-in-estop ;;
        console) start_node console "$(awk -v d="$duration" -v now="$(elapsed)" 'BEGIN { r = d - now; printf "%.3f", (r > 1 ? r : 1) }')" ;;
        *) start_node "$node" ;;
      esac ;;
  esac
  local generation=0
  [[ -z "$node" ]] || generation="${gen[$node]:-0}"
  printf '{"at_s": %s, "unix_s": %s, "fault": "%s", "node": "%s", "generation": %s, "was_running": %s}\n' \
    "$(elapsed)" "$(date +%s.%N)" "$what" "$node" "$generation" "$was_running" >>"$out/faults.jsonl"
  echo "two-site: $(elapsed) s: $what $node" >&2
}
while read -r at what node; do
  [[ -n "$at" ]] || continue
  sleep "$(awk -v at="$at" -v now="$(elapsed)" 'BEGIN { d = at - now; printf "%.3f", (d > 0 ? d : 0) }')"
  run_fault "$what" "$node"
done < <(printf '%s\n' "${fault_events[@]}" | sort -g)

console_rc=0
wait "${pid[console]}" || console_rc=$?

# Stop in order (SIGTERM: the nodes flush, close their recordings and report), routers last.
for node in relay patient; do
  kill -TERM "${pid[$node]}" 2>/dev/null || true
  wait "${pid[$node]}" || true
done
cleanup
pids=()
trap - EXIT INT TERM

if [[ $console_rc -ne 0 ]]; then
  echo "two-site: the console failed (rc $console_rc); see $out/console$(sfx console).log" >&2
  exit 1
fi
for f in "router-console$(sfx router-console).json" "router-patient$(sfx router-patient).json"; do
  [[ -s "$out/$f" ]] || { echo "two-site: $out/$f missing; see $out/${f%.json}.log" >&2; exit 1; }
done
if [[ ${#fault_events[@]} -eq 0 ]]; then
  finish_session "$bin" "$out" "$report"
else
  finish_fault_session
fi
python3 - "$out" "router-console$(sfx router-console)" "router-patient$(sfx router-patient)" <<'PY'
import json, sys
out = sys.argv[1]
# Each router's last run (a restarted router's first run was killed and wrote no statistics).
routers = {n: json.load(open(f"{out}/{f}.json")) for n, f in zip(("router-console", "router-patient"), sys.argv[2:4])}
s = json.load(open(f"{out}/summary.json"))
s["tls"] = all(r["mtls_only"] for r in routers.values())
s["routers"] = {n: {k: r[k] for k in ("listen", "connect", "mtls_only", "acl", "acl_denied", "acl_unknown_identities")}
                for n, r in routers.items()}
json.dump(s, open(f"{out}/summary.json", "w"), indent=2)
denied = sum(r["acl_denied"] for r in routers.values())
print(f"  two sites over {'mutual TLS (QUIC)' if s['tls'] else 'NOT only mutual TLS'}; access-control denials: {denied}")
PY
