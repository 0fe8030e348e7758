"""One control step for every engine: the lockstep SITL writes what the in-process engine
writes, topic by topic, column by column, /landing and /contact included.

The SITL's measurements cross MAVLink as float32 (ATTITUDE, LOCAL_POSITION_NED), so the
two agree to float32 rounding carried through the dynamics, not to the bit; every event
(descent, touchdown) happens at the same step.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.scenario import builtin_scenarios
from tests.conftest import free_tcp_port, free_udp_ports

# long enough for the descent and touchdown where the scenario lands early
DURATION_S = {"ideal-delay-1s": 75.0, "seed-delay-1s": 55.0}
SHORT_S = 12.0
SITL_ONLY = {"/radio/link", "/mavlink"}
# float32 measurements (relative rounding 6e-8 of values up to ~10) carried through the loop
ATOL = 2e-5


def run_log(name: str, duration_s: float, out, *extra: str):
    """`tandem run` (SITL unless extra says --inprocess) and its log, read back."""
    q, u = free_udp_ports(2)
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", name, "--duration", str(duration_s),
           "--out", str(out), "--quiet", "--ports", f"{q},{u}",
           "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", *extra]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return read_log(out / "run.mcap")


def compare_engines(sitl_rows: dict, ref_rows: dict) -> None:
    """Every topic both engines write: same rows and times, every column within ATOL."""
    for topic in TOPICS:
        if topic in SITL_ONLY:
            continue
        a, b = sitl_rows[topic], ref_rows[topic]
        assert a.shape == b.shape, f"{topic}: SITL {a.shape} vs in-process {b.shape}"
        if not a.size:
            continue
        np.testing.assert_array_equal(a[:, 0], b[:, 0], err_msg=f"{topic}: times differ")
        for i, col in enumerate(TOPICS[topic].columns[1:], start=1):
            np.testing.assert_allclose(a[:, i], b[:, i], rtol=0, atol=ATOL, equal_nan=True,
                                       err_msg=f"{topic}.{col}")  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_lockstep_sitl_writes_what_the_inprocess_engine_writes(name, tmp_path):
    duration = DURATION_S.get(name, SHORT_S)
    log = run_log(name, duration, tmp_path / "sitl")
    ref = run_log(name, duration, tmp_path / "inprocess", "--inprocess")
    compare_engines(log.rows, ref.rows)
    if name in DURATION_S:  # the landing is part of the comparison
        assert len(ref.rows["/landing"]) >= 2 and len(ref.rows["/contact"]) == 1


def test_the_report_slices_are_the_schema_columns():
    from tandem.sitl.sim import control_step as cs
    from tandem.vehicles.controller_api import QuadCommand, QuadReport, UgvCommand, UgvReport

    f = QuadReport._fields
    cmd = TOPICS["/quad/command"].fields
    assert len(cmd[:4]) == len(QuadCommand._fields) and cmd[4:] == f[cs._COMMAND_TERMS]
    assert TOPICS["/joint"].fields == f[cs._JOINT_TERMS]
    assert TOPICS["/landing"].fields == f[cs._LANDING_TERMS]
    ugv = UgvReport._fields
    assert TOPICS["/ugv/command"].fields == UgvCommand._fields + ugv[cs._UGV_COMMAND_TERMS]
    assert f[cs._FAILSAFE] == ugv[cs._UGV_FAILSAFE] == "failsafe"
