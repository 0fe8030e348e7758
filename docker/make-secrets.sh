#!/bin/sh
# Writes the secrets of the docker compose SITL's Zenoh bus (docker/docker-compose.yml,
# docker/zenoh-router.json5): a certificate authority, the router's TLS certificate, one
# client certificate and one user/password per tandem service, and the router's list of
# users. Needs only the openssl command.
#
#     docker/make-secrets.sh [-d DIR] [-n NAME]... [-f]
#
#   -d DIR   where to write them (default: docker/secrets, which docker-compose.yml mounts)
#   -n NAME  another DNS name or IP address clients reach the router by (the router's
#            certificate always names zenoh-router, localhost and 127.0.0.1); repeat it.
#            For two hosts: -n the router host's LAN address or name.
#   -f       replace DIR's secrets (default: refuse if DIR holds anything)
#
# Everything is made in a fresh directory inside DIR, under umask 077, and moved into
# DIR only once all of it was made: a failure (one line, exit 2) leaves DIR as it was,
# and a replaced secret is never rewritten in place (a new file, mode 0600 from the
# start, takes its name).
#
# Written (DIR is mode 0700, every key and password file 0600):
#   ca.pem, ca.key              the CA; ca.key signs nothing else: keep it off the hosts
#   router.pem, router.key      the router's certificate (serverAuth), signed by the CA
#   SERVICE.pem, SERVICE.key    a client certificate whose CN is the service (mTLS)
#   SERVICE.auth                SERVICE:PASSWORD, the service's --zenoh-auth file
#   zenoh-users                 every SERVICE:PASSWORD, the router's dictionary_file
#   quad-link.key, ugv-link.key the handshake key of each vehicle's sim<->controller link
# for SERVICE in radio recorder quad-sim ugv-sim quad-ctrl ugv-ctrl (the services of
# docker-compose.yml; the router's access-control list gives each one its own keys).
# Certificates are ECDSA P-256, valid for DAYS days ($TANDEM_SECRETS_DAYS, default 365).
set -eu

SERVICES="radio recorder quad-sim ugv-sim quad-ctrl ugv-ctrl"
dir="$(dirname "$0")/secrets"
names=""
force=0
days="${TANDEM_SECRETS_DAYS:-365}"

die() {
    echo "$0: $*" >&2
    exit 2
}
usage() {
    echo "usage: $0 [-d DIR] [-n NAME]... [-f]" >&2
    exit 2
}
while getopts "d:n:f" opt; do
    case "$opt" in
        d) dir="$OPTARG" ;;
        n)
            case "$OPTARG" in
                '' | *[!A-Za-z0-9.:-]*) die "-n '$OPTARG': a DNS name or an IP address (letters, digits, '.', '-', ':')" ;;
            esac
            names="$names $OPTARG"
            ;;
        f) force=1 ;;
        *) usage ;;
    esac
done
shift $((OPTIND - 1))
[ $# -eq 0 ] || usage
command -v openssl >/dev/null || die "needs the openssl command"
case "$days" in
    '' | *[!0-9]* | 0 | 00*) die "TANDEM_SECRETS_DAYS must be a positive number of days, got '$days'" ;;
esac
[ -n "$dir" ] || die "-d '': give a directory"

umask 077
if [ -e "$dir" ] || [ -L "$dir" ]; then
    [ -d "$dir" ] || die "$dir exists and is not a directory"
    # refuse before touching it (its mode included) unless told to replace its secrets
    if [ "$force" -eq 0 ] && [ -n "$(ls -A "$dir")" ]; then
        die "$dir is not empty (use -f to replace its secrets)"
    fi
else
    mkdir -p "$dir" || die "cannot make $dir"
fi
chmod 700 "$dir" || die "cannot chmod 700 $dir"

# made here, moved into DIR at the end (the same file system: each move is a rename)
tmp="$dir/.make-secrets.$$"
mkdir "$tmp" || die "cannot make $tmp"
trap 'rm -rf "$tmp"' EXIT
trap 'exit 2' HUP INT TERM

# the router's subjectAltName: DNS names and IP addresses
san="DNS:zenoh-router,DNS:localhost,IP:127.0.0.1"
for n in $names; do
    case "$n" in
        *[!0-9.]*) case "$n" in *:*) san="$san,IP:$n" ;; *) san="$san,DNS:$n" ;; esac ;;
        *) san="$san,IP:$n" ;;
    esac
done

# openssl ARGS...: its output kept; on failure one line (its first error line), exit 2
ossl() {
    if ! out="$(openssl "$@" 2>&1)"; then
        die "openssl $1 failed: $(printf '%s\n' "$out" | grep -v '^[[:space:]]*$' | head -n 1)"
    fi
}

key() { ossl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1"; }

# sign NAME CN EXTENSIONS: NAME.key and NAME.pem, a certificate for CN signed by the CA
sign() {
    key "$tmp/$1.key"
    ossl req -new -key "$tmp/$1.key" -subj "/CN=$2" -out "$tmp/$1.csr"
    printf '%s\n' "$3" > "$tmp/$1.ext"
    ossl x509 -req -in "$tmp/$1.csr" -CA "$tmp/ca.pem" -CAkey "$tmp/ca.key" \
        -CAcreateserial -days "$days" -sha256 -extfile "$tmp/$1.ext" -out "$tmp/$1.pem"
    rm -f "$tmp/$1.csr" "$tmp/$1.ext"
}

key "$tmp/ca.key"
ossl req -x509 -new -key "$tmp/ca.key" -subj "/CN=tandem SITL CA" -days "$days" \
    -sha256 -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$tmp/ca.pem"
sign router zenoh-router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san"
: > "$tmp/zenoh-users"
for s in $SERVICES; do
    sign "$s" "$s" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
    ossl rand -hex 24
    printf '%s:%s\n' "$s" "$out" > "$tmp/$s.auth"
    printf '%s:%s\n' "$s" "$out" >> "$tmp/zenoh-users"
done
# the sim<->controller handshake keys, one per vehicle (quad-sim and quad-ctrl share
# quad-link.key, the UGV pair ugv-link.key): a passphrase each (TANDEM_LINK_KEY_FILE)
for v in quad ugv; do
    ossl rand -hex 32
    printf '%s\n' "$out" > "$tmp/$v-link.key"
done
rm -f "$tmp/ca.srl"
chmod 600 "$tmp"/*.key "$tmp"/*.auth "$tmp/zenoh-users"
chmod 644 "$tmp"/*.pem
for f in "$tmp"/*; do
    mv -f "$f" "$dir/" || die "cannot move $f into $dir"
done
echo "$0: wrote the CA, the router's certificate ($san) and the credentials of: $SERVICES, in $dir"
