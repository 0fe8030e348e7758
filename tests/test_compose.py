"""docker compose: the committed file against the process table, `--check`, and the
compose topology (a separate Zenoh router, every tandem process its client over TLS with
its own certificate and password, behind the router's access-control list) run as local
processes over loopback."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.sitl.deploy import compose
from tandem.sitl.deploy.process_table import process_table
from tandem.sitl.procs.options import SitlOptions
from tests.conftest import free_tcp_port as _free_tcp_port
from tests.conftest import free_udp_ports as _free_udp_ports
from tests.test_zenoh_tls import compose_client_config, compose_router_file, make_secrets

REPO = Path(__file__).resolve().parent.parent
COMPOSE_YML = REPO / "docker" / "docker-compose.yml"
ROUTER_JSON5 = REPO / "docker" / "zenoh-router.json5"
TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]


def _table():
    out = Path(str(compose.RUNS_DIR / "${TANDEM_RUN:-compose}"))
    return process_table(compose.compose_options(), out, embedded_router=False)


def test_committed_file_is_what_the_generator_writes():
    text = COMPOSE_YML.read_text()
    assert compose.parse_yaml(text) == compose.compose_document()
    assert text == compose.compose_yaml(), (
        "regenerate: python -m tandem.sitl.deploy.compose --write ..."
    )
    assert compose.check_file(COMPOSE_YML) is None


def test_committed_file_follows_the_process_table():
    services = compose.parse_yaml(COMPOSE_YML.read_text())["services"]
    table = _table()
    assert list(services) == [compose.ROUTER_SERVICE, *(s.name for s in table)]
    for spec in table:
        svc = services[spec.name]
        cmd = svc["command"]
        assert cmd[0] == spec.name
        assert len(cmd) >= 1 + len(spec.args)
        assert "--listen" not in cmd  # a client of the router, not hosting it
        assert cmd[cmd.index("--zenoh") + 1] == "${TANDEM_ZENOH:-tls/zenoh-router:7447}"
        assert cmd[cmd.index("--host") + 1] == "0.0.0.0"
        assert "${TANDEM_CLOCK:---realtime}" in cmd  # real time by default
        # depends_on: the router, then the spec's dependencies in order, healthy
        assert list(svc["depends_on"]) == [compose.ROUTER_SERVICE, *spec.depends_on]
        assert svc["depends_on"][compose.ROUTER_SERVICE] == {"condition": "service_started"}
        for dep in spec.depends_on:
            assert svc["depends_on"][dep] == {"condition": "service_healthy"}
            assert "healthcheck" in services[dep]
        vehicle = {"quad-sim": "quad", "quad-ctrl": "quad", "ugv-sim": "ugv",
                   "ugv-ctrl": "ugv"}.get(spec.name)  # fmt: skip
        assert svc["environment"] == {
            "TANDEM_READY_FILE": compose.READY_FILE,
            "TANDEM_ZENOH_AUTH_FILE": "/run/secrets/zenoh-auth",
            "TANDEM_ZENOH_CONFIG_FILE": compose.CLIENT_CONFIG,
            # the radio's release lead: empty (its default) unless the host sets it
            **({"TANDEM_RADIO_LEAD_S": "${TANDEM_RADIO_LEAD_S:-}"} if spec.name == "radio" else {}),
            # a sim and its controller: their link's handshake key
            **({"TANDEM_LINK_KEY_FILE": "/run/secrets/link.key"} if vehicle else {}),
        }
        assert svc["restart"] == "no"
        # its own certificate, key and password (make-secrets.sh's names), and the CA, all
        # read-only and refused by compose when missing (no directory made in their place)
        mounts = {v["target"]: v for v in svc["volumes"] if isinstance(v, dict)}
        sec = "${TANDEM_SECRETS:-./secrets}"  # docker/secrets unless TANDEM_SECRETS says
        assert {t: m["source"] for t, m in mounts.items()} == {
            compose.CLIENT_CONFIG: "./zenoh-client.json5",
            "/run/secrets/ca.pem": f"{sec}/ca.pem",
            "/run/secrets/client.pem": f"{sec}/{spec.name}.pem",
            "/run/secrets/client.key": f"{sec}/{spec.name}.key",
            "/run/secrets/zenoh-auth": f"{sec}/{spec.name}.auth",
            **({"/run/secrets/link.key": f"{sec}/{vehicle}-link.key"} if vehicle else {}),
        }
        # a CPU weight that holds real time on a loaded host, under the chosen cgroup
        assert svc["cpu_shares"] == compose.CPU_SHARES
        assert svc["cgroup_parent"] == "${TANDEM_CGROUP_PARENT:-}"
        assert all(m["type"] == "bind" and m["read_only"] for m in mounts.values())
        assert svc["user"] == "${TANDEM_UID:-1000}:${TANDEM_GID:-1000}"
    assert services["quad-ctrl"]["command"][-2:] == ["--sim-host", "quad-sim"]
    assert services["ugv-ctrl"]["command"][-2:] == ["--sim-host", "ugv-sim"]
    rec = services["recorder"]["command"]
    assert rec[rec.index("--out") + 1] == "/runs/${TANDEM_RUN:-compose}"
    # the router: `tandem router` in the same image, with the committed configuration
    router = services[compose.ROUTER_SERVICE]
    assert router["image"] == compose.TANDEM_IMAGE
    assert router["command"] == ["router", "-c", compose.ROUTER_CONFIG]
    assert "build" not in router  # (an override's image must not be built from ours)


def _defaults(cmd: list[str], env: dict | None = None) -> list[str]:
    return [compose.with_defaults(a, env) for a in cmd]


def test_commands_with_the_defaults_parse_and_resolve():
    from tandem.sitl.cli.main import build_parser
    from tandem.sitl.procs.options import options_from_args

    for name, svc in compose.parse_yaml(COMPOSE_YML.read_text())["services"].items():
        if name == compose.ROUTER_SERVICE:
            continue
        cmd = _defaults(svc["command"])
        if "--sim-host" in cmd:  # not an option yet (see test below)
            i = cmd.index("--sim-host")
            del cmd[i : i + 2]
        if "--gcs" in cmd:  # the default host.docker.internal resolves only in a container
            i = cmd.index("--gcs")
            assert cmd[i + 1] == "host.docker.internal:14550"
            if name.endswith("-sim"):  # (compose maps it to the host for the sims)
                assert "host.docker.internal:host-gateway" in svc["extra_hosts"]
            cmd[i + 1] = "127.0.0.1:14550"
        opts = options_from_args(build_parser().parse_args(cmd))
        assert opts.realtime
        assert opts.delay_s is None and opts.resolve().delay_s == 1.0
        assert opts.endpoint == "tls/zenoh-router:7447"
    clock = "${TANDEM_CLOCK:---realtime}"
    assert _defaults([clock], {"TANDEM_CLOCK": "--no-realtime"}) == ["--no-realtime"]


def test_controllers_take_sim_host():
    from tandem.sitl.cli.main import build_parser

    build_parser().parse_args(["quad-ctrl", "seed-delay-1s", "--sim-host", "quad-sim"])


def test_lockstep_switch_parses():
    from tandem.sitl.cli.main import build_parser

    a = build_parser().parse_args(["radio", "seed-delay-1s", "--realtime", "--no-realtime"])
    assert not a.realtime


def test_check_names_the_service_and_field(tmp_path):
    lines = COMPOSE_YML.read_text().splitlines(keepends=True)
    start = lines.index("  ugv-ctrl:\n")
    i = next(j for j in range(start, len(lines)) if lines[j].strip() == "- '20.0'")
    lines[i] = lines[i].replace("20.0", "30.0")  # ugv-ctrl's --peer-timeout
    edited = tmp_path / "docker-compose.yml"
    edited.write_text("".join(lines))
    r = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.deploy.compose", "--check", str(edited)],
        check=False, capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 1
    out = r.stdout.strip()
    assert "\n" not in out
    assert "service ugv-ctrl: command[" in out and '"30.0", expected "20.0"' in out
    ok = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.deploy.compose", "--check", str(COMPOSE_YML)],
        check=False, capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert ok.returncode == 0, ok.stdout + ok.stderr


def test_first_difference_cases():
    doc = compose.compose_document()
    assert compose.first_difference(doc, doc) is None
    other = json.loads(json.dumps(doc))
    del other["services"]["recorder"]
    assert compose.first_difference(doc, other) == "service recorder: missing"
    other = json.loads(json.dumps(doc))
    other["services"]["radio"]["environment"] = {}
    assert compose.first_difference(doc, other).startswith(
        "service radio: environment.TANDEM_READY_FILE"
    )
    other = json.loads(json.dumps(doc))
    other["services"]["ugv-ctrl"]["volumes"][3]["source"] = "./secrets/quad-ctrl.key"
    assert compose.first_difference(doc, other) == (
        'service ugv-ctrl: volumes[3].source is "./secrets/quad-ctrl.key", '
        'expected "${TANDEM_SECRETS:-./secrets}/ugv-ctrl.key"'
    )
    other = json.loads(json.dumps(doc))
    deps = other["services"]["quad-ctrl"]["depends_on"]
    other["services"]["quad-ctrl"]["depends_on"] = dict(reversed(list(deps.items())))
    assert compose.first_difference(doc, other).startswith("service quad-ctrl: depends_on")


def test_yaml_round_trip_and_errors():
    # strings YAML 1.1 would read as another type stay strings; order is kept
    doc = {
        "z": {"b c": [1, "x: y", True, None, "no", "20.0", "14580", "-c"], "d": "${V:-w}"},
        "a": [],
        "m": {},
    }
    text = compose.compose_yaml(doc)
    assert text.startswith(compose.HEADER)
    back = compose.parse_yaml(text)
    assert back == doc and list(back) == ["z", "a", "m"]
    with pytest.raises(compose.ComposeYamlError, match="line 2: mapping values are not allowed"):
        compose.parse_yaml("a: 1\nb: c: d\n")
    with pytest.raises(compose.ComposeYamlError, match="line 3: expected ',' or ']'"):
        compose.parse_yaml("a:\n  b: [1, 2\n")
    with pytest.raises(compose.ComposeYamlError, match=r"line 3: found duplicate key 'b'"):
        compose.parse_yaml("a:\n  b: 1\n  b: 2\n")
    with pytest.raises(compose.ComposeYamlError, match="not a mapping"):
        compose.parse_yaml("- 1\n")
    with pytest.raises(compose.ComposeYamlError, match="not a mapping"):
        compose.parse_yaml("# only a comment\n")


def test_check_file_same_content_other_formatting_and_bad_yaml(tmp_path):
    flow = tmp_path / "flow.yml"
    flow.write_text(json.dumps(compose.compose_document()))  # JSON is YAML
    assert compose.check_file(flow).endswith("same content, different formatting")
    dated = tmp_path / "dated.yml"  # YAML types JSON has not: still one line
    dated.write_text(compose.compose_yaml().replace("interval: 1s", "interval: 2024-01-01", 1))
    assert compose.check_file(dated).endswith(
        'service radio: healthcheck.interval is "2024-01-01", expected "1s"'
    )
    dup = tmp_path / "dup.yml"
    dup.write_text(compose.compose_yaml() + "services: {}\n")
    assert "duplicate key 'services'" in compose.check_file(dup)


# --- the compose topology as local processes -------------------------------------


class _Proc:
    def __init__(self, name: str, cmd: list[str], log_dir: Path, env: dict | None = None) -> None:
        self.name = name
        self.log = log_dir / f"{name}.log"
        self.ready = threading.Event()
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})), cwd=REPO,
            )  # fmt: skip
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("READY"):
                self.ready.set()

    def wait_ready(self, timeout_s: float) -> None:
        if not self.ready.wait(timeout_s):
            raise AssertionError(f"{self.name} not READY: {self.tail()}")

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-2000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def _compose_run(tmp_path: Path, realtime: bool, duration_s: float) -> Path:
    """The compose topology as local processes: a separate router (`tandem router` of
    docker/zenoh-router.json5 as committed: TLS only, mTLS, passwords, the access-control
    list) on a free loopback port, and the process table with embedded_router=False,
    each process with its own certificate and password (docker/make-secrets.sh) and
    docker/zenoh-client.json5, as docker-compose.yml gives them. Returns the run's folder
    once every process ended."""
    secrets = make_secrets(tmp_path / "secrets")
    endpoint = f"tls/127.0.0.1:{_free_tcp_port()}"
    q, u, g = _free_udp_ports(3)
    opts = SitlOptions(
        "seed-delay-1s", duration_s=duration_s, endpoint=endpoint, realtime=realtime,
        quad_port=q, ugv_port=u, gcs=f"127.0.0.1:{g}",
    )  # fmt: skip
    out = tmp_path / "run"
    table = process_table(opts, out, embedded_router=False)
    assert all("--listen" not in spec.args for spec in table)
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, _Proc] = {}
    try:
        # docker/zenoh-router.json5 as committed, the test's secrets, on a loopback port
        config = compose_router_file(secrets, tmp_path / compose.ROUTER_CONFIG_FILE)
        router = _Proc("zenoh-router", [*TANDEM, "router", "-c", str(config),
                                        "--listen", endpoint], logs)  # fmt: skip
        router.wait_ready(30)
        for spec in table:
            for dep in spec.depends_on:
                procs[dep].wait_ready(60)
            env = {  # what the compose file's environment and mounts give the service
                "TANDEM_ZENOH_AUTH_FILE": str(secrets / f"{spec.name}.auth"),
                "TANDEM_ZENOH_CONFIG_FILE": str(compose_client_config(
                    secrets, spec.name, tmp_path / f"{spec.name}.json5")),
            }  # fmt: skip
            procs[spec.name] = _Proc(spec.name, spec.command(), logs, env)
        for p in procs.values():
            p.wait_ready(60)
        deadline = time.monotonic() + 90
        for p in procs.values():  # the run ends by itself: every tandem process exits
            left = max(1.0, deadline - time.monotonic())
            try:
                code = p.proc.wait(timeout=left)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{p.name} still running: {p.tail()}") from None
            assert code == 0, f"{p.name} exited {code}: {p.tail()}"
        assert router.proc.poll() is None  # the router outlives the run, as under compose
    finally:
        for p in procs.values():
            p.stop()
        if "router" in locals():
            router.stop()
    return out


@pytest.mark.timeout(150)
@pytest.mark.slow
def test_compose_topology_over_loopback(tmp_path):
    """Real time, seed-delay-1s for 20 s, behind the router's TLS, passwords and
    access-control list: the run completes and the log has every topic it should."""
    out = _compose_run(tmp_path, realtime=True, duration_s=20.0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "sitl-realtime"
    assert summary["completed"] is True and summary["ended_by"] == "duration"
    assert summary["end_time_s"] == pytest.approx(20.0, abs=0.01)
    r = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", "check", str(out / "run.mcap"), "--json"],
        check=False, capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stderr
    assert isinstance(json.loads(r.stdout), dict)
    rows = read_log(out / "run.mcap").rows
    # what each process publishes reached the recorder through the list
    for topic in (
        "/quad/state",
        "/ugv/state",
        "/quad/command",
        "/ugv/command",
        "/relative",
        "/radio",
        "/radio/link",
        "/mavlink",
        "/environment",
        "/joint",
    ):
        assert len(rows[topic]) > 0, topic  # fmt: skip


@pytest.mark.timeout(150)
@pytest.mark.slow
def test_compose_topology_in_lockstep_equals_tandem_run(tmp_path):
    """Lockstep behind the router's access-control list gives the log of `tandem run`
    (bit-identical trajectories): the list lets through every row the processes send."""
    out = _compose_run(tmp_path, realtime=False, duration_s=10.0)
    ref = tmp_path / "tandem-run"
    r = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration", "10",
         "--out", str(ref), "--quiet", "--json"],
        check=False, capture_output=True, text=True, timeout=120, cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = read_log(out / "run.mcap").rows, read_log(ref / "run.mcap").rows
    assert json.loads((out / "summary.json").read_text())["completed"] is True
    for topic in (
        "/quad/state",
        "/ugv/state",
        "/quad/command",
        "/ugv/command",
        "/relative",
        "/radio",
        "/joint",
        "/quad/measured",
        "/ugv/measured",
    ):
        assert a[topic].shape == b[topic].shape and len(a[topic]) > 0, topic
        assert a[topic].tobytes() == b[topic].tobytes(), topic  # fmt: skip


def test_the_zenoh_configurations_are_checked_beside_the_compose_file(tmp_path):
    names = ("docker-compose.yml", compose.ROUTER_CONFIG_FILE, compose.CLIENT_CONFIG_FILE,
             compose.ZENOHD_FILE)  # fmt: skip
    for name in names:
        (tmp_path / name).write_text((REPO / "docker" / name).read_text())
    assert compose.check_file(tmp_path / "docker-compose.yml") is None
    zenohd = tmp_path / compose.ZENOHD_FILE
    zenohd.write_text(zenohd.read_text().replace("eclipse/zenoh:", "eclipse/zenoh-old:"))
    assert compose.check_file(tmp_path / "docker-compose.yml") == (
        f"{zenohd}: differs from what the generator writes"
    )
    zenohd.write_text((REPO / "docker" / compose.ZENOHD_FILE).read_text())
    router = tmp_path / compose.ROUTER_CONFIG_FILE
    router.write_text(router.read_text().replace('"default_permission": "deny"',
                                                 '"default_permission": "allow"'))  # fmt: skip
    r = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.deploy.compose", "--check",
         str(tmp_path / "docker-compose.yml")],
        check=False, capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 1
    assert r.stdout.strip() == (
        f"{router}: differs from what the generator writes (regenerate: python -m "
        f"tandem.sitl.deploy.compose --write {tmp_path / 'docker-compose.yml'})"
    )


def test_make_secrets_writes_the_credentials_of_every_compose_service():
    script = (REPO / "docker" / "make-secrets.sh").read_text()
    line = next(ln for ln in script.splitlines() if ln.startswith("SERVICES="))
    assert tuple(line.split("=", 1)[1].strip('"').split()) == compose.SERVICES
    services = compose.parse_yaml(COMPOSE_YML.read_text())["services"]
    assert tuple(n for n in services if n != compose.ROUTER_SERVICE) == compose.SERVICES
    # every key a service uses is one of the run's (comms/keys.py spells them all)
    for name, k in compose.service_keys().items():
        assert f"tandem/ctl/alive/{name}" in k.puts
        for expr in (*k.puts, *k.subscribes, *k.serves, *k.queries, *k.watches):
            assert expr.startswith("tandem/") and "//" not in expr, (name, expr)
