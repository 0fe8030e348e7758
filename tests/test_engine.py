"""Acceptance of the in-process engine against the paper's section IV and the RFDE (11)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tandem.analysis.rfde_sim import simulate_rfde
from tandem.analysis.roots import rightmost_roots
from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.joint import joint_states
from tandem.vehicles.quadrotor import hover_thrust
from tests.conftest import column


def _rfde_prediction(sc, duration_s: float):
    """Relative position per axis from the linear RFDE with the engine's initial function."""
    A0, A1 = sc.design.rfde()
    qs, us = sc.quad_initial_state(), sc.ugv_initial_state()
    z1 = hover_thrust(sc.quad, qs[6], qs[8])
    xi_x, xi_y = joint_states(qs, us, z1, 0.0, sc.quad.gravity_mps2)
    out = []
    for xi0 in (xi_x, xi_y):
        t, X = simulate_rfde(A0, A1, sc.delay_s, xi0, duration_s, dt_s=1e-3, history="zero")
        out.append((t, X[:, 0]))
    return out


def test_ideal_run_follows_the_delay_equation(run_of):
    """ideal-delay-1s: the engine's e = q − UGV follows ẋ = A0x + A1x(t − τ) within 1 cm."""
    rec = run_of("ideal-delay-1s")
    sc = rec.scenario
    pred = _rfde_prediction(sc, sc.duration_s)
    t = column(rec, "/relative", "t_s")
    worst = []
    for (tp, ep), name in zip(pred, ("ex_m", "ey_m"), strict=True):
        e = column(rec, "/relative", name)
        assert len(tp) == len(t)
        np.testing.assert_allclose(tp, t, atol=1e-9)
        worst.append(np.max(np.abs(e - ep)))
    assert max(worst) < 0.01, worst
    # the comparison can fail: the same run against a wrong delay is far off
    wrong = dataclasses.replace(sc, delay_s=1.5)
    (tp, ep), _ = _rfde_prediction(wrong, sc.duration_s)
    assert np.max(np.abs(column(rec, "/relative", "ex_m") - ep)) > 0.1


def test_ideal_run_converges_and_lands_inside_the_footprint(run_of):
    rec = run_of("ideal-delay-1s")
    assert column(rec, "/relative", "exy_m")[-1] < 0.01
    assert rec.touchdown_time_s is not None and rec.touchdown_time_s < 120.0
    assert not rec.below_deck_outside_footprint
    dx, dy = rec.touchdown_offset_m
    deck = rec.scenario.deck
    assert abs(dx) < deck.width_m / 2 and abs(dy) < deck.width_m / 2
    # after touchdown the quadrotor rides on the deck at its top
    z = column(rec, "/quad/state", "z_m")
    t = column(rec, "/quad/state", "t_s")
    np.testing.assert_allclose(z[t > rec.touchdown_time_s + 0.01], deck.top_m)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_noisy_run_converges_into_a_region(run_of, seed):
    """seed-delay-1s: RMS error over 60–120 s < 1 m and < a third of its RMS over 0–60 s."""
    rec = run_of("seed-delay-1s", seed=seed)
    t = column(rec, "/relative", "t_s")
    e = column(rec, "/relative", "exy_m")
    early = np.sqrt(np.mean(e[t < 60.0] ** 2))
    late = np.sqrt(np.mean(e[t >= 60.0] ** 2))
    assert late < 1.0
    assert late < early / 3.0
    assert not rec.below_deck_outside_footprint


def test_noisy_runs_land_with_the_safe_rule(run_of):
    landed = [run_of("seed-delay-1s", seed=s).touchdown_time_s for s in range(1, 6)]
    assert sum(t is not None and t <= 120.0 for t in landed) >= 4, landed


def test_noise_seeds_change_the_run_and_repeat_exactly(run_of):
    a = run_of("seed-delay-1s", seed=1)
    b = run_inprocess(dataclasses.replace(load_scenario("seed-delay-1s"), seed=1))
    c = run_of("seed-delay-1s", seed=2)
    np.testing.assert_array_equal(a.rows["/relative"], b.rows["/relative"])
    assert not np.array_equal(a.rows["/relative"], c.rows["/relative"])


def test_timed_trigger_reproduces_figure_3(run_of):
    """The paper's run: z holds 5 m, descends at 25 s to the 1 m deck height."""
    sc = load_scenario("seed-delay-1s")
    rec = run_of("seed-delay-1s", landing=dataclasses.replace(sc.landing, trigger="timed"))
    t = column(rec, "/quad/state", "t_s")
    z = column(rec, "/quad/state", "z_m")
    assert np.all(np.abs(z[t < 25.0] - 5.0) < 0.3)
    late = t > 40.0
    assert np.all(np.abs(z[late] - 1.0) < 0.3)
    # the descent starts at 25 s, not before
    assert np.all(z[(t > 20.0) & (t < 25.0)] > 4.7)
    assert np.any(z[(t > 25.0) & (t < 30.0)] < 3.0)


@pytest.mark.slow
def test_delay_6_2s_decays_slowly_as_the_rightmost_root_says(run_of):
    rec = run_of("ideal-delay-6.2s")
    sc = rec.scenario
    assert rec.touchdown_time_s is None or rec.touchdown_time_s > 300.0
    from tandem.sitl.sim.summary import summarize

    s = summarize(rec, None)
    assert s["trend"] in ("converging", "landed"), s["trend"]
    A0, A1 = sc.design.rfde()
    predicted = rightmost_roots(A0, A1, sc.delay_s, count=1)[0].root.real
    assert -0.01 < predicted < 0
    if s["error_envelope_rate_per_s"] is not None:
        assert s["error_envelope_rate_per_s"] == pytest.approx(predicted, abs=0.002)


@pytest.mark.slow
def test_delay_above_the_margin_is_reported_as_diverging():
    sc = load_scenario("ideal-delay-6.2s")
    sc = dataclasses.replace(sc, delay_s=7.2, duration_s=600.0)
    rec = run_inprocess(sc)
    from tandem.sitl.sim.summary import summarize

    s = summarize(rec, None)
    assert s["trend"] in ("diverging", "diverged"), s
    assert not s["landed"]


def test_control_at_250_hz_with_physics_at_1_khz_stays_close(run_of):
    fast = run_of("ideal-delay-1s")
    sc = load_scenario("ideal-delay-1s")
    slow = run_of("ideal-delay-1s", control_rate_hz=250)
    assert slow.scenario.physics_per_control == 4
    assert slow.scenario.delay_steps == 250
    a = column(fast, "/relative", "exy_m")
    b = column(slow, "/relative", "exy_m")
    assert len(a) == len(b) == sc.n_steps + 1
    assert np.max(np.abs(a - b)) < 0.05
    assert len(slow.rows["/quad/command"]) == sc.n_steps // 4
