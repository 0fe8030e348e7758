#!/bin/sh
# Writes docker/.env, which docker compose reads beside docker/docker-compose.yml: this
# checkout's settings for the compose SITL.
#
#     docker/make-env.sh [-f]
#
#   -f   replace an existing docker/.env (default: refuse, and leave it as it is)
#
# Written:
#   COMPOSE_PROJECT_NAME  tandem-<folder>-<8 hex digits of the checkout's path>: two
#                         checkouts on one host never share containers or networks
#   TANDEM_UID, TANDEM_GID  who runs this script: the owner of docker/secrets (make them
#                         as the same user) and of the files the recorder writes in runs/
#   TANDEM_CGROUP_PARENT  "/" when the Docker engine uses its cgroupfs driver (every
#                         container would otherwise sit in one /docker cgroup, weighed
#                         like a single process: a real-time run on a loaded host falls
#                         behind); nothing with the systemd driver (containers sit in
#                         system.slice, beside the users' slices)
# A variable set in the shell overrides the file (compose's rule).
set -eu

here="$(cd "$(dirname "$0")" && pwd -P)"
env_file="$here/.env"
force=0
while getopts "f" opt; do
    case "$opt" in
        f) force=1 ;;
        *) echo "usage: $0 [-f]" >&2; exit 2 ;;
    esac
done
if [ -e "$env_file" ] && [ "$force" = 0 ]; then
    echo "$0: $env_file exists (use -f to replace it)" >&2
    exit 2
fi
checkout="$(dirname "$here")"
folder="$(basename "$checkout" | tr 'A-Z' 'a-z' | tr -c 'a-z0-9_-' '-' | cut -c1-20)"
digest="$(printf '%s' "$checkout" | sha256sum | cut -c1-8)"
driver="$(docker info --format '{{.CgroupDriver}}' 2>/dev/null || true)"
tmp="$env_file.$$"
{
    echo "# written by docker/make-env.sh for $checkout"
    echo "COMPOSE_PROJECT_NAME=tandem-${folder%-}-$digest"
    echo "TANDEM_UID=$(id -u)"
    echo "TANDEM_GID=$(id -g)"
    if [ "$driver" = cgroupfs ]; then
        echo "TANDEM_CGROUP_PARENT=/"
    fi
} > "$tmp"
mv "$tmp" "$env_file"
echo "$env_file: project tandem-${folder%-}-$digest, uid $(id -u), cgroup driver ${driver:-unknown}"
