# Generated from sitl/deploy/process_table.py by `python -m tandem.sitl.deploy.compose --write docker/docker-compose.yml`: do not edit.
# Run from the repository root: see README.md, "docker compose".
services:
  zenoh-router:
    image: ${TANDEM_IMAGE:-tandem:latest}
    command:
    - router
    - -c
    - /etc/zenoh/zenoh-router.json5
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    volumes:
    - type: bind
      source: ./zenoh-router.json5
      target: /etc/zenoh/zenoh-router.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/router.pem
      target: /run/secrets/router.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/router.key
      target: /run/secrets/router.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/zenoh-users
      target: /run/secrets/zenoh-users
      read_only: true
    ports:
    - ${TANDEM_ZENOH_PUBLISH:-127.0.0.1:7447}:7447
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
  radio:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - radio
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    depends_on:
      zenoh-router:
        condition: service_started
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
      TANDEM_RADIO_LEAD_S: ${TANDEM_RADIO_LEAD_S:-}
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/radio.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/radio.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/radio.auth
      target: /run/secrets/zenoh-auth
      read_only: true
  recorder:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - recorder
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    - --out
    - /runs/${TANDEM_RUN:-compose}
    depends_on:
      zenoh-router:
        condition: service_started
      radio:
        condition: service_healthy
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/recorder.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/recorder.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/recorder.auth
      target: /run/secrets/zenoh-auth
      read_only: true
    - ${TANDEM_RUNS:-../runs}:/runs
  quad-sim:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - quad-sim
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    depends_on:
      zenoh-router:
        condition: service_started
      radio:
        condition: service_healthy
      recorder:
        condition: service_healthy
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
      TANDEM_LINK_KEY_FILE: /run/secrets/link.key
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-sim.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-sim.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-sim.auth
      target: /run/secrets/zenoh-auth
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-link.key
      target: /run/secrets/link.key
      read_only: true
    extra_hosts:
    - host.docker.internal:host-gateway
  ugv-sim:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - ugv-sim
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    depends_on:
      zenoh-router:
        condition: service_started
      radio:
        condition: service_healthy
      recorder:
        condition: service_healthy
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
      TANDEM_LINK_KEY_FILE: /run/secrets/link.key
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-sim.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-sim.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-sim.auth
      target: /run/secrets/zenoh-auth
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-link.key
      target: /run/secrets/link.key
      read_only: true
    extra_hosts:
    - host.docker.internal:host-gateway
  quad-ctrl:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - quad-ctrl
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    - --sim-host
    - quad-sim
    depends_on:
      zenoh-router:
        condition: service_started
      radio:
        condition: service_healthy
      recorder:
        condition: service_healthy
      quad-sim:
        condition: service_healthy
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
      TANDEM_LINK_KEY_FILE: /run/secrets/link.key
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-ctrl.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-ctrl.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-ctrl.auth
      target: /run/secrets/zenoh-auth
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/quad-link.key
      target: /run/secrets/link.key
      read_only: true
  ugv-ctrl:
    image: ${TANDEM_IMAGE:-tandem:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
    - ugv-ctrl
    - ${TANDEM_SCENARIO:-seed-delay-1s}
    - --delay
    - ${TANDEM_DELAY:-}
    - --duration
    - ${TANDEM_DURATION:-}
    - --zenoh
    - ${TANDEM_ZENOH:-tls/zenoh-router:7447}
    - --host
    - 0.0.0.0
    - --quad-port
    - '14580'
    - --ugv-port
    - '14581'
    - --gcs
    - ${TANDEM_GCS:-host.docker.internal:14550}
    - --peer-timeout
    - '20.0'
    - --overload-limit
    - '10.0'
    - ${TANDEM_GCS_CONTROL:---no-gcs-control}
    - ${TANDEM_CLOCK:---realtime}
    - --sim-host
    - ugv-sim
    depends_on:
      zenoh-router:
        condition: service_started
      radio:
        condition: service_healthy
      recorder:
        condition: service_healthy
      ugv-sim:
        condition: service_healthy
    environment:
      TANDEM_READY_FILE: /tmp/ready
      TANDEM_ZENOH_AUTH_FILE: /run/secrets/zenoh-auth
      TANDEM_ZENOH_CONFIG_FILE: /etc/tandem/zenoh-client.json5
      TANDEM_LINK_KEY_FILE: /run/secrets/link.key
    healthcheck:
      test:
      - CMD
      - test
      - -f
      - /tmp/ready
      interval: 1s
      timeout: 2s
      retries: 60
    tmpfs:
    - /tmp
    cgroup_parent: ${TANDEM_CGROUP_PARENT:-}
    cpu_shares: 262144
    init: true
    restart: 'no'
    user: ${TANDEM_UID:-1000}:${TANDEM_GID:-1000}
    volumes:
    - type: bind
      source: ./zenoh-client.json5
      target: /etc/tandem/zenoh-client.json5
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ca.pem
      target: /run/secrets/ca.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-ctrl.pem
      target: /run/secrets/client.pem
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-ctrl.key
      target: /run/secrets/client.key
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-ctrl.auth
      target: /run/secrets/zenoh-auth
      read_only: true
    - type: bind
      source: ${TANDEM_SECRETS:-./secrets}/ugv-link.key
      target: /run/secrets/link.key
      read_only: true
