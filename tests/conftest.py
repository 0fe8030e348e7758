"""Shared fixtures: engine runs are cached per session (each takes seconds)."""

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
