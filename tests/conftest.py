"""Shared fixtures: engine runs are cached per session (each takes seconds); helpers for
tests that start real processes (free loopback ports, process groups, the processes and
UDP ports of one run found through /proc, never by name machine-wide, so that tests run
side by side under `pytest -n 2`).

Scheduling (`pytest -n 2` on two cores): a test whose body runs the SITL in real time
(its source says "realtime") is marked `realtime`; these run one after the other on one
worker (xdist group "realtime", `--dist loadgroup` in pyproject's addopts) at the normal
CPU priority, and every other test runs at niceness 10 (inherited by the processes it
starts), so neither a second real-time run nor a lockstep run or a browser on the other
worker, which take every cycle they get, can starve a real-time run into late samples
(seen in clean-clone CI runs: 1,567–1,893 late steps, up to 0.43 s late, in a 40 s
real-time run). Niceness needs root to go back from 10 to 0 (CI is root); otherwise
priorities are left alone.

Niceness only ranks processes of one scheduling autogroup (with the kernel's autogroups
on, as in Debian, every session is its own group, and the launcher starts each process of
a run in a session of its own), so it is not what keeps a real-time run on time: the run's
processes claim SCHED_FIFO themselves where permitted (`tandem.sitl.procs.priority`; as
root, as in CI), as a user's runs do. The test session changes no kernel setting (the
report header says whether real-time runs get SCHED_FIFO here)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.engine import run_inprocess

_NICE_OTHERS = 10


def pytest_report_header(config):
    from tandem.sitl.procs.priority import fifo_refusal, rt_priority

    why = fifo_refusal(rt_priority())
    return "scheduling: " + (why or "real-time runs get SCHED_FIFO")


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the xdist_group marks
def pytest_collection_modifyitems(config, items):
    import inspect

    for item in items:
        fn = getattr(item, "function", None)
        try:
            src = inspect.getsource(fn) if fn is not None else ""
        except (OSError, TypeError):
            src = ""
        if "realtime" in src:
            item.add_marker(pytest.mark.realtime)
            item.add_marker(pytest.mark.xdist_group("realtime"))


def _set_niceness(value: int) -> None:
    with contextlib.suppress(OSError):  # without privilege going down is refused: leave it
        os.setpriority(os.PRIO_PROCESS, 0, value)


def pytest_runtest_setup(item):
    if os.geteuid() != 0:
        return
    _set_niceness(0 if item.get_closest_marker("realtime") else _NICE_OTHERS)


@functools.cache
def cached_run(name: str, **changes):
    """The in-process run of a built-in scenario with dataclass field changes."""
    sc = load_scenario(name)
    if changes:
        sc = dataclasses.replace(sc, **changes)
    return run_inprocess(sc)


@pytest.fixture(scope="session")
def run_of():
    """Callable fixture: run_of(name, **changes) -> RunRecord (cached)."""
    return cached_run


def column(rec, topic: str, name: str) -> np.ndarray:
    """One column of a run's topic."""
    from tandem.analysis.logformat.schema import TOPICS

    return rec.rows[topic][:, TOPICS[topic].columns.index(name)]


def free_udp_ports(n: int) -> list[int]:
    """n UDP ports free on loopback right now (bound, read, released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def free_tcp_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def popen_group(cmd: list[str], log_path: Path, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    """Start cmd in its own process group, stderr to log_path (reap it with `reap`)."""
    with open(log_path, "w") as err:
        return subprocess.Popen(cmd, stdout=stdout, stderr=err, text=True,
                                start_new_session=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip


def reap(procs: dict[str, subprocess.Popen], grace_s: float = 5.0) -> None:
    """SIGINT every group still running, then SIGKILL what outlives grace_s; wait for all."""
    for p in procs.values():
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def run_processes(root: int) -> dict[int, tuple[int, list[str]]]:
    """Every live process descending from pid root (e.g. a `tandem run` launcher):
    pid -> (start time in clock ticks, command line). Zombies are left out."""
    parent, info = {}, {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid ...
        if fields[0] == "Z":
            continue
        parent[int(pid)] = int(fields[1])
        info[int(pid)] = (int(fields[19]), cmd.split("\0")[:-1])
    out = {}
    for pid, item in info.items():
        p = pid
        for _ in range(20):
            p = parent.get(p, 0)
            if p == root:
                out[pid] = item
                break
            if p <= 1:
                break
    return out


def process_alive(pid: int, start_ticks: int) -> bool:
    """True while the process pid started at start_ticks (not a reused pid) is alive and
    not a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z" and int(fields[19]) == start_ticks


def udp_ports(pids) -> dict[int, int]:
    """The loopback/any UDP sockets the processes pids hold: local port -> the kernel's
    drop count of that socket (/proc/net/udp)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(int(link[8:-1]))
        except OSError:
            continue
    ports = {}
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if int(f[9]) in inodes:
            ports[int(f[1].split(":")[1], 16)] = int(f[12])
    return ports
