"""`tandem router`: a Zenoh router from a Zenoh JSON5 file (docker compose's router).

Its help; a missing, unreadable-as-JSON5 or non-router file (and a bad --listen) is one
line and exit status 2; and the real thing: `tandem router -c <docker/zenoh-router.json5
with the test's secrets> --listen tls/127.0.0.1:PORT` as a process of its own, whose TLS
with client certificates, passwords and access-control list real Zenoh clients meet, and
which SIGTERM ends with status 0. tests/test_compose.py runs the whole compose topology
behind it."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tests.conftest import free_tcp_port
from tests.test_zenoh_tls import (
    _Peer,
    _until,
    client,
    client_tls,
    compose_router_file,
    make_secrets,
)

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
READY_S = 30.0  # the router's start-up, at most (wall)
EXIT_S = 5.0  # SIGTERM to its exit, at most (wall)


def _tandem(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*TANDEM, *args], capture_output=True, text=True, timeout=60,
                          check=False)  # fmt: skip


@pytest.mark.timeout(60)
def test_router_help():
    r = _tandem("router", "--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: tandem router")
    assert "-c FILE, --config FILE" in r.stdout and "--listen ENDPOINT" in r.stdout


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("content", "extra", "message"),
    [
        (None, (), "cannot read it: No such file or directory"),
        ("{ mode: ", (), "not JSON5: line 1, column"),
        ('{ mode: "client" }', (), 'mode "client", expected "mode": "router"'),
        ("{ }", (), 'no mode, expected "mode": "router"'),
        ('{ mode: "router" }', ("--listen", "bogus"), "--listen bogus: expected PROTO/ADDRESS"),
        ('{ mode: "router" }', ("--listen", "tls/127.0.0.1:70000"), "port 70000 is out of range"),
    ],
    ids=["missing", "not-json5", "client", "no-mode", "bad-endpoint", "bad-port"],
)
def test_a_bad_config_or_endpoint_is_one_line_and_exit_2(tmp_path, content, extra, message):
    path = tmp_path / "zenoh-router.json5"
    if content is not None:
        path.write_text(content)
    r = _tandem("router", "-c", str(path), *extra)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr  # no traceback
    assert lines[0].startswith("tandem router: error: ") and message in lines[0], r.stderr
    if not extra:
        assert str(path) in lines[0]  # the file is named
    assert r.stdout == ""  # never READY


class _Router:
    """`tandem router` as a process of its own session, its stdout read for READY."""

    def __init__(self, config: Path, endpoint: str, ready_file: Path) -> None:
        env = dict(os.environ, TANDEM_READY_FILE=str(ready_file))
        self.proc = subprocess.Popen(
            [*TANDEM, "router", "-c", str(config), "--listen", endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
            start_new_session=True,
        )  # fmt: skip
        self.lines: list[str] = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self.lines.append(line)
            if line.startswith("READY "):
                self.ready.set()
        self.ready.set()  # EOF: the process ended (wait_ready says so)

    def wait_ready(self, timeout_s: float) -> None:
        if not self.ready.wait(timeout_s) or self.proc.poll() is not None:
            self.reap()
            pytest.fail(f"tandem router not READY (exit {self.proc.returncode}): "
                        f"{self.proc.stderr.read()[-2000:]}")  # fmt: skip

    def reap(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


@pytest.mark.timeout(60)
def test_the_router_enforces_tls_passwords_and_the_access_list_and_ends_on_sigterm(tmp_path):
    """docker/zenoh-router.json5 with the test's secrets, on a loopback port: the radio's
    put on one of its keys reaches the recorder, its put on the quadrotor's state does
    not; a wrong password or no client certificate cannot open a session; SIGTERM ends
    the router with status 0 within EXIT_S."""
    secrets = make_secrets(tmp_path / "secrets")
    config = compose_router_file(secrets, tmp_path / "zenoh-router.json5")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    ready_file = tmp_path / "ready"
    router = _Router(config, endpoint, ready_file)
    peers: list[_Peer] = []
    try:
        router.wait_ready(READY_S)
        assert router.lines == ["READY zenoh-router\n"]
        assert _until(ready_file.exists) and ready_file.read_text() == "zenoh-router\n"
        radio, recorder = _Peer(endpoint, secrets, "radio"), _Peer(endpoint, secrets, "recorder")
        peers += [radio, recorder]
        sub = recorder.subscribe("tandem/log/**")
        own = ("tandem/log/radio/link", b"the radio's own rows")
        forged = ("tandem/log/quad/state", b"forged by the radio")

        def puts() -> bool:
            radio.session.put(*forged)
            radio.session.put(*own)
            time.sleep(0.05)
            return own in recorder.got

        # again until the allowed put arrives (one sent before the subscriber's declaration
        # reached the radio is lost): the forged one was then sent with a subscriber known
        assert _until(puts, 10.0), recorder.got
        puts()
        time.sleep(0.5)  # anything else let through has arrived by now
        assert set(recorder.got) == {own}
        sub.undeclare()
        auth = secrets / "radio.auth"
        with pytest.raises(zenoh.ZError):
            client(endpoint, client_tls(secrets, "radio"), auth, password="wrong").close()
        with pytest.raises(zenoh.ZError):
            client(endpoint, {"root_ca_certificate": str(secrets / "ca.pem")}, auth).close()
        for p in peers:
            p.session.close()
        peers.clear()
        assert router.proc.poll() is None, router.proc.stderr.read()[-2000:]
        t0 = time.monotonic()
        router.proc.send_signal(signal.SIGTERM)
        code = router.proc.wait(timeout=EXIT_S)
        assert code == 0, router.proc.stderr.read()[-2000:]
        assert time.monotonic() - t0 < EXIT_S
        assert router.proc.stderr.read() == ""
    finally:
        for p in peers:
            p.session.close()
        router.reap()
