"""Another local user against a default `tandem run` (no flag), as an attacker would go
about it: read the ports off the processes' command lines (world-readable), then

- answer the sim's handshake first, the controller's HEARTBEAT and zero thrust for every
  step (the run's own key signs the handshake: the stranger is never a candidate, and a
  lockstep run is bit-identical to an undisturbed one);
- bind a sim's link port the moment it appears on a command line (the launcher bound it
  before: always "Address already in use");
- connect to the run's Zenoh endpoint (a Unix socket in a directory only the run's user
  may enter: there is no TCP port to reach or take).

The stranger is a real second user (`useradd`, removed afterwards) where the test runs
as root; elsewhere a process of the same user without the run's key.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.comms.mavframe import MSG_HEARTBEAT, MSG_HIL_ACTUATOR_CONTROLS, Framer
from tests.conftest import run_processes

pytestmark = pytest.mark.timeout(300)

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
STRANGER = "tandem-stranger"

# The stranger: a standard-library script (it may be another user, who cannot run this
# checkout's interpreter) that sends the frames given on stdin (hex, "PORT HEX" lines) to
# loopback as fast as it can for argv[1] seconds, and prints how many it sent.
_STRANGER = r"""
import socket, sys, time
frames = [(int(p), bytes.fromhex(h)) for p, h in (line.split() for line in sys.stdin)]
until = time.monotonic() + float(sys.argv[1])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
sent = 0
while time.monotonic() < until:
    for port, f in frames:
        s.sendto(f, ("127.0.0.1", port))
        sent += 1
print(sent)
"""
STRANGER_PYTHON = "/usr/bin/python3" if Path("/usr/bin/python3").exists() else sys.executable


def _attack_frames(ports: list[int]) -> str:
    """For each sim (quad sysid 1, UGV 2): the controller's HEARTBEAT, unsigned, and
    HIL_ACTUATOR_CONTROLS of zero thrust for the first steps, as "PORT HEX" lines."""
    lines = []
    for sysid, port in zip((1, 2), ports, strict=True):
        f = Framer(sysid, 191)
        frames = [f.encode(MSG_HEARTBEAT, 0, 18, 8, 0, 4, 3)]
        frames += [f.encode(MSG_HIL_ACTUATOR_CONTROLS, t_us, 0, *([0.0] * 16), 0)
                   for t_us in range(0, 200_000, 20_000)]  # fmt: skip
        lines += [f"{port} {fr.hex()}" for fr in frames]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def stranger() -> list[str]:
    """A command prefix that runs as another local user (root: useradd), else []."""
    if os.geteuid() != 0 or not Path("/usr/sbin/useradd").exists():
        yield []
        return
    created = False
    try:
        pwd.getpwnam(STRANGER)
    except KeyError:
        subprocess.run(["/usr/sbin/useradd", "--system", "--no-create-home", STRANGER],
                       check=True, capture_output=True)  # fmt: skip
        created = True
    try:
        yield ["setpriv", f"--reuid={STRANGER}", f"--regid={STRANGER}", "--clear-groups"]
    finally:
        if created:
            subprocess.run(["/usr/sbin/userdel", STRANGER], check=False, capture_output=True)


def _sim_ports(launcher: subprocess.Popen, timeout_s: float) -> tuple[list[int], dict]:
    """The sims' link ports, read off their command lines as soon as both appear."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        procs = run_processes(launcher.pid)
        sims = {}
        for _, cmd in procs.values():
            if len(cmd) > 3 and cmd[3] in ("quad-sim", "ugv-sim"):
                sims[cmd[3]] = cmd
        if len(sims) == 2:
            q = sims["quad-sim"]
            return [int(q[q.index("--quad-port") + 1]), int(q[q.index("--ugv-port") + 1])], q
        time.sleep(0.001)
    raise AssertionError("the sims never appeared")


def _run(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [*TANDEM, "run", "ideal-delay-1s", "--duration", "8", "--out", str(out), "--quiet",
           *extra]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip


def _finish(p: subprocess.Popen) -> str:
    try:
        _, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    return err


def test_a_stranger_who_answers_every_handshake_first_changes_nothing(tmp_path, stranger):
    quiet = tmp_path / "quiet"
    _finish(_run(quiet))
    out = tmp_path / "attacked"
    launcher = _run(out)
    try:
        ports, _ = _sim_ports(launcher, 60)
        attack = subprocess.Popen(
            [*stranger, STRANGER_PYTHON, "-c", _STRANGER, "6"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd="/",
        )  # fmt: skip
        attack.stdin.write(_attack_frames(ports))
        attack.stdin.close()
        _finish(launcher)
        sent, err = attack.stdout.read(), attack.stderr.read()
        attack.wait(timeout=30)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert attack.returncode == 0, err
    assert int(sent) > 1000  # it was there, throughout
    a, b = read_log(out / "run.mcap").rows, read_log(quiet / "run.mcap").rows
    for topic in ("/quad/state", "/ugv/state", "/quad/command", "/ugv/command"):
        assert a[topic].tobytes() == b[topic].tobytes(), topic


def test_a_link_port_is_bound_before_it_is_on_any_command_line(tmp_path, stranger):
    """The moment the sims' ports can be read, binding them fails: the launcher bound
    them itself and handed them down (no pick-release-pass window)."""
    launcher = _run(tmp_path / "run")
    try:
        ports, _ = _sim_ports(launcher, 60)
        probe = (
            "import socket, sys\n"
            "for p in map(int, sys.argv[1].split(',')):\n"
            "    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            "    try:\n"
            "        s.bind(('127.0.0.1', p)); print('bound', p)\n"
            "    except OSError as e:\n"
            "        print('refused', e.errno)\n"
        )
        cmd = [*stranger, STRANGER_PYTHON, "-c", probe, ",".join(map(str, ports))]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False,
                           cwd="/")  # fmt: skip
        _finish(launcher)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert r.stdout.split("\n")[:2] == ["refused 98", "refused 98"], r.stdout + r.stderr


def test_the_runs_bus_is_a_unix_socket_only_its_user_can_reach(tmp_path):
    launcher = _run(tmp_path / "run")
    try:
        _, cmd = _sim_ports(launcher, 60)
        endpoint = cmd[cmd.index("--zenoh") + 1]
        assert endpoint.startswith("unixsock-stream/"), endpoint
        folder = Path(endpoint.split("/", 1)[1]).parent
        st = folder.stat()
        assert st.st_uid == os.getuid() and st.st_mode & 0o077 == 0, oct(st.st_mode)
        assert not any("tcp/" in a for a in cmd)
        _finish(launcher)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert not folder.exists()  # removed with the run's secret


def test_an_explicit_port_that_is_taken_is_one_line_and_exit_2(tmp_path):
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        r = subprocess.run(
            [*TANDEM, "run", "ideal-delay-1s", "--duration", "1", "--out", str(tmp_path / "r"),
             "--ports", f"{port},{port + 1}"],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and str(port) in r.stderr
