# The tandem SITL image: every process of docker/docker-compose.yml runs it as
# `tandem <process> ...`, the Zenoh router too (`tandem router`). Build it from the
# repository root with BuildKit (the default builder of Docker 23 and later):
#
#     docker build -f docker/Dockerfile -t tandem:latest .
#
# or with `python -m tandem.sitl.deploy.image build`, which also hands this machine's pip
# configuration to the build (below) and picks a BuildKit-capable docker client.
#
# BASE_IMAGE: any image with Python >= 3.11 and its venv module (python3 -m venv), e.g.
# python:3.11-slim (the default, from Docker Hub) or, where Docker Hub is out of reach, a
# Debian bookworm made with debootstrap and `docker import`
# (`python -m tandem.sitl.deploy.image base`, tagged tandem-base:bookworm).
ARG BASE_IMAGE=python:3.11-slim

# Builder: wheels for tandem and every dependency, so the final stage needs no network.
# pip reads the host's configuration (index, certificate authority, constraints) from the
# optional secret `pip` (a tar of pip.conf and the files it names, docker/build-pip.sh),
# unpacked into a tmpfs for each RUN that needs it: it is in no layer of either stage.
FROM ${BASE_IMAGE} AS builder
RUN python3 -m venv /opt/tandem
WORKDIR /src
# the dependencies first, from pyproject.toml alone: a layer that survives source changes
COPY docker/build-pip.sh /usr/local/bin/build-pip
COPY pyproject.toml ./
RUN /opt/tandem/bin/python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt
RUN --mount=type=secret,id=pip --mount=type=tmpfs,target=/tmp/pipconf \
    build-pip wheel --no-cache-dir --wheel-dir /wheels -r /tmp/requirements.txt
COPY README.md ./
COPY sitl ./sitl
COPY vehicles ./vehicles
COPY comms ./comms
COPY analysis ./analysis
RUN --mount=type=secret,id=pip --mount=type=tmpfs,target=/tmp/pipconf \
    build-pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# Final: the wheels installed into a virtual environment, the wheel files removed, a
# non-root user (compose runs the services as TANDEM_UID:TANDEM_GID).
FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    PATH=/opt/tandem/bin:$PATH
COPY --from=builder /wheels /tmp/wheels
RUN python3 -m venv /opt/tandem \
    && /opt/tandem/bin/pip install --no-index --find-links /tmp/wheels tandem \
    && rm -rf /tmp/wheels \
    && useradd --create-home --uid 1000 --user-group tandem
USER tandem
WORKDIR /home/tandem
ENTRYPOINT ["tandem"]
CMD ["--help"]
