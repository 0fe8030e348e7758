"""Process lifetime: no process outlives its run, whatever ends the launcher; every process
honours SIGTERM at every stage, start-up included; a dead process is named with how it died.

Real processes: `tandem run` in its own session on free ports; the processes of a run are
found by its unique Zenoh port, which every one of them has on its command line.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.sitl.deploy.launcher import _Child, exit_status
from tests.conftest import free_tcp_port, free_udp_ports

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
GONE_WITHIN_S = 3.0  # every process of a run is gone this soon after the launcher's end


def _pids(pattern: str) -> list[int]:
    """Processes whose command line matches pattern (pgrep -f), this test's own excluded."""
    out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True, check=False)
    return [int(p) for p in out.stdout.split() if int(p) != os.getpid()]


def _wait_until(cond, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the launcher ended ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


class _Run:
    """One `tandem run` on its own free ports, started in its own session."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp = tmp_path
        self.zport = free_tcp_port()
        self.quad, self.ugv, self.gcs = free_udp_ports(3)
        self.tag = f"127.0.0.1:{self.zport}"  # on every command line of the run
        self.procs: list[subprocess.Popen] = []

    def command(self, out: Path, *extra: str) -> list[str]:
        return [*TANDEM, "run", "ideal-delay-1s", "--out", str(out), "--quiet",
                "--zenoh", f"tcp/{self.tag}", "--ports", f"{self.quad},{self.ugv}",
                "--gcs", f"127.0.0.1:{self.gcs}", *extra]  # fmt: skip

    def start(self, name: str, *extra: str) -> tuple[subprocess.Popen, Path]:
        out = self.tmp / name
        err = open(self.tmp / f"{name}.stderr", "w")  # noqa: SIM115
        proc = subprocess.Popen(self.command(out, *extra), stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)  # fmt: skip
        err.close()
        self.procs.append(proc)
        return proc, out

    def stderr(self, name: str) -> str:
        return (self.tmp / f"{name}.stderr").read_text()

    def left(self) -> list[int]:
        # the port as a whole word: 127.0.0.1:4123 must not match another run's :41234
        return _pids(f"tcp/{re.escape(self.tag)}( |$)")

    def cleanup(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        for pid in self.left():  # only processes of this run (its unique port)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def run(tmp_path):
    r = _Run(tmp_path)
    yield r
    r.cleanup()


def _quad_rows(log: Path) -> int:
    """Rows of /quad/state in run.mcap so far (the reader takes a log being written)."""
    try:
        return len(read_log(log).rows["/quad/state"])
    except Exception:  # not there yet, or nothing intact yet
        return 0


def _start_long_run(run: _Run) -> tuple[subprocess.Popen, Path]:
    """A real-time run of 60 s, returned once run.mcap holds quad-sim rows (every process
    is past its start-up then)."""
    proc, out = run.start("first", "--realtime", "--duration", "60")
    _wait_until(lambda: _quad_rows(out / "run.mcap"), 60, "rows in run.mcap", proc)
    assert len(run.left()) == 7  # the launcher and its six processes
    return proc, out


def _assert_all_gone(run: _Run) -> float:
    t0 = time.monotonic()
    _wait_until(lambda: not run.left(), GONE_WITHIN_S,
                f"every process of the run to end (left: {run.left()})")  # fmt: skip
    return time.monotonic() - t0


def _assert_next_run_starts(run: _Run) -> None:
    """A run on the same ports (TCP of the Zenoh endpoint, UDP of the links) starts at
    once and completes."""
    t0 = time.monotonic()
    for attempt in ("next", "next-again"):
        proc, out = run.start(attempt, "--duration", "2")
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("the next run on the same ports did not end within 60 s")
        # A port this run released is free for anyone: under pytest -n 2 the other
        # worker's free-port probes (bind to port 0, read, close) can hold it for a
        # moment. Our processes are gone (asserted before): try once more.
        if code == 0 or "Address already in use" not in run.stderr(attempt):
            break
    assert code == 0, run.stderr(attempt)
    assert (out / "summary.json").exists()
    assert time.monotonic() - t0 < 30


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stopped_launcher_stops_its_run(run, sig):
    proc, out = _start_long_run(run)
    proc.send_signal(sig)
    assert proc.wait(timeout=15) == 128 + sig
    _assert_all_gone(run)
    err = run.stderr("first")
    assert f"stopped by {signal.Signals(sig).name}" in err, err
    log = read_log(out / "run.mcap")  # the recorder closed it: footer and all
    assert len(log.rows["/quad/state"]) > 0
    _assert_next_run_starts(run)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_killed_launcher_leaves_no_process(run):
    proc, _ = _start_long_run(run)
    proc.kill()
    assert proc.wait(timeout=5) == -signal.SIGKILL
    took = _assert_all_gone(run)
    assert took < 2.0 + 0.5  # PR_SET_PDEATHSIG / the lifeline: within 2 s (+ polling)
    _assert_next_run_starts(run)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_killed_process_is_named_with_its_signal(run):
    proc, _ = _start_long_run(run)
    (sim,) = _pids(f"tandem.sitl.cli quad-sim .*tcp/{re.escape(run.tag)}( |$)")
    os.kill(sim, signal.SIGKILL)
    assert proc.wait(timeout=30) == 1
    err = run.stderr("first")
    assert "quad-sim was killed by SIGKILL" in err, err
    assert "quad-sim.log is empty" in err, err
    _assert_all_gone(run)


# --- a process on its own, with no router to reach --------------------------------------


def _controller_alone(tmp_path: Path, env: dict | None = None) -> tuple[subprocess.Popen, Path]:
    """quad-ctrl with -v, pointed at a port where nothing listens, started in its own
    session, returned once it says it is waiting for the router."""
    err_path = tmp_path / "quad-ctrl.stderr"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([*TANDEM, "-v", "quad-ctrl", "ideal-delay-1s", "--zenoh", endpoint],
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                                env={**os.environ, **(env or {})})  # fmt: skip
    return proc, err_path


def _wait_connecting(proc, err_path: Path) -> None:
    _wait_until(lambda: "no Zenoh router at" in err_path.read_text(), 60,
                "the controller to wait for the router", proc)  # fmt: skip


@pytest.fixture
def reaped():
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
        p.wait()


@pytest.mark.timeout(90)
def test_a_controller_waiting_for_the_router_ends_on_sigterm(tmp_path, reaped):
    proc, err_path = _controller_alone(tmp_path)
    reaped.append(proc)
    _wait_connecting(proc, err_path)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    assert time.monotonic() - t0 < 2.0  # a connection attempt lasts 0.25 s


@pytest.mark.timeout(90)
def test_an_unreachable_router_is_one_line_and_exit_2(tmp_path, reaped):
    proc, err_path = _controller_alone(tmp_path, {"TANDEM_ZENOH_CONNECT_TIMEOUT_S": "1"})
    reaped.append(proc)
    _wait_connecting(proc, err_path)
    assert proc.wait(timeout=30) == 2
    errors = [ln for ln in err_path.read_text().splitlines() if not ln.startswith("DEBUG")]
    assert len(errors) == 1, errors
    assert errors[0].startswith("tandem quad-ctrl: error: cannot reach the Zenoh router at tcp/")
    assert errors[0].endswith(" within 1 s")


@pytest.mark.timeout(90)
def test_a_process_ends_when_its_lifeline_closes(tmp_path, reaped):
    """The portable fallback alone: the launcher (here this test, alive, so no
    PR_SET_PDEATHSIG) closes the write end of the pipe; the process ends."""
    r, w = os.pipe()
    try:
        env = {"TANDEM_LAUNCHER_PID": str(os.getpid()), "TANDEM_LIFELINE_FD": str(r)}
        err_path = tmp_path / "quad-ctrl.stderr"
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        with open(err_path, "w") as err:
            proc = subprocess.Popen([*TANDEM, "-v", "quad-ctrl", "ideal-delay-1s", "--zenoh",
                                     endpoint], stdout=subprocess.DEVNULL, stderr=err,
                                    start_new_session=True, pass_fds=(r,),
                                    env={**os.environ, **env})  # fmt: skip
        reaped.append(proc)
        os.close(r)
        r = -1
        _wait_connecting(proc, err_path)
        assert proc.poll() is None  # alive while the lifeline is open
        t0 = time.monotonic()
        os.close(w)
        w = -1
        proc.wait(timeout=10)
        assert time.monotonic() - t0 < 2.0
    finally:
        for fd in (r, w):
            if fd >= 0:
                os.close(fd)


def test_exit_status_names_the_signal():
    assert exit_status(-signal.SIGKILL) == "was killed by SIGKILL"
    assert exit_status(-signal.SIGTERM) == "was killed by SIGTERM"
    assert exit_status(3) == "exited with status 3"


def test_an_empty_log_is_said_to_be_empty(tmp_path):
    log = tmp_path / "quad-sim.log"
    log.write_text("")
    child = _Child(spec=None, proc=None, log_path=log)  # type: ignore[arg-type]
    assert child.last_lines() == f"its log {log} is empty"
    log.write_text("one\ntwo\n\n")
    assert child.last_lines() == f"last lines of {log}:\n    one\n    two"
