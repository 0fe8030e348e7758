"""tandem.analysis.check: verdicts on ideal runs around the delay margin, forged and broken logs."""

from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing

import numpy as np
import pytest

from tandem.analysis.check import (
    RATE_REL_TOL,
    Finding,
    check_run,
    fit_decay,
    predict,
    rate_tolerance,
)
from tandem.analysis.logformat.reader import RunLog, read_log
from tandem.sitl.scenario import load_scenario, with_overrides
from tests.conftest import cached_run
from tests.test_logread import forged_rows, ideal_log, truncated_log

MARGIN_S = 6.6445  # the default design's delay margin (6.64453 s, tandem margin)
FACTORS = (0.5, 0.9, 1.1, 1.2)
DURATION_S = 200.0  # landing disabled: the fit window is the second half, 100–200 s


def run_log(rec, scenario=None, design=None, rows=None) -> RunLog:
    """A RunLog straight from an engine run (what reading its MCAP would give)."""
    sc = rec.scenario
    return RunLog(
        path="<memory>",
        scenario=scenario if scenario is not None else sc.to_dict(),
        design=design if design is not None else sc.design.to_dict(),
        engine={"engine": rec.engine},
        rows=rows if rows is not None else rec.rows,
        topics={},
        truncated=False,
        last_time_s=rec.end_time_s,
        max_time_s=rec.end_time_s,
    )


def _no_landing_case(factor: float):
    """Worker: the ideal scenario at factor × margin, landing disabled, checked."""
    from tandem.sitl.sim.engine import run_inprocess

    tau = round(factor * MARGIN_S, 3)  # whole ms: whole control steps
    sc = with_overrides(load_scenario("ideal-delay-1s"), delay_s=tau, duration_s=DURATION_S)
    sc = dataclasses.replace(
        sc, landing=dataclasses.replace(sc.landing, trigger="timed", descent_time_s=1e9)
    )
    return factor, check_run(run_log(run_inprocess(sc)))


@functools.cache
def margin_cases() -> dict:
    """factor → CheckResult, the four runs on both cores (fork), once per session."""
    with multiprocessing.get_context("fork").Pool(2) as pool:
        return dict(pool.map(_no_landing_case, FACTORS, chunksize=1))


@pytest.mark.parametrize("factor", FACTORS)
def test_ideal_runs_around_the_margin_are_consistent(factor):
    r = margin_cases()[factor]
    assert r.verdict == "consistent", [x.message for x in r.reasons]
    assert r.predicted.delay_margin_s == pytest.approx(MARGIN_S, abs=1e-4)
    # the stability call flips at the margin, and observation agrees
    assert r.predicted.stable is (factor < 1.0)
    assert r.observed.stable is (factor < 1.0)
    sigma = r.predicted.rightmost_root.real
    fit = r.observed.fit
    assert abs(fit.decay_rate_per_s - sigma) <= RATE_REL_TOL * abs(sigma)
    assert fit.frequency_rad_s == pytest.approx(r.predicted.rightmost_root.imag, rel=0.01)
    assert fit.r_squared > 0.999
    assert r.rfde is not None and r.rfde.judged
    assert r.rfde.max_deviation_m < r.rfde.tolerance_m
    assert not r.observed.landed


def test_ideal_landing_run_is_consistent(run_of):
    rec = run_of("ideal-delay-1s")
    r = check_run(run_log(rec))
    assert r.verdict == "consistent", [x.message for x in r.reasons]
    assert r.observed.landed
    assert r.observed.touchdown_time_s == pytest.approx(rec.touchdown_time_s)
    assert r.observed.fit.t_end_s <= rec.touchdown_time_s
    assert r.rfde.max_deviation_m < 0.01
    assert r.radio.dropped == 0 and r.radio.q2u.count == r.radio.expected_steps


def test_forged_delay_is_inconsistent_and_names_the_delay(run_of):
    rec = run_of("ideal-delay-1s")
    r = check_run(run_log(rec, rows=forged_rows(rec.rows, 2.0)))
    assert r.verdict == "inconsistent"
    assert {x.finding for x in r.reasons} == {Finding.DELAY}
    assert any("delay" in x.message and "τ = 1 s" in x.message for x in r.reasons)
    assert r.radio.q2u.mean_s == pytest.approx(2.0)
    assert r.radio.q2u.late == r.radio.q2u.count


def test_dropped_samples_are_inconsistent(run_of):
    rec = run_of("ideal-delay-1s")
    rows = dict(rec.rows)
    radio = rows["/radio"]
    rows["/radio"] = np.delete(radio, np.arange(5000, 5010), axis=0)
    r = check_run(run_log(rec, rows=rows))
    assert r.verdict == "inconsistent"
    assert [x.finding for x in r.reasons] == [Finding.DROPPED]
    assert r.radio.dropped == 10


def test_wrong_design_in_metadata_is_inconsistent(run_of):
    """A log whose design claims poles {−1..−4} (margin 0.52 s < τ = 1 s): unstable predicted."""
    from tandem.vehicles.design import place_design

    rec = run_of("ideal-delay-1s")
    r = check_run(run_log(rec, design=place_design([-1, -2, -3, -4]).to_dict()))
    assert r.verdict == "inconsistent"
    found = {x.finding for x in r.reasons}
    assert Finding.STABILITY in found
    assert Finding.RFDE in found


def test_noisy_run_is_judged_on_stability_only(run_of):
    rec = run_of("seed-delay-1s", seed=1)
    r = check_run(run_log(rec))
    assert r.verdict == "consistent", [x.message for x in r.reasons]
    assert r.observed.stable is True
    assert r.rfde is None  # noise and wind on: no RFDE comparison
    assert any("not compared" in n for n in r.notes)


def test_truncated_log_is_checked_up_to_the_break():
    log = read_log(truncated_log())
    r = check_run(log)
    assert r.truncated and r.last_time_s == log.last_time_s
    assert r.verdict in ("consistent", "undetermined")
    assert r.observed.free_end_s <= log.last_time_s + 1e-9
    assert any("truncated" in n for n in r.notes)


def test_to_dict_has_the_documented_keys():
    r = check_run(read_log(ideal_log()))
    d = r.to_dict()
    for key in ("verdict", "reasons", "predicted", "observed", "truncated", "last_time_s"):
        assert key in d
    assert set(d["predicted"]) >= {"delay_margin_s", "rightmost_root", "stable"}
    assert len(d["predicted"]["rightmost_root"]) == 2
    assert set(d["observed"]) >= {
        "delay_s",
        "decay_rate_per_s",
        "frequency_rad_s",
        "final_xy_error_m",
        "stable",
        "landed",
        "touchdown_time_s",
    }
    assert set(d["observed"]["delay_s"]) >= {"mean", "p99", "max"}


# ---------------------------------------------------------------- the parts alone


@pytest.mark.parametrize(("sigma", "omega", "noise"), [(-0.05, 0.3, 0.0), (0.01, 0.15, 0.01)])
def test_fit_recovers_a_damped_sinusoid(sigma, omega, noise):
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 150.0, 0.01)
    ex = 2.0 * np.exp(sigma * t) * np.cos(omega * t + 0.4) + 0.1
    ey = 1.0 * np.exp(sigma * t) * np.cos(omega * t - 1.0) - 0.2
    E = np.stack([ex, ey], axis=1) + noise * rng.standard_normal((t.size, 2))
    fit = fit_decay(t, E, 20.0, 150.0)
    assert fit.decay_rate_per_s == pytest.approx(sigma, abs=1e-3)
    assert fit.frequency_rad_s == pytest.approx(omega, rel=1e-3)
    assert fit.offset_m == pytest.approx((0.1, -0.2), abs=0.02)


def test_predict_matches_the_margin_and_roots():
    K = cached_run("ideal-delay-1s").scenario.design.gain
    below, above = predict(K, 6.6), predict(K, 6.7)
    assert below.stable and not above.stable
    assert below.rightmost_root.real < 0 < above.rightmost_root.real
    assert below.rightmost_root.imag > 0
    assert math.isclose(below.delay_margin_s, above.delay_margin_s)


def test_rate_tolerance():
    assert rate_tolerance(-0.1) == pytest.approx(0.01)
    assert rate_tolerance(0.0001) == pytest.approx(0.002)
