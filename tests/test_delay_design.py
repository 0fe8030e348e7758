"""Delay-aware gain design (issue 12 item 1): root derivatives, the acceptance figures at
τ = 6.2 s through `tandem design`, its --out file read by `tandem margin --gains`, bad input.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from tandem.analysis.delay_design import (
    delay_aware_design,
    root_sensitivity,
    time_scaled_gain,
)
from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import delay_margin
from tandem.analysis.roots import rightmost_roots
from tandem.vehicles.design import lqr_design
from tandem.vehicles.joint import rfde_matrices


def tandem(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _nearest(roots, s):
    return min((r.root for r in roots), key=lambda z: abs(z - s))


def test_root_derivative_matches_finite_differences():
    K = lqr_design().gain
    tau = 6.2
    s = rightmost_roots(*rfde_matrices(K), tau, count=1, nodes=16)[0].root
    ds_dK, ds_dtau = root_sensitivity(K, tau, s)
    fd = np.zeros((2, 4), dtype=complex)
    for i in range(2):
        for j in range(4):
            h = 1e-6 * max(abs(K[i, j]), 1e-2)
            Kp, Km = K.copy(), K.copy()
            Kp[i, j] += h
            Km[i, j] -= h
            sp = _nearest(rightmost_roots(*rfde_matrices(Kp), tau, count=4, nodes=16), s)
            sm = _nearest(rightmost_roots(*rfde_matrices(Km), tau, count=4, nodes=16), s)
            fd[i, j] = (sp - sm) / (2.0 * h)
    assert np.abs(ds_dK - fd).max() <= 1e-6 * np.abs(fd).max()
    h = 1e-6
    sp = _nearest(rightmost_roots(*rfde_matrices(K), tau + h, count=4, nodes=16), s)
    sm = _nearest(rightmost_roots(*rfde_matrices(K), tau - h, count=4, nodes=16), s)
    assert abs(ds_dtau - (sp - sm) / (2.0 * h)) <= 1e-6 * abs(ds_dtau)


def test_time_scaling_moves_roots_and_margin():
    K = lqr_design().gain
    s = 2.5
    m = delay_margin(*rfde_matrices(K)).delay_margin_s
    ms = delay_margin(*rfde_matrices(time_scaled_gain(K, s))).delay_margin_s
    assert ms == pytest.approx(m / s, rel=1e-10)
    r = rightmost_roots(*rfde_matrices(K), 6.2, count=1)[0].root
    rs = rightmost_roots(*rfde_matrices(time_scaled_gain(K, s)), 6.2 / s, count=1)[0].root
    assert rs == pytest.approx(s * r, rel=1e-9)


@pytest.fixture(scope="module")
def designed_6_2(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "K.json"
    proc = tandem("design", "--delay", "6.2", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), out


def test_design_meets_the_acceptance_figures_at_6_2_s(designed_6_2):
    report, _ = designed_6_2
    d, default = report["design"], report["default_lqr"]
    assert d["delay_margin_s"] >= 1.5 * 6.2
    assert d["rightmost_per_s"] <= -0.05
    assert default["rightmost_per_s"] == pytest.approx(-0.0035, abs=1e-4)
    assert d["wander"]["rms_m"] < default["wander"]["rms_m"]
    # the reported roots are roots, and the rightmost is right of every other one
    A0, A1 = rfde_matrices(np.array(d["K"]))
    for re, im in d["rightmost_roots"]:
        s = complex(re, im)
        M = s * np.eye(4) - A0 - A1 * np.exp(-s * 6.2)
        assert np.linalg.svd(M, compute_uv=False)[-1] <= 1e-9 * (1.0 + abs(s))
    assert d["rightmost_per_s"] == max(re for re, _ in d["rightmost_roots"])
    # and `tandem roots`'s collocation (N = 32) finds no root further right
    right = rightmost_roots(A0, A1, 6.2, count=1)[0]
    assert right.converged and right.root.real == pytest.approx(d["rightmost_per_s"], abs=1e-9)


def test_out_file_is_read_by_tandem_margin(designed_6_2):
    report, out = designed_6_2
    assert json.loads(out.read_text()) == {"K": report["design"]["K"]}
    proc = tandem("margin", "--gains", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    margin = json.loads(proc.stdout)["delay_margin_s"]
    assert margin == pytest.approx(report["design"]["delay_margin_s"], rel=1e-9)
    assert margin >= 1.5 * 6.2


def test_design_is_deterministic_and_scale_free():
    # decay alone is scale-free: the design at τ = 2 is the one at τ = 1 time-scaled
    a = delay_aware_design(1.0, objective="decay", restarts=0, iterations=8)
    b = delay_aware_design(1.0, objective="decay", restarts=0, iterations=8)
    c = delay_aware_design(2.0, objective="decay", restarts=0, iterations=8)
    assert np.array_equal(a.K, b.K)
    assert time_scaled_gain(a.K, 0.5) == pytest.approx(c.K, rel=1e-6)
    assert a.margin_s >= 1.5
    assert c.margin_s >= 3.0
    assert c.rightmost_per_s == pytest.approx(a.rightmost_per_s / 2.0, rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tau_s": 0.0}, "delay must be positive"),
        ({"tau_s": -1.0}, "delay must be positive"),
        ({"tau_s": math.inf}, "delay must be positive"),
        ({"tau_s": 1.0, "robustness": 0.9}, "robustness must be at least 1"),
        ({"tau_s": 1.0, "objective": "fast"}, "objective must be one of"),
        ({"tau_s": 1.0, "start": [[1.0, 2.0]]}, "shape (2, 4)"),
    ],
)
def test_bad_input_is_one_line(kwargs, message):
    with pytest.raises(AnalysisError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        delay_aware_design(**kwargs)
    assert "\n" not in str(e.value)


def test_no_feasible_design_names_the_best_margin():
    # a time-scaled start always meets the margin, and one BFGS line search of the first
    # phase raises the default LQR's 6.64 s to 6200 s: only a search given no steps fails
    with pytest.raises(AnalysisError, match=r"no feasible design: the best delay margin reached"
                       r" is [0-9.]+ s, below 1000 × 6.2 s") as e:  # fmt: skip
        delay_aware_design(6.2, robustness=1000.0, rescale=False, restarts=0, iterations=0)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--delay", "0"), "--delay must be positive"),
        (("--delay", "-2"), "--delay must be positive"),
        (("--delay", "6.2", "--robustness", "0.5"), "--robustness must be at least 1"),
        (
            ("--delay", "6.2", "--robustness", "1.5", "--keep-scale", "--iterations", "0"),
            "no feasible design: the best delay margin reached is",
        ),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(args, message):
    proc = tandem("design", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert proc.stdout == ""
