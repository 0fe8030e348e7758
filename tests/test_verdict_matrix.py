"""Verdicts that hold (issue 12 item 5): `tandem check` on fault-free runs is undetermined
when the run is too short to judge and consistent otherwise, never inconsistent; the
injected faults (tests/test_check.py) are still found there.

The matrix: 5, 10, 40 and 120 s of `seed-delay-1s` (noise, gusts, drag) and of
`ideal-delay-1s` (none), in process (the lockstep SITL writes the same rows to 6e-6:
tests/test_cross_engine.py), in the lockstep SITL at 10 and 40 s, and in real time at 5,
10 and 40 s (120 s of real time is left to the hand-run script below, for CI's sake:
`python tests/test_verdict_matrix.py --realtime 120`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
TOO_SHORT_S = 10.0  # at τ = 1 s the dominant mode's period is 21.4 s: 10 s is half of it


def _verdict(tmp: Path, scenario: str, duration: float, *engine: str) -> dict:
    out = tmp / f"{scenario}-{duration:g}{'-'.join(('', *engine))}"
    run = subprocess.run([*TANDEM, "run", scenario, "--duration", f"{duration:g}", "--out",
                          str(out), "--quiet", *engine], capture_output=True, text=True,
                         timeout=600, check=False)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    check = subprocess.run([*TANDEM, "check", str(out / "run.mcap"), "--json"],
                           capture_output=True, text=True, timeout=300, check=False)  # fmt: skip
    assert check.returncode in (0, 1), check.stderr[-2000:]
    return json.loads(check.stdout)


def _expect(result: dict, duration: float) -> None:
    why = (result["verdict"], result["reasons"], result["notes"])
    expected = "undetermined" if duration <= TOO_SHORT_S else "consistent"
    assert result["verdict"] == expected, why
    if expected == "undetermined":
        assert result["reason_codes"] and set(result["reason_codes"]) <= {"too_short", "fit"}


@pytest.mark.parametrize("duration", [5.0, 10.0, 40.0, 120.0])
@pytest.mark.parametrize("scenario", ["seed-delay-1s", "ideal-delay-1s"])
def test_inprocess_runs(tmp_path, scenario, duration):
    _expect(_verdict(tmp_path, scenario, duration, "--inprocess"), duration)


@pytest.mark.slow
@pytest.mark.parametrize("duration", [10.0, 40.0])
def test_lockstep_sitl_runs(tmp_path, duration):
    _expect(_verdict(tmp_path, "seed-delay-1s", duration), duration)


@pytest.mark.slow
@pytest.mark.parametrize("duration", [5.0, 10.0, 40.0])
def test_real_time_runs(tmp_path, duration):
    """Real time on this shared machine: a few control steps may use a sample a
    millisecond late; the transport notes them and stays consistent below 1 % of the
    steps and 10 % of τ."""
    result = _verdict(tmp_path, "seed-delay-1s", duration, "--realtime")
    _expect(result, duration)
    late = [n for n in result["notes"] if "late" in n]
    observed = result["observed"]["delay_s"]
    if observed["q2u"]["late"] or observed["u2q"]["late"]:
        assert late, result["notes"]


if __name__ == "__main__":  # the real-time row CI leaves out
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(description="a real-time fault-free run, checked")
    ap.add_argument("--realtime", type=float, default=120.0, metavar="S")
    a = ap.parse_args()
    r = _verdict(Path(tempfile.mkdtemp()), "seed-delay-1s", a.realtime, "--realtime")
    print(r["verdict"], r["reasons"], r["notes"])
    sys.exit(0 if r["verdict"] == ("undetermined" if a.realtime <= TOO_SHORT_S else
                                   "consistent") else 1)  # fmt: skip
