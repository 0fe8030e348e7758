#!/bin/sh
# pip in the builder stage of docker/Dockerfile, with the host's pip configuration when
# the build was given one: the BuildKit secret `pip` (a tar of pip.conf and the files it
# names, made by `python -m tandem.sitl.deploy.image build`), unpacked into the tmpfs
# /tmp/pipconf that the RUN mounts, so it is in no layer. Arguments: pip's.
set -e
if [ -s /run/secrets/pip ]; then
    tar -xf /run/secrets/pip -C /tmp/pipconf
    export PIP_CONFIG_FILE=/tmp/pipconf/pip.conf
fi
exec /opt/tandem/bin/pip "$@"
