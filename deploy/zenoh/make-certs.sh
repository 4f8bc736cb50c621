#!/usr/bin/env bash
# Certificates and access control for mutual TLS at the Zenoh router (router-mtls.json5).
#
# Usage: make-certs.sh [-o DIR] [-p PREFIX] [-n NAMES] [-l ENDPOINTS] [-v DAYS] [-m MOUNT]
#                      [-r NAME]... N | ROBOT_ID...
#
#   N            robots r1..rN            ROBOT_ID...  explicit robot ids (e.g. r1 r2 forklift-7)
#   -o DIR       where to write (default: this script's folder, deploy/zenoh)
#   -p PREFIX    the deployment's key prefix (default: $SACP_KEY_PREFIX, else sacp)
#   -n NAMES     more names (DNS or IP, comma-separated) clients may dial the router by, beside
#                router, localhost and 127.0.0.1: the edge box's name and address for robots
#   -l ENDPOINTS the router's listen endpoints, comma-separated (default tls/0.0.0.0:7447;
#                quic/0.0.0.0:7447 takes the same certificates, over UDP)
#   -v DAYS      validity of the certificates issued now (default 365)
#   -m MOUNT     the folder the router finds DIR/tls/ files in, as written into
#                router-mtls.json5 (default /etc/sacplanner/tls, the compose mounts)
#   -r NAME      issue NAME's certificate again now (repeatable; "all": every one but the CA)
#
# Writes, in DIR:
#   tls/ca.crt, tls/ca.key     the fleet's certificate authority (made once; its key 0600:
#                              keep it offline once the fleet is issued)
#   tls/router.crt, .key       the router's certificate (CN router, the names above)
#   tls/NAME.crt, NAME.key     one client certificate per robot (CN = the robot id) and per
#                              service: costmap, waypoint, inference, worker, ops, sim
#                              (folder 0700; keys 0644 so a container's non-root user can read
#                              its bind-mounted file)
#   router-mtls.json5          the router config: TLS with client certificates required, and
#                              access control (default deny) by certificate common name for
#                              exactly these robots
#
# A certificate is kept unless it is missing, expires within 30 days, is not signed by this
# CA, or is named by -r: running the script again rotates what is due and nothing else.
# Robots left off the command line lose their certificate and their rules.
set -euo pipefail
set -f # no globbing: key expressions are full of *

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=acl.sh
. "$here/acl.sh"
out="$here"
prefix="${SACP_KEY_PREFIX:-sacp}"
names=""
listen="tls/0.0.0.0:7447"
days=365
mount="/etc/sacplanner/tls"
renew=()
RENEW_WITHIN_S=$((30 * 24 * 3600))
CA_DAYS=3650

usage() { sed -n '4,17p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2; exit 2; }

while getopts "o:p:n:l:v:m:r:h" opt; do
  case "$opt" in
    o) out="$OPTARG" ;;
    p) prefix="$OPTARG" ;;
    n) names="$OPTARG" ;;
    l) listen="$OPTARG" ;;
    v) days="$OPTARG" ;;
    m) mount="$OPTARG" ;;
    r) renew+=("$OPTARG") ;;
    *) usage ;;
  esac
done
shift $((OPTIND - 1))
[ $# -ge 1 ] || usage
command -v openssl >/dev/null || { echo "error: needs openssl" >&2; exit 2; }
[[ "$days" =~ ^-?[0-9]+$ ]] || { echo "error: -v takes a number of days" >&2; exit 2; }
acl_check_prefix "$prefix"

acl_robots "$@" # -> robots

tls="$out/tls"
mkdir -p "$tls"
chmod 700 "$tls"
umask 077
work="$(mktemp -d "$out/.certs.XXXXXX")"
trap 'rm -rf "$work"' EXIT

# --- the CA -------------------------------------------------------------------------------
if [ ! -f "$tls/ca.crt" ] || [ ! -f "$tls/ca.key" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -keyout "$tls/ca.key" -out "$tls/ca.crt" -days "$CA_DAYS" -subj "/CN=sacplanner-fleet-ca" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" 2>"$work/openssl.log" \
    || { cat "$work/openssl.log" >&2; exit 1; }
  chmod 600 "$tls/ca.key"
  chmod 644 "$tls/ca.crt"
  echo "made a new CA: $tls/ca.crt (every certificate below is issued again)" >&2
  renew+=(all)
fi

due() { # name: whether its certificate must be issued (again)
  local name="$1" r
  for r in "${renew[@]}"; do [ "$r" != all ] && [ "$r" != "$name" ] || return 0; done
  [ -f "$tls/$name.crt" ] && [ -f "$tls/$name.key" ] || return 0
  openssl x509 -in "$tls/$name.crt" -noout -checkend "$RENEW_WITHIN_S" >/dev/null || return 0
  openssl verify -CAfile "$tls/ca.crt" "$tls/$name.crt" >/dev/null 2>&1 || return 0
  return 1
}

issue() { # name extensions
  local name="$1" extensions="$2"
  printf '%s\n' "$extensions" >"$work/$name.ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -keyout "$work/$name.key" -out "$work/$name.csr" -subj "/CN=$name" 2>"$work/openssl.log" \
    && openssl x509 -req -sha256 -in "$work/$name.csr" -CA "$tls/ca.crt" -CAkey "$tls/ca.key" \
      -CAcreateserial -CAserial "$work/ca.srl" -days "$days" -out "$work/$name.crt" \
      -extfile "$work/$name.ext" 2>>"$work/openssl.log" \
    || { cat "$work/openssl.log" >&2; exit 1; }
  chmod 644 "$work/$name.crt" "$work/$name.key"
  mv "$work/$name.key" "$tls/$name.key"
  mv "$work/$name.crt" "$tls/$name.crt"
  issued+=("$name")
}

issued=()
san="DNS:router,DNS:localhost,IP:127.0.0.1"
IFS=, read -r -a extra_names <<<"$names"
for n in "${extra_names[@]}"; do
  [ -n "$n" ] || continue
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+=",IP:$n"; else san+=",DNS:$n"; fi
done
# The router's SAN list is part of its certificate: a changed -n list issues it again.
if [ -f "$tls/router.crt" ] && ! openssl x509 -in "$tls/router.crt" -noout -ext subjectAltName \
  2>/dev/null | tr -d ' \n' | grep -qxF "X509v3SubjectAlternativeName:${san//IP:/IPAddress:}"; then
  renew+=(router)
fi
if due router; then
  # Its own certificate also identifies it to another router of a mesh (subject router).
  issue router "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
fi
clients=("${robots[@]}" "${ACL_SERVICES[@]}" ops sim)
for name in "${clients[@]}"; do
  if due "$name"; then
    issue "$name" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
  fi
done
# Certificates of robots no longer in the fleet: gone (their subject is gone from the ACL).
for crt in "$tls"/*.crt; do
  [ -e "$crt" ] || continue
  name="$(basename "$crt" .crt)"
  keep=0
  for n in ca router "${clients[@]}"; do [ "$n" != "$name" ] || keep=1; done
  [ "$keep" = 1 ] || rm -f "$tls/$name.crt" "$tls/$name.key"
done

# --- router config --------------------------------------------------------------------------
IFS=, read -r -a listen_endpoints <<<"$listen"
{
  cat <<EOF
// Zenoh router of SACPlanner Edge with mutual TLS: a client needs a certificate of the fleet's
// CA, and its certificate's common name is its identity in the access control below.
// GENERATED by make-certs.sh for robots: ${robots[*]} (key prefix $prefix). Run it again to
// add or remove a robot or to rotate certificates, then restart the router.
//
// Subjects: each robot (its id), costmap, waypoint, inference, worker, ops (operators'
// tools: health, goals, monitoring), router (another router of a mesh) and sim (simulated
// robots $prefix/robot/sim-*). Everything not allowed below is denied.
{
  mode: "router",
  listen: { endpoints: $(_acl_list "${listen_endpoints[@]}") },
  scouting: { multicast: { enabled: false } },
  transport: {
    link: {
      tls: {
        root_ca_certificate: "$mount/ca.crt",
        listen_certificate: "$mount/router.crt",
        listen_private_key: "$mount/router.key",
        // Client certificates required: a client without one (or of another CA) is refused.
        enable_mtls: true,
        // Another router of a mesh is dialled with the same certificate.
        connect_certificate: "$mount/router.crt",
        connect_private_key: "$mount/router.key",
        verify_name_on_connect: true,
        // A link ends when a certificate on it expires: a rotated client reconnects.
        close_link_on_expiration: true,
      },
    },
  },
EOF
  acl_print cert_common_names "$prefix" "${robots[@]}"
  echo "}"
} >"$work/router-mtls.json5"
chmod 644 "$work/router-mtls.json5"
mv "$work/router-mtls.json5" "$out/router-mtls.json5"

echo "wrote $tls/ and $out/router-mtls.json5 for robots: ${robots[*]};" \
  "issued: ${issued[*]:-none}" >&2
