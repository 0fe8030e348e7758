"""docker compose for the SITL, generated from the one process table.

`docker/docker-compose.yml` is this module's output, committed; a test checks that
it still equals what the process table gives. Regenerate or check it with

    python -m tandem.sitl.deploy.compose --write docker/docker-compose.yml
    python -m tandem.sitl.deploy.compose --check docker/docker-compose.yml  # exit 1 if stale

One service per `ProcessSpec` (service name = process name = `tandem` subcommand,
`command` = `[name, *args]` for the image's `tandem` entry point, `depends_on`
from the spec), plus `zenoh-router` (the official `eclipse/zenoh` image with
`docker/zenoh-router.json5`). Under compose:

- every tandem process is a Zenoh client of `tcp/zenoh-router:7447`
  (`embedded_router=False`: the radio gets no `--listen`);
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
    TANDEM_CLOCK      --realtime, or --no-realtime for lockstep (--realtime)
    TANDEM_RUN        folder under runs/ for run.mcap and summary.json (compose)
    TANDEM_ZENOH      the router endpoint the processes connect to (tcp/zenoh-router:7447)
    TANDEM_ZENOH_PUBLISH  host address:port the router is published on (127.0.0.1:7447)
    TANDEM_GCS        where the sims send ground-station MAVLink (host.docker.internal:14550)
    TANDEM_UID, TANDEM_GID  the recorder's user, owner of the files in runs/ (1000)

The YAML is written with PyYAML's `yaml.safe_dump` (block style, the document's
order) under a generated header comment, and read back with `yaml.safe_load`'s
loader (duplicate keys refused); `--check` compares the file's mapping with the
generated one and names the first service and field that differ.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path, PurePosixPath

import yaml

from tandem.sitl.deploy.process_table import ProcessSpec, process_table
from tandem.sitl.procs.options import GCS_PORT, SitlOptions
from tandem.sitl.scenario import load_scenario

__all__ = [
    "COMPOSE_FILE",
    "DEFAULT_SCENARIO",
    "ROUTER_SERVICE",
    "ComposeYamlError",
    "compose_document",
    "compose_options",
    "compose_yaml",
    "first_difference",
    "main",
    "parse_yaml",
    "with_defaults",
]

# in a source checkout: sitl/deploy/compose.py -> docker/docker-compose.yml
COMPOSE_FILE = Path(__file__).resolve().parents[2] / "docker" / "docker-compose.yml"
DEFAULT_SCENARIO = "seed-delay-1s"
ROUTER_SERVICE = "zenoh-router"
ROUTER_PORT = 7447
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"  # the zenohd matching the eclipse-zenoh Python we test
ROUTER_CONFIG = "/etc/zenoh/zenoh-router.json5"  # where docker/zenoh-router.json5 is mounted
TANDEM_IMAGE = "tandem:latest"
RUNS_DIR = PurePosixPath("/runs")  # the mount point of the repository's runs/ folder
READY_FILE = "/tmp/ready"  # written by a process once it printed READY (TANDEM_READY_FILE)
GCS_HOST = "host.docker.internal"
# a controller reaches its sim by the sim's service name
CONTROLLER_SIM = {"quad-ctrl": "quad-sim", "ugv-ctrl": "ugv-sim"}
SIMS = ("quad-sim", "ugv-sim")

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
        endpoint=_var("TANDEM_ZENOH", f"tcp/{ROUTER_SERVICE}:{ROUTER_PORT}"),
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
    if "--realtime" in out:
        out[out.index("--realtime")] = _var("TANDEM_CLOCK", "--realtime")
    return out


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
        "environment": {"TANDEM_READY_FILE": READY_FILE},
        "healthcheck": {
            "test": ["CMD", "test", "-f", READY_FILE],
            "interval": "1s",
            "timeout": "2s",
            "retries": 60,
        },
        "tmpfs": ["/tmp"],  # fresh per container start: no stale ready file
        "init": True,
        "restart": "no",
    }
    if spec.name in SIMS:
        svc["extra_hosts"] = [f"{GCS_HOST}:host-gateway"]
    if spec.name == "recorder":
        svc["user"] = "${TANDEM_UID:-1000}:${TANDEM_GID:-1000}"
        svc["volumes"] = [f"../runs:{RUNS_DIR}"]
    return svc


def compose_document() -> dict:
    """The compose document (a dict, in file order) from the process table."""
    out_dir = RUNS_DIR / _var("TANDEM_RUN", "compose")
    table = process_table(compose_options(), Path(str(out_dir)), embedded_router=False)
    names = {spec.name for spec in table}
    missing = (set(CONTROLLER_SIM) | set(CONTROLLER_SIM.values()) | set(SIMS)) - names
    if missing:
        raise ValueError(f"process table lacks {sorted(missing)}: update sitl/deploy/compose.py")
    services: dict = {
        ROUTER_SERVICE: {
            "image": ZENOH_IMAGE,
            "command": ["-c", ROUTER_CONFIG],
            "volumes": [f"./zenoh-router.json5:{ROUTER_CONFIG}:ro"],
            "ports": [_var("TANDEM_ZENOH_PUBLISH", f"127.0.0.1:{ROUTER_PORT}") + f":{ROUTER_PORT}"],
            "init": True,
            "restart": "no",
        }
    }
    for spec in table:
        services[spec.name] = _service(spec)
    return {"services": services}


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


def check_file(path: Path) -> str | None:
    """None if the file is what the generator writes, else one line saying what differs."""
    text = Path(path).read_text()
    try:
        actual = parse_yaml(text)
    except ComposeYamlError as exc:
        return f"{path}: {exc}"
    diff = first_difference(compose_document(), actual)
    if diff is None and text != compose_yaml():
        diff = "same content, different formatting"
    return None if diff is None else f"{path}: {diff}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tandem.sitl.deploy.compose",
        description="Write or check docker/docker-compose.yml from the process table.",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--write", type=Path, metavar="FILE", help="write the compose file")
    g.add_argument(
        "--check", type=Path, metavar="FILE",
        help="exit 1 with one line if FILE differs from what --write would write",
    )  # fmt: skip
    a = p.parse_args(argv)
    if a.write:
        a.write.write_text(compose_yaml())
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
