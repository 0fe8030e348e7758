"""Zenoh over TLS (`--zenoh tls/HOST:PORT --zenoh-config FILE`), with certificates made in
the test by docker/make-secrets.sh (openssl): a lockstep run over TLS gives the same
/quad/state as over TCP; only a client with the CA, a certificate of that CA and the
password joins; a bad configuration file is one line and exit status 2 before anything
starts; the docker compose router's access-control list (docker/zenoh-router.json5) lets
a service put and get only its own keys (tests/test_compose.py runs the whole compose
topology behind it)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from tandem.analysis.logformat.reader import read_log
from tandem.sitl.deploy import compose
from tests.conftest import free_tcp_port, run_processes

pytestmark = pytest.mark.timeout(240)

REPO = Path(__file__).resolve().parent.parent
MAKE_SECRETS = REPO / "docker" / "make-secrets.sh"
DOCKER = REPO / "docker"
TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
SCENARIO = "seed-delay-1s"
RESULT = ("completed", "ended_by", "end_time_s", "final_xy_error_m", "max_xy_error_m",
          "rms_xy_error_m", "landed", "descents", "aborts")  # fmt: skip


def make_secrets(out: Path) -> Path:
    """docker/make-secrets.sh into out (a CA, the router's certificate for 127.0.0.1 and
    localhost, a certificate and a password per service)."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    r = subprocess.run(["sh", str(MAKE_SECRETS), "-d", str(out)], capture_output=True,
                       text=True, timeout=120, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    return make_secrets(tmp_path_factory.mktemp("pki") / "secrets")


def run_config(secrets: Path, path: Path, client: str = "radio") -> Path:
    """One --zenoh-config for every process of a `tandem run` over TLS: the radio listens
    with the router's certificate, every process connects with `client`'s (mTLS)."""
    tls = {
        "root_ca_certificate": str(secrets / "ca.pem"),
        "listen_certificate": str(secrets / "router.pem"),
        "listen_private_key": str(secrets / "router.key"),
        "connect_certificate": str(secrets / f"{client}.pem"),
        "connect_private_key": str(secrets / f"{client}.key"),
        "enable_mtls": True,
    }
    path.write_text(
        "// a tandem run over TLS\n" + json.dumps({"transport": {"link": {"tls": tls}}})
    )
    return path


def client(endpoint: str, tls: dict | None = None, auth: Path | None = None,
           password: str | None = None) -> zenoh.Session:  # fmt: skip
    """A Zenoh client of endpoint with these transport/link/tls settings and the
    user:password of auth (password: another one instead)."""
    conf = zenoh.Config.from_json5(json.dumps({"transport": {"link": {"tls": tls or {}}}}))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "1000")
    if auth is not None:
        user, _, secret = auth.read_text().strip().partition(":")
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password or secret))
    return zenoh.open(conf)


def client_tls(secrets: Path, name: str = "quad-ctrl") -> dict:
    return {
        "root_ca_certificate": str(secrets / "ca.pem"),
        "connect_certificate": str(secrets / f"{name}.pem"),
        "connect_private_key": str(secrets / f"{name}.key"),
        "enable_mtls": True,
    }


def _run(out: Path, duration_s: float, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*TANDEM, "run", SCENARIO, "--duration", f"{duration_s:g}", "--out",
                           str(out), "--quiet", "--json", *extra],
                          capture_output=True, text=True, timeout=180, check=False)  # fmt: skip


def _result(out: Path) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    return {k: summary[k] for k in RESULT}


def test_a_lockstep_run_over_tls_equals_the_same_run_over_tcp(tmp_path, secrets):
    tcp = _run(tmp_path / "tcp", 10.0)
    assert tcp.returncode == 0, tcp.stderr[-2000:]
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    cfg = run_config(secrets, tmp_path / "tls.json5")
    tls = _run(tmp_path / "tls", 10.0, "--zenoh", endpoint, "--zenoh-config", str(cfg))
    assert tls.returncode == 0, tls.stderr[-2000:]
    assert _result(tmp_path / "tls") == _result(tmp_path / "tcp")
    a = read_log(tmp_path / "tls" / "run.mcap", ["/quad/state"]).rows["/quad/state"]
    b = read_log(tmp_path / "tcp" / "run.mcap", ["/quad/state"]).rows["/quad/state"]
    assert a.shape == b.shape and a.tobytes() == b.tobytes()


def _wait_radio(proc: subprocess.Popen, endpoint: str, tls: dict, auth: Path) -> zenoh.Session:
    """A client with everything it needs, once the run's radio listens."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            return client(endpoint, tls, auth)
        except zenoh.ZError:
            time.sleep(0.2)
    pytest.fail(f"no client joined the TLS run (exit {proc.poll()})")


def test_only_a_client_with_the_ca_its_certificate_and_the_password_joins(tmp_path, secrets):
    """During a TLS run (mTLS, user/password): the client with the CA, a certificate of
    the CA and the password joins and sees the run's keys; without the CA, without a
    certificate, with a certificate of another CA, over plain TCP on the same port, or
    with a wrong password, it cannot open a session."""
    port = free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    cfg = run_config(secrets, tmp_path / "tls.json5")
    auth = tmp_path / "zenoh-auth"
    auth.write_text("tandem:correct-horse-battery\n")
    auth.chmod(0o600)
    other = make_secrets(tmp_path / "other-ca")
    proc = subprocess.Popen([*TANDEM, "run", SCENARIO, "--duration", "600", "--out",
                             str(tmp_path / "run"), "--quiet", "--zenoh", endpoint,
                             "--zenoh-config", str(cfg), "--zenoh-auth", str(auth)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        good = _wait_radio(proc, endpoint, client_tls(secrets), auth)
        seen: list[str] = []
        sub = good.declare_subscriber("tandem/**", lambda s: seen.append(str(s.key_expr)))
        deadline = time.monotonic() + 30
        while not any("/log/" in k for k in seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        good.close()
        assert any("/log/" in k for k in seen), seen[:5]
        no_ca = {k: v for k, v in client_tls(secrets).items() if k != "root_ca_certificate"}
        no_cert = {"root_ca_certificate": str(secrets / "ca.pem")}
        foreign = {**client_tls(other), "root_ca_certificate": str(secrets / "ca.pem")}
        refused = {
            "no CA": (endpoint, no_ca, auth, None),
            "no certificate": (endpoint, no_cert, auth, None),
            "another CA's certificate": (endpoint, foreign, auth, None),
            "plain TCP": (f"tcp/127.0.0.1:{port}", None, auth, None),
            "wrong password": (endpoint, client_tls(secrets), auth, "wrong"),
            "no password": (endpoint, client_tls(secrets), None, None),
        }
        joined = []
        for what, args in refused.items():
            try:
                client(*args).close()
                joined.append(what)
            except zenoh.ZError:
                pass
        assert joined == [], f"joined the TLS run: {joined}"
        assert proc.poll() is None, proc.stderr.read()[-2000:] if proc.stderr else ""
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            for pid in run_processes(proc.pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + signal.SIGINT, err[-2000:]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot read it: No such file or directory"),
        ("{ transport: { link: ", "not JSON5: line 1, column"),
        ("{ transprot: {} }", "unknown field `transprot`"),
        ('{ transport: { link: { tls: { enable_mtls: "yes" } } } }', "invalid type"),
        ('{ transport: { link: { tls: { root_ca_certificate: "/no/such/ca.pem" } } } }',
         "transport/link/tls/root_ca_certificate /no/such/ca.pem: no such readable file"),
    ],
)  # fmt: skip
@pytest.mark.parametrize("command", ["run", "radio"])
def test_a_bad_zenoh_config_is_one_line_and_exit_2(tmp_path, content, message, command):
    path = tmp_path / "zenoh.json5"
    if content is not None:
        path.write_text(content)
    extra = ["--out", str(tmp_path / "run")] if command == "run" else []
    r = subprocess.run([*TANDEM, command, SCENARIO, "--duration", "2", *extra,
                        "--zenoh-config", str(path)],
                       capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and str(path) in lines[0], r.stderr
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_tandem_run_reads_the_zenoh_config_from_the_environment(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text("{ transprot: {} }")
    env = {**os.environ, "TANDEM_ZENOH_CONFIG_FILE": str(path)}
    r = subprocess.run([*TANDEM, "run", SCENARIO, "--duration", "2", "--out",
                        str(tmp_path / "run")], capture_output=True, text=True, timeout=60,
                       check=False, env=env)  # fmt: skip
    assert r.returncode == 2 and "unknown field `transprot`" in r.stderr, r.stderr


# --- the docker compose router's access-control list --------------------------------------


def compose_router_text(secrets: Path) -> str:
    """docker/zenoh-router.json5 as committed, with the secrets of `secrets` where the
    compose file mounts them (/run/secrets)."""
    text = (DOCKER / compose.ROUTER_CONFIG_FILE).read_text()
    return text.replace(str(compose.SECRETS_IN), str(secrets))


def compose_router_config(secrets: Path, endpoint: str) -> zenoh.Config:
    """docker/zenoh-router.json5 as committed, listening on endpoint, with the secrets of
    `secrets` where the compose file mounts them (/run/secrets)."""
    conf = zenoh.Config.from_json5(compose_router_text(secrets))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return conf


def compose_router_file(secrets: Path, path: Path) -> Path:
    """`compose_router_text` written to path (for `tandem router -c PATH`)."""
    path.write_text(compose_router_text(secrets))
    return path


def compose_client_config(secrets: Path, service: str, path: Path) -> Path:
    """docker/zenoh-client.json5 as committed, with `service`'s certificate and key and the
    CA of `secrets` (the compose file mounts them as /run/secrets/client.pem, ...)."""
    text = (DOCKER / compose.CLIENT_CONFIG_FILE).read_text()
    text = text.replace(f"{compose.SECRETS_IN}/client.", f"{secrets}/{service}.")
    path.write_text(text.replace(str(compose.SECRETS_IN), str(secrets)))
    return path


class _Peer:
    """A compose service's Zenoh client: its certificate (`cert`) and password (`user`)."""

    def __init__(self, endpoint: str, secrets: Path, user: str, cert: str | None = None):
        self.session = client(endpoint, client_tls(secrets, cert or user), secrets / f"{user}.auth")
        self.got: list[tuple[str, bytes]] = []
        self.replies: list[str] = []

    def subscribe(self, key: str):
        got = self.got
        return self.session.declare_subscriber(
            key, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))  # fmt: skip

    def ask(self, key: str) -> list[str]:
        return [r.ok.payload.to_string() for r in self.session.get(key, timeout=1.0) if r.ok]


def _until(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def test_the_compose_access_control_list_gives_each_service_only_its_own_keys(secrets):
    """Behind docker/zenoh-router.json5 (TLS, mTLS, passwords, default deny): the UGV's
    controller cannot put on the quadrotor's radio key, receive the quadrotor's radio
    samples, or ask the radio about the quadrotor; the quadrotor's controller can (the
    same puts, subscriptions and queries, so a refusal is the list's, not the test's); a
    client whose password and certificate are of different services may do nothing; the
    radio may ask the recorder only whether it is complete; of /mavlink, which several
    services write, each puts only on its own key (tandem/log/mavlink/<service>)."""
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(compose_router_config(secrets, endpoint))
    peers: list[_Peer] = []
    subs = []
    try:
        names = ("radio", "quad-ctrl", "ugv-ctrl", "recorder")
        radio, quad, ugv, recorder = (_Peer(endpoint, secrets, n) for n in names)
        mixed = _Peer(endpoint, secrets, "quad-ctrl", cert="ugv-ctrl")
        peers += [radio, quad, ugv, recorder, mixed]
        subs += [radio.subscribe("tandem/radio/tx/quad"), radio.subscribe("tandem/radio/tx/ugv")]
        subs.append(recorder.subscribe("tandem/log/**"))
        subs += [quad.subscribe("tandem/radio/rx/quad"), ugv.subscribe("tandem/radio/rx/quad"),
                 mixed.subscribe("tandem/radio/rx/quad")]  # fmt: skip
        subs.append(radio.session.declare_queryable(
            "tandem/ctl/radio_ready/*", lambda q: q.reply(q.key_expr, "yes")))  # fmt: skip
        for k in ("tandem/ctl/recorder_ready", "tandem/ctl/recorder_complete"):
            subs.append(recorder.session.declare_queryable(k, lambda q: q.reply(q.key_expr, "yes")))
        # the forged and the allowed puts together, again until the allowed ones arrive (a
        # put sent before a subscriber's declaration reached the sender is lost): the
        # forged ones were then sent where a subscriber was known, and refused
        own = {("tandem/radio/tx/quad", b"quad-ctrl's own"),
               ("tandem/radio/tx/ugv", b"ugv-ctrl's own")}  # fmt: skip
        own_logs = {("tandem/log/mavlink/quad-ctrl", b"quad-ctrl's rows"),
                    ("tandem/log/mavlink/ugv-ctrl", b"ugv-ctrl's rows")}  # fmt: skip

        def puts() -> bool:
            ugv.session.put("tandem/radio/tx/quad", b"forged by ugv-ctrl")
            mixed.session.put("tandem/radio/tx/quad", b"forged by a mixed identity")
            ugv.session.put("tandem/radio/tx/ugv", b"ugv-ctrl's own")
            quad.session.put("tandem/radio/tx/quad", b"quad-ctrl's own")
            radio.session.put("tandem/radio/rx/quad", b"for quad-ctrl")
            ugv.session.put("tandem/log/mavlink/quad-ctrl", b"forged by ugv-ctrl")
            ugv.session.put("tandem/log/mavlink/ugv-ctrl", b"ugv-ctrl's rows")
            quad.session.put("tandem/log/mavlink/quad-ctrl", b"quad-ctrl's rows")
            time.sleep(0.05)
            return own <= set(radio.got) and bool(quad.got) and own_logs <= set(recorder.got)

        assert _until(puts, 10.0), (radio.got, quad.got, recorder.got)
        puts()  # once more, every declaration known
        time.sleep(0.5)  # anything else that was let through has arrived by now
        assert set(radio.got) == own
        assert set(quad.got) == {("tandem/radio/rx/quad", b"for quad-ctrl")}
        assert set(recorder.got) == own_logs
        assert ugv.got == [] and mixed.got == []
        assert _until(lambda: quad.ask("tandem/ctl/radio_ready/quad") == ["yes"])
        assert ugv.ask("tandem/ctl/radio_ready/ugv") == ["yes"]
        assert ugv.ask("tandem/ctl/radio_ready/quad") == []
        assert mixed.ask("tandem/ctl/radio_ready/quad") == []
        # the radio asks whether the recorder is complete, never whether it is ready
        assert _until(lambda: quad.ask("tandem/ctl/recorder_ready") == ["yes"])
        assert radio.ask("tandem/ctl/recorder_complete") == ["yes"]
        assert radio.ask("tandem/ctl/recorder_ready") == []
    finally:
        for sub in subs:
            sub.undeclare()
        for p in peers:
            p.session.close()
        router.close()


# --- what a configuration may not do ----------------------------------------------------


def _private(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o600)
    return path


def _tandem(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*TANDEM, *args], capture_output=True, text=True, timeout=60,
                          check=False, env=env)  # fmt: skip


def _usrpwd(**kw) -> str:
    return json.dumps({"transport": {"auth": {"usrpwd": kw}}})


def test_secrets_a_config_names_or_holds_must_be_private(tmp_path, secrets):
    """A private key or a dictionary file the configuration names, or the configuration
    itself when it holds a password or a private key, readable by others: one line, exit
    2."""
    key = tmp_path / "open.key"
    key.write_bytes((secrets / "quad-ctrl.key").read_bytes())
    key.chmod(0o644)
    users = tmp_path / "users"
    users.write_text("tandem:pw\n")
    users.chmod(0o640)
    cases = {
        "key": (json.dumps({"transport": {"link": {"tls": {"connect_private_key": str(key)}}}}),
                f"connect_private_key {key}: readable by others (mode 644); chmod 600 it"),
        "users": (_usrpwd(dictionary_file=str(users)),
                  f"dictionary_file {users}: readable by others (mode 640); chmod 600 it"),
        "inline key": (json.dumps({"transport": {"link": {"tls": {
                           "connect_private_key_base64": "c2VjcmV0"}}}}),
                       "holds transport/link/tls/connect_private_key_base64 and is readable"),
        "password": (_usrpwd(user="tandem", password="pw"),
                     "holds transport/auth/usrpwd/password and is readable by others"),
    }  # fmt: skip
    for name, (text, message) in cases.items():
        cfg = tmp_path / f"{name}.json5"
        cfg.write_text(text)
        cfg.chmod(0o644)
        r = _tandem("radio", SCENARIO, "--zenoh-config", str(cfg))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], (name, r.stderr)
    cfg.chmod(0o600)  # the password one, private: accepted (the radio then runs: not here)
    from tandem.comms.bus import read_zenoh_config

    read_zenoh_config(str(cfg))


def test_tandem_run_refuses_a_usrpwd_config_that_would_lock_its_processes_out(tmp_path):
    """tandem run gives the same --zenoh-config to its router (the radio) and to every
    process: a part of transport/auth/usrpwd, a user its dictionary lacks, or both it and
    --zenoh-auth, is one line and exit 2 before anything starts."""
    users = _private(tmp_path / "users", "tandem:right\n")
    auth = _private(tmp_path / "auth", "tandem:right\n")
    cases = {
        "no dictionary": (_usrpwd(user="tandem", password="right"), (),
                          "transport/auth/usrpwd lacks dictionary_file"),
        "no user": (_usrpwd(dictionary_file=str(users)), (),
                    "transport/auth/usrpwd lacks user and password"),
        "not in the dictionary": (
            _usrpwd(user="tandem", password="wrong", dictionary_file=str(users)), (),
            f"user tandem with its password is not in dictionary_file {users}"),
        "and --zenoh-auth": (
            _usrpwd(user="tandem", password="right", dictionary_file=str(users)),
            ("--zenoh-auth", str(auth)), "both set the user/password: give one of them"),
    }  # fmt: skip
    for name, (text, extra, message) in cases.items():
        cfg = _private(tmp_path / "zenoh.json5", text)
        r = _tandem("run", SCENARIO, "--duration", "2", "--out", str(tmp_path / "run"),
                    "--zenoh-config", str(cfg), *extra)  # fmt: skip
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], (name, r.stderr)
        assert not (tmp_path / "run").exists()


def test_a_whole_usrpwd_config_replaces_the_per_run_secret_and_a_part_does_not(tmp_path):
    from tandem.sitl.deploy.launcher import RunSecret, _with_secret
    from tandem.sitl.procs.options import SitlOptions

    users = _private(tmp_path / "users", "tandem:right\n")
    whole = _private(
        tmp_path / "whole.json5",
        _usrpwd(user="tandem", password="right", dictionary_file=str(users)),
    )
    part = _private(tmp_path / "part.json5", _usrpwd(user="tandem", password="right"))
    secret = RunSecret()
    try:
        opts = SitlOptions(SCENARIO, zenoh_config=str(whole))
        assert _with_secret(opts, secret) is opts and secret.dir is None
        got = _with_secret(SitlOptions(SCENARIO, zenoh_config=str(part)), secret)
        assert got.zenoh_auth is not None and Path(got.zenoh_auth).parent == secret.dir
    finally:
        secret.remove()


def test_a_config_cannot_add_links_beside_the_endpoint(tmp_path):
    """A --zenoh-config's listen/connect endpoints are not used: a client listens nowhere
    (Zenoh clients do listen on configured endpoints) and the router connects nowhere."""
    from tandem.comms.bus import BusConfig, open_session

    extra_port, other_port = free_tcp_port(), free_tcp_port()
    cfg = tmp_path / "links.json5"
    links = {"listen": {"endpoints": [f"tcp/127.0.0.1:{extra_port}"]},
             "connect": {"endpoints": [f"tcp/127.0.0.1:{other_port}"]}}  # fmt: skip
    cfg.write_text(json.dumps(links))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router_cfg = BusConfig(endpoint=endpoint, router=True, config_file=str(cfg))
    assert json.loads(router_cfg.zenoh_config().get_json("connect/endpoints")) == []
    router = open_session(router_cfg)
    try:
        client_cfg = BusConfig(endpoint=endpoint, config_file=str(cfg))
        assert json.loads(client_cfg.zenoh_config().get_json("listen/endpoints")) == []
        session = open_session(client_cfg)
        try:
            import socket

            with socket.socket() as s, pytest.raises(ConnectionRefusedError):
                s.connect(("127.0.0.1", extra_port))
        finally:
            session.close()
    finally:
        router.close()


# --- docker/make-secrets.sh -----------------------------------------------------------------


def _make(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["sh", str(MAKE_SECRETS), *args], capture_output=True, text=True,
                          timeout=120, check=False, env=env)  # fmt: skip


def _contents(d: Path) -> dict[str, tuple[int, bytes]]:
    return {p.name: (stat_mode(p), p.read_bytes()) for p in sorted(d.iterdir()) if p.is_file()}


def stat_mode(p: Path) -> int:
    import stat

    return stat.S_IMODE(p.stat().st_mode)


def test_make_secrets_modes_refusals_and_a_failure_that_leaves_dir_as_it_was(tmp_path):
    """make-secrets.sh (run by sh, dash here): DIR 0700, keys and passwords 0600,
    certificates 0644, each service's password the router's; a DIR that holds anything is
    refused (untouched, its mode too) without -f; an openssl failure is one line, exit 2,
    and leaves DIR as it was (the secrets it had, nothing half-made); -f replaces them."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    d = tmp_path / "secrets"
    r = _make("-d", str(d))
    assert r.returncode == 0, r.stderr
    first = _contents(d)
    assert stat_mode(d) == 0o700 and sorted(p.name for p in d.iterdir()) == sorted(first)
    for name, (mode, _) in first.items():
        assert mode == (0o644 if name.endswith(".pem") else 0o600), name
    users = (d / "zenoh-users").read_text().splitlines()
    assert [(d / f"{s}.auth").read_text().strip() for s in compose.SERVICES] == users
    assert len({u.split(":")[1] for u in users}) == len(compose.SERVICES)
    # refused without -f
    again = _make("-d", str(d))
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1
    assert "is not empty (use -f" in again.stderr and _contents(d) == first
    other = tmp_path / "other"
    other.mkdir(mode=0o755)
    (other / "notes.txt").write_text("mine")
    assert _make("-d", str(other)).returncode == 2 and stat_mode(other) == 0o755
    # an openssl that fails once the CA is made: DIR keeps its secrets, nothing else
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "openssl"
    fake.write_text('#!/bin/sh\nif [ "$1" = x509 ]; then echo "x509: simulated failure" >&2;'
                    f' exit 1; fi\nexec {shutil.which("openssl")} "$@"\n')  # fmt: skip
    fake.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    failed = _make("-d", str(d), "-f", env=env)
    lines = failed.stderr.strip().splitlines()
    assert failed.returncode == 2 and len(lines) == 1, failed.stderr
    assert "openssl x509 failed: x509: simulated failure" in lines[0]
    assert _contents(d) == first and [p.name for p in d.iterdir() if p.is_dir()] == []
    # -f: every secret replaced, with the same names and modes
    forced = _make("-d", str(d), "-f")
    assert forced.returncode == 0, forced.stderr
    new = _contents(d)
    assert {n: m for n, (m, _) in new.items()} == {n: m for n, (m, _) in first.items()}
    assert all(new[n][1] != first[n][1] for n in new), "a secret was not replaced"
    assert sorted(p.name for p in d.iterdir()) == sorted(first)


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        (["-n", "host,IP:10.0.0.9"], {}, "-n 'host,IP:10.0.0.9': a DNS name or an IP address"),
        ([], {"TANDEM_SECRETS_DAYS": "0"}, "TANDEM_SECRETS_DAYS must be a positive number"),
        (["extra"], {}, "usage:"),
    ],
)
def test_make_secrets_bad_input_is_one_line_and_exit_2(tmp_path, args, env, message):
    r = _make("-d", str(tmp_path / "s"), *args, env={**os.environ, **env})
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
    assert not (tmp_path / "s").exists()
