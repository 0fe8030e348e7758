"""docker compose for the SITL, generated from the one process table.

`docker/docker-compose.yml` is this module's output, committed; a test checks that
it still equals what the process table gives. Regenerate or check it with

    python -m tandem.sitl.deploy.compose --write docker/docker-compose.yml
    python -m tandem.sitl.deploy.compose --check docker/docker-compose.yml  # exit 1 if stale

One service per `ProcessSpec` (service name = process name = `tandem` subcommand,
`command` = `[name, *args]` for the image's `tandem` entry point, `depends_on`
from the spec), plus `zenoh-router` (`tandem router`, a zenoh-python router, in the same
image, or with the override file `docker/docker-compose.zenohd.yml` the official
`eclipse/zenoh` image; either with
`docker/zenoh-router.json5`). Under compose:

- every tandem process is a Zenoh client of `tls/zenoh-router:7447`
  (`embedded_router=False`: the radio gets no `--listen`), through TLS with mutual
  certificates, logged in with its own user and password, and allowed by the router's
  access-control list to put, subscribe to, serve and query only its own keys
  (`service_keys`, spelled by `tandem.comms.keys`); the secrets are files
  `docker/make-secrets.sh` writes into docker/secrets/, each service mounting its own
  (certificate, key and `--zenoh-auth` file, `TANDEM_ZENOH_AUTH_FILE`) and the CA, with
  `docker/zenoh-client.json5` as its `--zenoh-config` (`TANDEM_ZENOH_CONFIG_FILE`);
  every tandem service runs as `${TANDEM_UID}:${TANDEM_GID}`, the owner of those files;
- the sims bind 0.0.0.0 (`--host`), the controllers reach their sim by service
  name (`--sim-host quad-sim` / `ugv-sim`);
- real time is the default; `TANDEM_CLOCK=--no-realtime` gives lockstep;
- both sims send their ground-station MAVLink to `host.docker.internal:14550`
  (QGroundControl's default UDP port on the host; `extra_hosts: host-gateway`);
- the recorder writes `runs/${TANDEM_RUN}` of the repository (a bind mount);
- a service is healthy once its process said READY: with `TANDEM_READY_FILE`
  set, the process writes that file (in a per-container tmpfs /tmp).

Environment variables (compose interpolation `${VAR:-default}`):

    TANDEM_SCENARIO   scenario name                        (seed-delay-1s)
    TANDEM_DELAY      τ in s; empty (the default): the scenario's own τ
    TANDEM_DURATION   the run's length in s of sim time; empty (the default): the scenario's
    TANDEM_CLOCK      --realtime, or --no-realtime for lockstep (--realtime)
    TANDEM_RUN        folder under runs/ for run.mcap and summary.json (compose)
    TANDEM_ZENOH      the router endpoint the processes connect to (tls/zenoh-router:7447)
    TANDEM_ZENOH_PUBLISH  host address:port the router is published on (127.0.0.1:7447)
    TANDEM_GCS        where the sims send ground-station MAVLink (host.docker.internal:14550)
    TANDEM_GCS_CONTROL  --gcs-control: the sims take PARAM_SET from an unsigned ground
                      station in real time (--no-gcs-control)
    TANDEM_UID, TANDEM_GID  the tandem services' user: owner of docker/secrets and of the
                      files in runs/ (1000)
    TANDEM_IMAGE      the image every service runs (tandem:latest)
    TANDEM_SECRETS    the folder of make-secrets.sh's files (./secrets, beside the file)
    TANDEM_RUNS       the folder mounted as /runs (../runs: the checkout's runs/)
    TANDEM_CGROUP_PARENT  the services' parent cgroup (empty: the engine's default;
                      docker/make-env.sh writes "/" for the cgroupfs driver)

`--write FILE` also writes the router's and the clients' Zenoh configurations beside
FILE (`zenoh-router.json5`, `zenoh-client.json5`, `router_config`, `client_config`) and
the eclipse/zenoh override (`docker-compose.zenohd.yml`, `zenohd_document`), and
`--check FILE` checks them too.

The YAML is written with PyYAML's `yaml.safe_dump` (block style, the document's
order) under a generated header comment, and read back with `yaml.safe_load`'s
loader (duplicate keys refused); `--check` compares the file's mapping with the
generated one and names the first service and field that differ.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import yaml

from tandem.sitl.deploy.process_table import ProcessSpec, process_table
from tandem.sitl.procs.options import GCS_PORT, SitlOptions
from tandem.sitl.scenario import load_scenario

__all__ = [
    "CLIENT_CONFIG_FILE",
    "COMPOSE_FILE",
    "DEFAULT_SCENARIO",
    "ROUTER_CONFIG_FILE",
    "ROUTER_SERVICE",
    "SERVICES",
    "ComposeYamlError",
    "ServiceKeys",
    "client_config",
    "compose_document",
    "compose_options",
    "compose_yaml",
    "config_text",
    "first_difference",
    "main",
    "parse_yaml",
    "router_config",
    "service_keys",
    "with_defaults",
    "zenohd_document",
    "zenohd_yaml",
]

# in a source checkout: sitl/deploy/compose.py -> docker/docker-compose.yml
COMPOSE_FILE = Path(__file__).resolve().parents[2] / "docker" / "docker-compose.yml"
DEFAULT_SCENARIO = "seed-delay-1s"
ROUTER_SERVICE = "zenoh-router"
ROUTER_PORT = 7447
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"  # the zenohd matching the eclipse-zenoh Python we test
ROUTER_CONFIG = "/etc/zenoh/zenoh-router.json5"  # where docker/zenoh-router.json5 is mounted
CLIENT_CONFIG = "/etc/tandem/zenoh-client.json5"  # where docker/zenoh-client.json5 is mounted
ROUTER_CONFIG_FILE = "zenoh-router.json5"  # beside the compose file
ZENOHD_FILE = "docker-compose.zenohd.yml"  # beside it too: the eclipse/zenoh router
CLIENT_CONFIG_FILE = "zenoh-client.json5"
SECRETS = "${TANDEM_SECRETS:-./secrets}"  # docker/make-secrets.sh writes them there
SECRETS_IN = PurePosixPath("/run/secrets")  # where a container finds its own
SERVICES = ("radio", "recorder", "quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")
TANDEM_IMAGE = "${TANDEM_IMAGE:-tandem:latest}"
RUNS_DIR = PurePosixPath("/runs")  # the mount point of the repository's runs/ folder
READY_FILE = "/tmp/ready"  # written by a process once it printed READY (TANDEM_READY_FILE)
GCS_HOST = "host.docker.internal"
# a controller reaches its sim by the sim's service name
CONTROLLER_SIM = {"quad-ctrl": "quad-sim", "ugv-ctrl": "ugv-sim"}
SIMS = ("quad-sim", "ugv-sim")
# which vehicle's link key a service holds (the sim and its controller share one)
_LINK_OF = {"quad-sim": "quad", "quad-ctrl": "quad", "ugv-sim": "ugv", "ugv-ctrl": "ugv"}

HEADER = (
    "# Generated from sitl/deploy/process_table.py by "
    "`python -m tandem.sitl.deploy.compose --write docker/docker-compose.yml`: do not edit.\n"
    '# Run from the repository root: see README.md, "docker compose".\n'
)


def _var(name: str, default: str) -> str:
    return "${" + name + ":-" + default + "}"


def compose_options() -> SitlOptions:
    """The options of every process under compose (placeholders for compose interpolation)."""
    return SitlOptions(
        scenario=_var("TANDEM_SCENARIO", DEFAULT_SCENARIO),
        delay_s=load_scenario(DEFAULT_SCENARIO).delay_s,  # replaced by ${TANDEM_DELAY:-}
        duration_s=load_scenario(DEFAULT_SCENARIO).duration_s,  # by ${TANDEM_DURATION:-}
        endpoint=_var("TANDEM_ZENOH", f"tls/{ROUTER_SERVICE}:{ROUTER_PORT}"),
        realtime=True,  # replaced by ${TANDEM_CLOCK:---realtime}
        host="0.0.0.0",
        gcs=_var("TANDEM_GCS", f"{GCS_HOST}:{GCS_PORT}"),
    )


def _compose_args(args: tuple[str, ...]) -> list[str]:
    """A spec's arguments with the compose switches: the delay and the clock."""
    out = list(args)
    if "--delay" in out:
        i = out.index("--delay") + 1
        out[i] = _var("TANDEM_DELAY", "")  # empty: the scenario's own τ
    if "--duration" in out:
        i = out.index("--duration") + 1
        out[i] = _var("TANDEM_DURATION", "")  # empty: the scenario's own duration
    if "--realtime" in out:
        out[out.index("--realtime")] = _var("TANDEM_CLOCK", "--realtime")
    if "--no-gcs-control" in out:  # unsigned PARAM_SETs refused unless the host says so
        out[out.index("--no-gcs-control")] = _var("TANDEM_GCS_CONTROL", "--no-gcs-control")
    return out


def _bind(source: str, target: PurePosixPath | str) -> dict:
    """A read-only bind mount whose source must exist (the long syntax: compose refuses to
    start instead of making a directory where a secret file is missing)."""
    return {"type": "bind", "source": source, "target": str(target), "read_only": True}


# the owner of docker/secrets (its keys and passwords are mode 0600)
_USER = "${TANDEM_UID:-1000}:${TANDEM_GID:-1000}"


def _healthcheck() -> dict:
    """Healthy once the process said READY (it wrote READY_FILE)."""
    return {"test": ["CMD", "test", "-f", READY_FILE], "interval": "1s", "timeout": "2s",
            "retries": 60}  # fmt: skip


# A container's CPU weight: the most cgroup v1 allows (cgroup v2: weight 10000). Docker's
# cgroupfs driver puts every container in one /docker cgroup that weighs as much as one
# busy process, so beside 16 busy loops a real-time run went 0.21x real time; with
# cgroup_parent "/" (TANDEM_CGROUP_PARENT, docker/make-env.sh sets it for that driver)
# 0.54x; with this weight as well, 1.000x and no late sample. The run's processes sleep
# between steps: the weight gives them what they ask for, not more.
CPU_SHARES = 262144


def _scheduling() -> dict:
    """A service's CPU weight and where its cgroup sits (TANDEM_CGROUP_PARENT; empty: the
    engine's default). Real-time priority (SCHED_FIFO) needs privileges a container lacks
    by default: each process says so in one line and keeps normal scheduling."""
    return {"cgroup_parent": _var("TANDEM_CGROUP_PARENT", ""), "cpu_shares": CPU_SHARES}


def _service(spec: ProcessSpec) -> dict:
    command = [spec.name, *_compose_args(spec.args)]
    if spec.name in CONTROLLER_SIM:
        command += ["--sim-host", CONTROLLER_SIM[spec.name]]
    depends = {ROUTER_SERVICE: {"condition": "service_started"}}
    for dep in spec.depends_on:
        depends[dep] = {"condition": "service_healthy"}
    svc: dict = {
        "image": TANDEM_IMAGE,
        "build": {"context": "..", "dockerfile": "docker/Dockerfile"},
        "command": command,
        "depends_on": depends,
        "environment": {
            "TANDEM_READY_FILE": READY_FILE,
            "TANDEM_ZENOH_AUTH_FILE": str(SECRETS_IN / "zenoh-auth"),
            "TANDEM_ZENOH_CONFIG_FILE": CLIENT_CONFIG,
            # the radio's real-time release lead (tandem radio --release-lead): across a
            # network, more than the one-way latency to the far controllers (empty: its default)
            **({"TANDEM_RADIO_LEAD_S": "${TANDEM_RADIO_LEAD_S:-}"} if spec.name == "radio" else {}),
        },
        "healthcheck": _healthcheck(),
        "tmpfs": ["/tmp"],  # fresh per container start: no stale ready file
        **_scheduling(),
        "init": True,
        "restart": "no",
        "user": _USER,
        "volumes": [
            _bind(f"./{CLIENT_CONFIG_FILE}", CLIENT_CONFIG),
            _bind(f"{SECRETS}/ca.pem", SECRETS_IN / "ca.pem"),
            _bind(f"{SECRETS}/{spec.name}.pem", SECRETS_IN / "client.pem"),
            _bind(f"{SECRETS}/{spec.name}.key", SECRETS_IN / "client.key"),
            _bind(f"{SECRETS}/{spec.name}.auth", SECRETS_IN / "zenoh-auth"),
        ],
    }
    link = _LINK_OF.get(spec.name)
    if link is not None:  # its vehicle's sim<->controller handshake key (make-secrets.sh)
        svc["environment"]["TANDEM_LINK_KEY_FILE"] = str(SECRETS_IN / "link.key")
        svc["volumes"].append(_bind(f"{SECRETS}/{link}-link.key", SECRETS_IN / "link.key"))
    if spec.name in SIMS:
        svc["extra_hosts"] = [f"{GCS_HOST}:host-gateway"]
    if spec.name == "recorder":
        svc["volumes"].append(f"${{TANDEM_RUNS:-../runs}}:{RUNS_DIR}")
    return svc


def compose_document() -> dict:
    """The compose document (a dict, in file order) from the process table."""
    out_dir = RUNS_DIR / _var("TANDEM_RUN", "compose")
    table = process_table(compose_options(), Path(str(out_dir)), embedded_router=False)
    names = [spec.name for spec in table]
    missing = (set(CONTROLLER_SIM) | set(CONTROLLER_SIM.values()) | set(SIMS)) - set(names)
    if missing:
        raise ValueError(f"process table lacks {sorted(missing)}: update sitl/deploy/compose.py")
    if tuple(names) != SERVICES:
        raise ValueError(f"process table has {names}, the secrets and the access-control "
                         f"list {list(SERVICES)}: update sitl/deploy/compose.py and "
                         "docker/make-secrets.sh")  # fmt: skip
    services: dict = {
        ROUTER_SERVICE: {
            "image": TANDEM_IMAGE,  # (built by the other services: no build of its own)
            # (no health check: the override of ZENOHD_FILE could not take it away in
            # docker-compose v1; the others wait for it to have started, their Zenoh
            # clients retry until it listens)
            "command": ["router", "-c", ROUTER_CONFIG],
            "tmpfs": ["/tmp"],
            **_scheduling(),
            "volumes": [
                _bind(f"./{ROUTER_CONFIG_FILE}", ROUTER_CONFIG),
                _bind(f"{SECRETS}/ca.pem", SECRETS_IN / "ca.pem"),
                _bind(f"{SECRETS}/router.pem", SECRETS_IN / "router.pem"),
                _bind(f"{SECRETS}/router.key", SECRETS_IN / "router.key"),
                _bind(f"{SECRETS}/zenoh-users", SECRETS_IN / "zenoh-users"),
            ],
            "ports": [_var("TANDEM_ZENOH_PUBLISH", f"127.0.0.1:{ROUTER_PORT}") + f":{ROUTER_PORT}"],
            "init": True,
            "restart": "no",
            "user": _USER,
        }
    }
    for spec in table:
        services[spec.name] = _service(spec)
    return {"services": services}


def zenohd_document() -> dict:
    """The override file (ZENOHD_FILE) that runs the router from the eclipse/zenoh image
    (TANDEM_ROUTER_IMAGE) with the same configuration, instead of `tandem router`: for
    hosts that reach Docker Hub."""
    return {
        "services": {
            ROUTER_SERVICE: {
                "image": _var("TANDEM_ROUTER_IMAGE", ZENOH_IMAGE),
                "command": ["-c", ROUTER_CONFIG],
            }
        }
    }


ZENOHD_HEADER = (
    "# Generated by `python -m tandem.sitl.deploy.compose --write docker/docker-compose.yml`:\n"
    "# do not edit. The Zenoh router from the eclipse/zenoh image instead of `tandem router`:\n"
    "#     docker compose -f docker/docker-compose.yml -f docker/docker-compose.zenohd.yml up\n"
)


def zenohd_yaml() -> str:
    """The text of docker/docker-compose.zenohd.yml."""
    return ZENOHD_HEADER + compose_yaml(zenohd_document())[len(HEADER) :]


# --- the Zenoh router's access-control list and the two Zenoh configurations ----------


@dataclass(frozen=True)
class ServiceKeys:
    """The key expressions one service uses (without a run id: compose has none)."""

    puts: tuple[str, ...]  # publishes on (and declares its liveliness token on, alive/NAME)
    subscribes: tuple[str, ...]  # subscribes to
    serves: tuple[str, ...] = ()  # declares queryables on (and replies)
    queries: tuple[str, ...] = ()  # queries (and gets replies)
    watches: tuple[str, ...] = ()  # liveliness subscriber (and query) on


def service_keys() -> dict[str, ServiceKeys]:
    """Which keys each compose service may use, spelled by `tandem.comms.keys` (the
    processes of sitl/procs/ use exactly these: a run behind the router's access-control
    list built from it completes, tests/test_compose.py)."""
    from tandem.analysis.logformat.schema import TOPICS
    from tandem.comms import keys

    saved = keys.run_id()
    keys.set_run_id(None)  # compose runs without a run id
    try:

        def logs(writer: str, *topics: str) -> tuple[str, ...]:
            """The keys `writer` puts these topics' rows on (its own, for a shared one)."""
            unknown = [t for t in topics if t not in TOPICS]
            if unknown:
                raise ValueError(f"no log topic {unknown}: update sitl/deploy/compose.py")
            return tuple(keys.log_by(t, writer) for t in topics)

        recorder_asks = (keys.RECORDER_READY, keys.RECORDER_COMPLETE)
        out = {
            "radio": ServiceKeys(
                puts=(keys.radio_rx("quad"), keys.radio_rx("ugv"), *logs("radio", "/radio/link"),
                      keys.done("radio")),
                subscribes=(keys.radio_tx("quad"), keys.radio_tx("ugv"), keys.done("*")),
                # (publish_done asks whether the recorder is complete; the radio never
                # waits for the recorder to be ready)
                serves=(keys.radio_ready("*"), keys.EPOCH), queries=(keys.RECORDER_COMPLETE,),
            ),
            "recorder": ServiceKeys(
                puts=(keys.done("recorder"),),
                subscribes=(keys.LOG_ALL, keys.LOG_INTERNAL_ALL, keys.done("*")),
                serves=recorder_asks, watches=(keys.alive("*"),),
            ),
            "quad-sim": ServiceKeys(
                puts=(*logs("quad-sim", "/quad/state", "/environment", "/contact", "/mavlink",
                           "/params"),
                      keys.done("quad-sim"), keys.params("quad")),
                subscribes=(keys.log("/ugv/state"),),
                queries=(keys.EPOCH, *recorder_asks),
            ),
            "ugv-sim": ServiceKeys(
                puts=(*logs("ugv-sim", "/ugv/state", "/mavlink", "/params"), keys.done("ugv-sim"),
                      keys.params("ugv")),
                subscribes=(keys.done("quad-sim"),),
                queries=(keys.EPOCH, *recorder_asks),
            ),
            "quad-ctrl": ServiceKeys(
                puts=(keys.radio_tx("quad"),
                      *logs("quad-ctrl", "/quad/measured", "/quad/command", "/joint",
                            "/landing", "/failsafe", "/mavlink", "/params"),
                      keys.radio_used("quad"), keys.done("quad-ctrl")),
                subscribes=(keys.radio_rx("quad"), keys.params("quad")),
                queries=(keys.radio_ready("quad"), *recorder_asks),
            ),
            "ugv-ctrl": ServiceKeys(
                puts=(keys.radio_tx("ugv"),
                      *logs("ugv-ctrl", "/ugv/measured", "/ugv/command", "/failsafe",
                            "/mavlink", "/params"),
                      keys.radio_used("ugv"), keys.done("ugv-ctrl")),
                subscribes=(keys.radio_rx("ugv"), keys.params("ugv")),
                queries=(keys.radio_ready("ugv"), *recorder_asks),
            ),
        }  # fmt: skip
        tokens = {name: keys.alive(name) for name in out}
        # how a run ends as one: a producer stopped by a signal says so, and ends on the
        # recorder's abort or when the recorder's token goes (tandem.sitl.procs.common)
        ending = {
            name: ServiceKeys(puts=(keys.ABORT,), subscribes=(keys.stopping("*"),))
            if name == "recorder" else
            ServiceKeys(puts=(keys.stopping(name),), subscribes=(keys.ABORT,),
                        watches=(keys.alive("recorder"),))
            for name in out
        }  # fmt: skip
    finally:
        keys.set_run_id(saved)
    return {
        name: dataclasses.replace(
            k,
            puts=(*k.puts, *ending[name].puts, tokens[name]),
            subscribes=(*k.subscribes, *ending[name].subscribes),
            watches=(*k.watches, *ending[name].watches),
        )
        for name, k in out.items()
    }


def _meeting(exprs: tuple[str, ...], others: list[str]) -> tuple[str, ...]:
    """exprs, and the expressions of others that intersect one of them (in order, once)."""
    import zenoh

    mine = [zenoh.KeyExpr(e) for e in exprs]
    extra = [o for o in others if any(zenoh.KeyExpr(o).intersects(m) for m in mine)]
    return tuple(dict.fromkeys([*exprs, *extra]))


def _rules(name: str, keys_of: dict[str, ServiceKeys]) -> list[dict]:
    """The access-control rules of one service: each message kind allowed in the one
    direction it flows (ingress: from the service to the router; egress: to it). A
    publisher (a querier) is also told of the subscribers (queryables) its keys meet: a
    Zenoh client sends a put only where it knows of a subscriber."""
    k = keys_of[name]

    def rule(what: str, messages: list[str], flow: str, exprs: tuple[str, ...]) -> list[dict]:
        if not exprs:
            return []
        return [{"id": f"{name}: {what}", "permission": "allow", "flows": [flow],
                 "messages": messages, "key_exprs": list(exprs)}]  # fmt: skip

    token = tuple(e for e in k.puts if "/ctl/alive/" in e)
    puts = tuple(e for e in k.puts if e not in token)
    subscribers = _meeting(puts, [e for o in keys_of.values() for e in o.subscribes])
    queryables = _meeting(k.queries, [e for o in keys_of.values() for e in o.serves])
    return [
        *rule("puts", ["put"], "ingress", puts),
        *rule("learns its subscribers", ["declare_subscriber"], "egress", subscribers),
        *rule("liveliness token", ["liveliness_token"], "ingress", token),
        *rule("subscribes", ["declare_subscriber"], "ingress", k.subscribes),
        *rule("receives", ["put"], "egress", k.subscribes),
        *rule("serves", ["declare_queryable", "reply"], "ingress", k.serves),
        *rule("is queried", ["query"], "egress", k.serves),
        *rule("queries", ["query"], "ingress", k.queries),
        *rule("learns its queryables", ["declare_queryable"], "egress", queryables),
        *rule("gets replies", ["reply"], "egress", k.queries),
        *rule("watches", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
              k.watches),
        *rule("sees tokens", ["liveliness_token", "reply"], "egress", k.watches),
    ]  # fmt: skip


def router_config(secrets_dir: str = str(SECRETS_IN), endpoint: str | None = None) -> dict:
    """The compose router's Zenoh configuration: TLS only, with mutual certificates (the
    CA of `docker/make-secrets.sh`), user/password authentication (its zenoh-users), and an
    access-control list that denies everything but what each service's `service_keys`
    need, to the service whose user name AND certificate name are the service's."""
    d = PurePosixPath(secrets_dir)
    keys_of = service_keys()
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint or f"tls/0.0.0.0:{ROUTER_PORT}"]},
        # Docker's bridge network carries no multicast, and nothing outside the run should
        # join it: clients are given the endpoint explicitly.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "listen_certificate": str(d / "router.pem"),
                    "listen_private_key": str(d / "router.key"),
                    "enable_mtls": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(d / "zenoh-users")}},
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [r for name in keys_of for r in _rules(name, keys_of)],
            "subjects": [
                {"id": name, "usernames": [name], "cert_common_names": [name]} for name in keys_of
            ],
            "policies": [
                {"id": name, "rules": [r["id"] for r in _rules(name, keys_of)], "subjects": [name]}
                for name in keys_of
            ],
        },
    }


def client_config(secrets_dir: str = str(SECRETS_IN), service: str | None = None) -> dict:
    """A compose service's `--zenoh-config`: TLS to the router, its CA, the service's
    certificate (mounted as client.pem/client.key; `service`: SERVICE.pem/.key instead, as
    make-secrets.sh names them, for use outside a container)."""
    d = PurePosixPath(secrets_dir)
    stem = "client" if service is None else service
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "connect_certificate": str(d / f"{stem}.pem"),
                    "connect_private_key": str(d / f"{stem}.key"),
                    "enable_mtls": True,  # else Zenoh sends no client certificate
                }
            }
        }
    }


_CONFIG_HEADERS = {
    ROUTER_CONFIG_FILE: (
        "// The Zenoh router of the docker compose SITL: docker/docker-compose.yml mounts it\n"
        "// as /etc/zenoh/zenoh-router.json5 for `tandem router` (or for the eclipse/zenoh\n"
        "// image, with docker-compose.zenohd.yml), and the secrets of make-secrets.sh under\n"
        "// /run/secrets. Every tandem process is a\n"
        "// TLS client of it (tls/zenoh-router:7447) with its own certificate and password;\n"
        "// the access-control list lets each one use only its own keys.\n"
    ),
    CLIENT_CONFIG_FILE: (
        "// Every tandem service's --zenoh-config under docker compose\n"
        "// (TANDEM_ZENOH_CONFIG_FILE): TLS to the router, verified with the CA; the\n"
        "// service's own certificate (mTLS).\n"
    ),
}


def config_text(name: str) -> str:
    """The text of docker/zenoh-router.json5 or docker/zenoh-client.json5 (JSON is JSON5)."""
    doc = router_config() if name == ROUTER_CONFIG_FILE else client_config()
    return (_CONFIG_HEADERS[name] + "// Generated by `python -m tandem.sitl.deploy.compose "
            "--write docker/docker-compose.yml`: do not edit.\n"
            + _json(doc) + "\n")  # fmt: skip


def _json(value, indent: str = "") -> str:
    """JSON (which JSON5 reads) with a mapping's entries one a line and a list of plain
    values, or a small mapping of them, on one line."""
    inner = indent + "  "
    if isinstance(value, dict) and value and not _flat(value):
        items = [f"{inner}{json.dumps(k)}: {_json(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and value and not all(map(_flat, value)):
        return "[\n" + ",\n".join(inner + _json(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value)


def _flat(value) -> bool:
    """A plain value, a list of them, or a mapping of at most 3 of those (one line)."""
    if isinstance(value, dict):
        return len(value) <= 3 and all(not isinstance(v, dict) and _flat(v) for v in value.values())
    if isinstance(value, list):
        return all(not isinstance(v, (dict, list)) for v in value)
    return True


_DEFAULT = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*):-([^}]*)\}")


def with_defaults(text: str, env: dict[str, str] | None = None) -> str:
    """Compose interpolation of `${VAR:-default}` (env values, else the defaults)."""
    env = env or {}
    return _DEFAULT.sub(lambda m: env.get(m.group(1)) or m.group(2), text)


# --- the YAML file ---------------------------------------------------------------


class ComposeYamlError(ValueError):
    """A compose file that is not YAML, has a duplicate key, or is not a mapping."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.safe_load, except that a mapping with a key twice is an error (PyYAML
    keeps the last one silently; a drift check must not)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"found duplicate key {key!r}", key_node.start_mark,
                )  # fmt: skip
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def compose_yaml(doc: dict | None = None) -> str:
    """The compose file's text: the header, then `yaml.safe_dump` of the document
    (block style, in the document's order; strings that YAML would read as another
    type, such as "no" or "20.0", quoted)."""
    body = yaml.safe_dump(
        compose_document() if doc is None else doc,
        sort_keys=False, default_flow_style=False, allow_unicode=True, width=1_000_000,
    )  # fmt: skip
    return HEADER + body


def parse_yaml(text: str) -> dict:
    """The mapping a compose file holds (`yaml.safe_load`, duplicate keys refused);
    anything else is a ComposeYamlError on one line, naming the line."""
    try:
        doc = yaml.load(text, Loader=_UniqueKeyLoader)  # safe: a yaml.SafeLoader
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ComposeYamlError(f"{where}{' '.join(problem.split())}") from None
    if not isinstance(doc, dict):
        raise ComposeYamlError("the document is not a mapping")
    return doc


# --- checking -----------------------------------------------------------------


def first_difference(expected: dict, actual: dict) -> str | None:
    """One line naming the first service and field where actual differs, or None."""
    return next(_differences(expected, actual), None)


def _differences(expected: dict, actual: dict):
    exp_s, act_s = expected.get("services", {}), actual.get("services", {})
    if set(expected) != set(actual):
        yield f"top-level keys {sorted(actual, key=str)}, expected {sorted(expected)}"
    yield from (f"service {s}: missing" for s in exp_s if s not in act_s)
    yield from (f"service {s}: not in the process table" for s in act_s if s not in exp_s)
    if list(act_s) != list(exp_s):
        yield f"services in order {list(act_s)}, expected {list(exp_s)}"
    for name, exp in exp_s.items():
        act = act_s[name]
        for field in list(exp) + [f for f in act if f not in exp]:
            if field not in act:
                yield f"service {name}: field {field} missing"
            elif field not in exp:
                yield f"service {name}: field {field} not generated"
            elif (where := _where(field, act[field], exp[field])) is not None:
                yield f"service {name}: {where}"
    for key, value in expected.items():
        if key != "services" and value != actual.get(key):
            yield f"{key} differs"


def _where(path: str, a, e) -> str | None:
    """Where a differs from e (first list item or mapping key, in order), short."""
    return next(_wheres(path, a, e), None)


def _wheres(path: str, a, e):
    if isinstance(a, dict) and isinstance(e, dict):
        for k in list(e) + [k for k in a if k not in e]:
            if k not in a or k not in e:
                yield f"{path}.{k} {'missing' if k not in a else 'not generated'}"
            else:
                yield from _wheres(f"{path}.{k}", a[k], e[k])
        if list(a) != list(e):
            yield f"{path} in order {list(a)}, expected {list(e)}"
    elif isinstance(a, list) and isinstance(e, list):
        for i, (x, y) in enumerate(zip(a, e, strict=False)):
            yield from _wheres(f"{path}[{i}]", x, y)
        if len(a) != len(e):
            yield f"{path} has {len(a)} items, expected {len(e)}"
    elif a != e or type(a) is not type(e):
        # default=str: YAML values JSON has not (a date, a set) in a hand-edited file
        yield f"{path} is {json.dumps(a, default=str)}, expected {json.dumps(e, default=str)}"


def _beside_text(name: str) -> str:
    return zenohd_yaml() if name == ZENOHD_FILE else config_text(name)


def check_file(path: Path) -> str | None:
    """None if the file, and the Zenoh configurations beside it, are what the generator
    writes, else one line saying what differs (the compose file's first difference first)."""
    text = Path(path).read_text()
    try:
        actual = parse_yaml(text)
    except ComposeYamlError as exc:
        return f"{path}: {exc}"
    diff = first_difference(compose_document(), actual)
    if diff is None and text != compose_yaml():
        diff = "same content, different formatting"
    if diff is not None:
        return f"{path}: {diff}"
    for name in (ROUTER_CONFIG_FILE, CLIENT_CONFIG_FILE, ZENOHD_FILE):
        beside = Path(path).with_name(name)
        try:
            same = beside.read_text() == _beside_text(name)
        except OSError as exc:
            return f"{beside}: cannot read it ({exc.strerror})"
        if not same:
            return f"{beside}: differs from what the generator writes"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tandem.sitl.deploy.compose",
        description="Write or check docker/docker-compose.yml from the process table.",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--write", type=Path, metavar="FILE",
        help="write the compose file, and the Zenoh configurations beside it",
    )  # fmt: skip
    g.add_argument(
        "--check", type=Path, metavar="FILE",
        help="exit 1 with one line if FILE differs from what --write would write",
    )  # fmt: skip
    a = p.parse_args(argv)
    if a.write:
        a.write.write_text(compose_yaml())
        for name in (ROUTER_CONFIG_FILE, CLIENT_CONFIG_FILE, ZENOHD_FILE):
            a.write.with_name(name).write_text(_beside_text(name))
        return 0
    if a.check:
        try:
            diff = check_file(a.check)
        except OSError as exc:
            print(f"python -m tandem.sitl.deploy.compose: error: {exc}", file=sys.stderr)
            return 2
        if diff:
            print(f"{diff} (regenerate: python -m tandem.sitl.deploy.compose --write {a.check})")
            return 1
        return 0
    sys.stdout.write(compose_yaml())
    return 0


if __name__ == "__main__":
    sys.exit(main())
