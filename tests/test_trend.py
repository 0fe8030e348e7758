"""tandem.analysis.trend and tandem.analysis.textfmt: the one trend rule and number format."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tandem.analysis.textfmt import fmt_list, fmt_value
from tandem.analysis.trend import STEADY_RATE_PER_S, classify_tail, classify_trend


@pytest.mark.parametrize(
    ("rate", "diverged", "trend"),
    [
        (None, False, None),
        (None, True, "diverged"),
        (1.0, True, "diverged"),
        (-1.0, True, "diverged"),
        (2 * STEADY_RATE_PER_S, False, "diverging"),
        (-2 * STEADY_RATE_PER_S, False, "converging"),
        (0.5 * STEADY_RATE_PER_S, False, "bounded"),
        (-0.5 * STEADY_RATE_PER_S, False, "bounded"),
        (STEADY_RATE_PER_S, False, "bounded"),  # the band's edges are steady
        (-STEADY_RATE_PER_S, False, "bounded"),
    ],
)
def test_classify_trend(rate, diverged, trend):
    assert classify_trend(rate, diverged=diverged) == trend


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (None, "—"),
        (True, "yes"),
        (False, "no"),
        (3, "3"),
        (1.0, "1"),
        (math.pi, "3.14159"),
        (-1234567.0, "-1.23457e+06"),
        (math.inf, "∞"),
        (complex(-1, 0), "-1"),
        (complex(-1, 2), "-1+2j"),
        (complex(-0.5, -1.25), "-0.5-1.25j"),
        ("text", "text"),
    ],
)
def test_fmt_value(value, text):
    assert fmt_value(value) == text


def test_fmt_value_reads_back_as_the_cli_reads_poles():
    z = complex(-1.5, 2.25)
    assert complex(fmt_value(z)) == z


def test_fmt_list():
    assert fmt_list([-1.0, complex(-2, 1), 3]) == "-1, -2+1j, 3"
    assert fmt_list([]) == ""


# --- classify_tail: the tail of a run, not the decay of its transient ----------------------


def _signal(amplitude, t_end=600.0, period=30.0, dt=0.05):
    t = np.arange(0.0, t_end + dt / 2, dt)
    return t, amplitude(t) * np.cos(2 * np.pi * t / period)


def test_a_decaying_oscillation_is_converging():
    t, e = _signal(lambda t: 5.0 * np.exp(-0.01 * t))
    tail = classify_tail(t, e, 30.0)
    assert tail.trend == "converging"
    assert tail.rate_per_s == pytest.approx(-0.01, rel=0.05)


def test_an_oscillation_settling_onto_a_limit_cycle_is_bounded_with_its_amplitude():
    # the envelope shrinks towards 1.6 m: its rate over the whole tail is still below
    # −STEADY_RATE_PER_S, but not over the last windows
    t, e = _signal(lambda t: 1.6 + 6.0 * np.exp(-0.02 * t))
    assert classify_tail(t, e, 30.0, t_start_s=100.0).trend == "bounded"
    tail = classify_tail(t, e, 30.0)
    assert tail.trend == "bounded"
    assert tail.amplitude_m == pytest.approx(1.6, rel=0.01)
    assert abs(tail.rate_per_s) <= STEADY_RATE_PER_S


def test_a_growing_oscillation_is_diverging_and_a_blown_up_run_diverged():
    t, e = _signal(lambda t: 0.1 * np.exp(0.004 * t))
    assert classify_tail(t, e, 30.0).trend == "diverging"
    assert classify_tail(t, e, 30.0, diverged=True).trend == "diverged"


def test_a_tail_of_fewer_than_three_windows_is_too_short_to_tell():
    t, e = _signal(lambda t: np.exp(-0.01 * t), t_end=170.0)
    assert classify_tail(t, e, 30.0) is None  # 85 s of tail: two windows
    assert classify_tail(t, e, 30.0, t_start_s=0.0) is not None


@pytest.mark.slow
@pytest.mark.parametrize(
    ("tau", "drag", "trend"),
    [(5.0, False, "converging"), (7.0, True, "bounded"), (7.2, False, "diverging")],
)
def test_runs_around_the_margin_are_classified_from_their_tail(tau, drag, trend):
    """The default design's margin is 6.64 s: an ideal run below it converges, one above
    it diverges; with drag alone at τ = 7 s the oscillation is bounded (600 s)."""
    import dataclasses

    from tandem.sitl.scenario import load_scenario, with_overrides
    from tandem.sitl.sim.engine import run_inprocess
    from tandem.sitl.sim.sweep import sweep_scenario

    base = dataclasses.replace(load_scenario("ideal-delay-6.2s"), drag_on=drag)
    sc = with_overrides(sweep_scenario(base, tau, 1), duration_s=600.0)
    rows = run_inprocess(sc).rows["/relative"]
    t, exy = rows[:, 0], rows[:, 3]
    tail = classify_tail(t, exy, max(20.0, 5.0 * tau))
    assert tail.trend == trend
    if trend == "bounded":  # the amplitude is the observed one over the last window
        last = exy[t >= t[-1] - tail.window_s]
        assert tail.amplitude_m == pytest.approx(last.max(), rel=0.2)
        assert 1.0 < tail.amplitude_m < 4.0


def test_a_noise_floor_is_bounded_even_when_its_envelope_scatters():
    """A stationary noise-driven error: the envelope's fitted rate is noise (here above
    +STEADY_RATE_PER_S), its standard error says so, and the tail is bounded."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 400.0, 0.1)
    e = np.abs(np.convolve(rng.standard_normal(t.size), np.ones(50) / 50, mode="same"))
    e[t > 330] *= 1.6  # the last windows happen to be larger
    tail = classify_tail(t, e, 31.0)
    assert tail.rate_per_s > STEADY_RATE_PER_S
    assert tail.rate_se_per_s > 0 and tail.trend == "bounded"
