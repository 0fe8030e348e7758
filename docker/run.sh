#!/bin/sh
# One run of the docker compose SITL, as one command: up, wait for the recorder, down.
#
#     docker/run.sh [-f OVERRIDE.yml]...
#
# Starts the deployment (docker/docker-compose.yml, and any -f override such as
# docker/docker-compose.zenohd.yml) detached, waits for the recorder, which ends once the
# run has (by itself, or when any service dies: the others then end within seconds),
# prints the recorder's last lines if it did not exit 0, takes the deployment down and
# exits with the recorder's status: 0 the run completed, 1 it was cut short (its
# summary.json says how: a service died, interrupted, overloaded ...), 2 the recorder
# refused (an existing run.mcap, bad input). SIGINT or SIGTERM takes the deployment
# down (recorded as interrupted). The log: runs/$TANDEM_RUN/ (default compose).
#
# Uses `docker compose` (v2) where present, else Debian's `docker-compose` (v1); the
# settings are compose's: docker/.env (docker/make-env.sh) and the TANDEM_* variables.
set -u

here="$(cd "$(dirname "$0")" && pwd -P)"
files="-f $here/docker-compose.yml"
while getopts "f:" opt; do
    case "$opt" in
        f) files="$files -f $OPTARG" ;;
        *) echo "usage: $0 [-f OVERRIDE.yml]..." >&2; exit 2 ;;
    esac
done
if docker compose version >/dev/null 2>&1; then
    compose="docker compose"
elif command -v docker-compose >/dev/null 2>&1; then
    compose="docker-compose"
else
    echo "$0: needs docker compose (v2) or docker-compose (Debian: apt-get install docker-compose)" >&2
    exit 2
fi
dc() {
    # shellcheck disable=SC2086  # (word splitting of $compose and $files is meant)
    $compose $files "$@"
}
down() {
    dc down >/dev/null 2>&1
}
trap 'down; rm -f "${out:-}"; exit 130' INT TERM

# (v1 reports a dependency that exited as unhealthy: not fatal here, the recorder's
# status below says what happened)
dc up -d || echo "$0: docker compose up reported errors; waiting for the recorder" >&2
recorder="$(dc ps -aq recorder)"
if [ -z "$recorder" ]; then
    echo "$0: no recorder container was created" >&2
    down
    exit 2
fi
# (in the background: the shell's `wait` gives way to a trapped signal at once)
out="$(mktemp)"
docker wait "$recorder" >"$out" &
wait $!
status="$(cat "$out")"
rm -f "$out"
if [ "$status" != 0 ]; then
    echo "$0: the recorder exited with status $status; its last lines:" >&2
    dc logs --no-color --tail 5 recorder >&2
fi
down
exit "$status"
