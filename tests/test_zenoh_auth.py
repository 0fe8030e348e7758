"""Zenoh user/password authentication (`--zenoh-auth FILE`): the run's router admits only
the users of the file; a client without them, or with a wrong password, cannot join."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import zenoh

from tests.conftest import free_tcp_port

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]


def _client(endpoint: str, user: str | None = None, password: str | None = None):
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "1500")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


@pytest.fixture
def auth_file(tmp_path):
    path = tmp_path / "zenoh-auth"
    path.write_text("tandem:correct-horse-battery\n")
    path.chmod(0o600)
    return path


def test_only_a_client_with_the_secret_joins_the_run(tmp_path, auth_file):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([*TANDEM, "run", "seed-delay-1s", "--duration", "60", "--out",
                             str(tmp_path / "run"), "--quiet", "--zenoh", endpoint,
                             "--zenoh-auth", str(auth_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        good = None
        while good is None and time.monotonic() < deadline and proc.poll() is None:
            try:  # the radio hosts the endpoint once it has started
                good = _client(endpoint, "tandem", "correct-horse-battery")
            except zenoh.ZError:
                time.sleep(0.2)
        assert good is not None, "the client with the secret never joined"
        seen: list[str] = []
        sub = good.declare_subscriber("tandem/**", lambda s: seen.append(str(s.key_expr)))
        time.sleep(1.0)
        sub.undeclare()
        good.close()
        assert any("/log/" in k for k in seen), seen[:5]
        for user, password in ((None, None), ("tandem", "wrong"), ("intruder", "x")):
            with pytest.raises(zenoh.ZError):
                _client(endpoint, user, password).close()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"] is True


@pytest.mark.parametrize(
    ("content", "mode", "message"),
    [
        ("tandem:x\n", 0o644, "readable by others"),
        ("no colon here\n", 0o600, "no 'user:password' line"),
        (None, 0o600, "cannot read it"),
    ],
)
def test_a_bad_auth_file_is_one_line_and_exit_2(tmp_path, content, mode, message):
    path = tmp_path / "zenoh-auth"
    if content is not None:
        path.write_text(content)
        path.chmod(mode)
    proc = subprocess.run([*TANDEM, "run", "seed-delay-1s", "--duration", "2", "--out",
                           str(tmp_path / "run"), "--zenoh-auth", str(path)],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()  # refused before anything started
