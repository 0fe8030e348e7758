"""Zenoh user/password authentication: the run's router admits only the users of its auth
file (`--zenoh-auth FILE`, or by default a per-run secret `tandem run` writes and removes);
a client without them, or with a wrong password, cannot join, and an isolated session sees
none of the run's keys and reaches no one with its puts."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tandem.analysis.logformat.reader import read_log
from tandem.sitl.deploy.launcher import RunSecret
from tests.conftest import free_tcp_port, run_processes

pytestmark = pytest.mark.timeout(240)

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
SCENARIO = "seed-delay-1s"
# what a run's result is (summary.json): the same with or without an intruder
RESULT = ("completed", "ended_by", "end_time_s", "final_xy_error_m", "max_xy_error_m",
          "rms_xy_error_m", "landed", "descents", "aborts")  # fmt: skip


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
        deadline = time.monotonic() + 30  # (the run publishes once every process is ready)
        while not any("/log/" in k for k in seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        good.close()
        assert any("/log/" in k for k in seen), seen[:5]
        for user, password in ((None, None), ("tandem", "wrong"), ("intruder", "x")):
            with pytest.raises(zenoh.ZError):
                _client(endpoint, user, password).close()
        # ... refused by the run's router, still up: the secret still joins
        _client(endpoint, "tandem", "correct-horse-battery").close()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"] is True
    assert auth_file.read_text() == "tandem:correct-horse-battery\n"  # the user's: kept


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


# --- the default: a per-run secret ---------------------------------------------------------


def _run_cmd(out: Path, duration_s: float, *extra: str) -> list[str]:
    return [*TANDEM, "run", SCENARIO, "--duration", f"{duration_s:g}", "--out", str(out),
            "--quiet", "--json", *extra]  # fmt: skip


def _radio_command(proc: subprocess.Popen, timeout_s: float = 60.0) -> list[str]:
    """The command line of the run's radio (a descendant of the launcher proc), once the
    launcher has started it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        for _, cmd in run_processes(proc.pid).values():
            if "tandem.sitl.cli" in cmd and cmd[cmd.index("tandem.sitl.cli") + 1] == "radio":
                return cmd
        time.sleep(0.02)
    pytest.fail(f"no radio process of the run within {timeout_s:g} s (exit {proc.poll()})")


def _option(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def _keys(run_id: str) -> list[str]:
    """Every key of a run (comms/keys.py, docs/wire-protocol.md), spelled with its prefix."""
    p = f"tandem/{run_id}"
    out = [f"{p}/radio/{d}/{v}" for d in ("tx", "rx") for v in ("quad", "ugv")]
    out += [f"{p}/log/quad/state", f"{p}/log/ugv/state", f"{p}/log/relative",
            f"{p}/log_internal/radio_used/quad", f"{p}/ctl/done/radio",
            f"{p}/ctl/done/quad-sim", f"{p}/ctl/epoch", f"{p}/ctl/recorder_ready"]  # fmt: skip
    return out


class _Intruder(threading.Thread):
    """A local process's Zenoh sessions without the run's secret, for as long as `stop` is
    unset: a client of the run's endpoint (refused, or `joined` counts it in) and a peer
    connecting to it (opens, isolated) that subscribes to everything (from other sessions:
    its own puts are delivered to it locally), queries the run's control keys and puts
    junk on every key of the run."""

    def __init__(self, endpoint: str, run_id: str, secret: Path) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.run_id, self.secret = endpoint, run_id, secret
        self.stop = threading.Event()
        self.refused = self.joined = self.puts = self.replies = 0
        # refusals right after which a client WITH the secret joined: the run's router
        # was up, so the refusal was the run's (and not of an endpoint no longer there)
        self.live_rounds = 0
        self.seen: list[str] = []
        self.error: BaseException | None = None

    def _conf(self, mode: str) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("connect/timeout_ms", "500")
        return conf

    def run(self) -> None:
        try:
            peer = zenoh.open(self._conf("peer"))
            subs = [peer.declare_subscriber("**", lambda s: self.seen.append(str(s.key_expr)),
                                            allowed_origin=zenoh.Locality.REMOTE),
                    peer.liveliness().declare_subscriber(
                        "**", lambda s: self.seen.append(f"alive {s.key_expr}"))]  # fmt: skip
            keys = _keys(self.run_id)
            while not self.stop.is_set():
                try:
                    zenoh.open(self._conf("client")).close()
                    self.joined += 1
                    refused = False
                except zenoh.ZError:
                    self.refused += 1
                    refused = True
                if refused and self._router_up():
                    self.live_rounds += 1
                for key in keys:
                    peer.put(key, b"\x00" * 64)
                    self.puts += 1
                for key in keys[-2:]:
                    self.replies += sum(1 for _ in peer.get(key, timeout=0.2))
            for sub in subs:
                sub.undeclare()
            peer.close()
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _router_up(self) -> bool:
        """Whether a client with the run's secret joins (the secret gone: the run ended)."""
        try:
            user, _, password = self.secret.read_text().strip().partition(":")
            _client(self.endpoint, user, password).close()
        except (OSError, zenoh.ZError):
            return False
        return True


def _result(out: Path) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    return {k: summary[k] for k in RESULT}


def test_a_default_run_refuses_a_client_without_its_secret(tmp_path):
    """During a default `tandem run` (no auth option), a local Zenoh client without the
    run's secret is refused, a peer session connecting to the run's endpoint sees none of
    its keys and its puts reach no one: the run's /quad/state and result equal those of
    the same run without the intruder (at least one of its refusals while a client with
    the secret joins: the run's router was up); the secret's file (0600, in a 0700 directory) is
    gone once the run ended."""
    duration_s = 20.0
    quiet = subprocess.run(_run_cmd(tmp_path / "quiet", duration_s), capture_output=True,
                           text=True, timeout=120, check=False)  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    proc = subprocess.Popen(_run_cmd(tmp_path / "run", duration_s), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    intruder = None
    try:
        radio = _radio_command(proc)
        endpoint, run_id = _option(radio, "--listen"), _option(radio, "--run-id")
        secret = Path(_option(radio, "--zenoh-auth"))
        assert stat.S_IMODE(secret.parent.stat().st_mode) == 0o700
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
        intruder = _Intruder(endpoint, run_id, secret)
        intruder.start()
        _, err = proc.communicate(timeout=120)
    finally:
        if intruder is not None:
            intruder.stop.set()
            intruder.join(30)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    assert intruder.error is None, repr(intruder.error)
    assert intruder.refused >= 1 and intruder.joined == 0
    assert intruder.live_rounds >= 1, "the intruder never tried while the run's router was up"
    assert intruder.puts >= len(_keys(run_id))
    assert intruder.seen == [] and intruder.replies == 0
    assert not secret.parent.exists()
    assert _result(tmp_path / "run") == _result(tmp_path / "quiet")
    a = read_log(tmp_path / "run" / "run.mcap", ["/quad/state"]).rows["/quad/state"]
    b = read_log(tmp_path / "quiet" / "run.mcap", ["/quad/state"]).rows["/quad/state"]
    assert a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "ugv-ctrl SIGKILL"])
def test_the_run_secret_is_removed_however_the_run_ends(tmp_path, how):
    proc = subprocess.Popen(_run_cmd(tmp_path / "run", 60.0), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    try:
        secret = Path(_option(_radio_command(proc), "--zenoh-auth"))
        deadline = time.monotonic() + 60
        while not (tmp_path / "run" / "logs" / "ugv-ctrl.log").exists():  # every one started
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.02)
        assert secret.exists()
        if how == "ugv-ctrl SIGKILL":
            for pid, (_, cmd) in run_processes(proc.pid).items():
                if "ugv-ctrl" in cmd:
                    os.kill(pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, getattr(signal, how))
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    expected = {"SIGTERM": 128 + signal.SIGTERM, "SIGINT": 128 + signal.SIGINT}.get(how, 1)
    assert proc.returncode == expected, err[-2000:]
    assert not secret.parent.exists()


def test_a_secret_left_by_a_killed_launcher_is_deleted_by_the_next_run(tmp_path):
    """SIGKILL of `tandem run` leaves its secret (nothing of it runs to delete it; its
    processes end by themselves); the next run of the same user deletes it."""
    proc = subprocess.Popen(_run_cmd(tmp_path / "killed", 600.0), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        secret = Path(_option(_radio_command(proc), "--zenoh-auth"))
        assert secret.exists()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert secret.exists()  # left behind
    nxt = subprocess.run(_run_cmd(tmp_path / "next", 1.0), capture_output=True, text=True,
                         timeout=120, check=False)  # fmt: skip
    assert nxt.returncode == 0, nxt.stderr[-2000:]
    assert not secret.parent.exists()


# --- the per-run secret's directory: where, and which stale ones a run deletes ------------

HOLD_LOCK = (
    "import fcntl, os, sys\n"
    "fd = os.open(sys.argv[1], os.O_RDONLY)\n"
    "fcntl.flock(fd, fcntl.LOCK_EX)\n"
    "print('locked', flush=True)\n"
    "sys.stdin.read()\n"
)


def _dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _secret_dir(base: Path, pid: int, content: str = "tandem-x:y\n") -> Path:
    d = base / f"{RunSecret.PREFIX}{pid}-{os.urandom(8).hex()}"
    d.mkdir(mode=0o700)
    (d / RunSecret.FILE).write_text(content)
    return d


def test_a_run_deletes_only_its_users_secret_directories_that_no_launcher_holds(
    tmp_path, monkeypatch
):
    """The sweep `RunSecret.create` does: deleted, a directory of this user named for a
    launcher pid that no longer runs whose lock no one holds; kept, one whose lock another
    process holds (a launcher in another pid namespace: its pid means nothing here), one
    whose pid runs, another user's, a symbolic link of that name (and what it points to),
    a file of that name, a name that is not ours. The new directory is locked while the
    run goes and gone after `remove`."""
    base = tmp_path / "runtime"
    base.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(base))
    assert RunSecret.base_dir() == base
    dead = _dead_pid()
    stale = _secret_dir(base, dead)
    held = _secret_dir(base, dead)
    live = _secret_dir(base, os.getpid())
    theirs = _secret_dir(base, dead)
    if os.getuid() == 0:
        os.chown(theirs, 65534, 65534)
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep").write_text("x")
    link = base / f"{RunSecret.PREFIX}{dead}-{'a' * 16}"
    link.symlink_to(target)
    file = base / f"{RunSecret.PREFIX}{dead}-{'b' * 16}"
    file.write_text("x")
    other = base / f"{RunSecret.PREFIX}not-ours"
    other.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(held)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    secret = RunSecret()
    try:
        assert holder.stdout.readline().strip() == "locked"
        path = secret.create()
        assert not stale.exists()
        kept = [held, live, link, file, other] + ([theirs] if os.getuid() == 0 else [])
        assert [p for p in kept if not os.path.lexists(p)] == []
        assert (target / "keep").read_text() == "x"
        assert path.parent.parent == base and path.read_text().count(":") == 1
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        # the new directory is its launcher's: locked, so another run's sweep keeps it
        # even where its pid means nothing (here: the pid is ours, so look at the lock)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    finally:
        holder.communicate("")  # it ends, its lock with it
        secret.remove()
    assert not path.parent.exists()
    assert RunSecret.sweep(base) == [held.name]  # its holder gone: stale now
    assert live.exists() and link.is_symlink() and file.exists() and other.exists()


def test_the_secret_goes_under_xdg_runtime_dir_only_if_it_is_the_users_and_private(
    tmp_path, monkeypatch
):
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert RunSecret.base_dir() == runtime
    runtime.chmod(0o777)  # anyone may write there: not a safe place for it
    assert RunSecret.base_dir() == Path(tempfile.gettempdir())
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    assert RunSecret.base_dir() == Path(tempfile.gettempdir())
    if os.getuid() == 0:
        runtime.chmod(0o700)
        os.chown(runtime, 65534, 65534)  # another user's
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
        assert RunSecret.base_dir() == Path(tempfile.gettempdir())


def test_a_refused_login_is_named_in_the_one_line_error(tmp_path, auth_file):
    """Zenoh reports a router that refused the password as a timeout: the error says
    that the router may have refused the process's credentials."""
    from tandem.comms.bus import BusConfig, open_session
    from tandem.comms.errors import CommsError

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_session(BusConfig(endpoint=endpoint, router=True, auth_file=str(auth_file)))
    wrong = tmp_path / "wrong"
    wrong.write_text("tandem:not-the-password\n")
    wrong.chmod(0o600)
    try:
        open_session(BusConfig(endpoint=endpoint, auth_file=str(auth_file))).close()
        with pytest.raises(CommsError) as err:
            open_session(BusConfig(endpoint=endpoint, connect_timeout_s=1.0,
                                   auth_file=str(wrong)))  # fmt: skip
    finally:
        router.close()
    because = "(or it refused this process's user/password or TLS certificate)"
    assert str(err.value) == f"cannot reach the Zenoh router at {endpoint} within 1 s {because}"
