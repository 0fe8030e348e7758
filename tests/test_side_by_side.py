"""Runs side by side: two `tandem run` at once with default options never see each other
(free loopback ports, a per-run Zenoh key prefix), and a taken explicit port fails up front."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.comms import keys

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

RUN = [sys.executable, "-m", "tandem.sitl.cli", "run"]


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([*RUN, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip


def _finish(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    """Its output, after it ended within timeout_s (its process group killed if not)."""
    try:
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()


def test_two_default_runs_side_by_side_agree(tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    procs = [_start("seed-delay-1s", "--duration", "5", "--out", str(o), "--quiet")
             for o in outs]  # fmt: skip
    try:
        results = [_finish(p, 240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    for p, (_, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err[-3000:]
    a, b = (read_log(o / "run.mcap").rows["/quad/state"] for o in outs)
    assert a.shape[0] > 0
    np.testing.assert_array_equal(a, b)  # same seed, no crosstalk: identical rows


def test_a_taken_explicit_port_fails_up_front(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = tmp_path / "run"
        proc = _start("seed-delay-1s", "--duration", "5", "--out", str(out), "--quiet",
                      "--zenoh", f"tcp/127.0.0.1:{port}")  # fmt: skip
        stdout, stderr = _finish(proc, 60)
    assert proc.returncode == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and str(port) in lines[0] and "taken" in lines[0], stderr
    assert stdout == ""
    assert not out.exists()  # nothing started: not even the output folder


def test_the_run_id_prefixes_every_key():
    try:
        keys.set_run_id("ab12cd34")
        assert keys.radio_tx("quad") == "tandem/ab12cd34/radio/tx/quad"
        assert keys.log("/quad/state") == "tandem/ab12cd34/log/quad/state"
        assert keys.done("*") == "tandem/ab12cd34/ctl/done/*"
        assert keys.EPOCH == "tandem/ab12cd34/ctl/epoch"
        with pytest.raises(ValueError):
            keys.set_run_id("a/b")
    finally:
        keys.set_run_id(None)
    assert keys.radio_tx("quad") == "tandem/radio/tx/quad"
    assert keys.LOG_ALL == "tandem/log/**"
