"""The shipped example controller runs in both engines, from its scenario and from the
command-line flags, and `tandem check` judges its logs on what it observes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tests.conftest import free_tcp_port, free_udp_ports

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "examples" / "predictive-delay-1s.toml"
FLAG = "examples/predictive_quad.py:PredictiveQuadController"


def _tandem(*argv: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "tandem.sitl.cli", *argv]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False,
                          cwd=ROOT)  # fmt: skip


def _check(log: Path) -> dict:
    proc = _tandem("check", str(log), "--json")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(proc.stdout)


def test_example_controller_from_its_scenario_in_process(tmp_path):
    proc = _tandem("run", str(SCENARIO), "--inprocess", "--out", str(tmp_path), "--quiet",
                   "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["landed"] and not summary["below_deck_outside_footprint"]
    meta = read_log(tmp_path / "run.mcap").scenario["controller"]
    assert meta["quad"].endswith("predictive_quad.py:PredictiveQuadController")
    assert meta["quad_params"] == {"horizon": 1.0}
    report = _check(tmp_path / "run.mcap")
    assert report["law"] == "user"


@pytest.mark.slow
def test_example_controller_from_the_flags_in_the_sitl_matches_in_process(tmp_path):
    from tests.test_cross_engine import compare_engines

    q, u = free_udp_ports(2)
    common = ["seed-delay-1s", "--duration", "55", "--quiet", "--quad-controller", FLAG]
    sitl = _tandem("run", *common, "--out", str(tmp_path / "sitl"), "--ports", f"{q},{u}",
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}")  # fmt: skip
    assert sitl.returncode == 0, sitl.stderr[-3000:]
    ref = _tandem("run", *common, "--out", str(tmp_path / "ref"), "--inprocess")
    assert ref.returncode == 0, ref.stderr
    a, b = read_log(tmp_path / "sitl" / "run.mcap"), read_log(tmp_path / "ref" / "run.mcap")
    compare_engines(a.rows, b.rows)
    assert len(b.rows["/contact"]) == 1  # it landed within the 55 s
    assert _check(tmp_path / "sitl" / "run.mcap")["law"] == "user"


def test_bad_controller_references_exit_2_with_one_line(tmp_path):
    bad = {
        "nosuch.module:X": "no module named 'nosuch'",
        "tandem.vehicles.controllers:Nope": "has no 'Nope'",
        "tandem.vehicles.controllers:UgvController": "expected 'quad'",
        "tandem.vehicles.controllers": "expected 'pkg.module:Class'",
        "examples/missing.py:X": "no such file",
        "tandem.vehicles.controller_api:QuadOutput": "vehicle is None",
    }
    for ref, message in bad.items():
        for engine in ("--inprocess", "--realtime"):
            proc = _tandem("run", "seed-delay-1s", engine, "--duration", "1",
                           "--out", str(tmp_path / "x"), "--quad-controller", ref)  # fmt: skip
            assert proc.returncode == 2, (ref, proc.stderr)
            lines = proc.stderr.strip().splitlines()
            assert len(lines) == 1 and message in lines[0], (ref, proc.stderr)
            assert not (tmp_path / "x" / "run.mcap").exists()  # before anything ran


@pytest.mark.slow
def test_example_controller_from_its_scenario_in_the_sitl_and_from_the_flags_in_process(tmp_path):
    q, u = free_udp_ports(2)
    sitl = _tandem("run", str(SCENARIO), "--duration", "5", "--quiet", "--out",
                   str(tmp_path / "sitl"), "--ports", f"{q},{u}",
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}")  # fmt: skip
    assert sitl.returncode == 0, sitl.stderr[-3000:]
    ref = _tandem("run", "seed-delay-1s", "--duration", "5", "--quiet", "--inprocess",
                  "--quad-controller", FLAG, "--out", str(tmp_path / "ref"))  # fmt: skip
    assert ref.returncode == 0, ref.stderr
    for run in ("sitl", "ref"):
        meta = read_log(tmp_path / run / "run.mcap").scenario["controller"]
        assert meta["quad"].endswith("predictive_quad.py:PredictiveQuadController")
    # the scenario is seed-delay-1s with the example controller: the same run
    from tests.test_cross_engine import compare_engines

    a = read_log(tmp_path / "sitl" / "run.mcap").rows
    b = read_log(tmp_path / "ref" / "run.mcap").rows
    compare_engines(a, b)
