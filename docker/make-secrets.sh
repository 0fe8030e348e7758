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
#   -f       overwrite DIR's secrets (default: refuse if DIR holds any)
#
# Written (DIR is mode 0700, every key and password file 0600):
#   ca.pem, ca.key              the CA; ca.key signs nothing else: keep it off the hosts
#   router.pem, router.key      the router's certificate (serverAuth), signed by the CA
#   SERVICE.pem, SERVICE.key    a client certificate whose CN is the service (mTLS)
#   SERVICE.auth                SERVICE:PASSWORD, the service's --zenoh-auth file
#   zenoh-users                 every SERVICE:PASSWORD, the router's dictionary_file
# for SERVICE in radio recorder quad-sim ugv-sim quad-ctrl ugv-ctrl (the services of
# docker-compose.yml; the router's access-control list gives each one its own keys).
# Certificates are ECDSA P-256, valid for DAYS days ($TANDEM_SECRETS_DAYS, default 365).
set -eu

SERVICES="radio recorder quad-sim ugv-sim quad-ctrl ugv-ctrl"
dir="$(dirname "$0")/secrets"
names=""
force=0
days="${TANDEM_SECRETS_DAYS:-365}"

usage() {
    echo "usage: $0 [-d DIR] [-n NAME]... [-f]" >&2
    exit 2
}
while getopts "d:n:f" opt; do
    case "$opt" in
        d) dir="$OPTARG" ;;
        n) names="$names $OPTARG" ;;
        f) force=1 ;;
        *) usage ;;
    esac
done
shift $((OPTIND - 1))
[ $# -eq 0 ] || usage
command -v openssl >/dev/null || { echo "$0: needs the openssl command" >&2; exit 2; }
case "$days" in
    '' | *[!0-9]*) echo "$0: TANDEM_SECRETS_DAYS must be a number of days, got '$days'" >&2; exit 2 ;;
esac

umask 077
mkdir -p "$dir"
chmod 700 "$dir"
if [ "$force" -eq 0 ] && [ -n "$(ls -A "$dir")" ]; then
    echo "$0: $dir is not empty (use -f to overwrite its secrets)" >&2
    exit 2
fi

# the router's subjectAltName: DNS names and IP addresses
san="DNS:zenoh-router,DNS:localhost,IP:127.0.0.1"
for n in $names; do
    case "$n" in
        *[!0-9.]* | '') case "$n" in *:*) san="$san,IP:$n" ;; *) san="$san,DNS:$n" ;; esac ;;
        *) san="$san,IP:$n" ;;
    esac
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# sign CN with the CA: sign NAME CN EXTENSIONS
sign() {
    key "$dir/$1.key"
    openssl req -new -key "$dir/$1.key" -subj "/CN=$2" -out "$dir/$1.csr"
    printf '%s\n' "$3" > "$dir/$1.ext"
    openssl x509 -req -in "$dir/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -days "$days" -sha256 -extfile "$dir/$1.ext" -out "$dir/$1.pem" \
        2>/dev/null
    rm -f "$dir/$1.csr" "$dir/$1.ext"
}

key "$dir/ca.key"
openssl req -x509 -new -key "$dir/ca.key" -subj "/CN=tandem SITL CA" -days "$days" \
    -sha256 -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$dir/ca.pem"
sign router zenoh-router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san"
: > "$dir/zenoh-users"
for s in $SERVICES; do
    sign "$s" "$s" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
    password="$(openssl rand -hex 24)"
    printf '%s:%s\n' "$s" "$password" > "$dir/$s.auth"
    printf '%s:%s\n' "$s" "$password" >> "$dir/zenoh-users"
done
rm -f "$dir/ca.srl"
chmod 600 "$dir"/*.key "$dir"/*.auth "$dir/zenoh-users"
chmod 644 "$dir"/*.pem
echo "$0: wrote the CA, the router's certificate ($san) and the credentials of: $SERVICES, in $dir"
