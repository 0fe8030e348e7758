"""`tandem run` for the SITL: start the process table on loopback, supervise, stop.

Each process runs in its own process group with its stdout read by a thread
(READY and PROGRESS lines) and its stderr kept in DIR/logs/NAME.log. All are
started at once; each waits for what it depends on by itself. A progress callback
gets the quad-sim's sim time. At the end, or on Ctrl-C, every process is
stopped (SIGINT, then SIGKILL after a grace period) and reaped; a process that
died is named with its exit status and the last lines of its log.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tandem.sitl.deploy.process_table import ProcessSpec, process_table
from tandem.sitl.procs.options import SitlOptions

__all__ = ["LaunchError", "launch"]

READY_TIMEOUT_S = 60.0
GRACE_S = 5.0


class LaunchError(RuntimeError):
    """A SITL process failed; the message names it, its status and its last lines."""


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    log_path: Path
    ready: threading.Event = field(default_factory=threading.Event)
    sim_time_s: float = 0.0

    def read_stdout(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("READY"):
                self.ready.set()
            elif line.startswith("PROGRESS"):
                with contextlib.suppress(IndexError, ValueError):
                    self.sim_time_s = float(line.split()[1])

    def last_lines(self, n: int = 8) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in lines[-n:])


def _start(spec: ProcessSpec, log_dir: Path) -> _Child:
    log_path = log_dir / f"{spec.name}.log"
    err = open(log_path, "w")  # noqa: SIM115 (the child owns it; closed at reap)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        spec.command(), stdout=subprocess.PIPE, stderr=err, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    err.close()
    _pin(spec.name, proc.pid)
    child = _Child(spec, proc, log_path)
    threading.Thread(target=child.read_stdout, daemon=True).start()
    return child


def _pin(name: str, pid: int) -> None:
    """Keep each sim with its controller on one CPU (the quadrotor pair on the first,
    the UGV pair on the second), radio and recorder free.

    A lockstep pair takes turns, so sharing a CPU costs it nothing, while waking a
    peer on another CPU costs an inter-processor interrupt: on this 2-core VM that
    made each UDP send cost ~90 µs instead of a few.
    """
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        return
    pair = {"quad-sim": 0, "quad-ctrl": 0, "ugv-sim": 1, "ugv-ctrl": 1}.get(name)
    if pair is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(pid, {cpus[pair]})


def _died(child: _Child) -> LaunchError:
    return LaunchError(
        f"{child.spec.name} exited with status {child.proc.returncode}; last lines of "
        f"{child.log_path}:\n{child.last_lines()}"
    )


def _stop_all(children: list[_Child]) -> None:
    for c in children:
        if c.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.proc.pid, signal.SIGINT)
    deadline = time.monotonic() + GRACE_S
    for c in children:
        left = max(0.0, deadline - time.monotonic())
        try:
            c.proc.wait(timeout=left)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.proc.pid, signal.SIGKILL)
            c.proc.wait()


def launch(opts: SitlOptions, out_dir: Path, force: bool = False, progress=None) -> float:
    """Run the SITL; return the wall time (s). Raises LaunchError if a process fails.

    progress: called as progress(sim_time_s) while the run goes (e.g. a status line).
    """
    out_dir = Path(out_dir)
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    table = process_table(opts, out_dir, embedded_router=True, force=force)
    children: dict[str, _Child] = {}
    t0 = time.perf_counter()
    try:
        # All at once: each process waits for what it needs itself (the Zenoh client
        # retries until the router listens, the readiness queries, the controllers'
        # re-sent HEARTBEAT), so imports overlap and start-up takes one process's time.
        for spec in table:
            children[spec.name] = _start(spec, log_dir)
        for c in children.values():
            _wait_ready(c, children)
        marks = {"ready": time.perf_counter() - t0}
        vehicle = [children[n] for n in ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")]
        while True:
            for c in children.values():
                code = c.proc.poll()
                if code not in (None, 0):
                    raise _died(c)
            if "vehicles_done" not in marks and all(c.proc.poll() is not None for c in vehicle):
                marks["vehicles_done"] = time.perf_counter() - t0
            if all(c.proc.poll() is not None for c in [*vehicle, children["recorder"]]):
                marks["recorder_done"] = time.perf_counter() - t0
                break
            if progress is not None:
                progress(children["quad-sim"].sim_time_s)
            time.sleep(0.05)
        radio = children["radio"]
        with contextlib.suppress(subprocess.TimeoutExpired):
            radio.proc.wait(timeout=GRACE_S)
        marks["radio_done"] = time.perf_counter() - t0
        if os.environ.get("TANDEM_LAUNCH_TIMES"):
            print(f"launch times (s): {marks}", file=sys.stderr)
        return time.perf_counter() - t0
    except KeyboardInterrupt:
        raise
    finally:
        _stop_all(list(children.values()))


def _wait_ready(child: _Child, children: dict[str, _Child]) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not child.ready.wait(0.05):
        for c in children.values():
            if c.proc.poll() is not None and not (c.ready.is_set() and c.proc.returncode == 0):
                raise _died(c)
        if time.monotonic() > deadline:
            raise LaunchError(f"{child.spec.name} not ready after {READY_TIMEOUT_S:g} s; last "
                              f"lines of {child.log_path}:\n{child.last_lines()}")  # fmt: skip
