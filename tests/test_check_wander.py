"""tandem check on noisy runs: the predicted stationary wander against the observed RMS."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import multiprocessing

import numpy as np
import pytest

from tandem.analysis.check import (
    CHECK_TOPICS,
    WANDER_MIN_PERIODS,
    WANDER_REL_TOL,
    WANDER_SETTLE_MIN_S,
    Finding,
    WanderCheck,
    check_run,
    settle_time_s,
    wander_model_of,
)
from tandem.analysis.verdict import wander_findings
from tandem.analysis.wander import WanderModel, joint_wander
from tandem.sitl.scenario import load_scenario, with_overrides
from tandem.vehicles.design import from_gains, lqr_design
from tandem.vehicles.wind import DrydenParams
from tests.test_check import run_log

# tandem design --delay 1 (balanced, section IV's wander model): K of 2–3 s of optimization,
# written out so the test does not optimize; its predicted wander is checked below
DESIGNED_1S = (
    (-0.0221709685, -0.0286002097, -0.0115823881, -0.00269795013),
    (5.37131587, 21.3568016, 14.3280555, 8.61520853),
)
HOVER_S = {"default": 200.0, "designed": 160.0}


def _hover(sc, duration_s):
    sc = with_overrides(sc, duration_s=duration_s)
    return dataclasses.replace(
        sc, landing=dataclasses.replace(sc.landing, trigger="timed", descent_time_s=1e9)
    )


def _case(name: str):
    """Worker: seed-delay-1s with a design, landing disabled (hover) or the safe rule."""
    from tandem.sitl.sim.engine import run_inprocess

    base = load_scenario("seed-delay-1s")
    if name == "safe":
        sc = base
    else:
        design = lqr_design() if name == "default" else from_gains(DESIGNED_1S)
        sc = _hover(dataclasses.replace(base, design=design), HOVER_S[name])
    rec = run_inprocess(sc, keep=CHECK_TOPICS)
    return name, rec


@functools.cache
def runs() -> dict:
    """name → RunRecord, on both cores (fork), once per session."""
    with multiprocessing.get_context("fork").Pool(2) as pool:
        return dict(pool.map(_case, ("default", "designed", "safe"), chunksize=1))


@pytest.mark.parametrize("name", ["seed-delay-1s", "seed-delay-6.2s"])
def test_the_model_is_rebuilt_from_the_log_metadata(name):
    sc = load_scenario(name)
    variants = [
        sc,
        dataclasses.replace(sc, noise_on=False),
        dataclasses.replace(sc, drag_on=False),
        dataclasses.replace(sc, wind=DrydenParams(w20_mps=5.0, mean_wind_mps=(1.0, 0.5, 0.0))),
        dataclasses.replace(sc, control_rate_hz=500, physics_rate_hz=1000),
    ]
    for v in variants:
        meta = json.loads(json.dumps(v.to_dict()))  # as the log carries it
        assert wander_model_of(meta) == WanderModel.from_scenario(v)


def test_settle_time():
    assert settle_time_s(5.83, 0.2986, -0.1364) == pytest.approx(
        math.log(100 * 5.83 / 0.2986) / 0.1364
    )
    assert settle_time_s(0.1, 0.3, -1.0) == WANDER_SETTLE_MIN_S  # already settled
    assert settle_time_s(5.0, 0.3, 0.01) == math.inf  # no decay: never settled


@pytest.mark.parametrize("name", ["default", "designed"])
def test_hover_run_wander_is_judged_and_consistent(name):
    rec = runs()[name]
    r = check_run(run_log(rec))
    assert r.verdict == "consistent", [x.message for x in r.reasons]
    w = r.wander
    assert w.judged and w.periods >= WANDER_MIN_PERIODS
    K = rec.scenario.design.gain
    pred = joint_wander(K, 1.0, WanderModel.from_scenario(rec.scenario)).rms_m
    assert r.predicted_wander_m == pytest.approx(pred, rel=1e-9)
    assert r.predicted_wander_m == pytest.approx(0.2986 if name == "default" else 0.0434,
                                                 abs=1e-3)  # fmt: skip
    # the settled window: from the decay of the initial error to 1 % of the RMS, to the end
    e0 = rec.rows["/relative"][0, 3]
    a, b = w.window_s
    assert a == pytest.approx(settle_time_s(e0, pred, r.predicted.rightmost_root.real))
    assert b == pytest.approx(rec.end_time_s)
    rel = rec.rows["/relative"]
    inside = rel[(rel[:, 0] >= a) & (rel[:, 0] <= b)]
    assert r.observed_wander_m == pytest.approx(
        math.sqrt(np.mean(inside[:, 1] ** 2 + inside[:, 2] ** 2)), rel=1e-12
    )
    assert abs(w.difference) <= WANDER_REL_TOL  # within the 25 % on this seed
    assert w.tolerance == pytest.approx(WANDER_REL_TOL + 2 * w.standard_error)
    assert any(n.startswith("stationary wander: observed RMS") for n in r.notes)
    d = r.to_dict()
    assert d["predicted_wander_m"] == pytest.approx(pred)
    assert d["observed_wander_m"] == pytest.approx(r.observed_wander_m)
    assert d["wander"]["judged"] is True and d["wander"]["window_s"] == [a, b]
    json.dumps(d)


def test_twice_the_wander_is_inconsistent():
    rec = runs()["default"]
    rows = dict(rec.rows)
    rel = rows["/relative"].copy()
    rel[:, 1:4] *= 2.0  # ex, ey, exy
    rows["/relative"] = rel
    r = check_run(run_log(rec, rows=rows))
    assert r.verdict == "inconsistent"
    assert [x.finding for x in r.reasons] == [Finding.WANDER]
    assert "difference +1" in r.reasons[0].message  # about +110 %
    # (twice |e1(0)| also starts the window ln 2 / |α| ≈ 5 s later)
    assert r.observed_wander_m == pytest.approx(
        2 * check_run(run_log(rec)).observed_wander_m, rel=0.05
    )


def test_a_window_of_too_few_periods_is_a_note():
    rec = runs()["default"]
    rows = {k: v[v[:, 0] <= 100.0] for k, v in rec.rows.items()}  # settled from ~56 s: 2 periods
    r = check_run(run_log(rec, rows=rows))
    assert Finding.WANDER not in {x.finding for x in r.reasons}
    assert not r.wander.judged and r.observed_wander_m is None
    assert r.predicted_wander_m == pytest.approx(0.2986, abs=1e-3)
    note = next(n for n in r.notes if n.startswith("wander not judged"))
    assert f"fewer than {WANDER_MIN_PERIODS:g}" in note


def test_a_safe_landing_descends_before_the_window():
    rec = runs()["safe"]
    assert rec.touchdown_time_s is not None
    r = check_run(run_log(rec))
    assert not r.wander.judged and r.wander.window_s is None
    note = next(n for n in r.notes if n.startswith("wander not judged"))
    assert "1 s before the first descent" in note
    assert r.to_dict()["observed_wander_m"] is None


def test_ideal_runs_and_old_metadata_have_no_wander(run_of):
    r = check_run(run_log(run_of("ideal-delay-1s")))
    assert r.wander is None and r.to_dict()["predicted_wander_m"] is None
    assert not any("wander" in n for n in r.notes)
    rec = runs()["default"]
    meta = rec.scenario.to_dict()
    meta["noise"] = {"position_m": 0.1, "colour": "pink"}  # unknown field: not this build's
    r = check_run(run_log(rec, scenario=meta))
    assert r.wander is None
    assert any(n.startswith("wander not predicted: scenario metadata: 'noise'") for n in r.notes)


def test_wander_findings_rule():
    base = {"predicted_m": 1.0, "abs_error_m": 0.0, "period_s": 10.0, "window_s": (50.0, 150.0),
            "periods": 10.0, "standard_error": 0.05, "tolerance": 0.35, "judged": True}  # fmt: skip
    inside = wander_findings(WanderCheck(observed_m=1.34, **base))
    assert not inside.reasons and "difference +34.0%" in inside.notes[0]
    outside = wander_findings(WanderCheck(observed_m=0.64, **base))
    assert outside.reasons[0].finding is Finding.WANDER and outside.reasons[0].fails
    assert wander_findings(None).notes == ()
