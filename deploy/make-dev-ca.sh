#!/bin/sh
# Make a DEVELOPMENT certificate authority and the identities of a stackcause farm on several machines
# (Zenoh TLS with mutual authentication, plus a user and password per identity).
#
#   deploy/make-dev-ca.sh OUTDIR [ROUTER_NAME_OR_IP ...]    the CA, the router, the coordinator, the shared client
#   deploy/make-dev-ca.sh OUTDIR --worker NAME              one more worker machine, NAME
#   deploy/make-dev-ca.sh OUTDIR --client NAME              one more named client (its own fair share), NAME
#
# OUTDIR gets:
#   ca.pem ca.key                  the authority (keep ca.key off the farm)
#   router.pem router.key          the router's certificate; its subjectAltName lists every ROUTER_NAME_OR_IP
#                                  (default: localhost 127.0.0.1), what workers and clients put in their connect
#   coordinator.pem .key           CN stackcause-coordinator
#   client.pem .key                CN stackcause-client: the shared, anonymous client identity
#   worker-NAME.pem .key           CN stackcause-worker-NAME (--worker NAME)
#   client-NAME.pem .key           CN stackcause-client-NAME (--client NAME)
#   passwords.txt                  the router's user:password file: one line per identity, random passwords
#   coordinator.json5 client.json5 worker-NAME.toml client-NAME.json5
#                                  the deploy/ files of each identity with its user, password and certificate
#                                  filled in (still to set: the router's address)
#
# The router's access control (stackcause router, stackcause/acl.py) gives every worker-NAME user rules of its own:
# it may only announce itself, take jobs and hear cancellations under stackcause/workers/NAME/. So add a worker
# machine with --worker NAME, copy worker-NAME.toml (as /etc/stackcause/worker.toml) and its certificate files to
# it, and restart the router. Running it again keeps the CA and re-issues what it is asked for.
# For production use your organisation's CA; the common names and user names are what matter.
set -eu

usage() { echo "usage: $0 OUTDIR [ROUTER_NAME_OR_IP ...] | $0 OUTDIR --worker NAME | $0 OUTDIR --client NAME" >&2; exit 2; }
[ $# -ge 1 ] || usage
out=$1; shift
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
umask 077
days=${DAYS:-825}

if [ ! -f "$out/ca.key" ]; then
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 -days "$days" \
    -subj "/O=stackcause dev/CN=stackcause dev CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
fi
chmod 644 "$out/ca.pem"

# issue FILE CN SAN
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
  rm -f "$out/$name.csr" "$ext" "$out/ca.srl"
  chmod 600 "$out/$name.key"; chmod 644 "$out/$name.pem"
  echo "$out/$name.pem  CN=$cn  $san"
}

# password USER: a fresh random password for USER in passwords.txt (an existing line of USER is replaced)
password() {
  user=$1
  pw=$(openssl rand -hex 16)
  touch "$out/passwords.txt"
  grep -v "^$user:" "$out/passwords.txt" >"$out/passwords.txt.new" || true
  echo "$user:$pw" >>"$out/passwords.txt.new"
  mv "$out/passwords.txt.new" "$out/passwords.txt"
  chmod 600 "$out/passwords.txt"
  echo "$pw"
}

# fill TEMPLATE DEST NAME PASSWORD: a deploy/ file with this identity's name, password and certificate
fill() {
  sed -e "s/CHANGE-ME-name/$3/g" -e "s/CHANGE-ME-password/$4/g" "$here/$1" >"$out/$2"
  chmod 600 "$out/$2"
  echo "$out/$2"
}

check_name() {
  case "$1" in
    ''|*[!A-Za-z0-9_.-]*) echo "a name is 1..64 of A-Z a-z 0-9 _ . - (it becomes a key chunk), got '$1'" >&2; exit 2 ;;
  esac
  [ ${#1} -le 64 ] || { echo "a name is at most 64 characters" >&2; exit 2; }
}

case "${1:-}" in
  --worker)
    [ $# -eq 2 ] || usage
    check_name "$2"
    issue "worker-$2" "stackcause-worker-$2" "DNS:$2"
    fill worker-tls.toml "worker-$2.toml" "$2" "$(password "worker-$2")"
    echo "restart the router so that it adds worker-$2's access rules"
    exit 0 ;;
  --client)
    [ $# -eq 2 ] || usage
    check_name "$2"
    issue "client-$2" "stackcause-client-$2" "DNS:$2"
    pw=$(password "client-$2")
    sed -e "s#certs/client\.#certs/client-$2.#g" -e "s/user: \"client\"/user: \"client-$2\"/" \
      -e "s/CHANGE-ME-client/$pw/" "$here/client.json5" >"$out/client-$2.json5"
    chmod 600 "$out/client-$2.json5"
    echo "$out/client-$2.json5"
    echo "restart the router so that it adds client-$2's access rules"
    exit 0 ;;
  --*) usage ;;
esac

[ $# -ge 1 ] || set -- localhost 127.0.0.1
san=""
for n in "$@"; do
  case "$n" in
    *[!0-9.]*) entry="DNS:$n" ;;   # a name (also IPv6 literals end up here; use names for those)
    *) entry="IP:$n" ;;
  esac
  san="${san:+$san,}$entry"
done
issue router stackcause-router "$san"
issue coordinator stackcause-coordinator "DNS:stackcause-coordinator"
issue client stackcause-client "DNS:stackcause-client"
pw=$(password coordinator)
sed "s/CHANGE-ME-coordinator/$pw/" "$here/coordinator.json5" >"$out/coordinator.json5"; chmod 600 "$out/coordinator.json5"
pw=$(password client)
sed "s/CHANGE-ME-client/$pw/" "$here/client.json5" >"$out/client.json5"; chmod 600 "$out/client.json5"
echo "$out/passwords.txt  $out/coordinator.json5  $out/client.json5"
echo "CA: $out/ca.pem (private key $out/ca.key: keep it off the farm machines)"
echo "next: $0 $out --worker NAME, once per worker machine"
