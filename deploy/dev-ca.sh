#!/usr/bin/env bash
# A development certificate authority for the nodes' mutual TLS (zenoh's quic/ links, TLS 1.3).
#
#   deploy/dev-ca.sh --out DIR [--san SAN]... [IDENTITY]...
#
# Writes DIR/ca.pem (the CA's certificate, every node's root_ca_certificate) and, for each
# identity, DIR/<identity>.pem and DIR/<identity>.key (its certificate and private key). The
# identity is the certificate's common name (CN): the routers' access-control list grants by
# it (teleop_protocol::keys::Role::identity; `netem-relay router --print-acl` shows the list).
#
# Default identities: the roles console, relay, patient, dashboard and dashboard-reset, and
# the routers router-console and router-patient. Every certificate is an ECDSA P-256 leaf for
# both TLS server and client use, valid 825 days, with the subject alternative names
# DNS:<identity>, DNS:localhost, IP:127.0.0.1 and each --san (e.g. --san IP:10.77.2.2: a
# client that verifies the router's name, zenoh's default, needs the address it dials here).
#
# An existing DIR/ca.pem and DIR/ca.key are reused, so identities can be added later with the
# same CA. The CA's key DIR/ca.key signs anything: on a real deployment keep it off the nodes,
# and use your organisation's CA instead of this one. Needs openssl (1.1.1 or later).
set -euo pipefail

usage() { sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

out=""
sans=()
ids=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --san) sans+=("$2"); shift 2 ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "dev-ca: unknown option '$1' (see --help)" >&2; exit 2 ;;
    *) ids+=("$1"); shift ;;
  esac
done
[[ -n "$out" ]] || { echo "dev-ca: --out DIR is required (see --help)" >&2; exit 2; }
command -v openssl >/dev/null || { echo "dev-ca: openssl not found (Debian: apt-get install openssl)" >&2; exit 1; }
[[ ${#ids[@]} -gt 0 ]] || ids=(console relay patient dashboard dashboard-reset router-console router-patient)
for id in "${ids[@]}"; do
  [[ "$id" =~ ^[a-z0-9][a-z0-9-]*$ ]] || { echo "dev-ca: identity '$id' must be lower-case letters, digits and '-'" >&2; exit 2; }
done
mkdir -p "$out"
umask 077

if [[ ! -s "$out/ca.pem" || ! -s "$out/ca.key" ]]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca.key" 2>/dev/null
  openssl req -x509 -new -key "$out/ca.key" -subj "/CN=teleop dev CA" -days 3650 -sha256 \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
  echo "dev-ca: new CA $out/ca.pem" >&2
fi

for id in "${ids[@]}"; do
  san="DNS:$id,DNS:localhost,IP:127.0.0.1"
  for s in "${sans[@]}"; do san="$san,$s"; done
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$id.key" 2>/dev/null
  ext="$(mktemp)"
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san" > "$ext"
  openssl req -new -key "$out/$id.key" -subj "/CN=$id" 2>/dev/null \
    | openssl x509 -req -CA "$out/ca.pem" -CAkey "$out/ca.key" -set_serial "0x$(openssl rand -hex 12)" \
        -days 825 -sha256 -extfile "$ext" -out "$out/$id.pem" 2>/dev/null
  rm -f "$ext"
done
chmod 644 "$out"/*.pem
echo "dev-ca: ${#ids[@]} identities in $out: ${ids[*]}" >&2
