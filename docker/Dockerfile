# The tandem SITL image: every process of docker/docker-compose.yml runs it as
# `tandem <process> ...`. Build from the repository root:
#
#     docker build -f docker/Dockerfile -t tandem:latest .
#
# (docker compose -f docker/docker-compose.yml build does the same).

# Builder: wheels for tandem and every dependency (compiled here if a platform
# has no binary wheel), so the final stage needs no compiler and no network.
FROM python:3.11-slim AS builder
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sitl ./sitl
COPY vehicles ./vehicles
COPY comms ./comms
COPY analysis ./analysis
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

# Final: the wheels installed, the wheel files removed, a non-root user.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib
COPY --from=builder /wheels /tmp/wheels
RUN pip install --no-index --find-links /tmp/wheels tandem \
    && rm -rf /tmp/wheels \
    && useradd --create-home --uid 1000 --user-group tandem
USER tandem
WORKDIR /home/tandem
ENTRYPOINT ["tandem"]
CMD ["--help"]
