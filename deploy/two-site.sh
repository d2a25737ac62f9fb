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
  --config FILE        patient config (default configs/patient.toml)
  --reset-after S      the console sends the reset S seconds after it sees E-Stop (default 2)
  --no-build           use the binaries already in target/release
  --bin-dir DIR        use the binaries in DIR (e.g. target/debug, as the tests do); no build
  --no-report          skip DIR/report.html
  --no-acl             routers without the access-control list (mTLS stays): to compare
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
duration=60
out=""
profile="$root/configs/netem/default-session.toml"
config="$root/configs/patient.toml"
source_spec="scripted"
reset_after=2
build=1
bin_dir=""
router_flags=()
report=1

while [[ $# -gt 0 ]]; do
  case "$1" in
    --duration) duration="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    --config) config="$2"; shift 2 ;;
    --source) source_spec="$2"; shift 2 ;;
    --reset-after) reset_after="$2"; shift 2 ;;
    --no-build) build=0; shift ;;
    --bin-dir) bin_dir="$2"; build=0; shift 2 ;;
    --no-report) report=0; shift ;;
    --no-acl) router_flags+=(--no-acl); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "two-site: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done

[[ "$duration" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "two-site: --duration must be a number of seconds, got '$duration'" >&2; exit 2; }
[[ -f "$profile" ]] || { echo "two-site: profile '$profile' not found" >&2; exit 2; }
[[ -f "$config" ]] || { echo "two-site: patient config '$config' not found" >&2; exit 2; }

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

[[ -n "$out" ]] || out="$root/runs/two-site-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$out"
out="$(cd "$out" && pwd)"

if [[ $build -eq 1 ]]; then
  echo "two-site: building (release)…" >&2
  (cd "$root" && cargo build --release --quiet -p patient-side -p netem-relay -p master-console)
fi
bin="${bin_dir:-${CARGO_TARGET_DIR:-$root/target}/release}"
[[ -d "$bin" ]] || { echo "two-site: no binaries directory $bin" >&2; exit 1; }
bin="$(cd "$bin" && pwd)"
for b in patient-side netem-relay master-console; do
  [[ -x "$bin/$b" ]] || { echo "two-site: $bin/$b missing (drop --no-build)" >&2; exit 1; }
done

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

echo "two-site: out=$out namespaces $ns_con, $ns_wan, $ns_pat" >&2
ip netns exec "$ns_pat" "$bin/netem-relay" router "${router_flags[@]}" --zenoh-config "$zc/router-patient.json5" \
  --stats-out "$out/router-patient.json" >"$out/router-patient.stdout" 2>"$out/router-patient.log" &
pids+=($!)
wait_listening "$ns_pat"
ip netns exec "$ns_con" "$bin/netem-relay" router "${router_flags[@]}" --zenoh-config "$zc/router-console.json5" \
  --stats-out "$out/router-console.json" >"$out/router-console.stdout" 2>"$out/router-console.log" &
pids+=($!)
wait_listening "$ns_con"
ip netns exec "$ns_pat" "$bin/patient-side" run --config "$config" --zenoh-config "$zc/patient.json5" \
  --record "$out/session.mcap" --summary-out "$out/patient-summary.json" \
  >"$out/patient.stdout" 2>"$out/patient.log" &
pid_patient=$!; pids+=("$pid_patient")
ip netns exec "$ns_wan" "$bin/netem-relay" run --profile "$profile" --zenoh-config "$zc/relay.json5" \
  --stats-out "$out/relay-stats.json" --record "$out/relay.mcap" >"$out/relay.stdout" 2>"$out/relay.log" &
pid_relay=$!; pids+=("$pid_relay")
sleep 1
console_rc=0
ip netns exec "$ns_con" "$bin/master-console" stream --source "$source_spec" --duration-s "$duration" \
  --reset-after-estop-s "$reset_after" --zenoh-config "$zc/console.json5" \
  --record "$out/console.mcap" --stats-out "$out/console-stats.json" \
  >"$out/console.stdout" 2>"$out/console.log" || console_rc=$?

# Stop in order (SIGTERM: the nodes flush, close their recordings and report), routers last.
for pid in "$pid_relay" "$pid_patient"; do
  kill -TERM "$pid" 2>/dev/null || true
  wait "$pid" || true
done
cleanup
pids=()
trap - EXIT INT TERM

if [[ $console_rc -ne 0 ]]; then
  echo "two-site: the console failed (rc $console_rc); see $out/console.log" >&2
  exit 1
fi
for f in router-console.json router-patient.json; do
  [[ -s "$out/$f" ]] || { echo "two-site: $out/$f missing; see $out/${f%.json}.log" >&2; exit 1; }
done
finish_session "$bin" "$out" "$report"
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
routers = {n: json.load(open(f"{out}/{n}.json")) for n in ("router-console", "router-patient")}
s = json.load(open(f"{out}/summary.json"))
s["tls"] = all(r["mtls_only"] for r in routers.values())
s["routers"] = {n: {k: r[k] for k in ("listen", "connect", "mtls_only", "acl", "acl_denied", "acl_unknown_identities")}
                for n, r in routers.items()}
json.dump(s, open(f"{out}/summary.json", "w"), indent=2)
denied = sum(r["acl_denied"] for r in routers.values())
print(f"  two sites over {'mutual TLS (QUIC)' if s['tls'] else 'NOT only mutual TLS'}; access-control denials: {denied}")
PY
