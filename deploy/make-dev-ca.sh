#!/bin/sh
# Make a DEVELOPMENT certificate authority and one certificate per role for a
# stackcause farm on several machines (Zenoh TLS with mutual authentication).
#
#   deploy/make-dev-ca.sh OUTDIR [ROUTER_NAME_OR_IP ...]
#
# OUTDIR gets:
#   ca.pem ca.key                      the authority (keep ca.key off the farm)
#   router.pem router.key              server certificate of the Zenoh router;
#                                      its subjectAltName lists every ROUTER_NAME_OR_IP
#                                      (default: localhost 127.0.0.1), which is what
#                                      workers and clients put in their connect endpoint
#   coordinator.pem coordinator.key    CN stackcause-coordinator
#   worker.pem worker.key              CN stackcause-worker (one for every worker machine, or
#                                      run `deploy/make-dev-ca.sh OUTDIR --role worker NAME`
#                                      to issue another certificate of that role from the same CA)
#   client.pem client.key              CN stackcause-client (robots and other API clients)
#
# The router's access control names roles by these common names, so keep them.
# Running it again keeps an existing CA and re-issues the role certificates.
# For production use your organisation's CA; the common names are what matter.
set -eu

usage() { echo "usage: $0 OUTDIR [ROUTER_NAME_OR_IP ...] | $0 OUTDIR --role ROLE NAME" >&2; exit 2; }
[ $# -ge 1 ] || usage
out=$1; shift
mkdir -p "$out"
umask 077
days=${DAYS:-825}

if [ ! -f "$out/ca.key" ]; then
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 -days "$days" \
    -subj "/O=stackcause dev/CN=stackcause dev CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
fi

# issue NAME CN SAN
issue() {
  name=$1 cn=$2 san=$3
  ext=$(mktemp)
  printf '%s\n' \
    "basicConstraints=critical,CA:FALSE" \
    "keyUsage=critical,digitalSignature,keyEncipherment" \
    "extendedKeyUsage=serverAuth,clientAuth" \
    "subjectAltName=$san" >"$ext"
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -subj "/O=stackcause dev/CN=$cn" -keyout "$out/$name.key" -out "$out/$name.csr" 2>/dev/null
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$ext"
  chmod 600 "$out/$name.key"; chmod 644 "$out/$name.pem"
  echo "$out/$name.pem  CN=$cn  $san"
}

if [ "${1:-}" = "--role" ]; then
  [ $# -eq 3 ] || usage
  role=$2 name=$3
  case "$role" in coordinator|worker|client) ;; *) echo "role must be coordinator, worker or client" >&2; exit 2 ;; esac
  issue "$name" "stackcause-$role" "DNS:$name"
  rm -f "$out/ca.srl"
  exit 0
fi

[ $# -ge 1 ] || set -- localhost 127.0.0.1
san=""
for n in "$@"; do
  case "$n" in
    *[!0-9.]*) entry="DNS:$n" ;;   # a name (also IPv6 literals end up here; use names for those)
    *) entry="IP:$n" ;;
  esac
  san="${san:+$san,}$entry"
done
chmod 644 "$out/ca.pem"
issue router stackcause-router "$san"
issue coordinator stackcause-coordinator "DNS:stackcause-coordinator"
issue worker stackcause-worker "DNS:stackcause-worker"
issue client stackcause-client "DNS:stackcause-client"
rm -f "$out/ca.srl"
echo "CA: $out/ca.pem (private key $out/ca.key: keep it off the farm machines)"
