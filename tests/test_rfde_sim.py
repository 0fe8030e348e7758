"""RFDE simulation: method-of-steps closed forms, 4th order, stability at the margin."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import scipy.linalg

from tandem.analysis import rfde_sim
from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import delay_margin
from tandem.analysis.rfde_sim import simulate_rfde
from tandem.analysis.roots import rightmost_roots
from tandem.vehicles.design import lqr_design, place_design

TAU_BAR = 2.0 * math.pi / (3.0 * math.sqrt(3.0))


def steps_solution(a: float, b: float, tau: float, x0: float, t: np.ndarray) -> np.ndarray:
    """x' = a x + b x(t − τ), x = 0 on [−τ, 0), x(0) = x0 (method of steps):
    x(t) = x0 Σ_{k=0}^{⌊t/τ⌋} b^k (t − kτ)^k / k! e^{a(t − kτ)}."""
    out = np.zeros_like(t)
    for i, ti in enumerate(t):
        total = 0.0
        for k in range(math.floor(ti / tau + 1e-12) + 1):
            u = ti - k * tau
            if u <= 0.0:
                total += 1.0 if k == 0 else 0.0
                continue
            # b^k u^k / k! e^{au} in logs (no overflow for k ~ 120)
            term = math.exp(k * math.log(abs(b) * u) - math.lgamma(k + 1) + a * u)
            total += term if (b > 0 or k % 2 == 0) else -term
        out[i] = x0 * total
    return out


def test_zero_history_closed_form_120s():
    a, b, tau = -1.0, 0.5, 1.0
    t, X = simulate_rfde([[a]], [[b]], tau, [1.0], 120.0, dt_s=1e-3)
    idx = np.arange(0, len(t), 250)
    assert t[-1] == pytest.approx(120.0)
    assert np.max(np.abs(X[idx, 0] - steps_solution(a, b, tau, 1.0, t[idx]))) < 1e-11


def test_zero_history_oscillatory_closed_form():
    a, b, tau = -1.0, -2.0, 0.5
    t, X = simulate_rfde([[a]], [[b]], tau, [2.0], 10.0, dt_s=1e-3)
    idx = np.arange(0, len(t), 50)
    assert np.max(np.abs(X[idx, 0] - steps_solution(a, b, tau, 2.0, t[idx]))) < 1e-10


def test_kink_at_tau_is_resolved():
    # With the zero history x' jumps by b·x0 at t = τ; the solution itself stays exact there.
    a, b, tau = -0.2, -3.0, 0.7
    t, X = simulate_rfde([[a]], [[b]], tau, [1.0], 2.1, dt_s=1e-2)
    assert np.max(np.abs(X[:, 0] - steps_solution(a, b, tau, 1.0, t))) < 1e-8


def test_fourth_order_convergence():
    a, b, tau = -1.0, -2.0, 0.5
    errs = []
    for dt in (1e-2, 5e-3):
        t, X = simulate_rfde([[a]], [[b]], tau, [1.0], 5.0, dt_s=dt)
        idx = np.arange(0, len(t), round(0.1 / dt))
        errs.append(np.max(np.abs(X[idx, 0] - steps_solution(a, b, tau, 1.0, t[idx]))))
    assert 12.0 < errs[0] / errs[1] < 20.0  # 2⁴ = 16


def test_constant_history_first_interval():
    # On [0, τ], x' = a x + b x0:  x = x0 e^{at} + (b x0 / a)(e^{at} − 1).
    a, b, tau, x0 = -0.5, 0.8, 2.0, 1.5
    t, X = simulate_rfde([[a]], [[b]], tau, [x0], tau, dt_s=1e-3, history="constant")
    exact = x0 * np.exp(a * t) + b * x0 / a * (np.exp(a * t) - 1.0)
    assert np.max(np.abs(X[:, 0] - exact)) < 1e-13


def test_diagonal_4_state_closed_form_120s():
    a = [-1.0, -0.5, -2.0, -0.3]
    b = [0.5, 0.2, 1.0, 0.25]
    x0 = np.array([1.0, -2.0, 0.5, 3.0])
    T = np.array([[1.0, 0.5, 0.0, 0.0], [0.0, 1.0, 0.3, 0.0], [0.2, 0.0, 1.0, 0.0], [0, 0, 0.4, 1]])
    Ti = np.linalg.inv(T)
    A0, A1 = T @ np.diag(a) @ Ti, T @ np.diag(b) @ Ti  # coupled, but commuting
    t, X = simulate_rfde(A0, A1, 1.0, T @ x0, 120.0, dt_s=1e-3)
    idx = np.arange(0, len(t), 1000)
    exact = (
        np.column_stack([steps_solution(a[i], b[i], 1.0, x0[i], t[idx]) for i in range(4)]) @ T.T
    )
    assert np.max(np.abs(X[idx] - exact)) < 1e-9


def test_joint_design_120s_against_finer_step():
    A0, A1 = lqr_design().rfde()
    x0 = np.array([5.0, 0.0, 0.0, 0.0])
    _, X = simulate_rfde(A0, A1, 1.0, x0, 120.0, dt_s=1e-3)
    _, Xf = simulate_rfde(A0, A1, 1.0, x0, 120.0, dt_s=2.5e-4)
    assert X.shape == (120001, 4)
    assert np.max(np.abs(X - Xf[::4])) < 1e-8  # error ≪ 1e-4


def test_tau_zero_is_the_plain_ode():
    A0, A1 = place_design([-1, -2, -3, -4]).rfde()
    x0 = np.array([1.0, 0.0, 0.0, 0.0])
    _, X = simulate_rfde(A0, A1, 0.0, x0, 3.0, dt_s=1e-3)
    assert X[-1] == pytest.approx(scipy.linalg.expm(3.0 * (A0 + A1)) @ x0, abs=1e-11)


def test_short_delay_path_matches_block_path(monkeypatch):
    A0, A1 = lqr_design().rfde()
    x0 = np.array([1.0, 0.5, 0.0, -0.2])
    _, fast = simulate_rfde(A0, A1, 5e-3, x0, 10.0, dt_s=1e-3)
    monkeypatch.setattr(rfde_sim, "_SHORT_DELAY_STEPS", 0)
    _, blocks = simulate_rfde(A0, A1, 5e-3, x0, 10.0, dt_s=1e-3)
    assert np.max(np.abs(fast - blocks)) < 1e-12
    a, b, tau = -1.0, -2.0, 5e-3
    t, X = simulate_rfde([[a]], [[b]], tau, [1.0], 1.0, dt_s=1e-3)
    idx = np.arange(0, len(t), 20)
    assert np.max(np.abs(X[idx, 0] - steps_solution(a, b, tau, 1.0, t[idx]))) < 1e-11


def _growth_rate(A0, A1, tau, duration_s):
    m = round(tau / 1e-3)
    dt = tau / m  # τ a whole number of steps
    n_steps = round(duration_s / dt)
    t, X = simulate_rfde(A0, A1, tau, np.eye(A0.shape[0])[0], n_steps * dt, dt_s=dt)
    amp = np.max(np.abs(X), axis=1)
    half = len(t) // 2
    w = round(30.0 / dt)
    early = np.max(amp[half - w : half])
    late = np.max(amp[-w:])
    return math.log(late / early) / (t[-1] - t[half - 1])


@pytest.mark.parametrize(
    "case",
    ["scalar", "place1", "lqr"],
)
def test_decays_below_and_grows_above_margin(case):
    if case == "scalar":
        A0, A1, duration = np.array([[-1.0]]), np.array([[-2.0]]), 200.0
    elif case == "place1":
        (A0, A1), duration = place_design([-1, -2, -3, -4]).rfde(), 200.0
    else:
        (A0, A1), duration = lqr_design().rfde(), 1500.0
    tau_bar = delay_margin(A0, A1).delay_margin_s
    for factor, sign in ((0.95, -1.0), (1.05, 1.0)):
        tau = factor * tau_bar
        rate = _growth_rate(A0, A1, tau, duration)
        assert math.copysign(1.0, rate) == sign
        predicted = rightmost_roots(A0, A1, tau, count=1)[0].root.real
        assert rate == pytest.approx(predicted, rel=0.15)


def test_fast_enough_for_120s_at_1ms():
    A0, A1 = lqr_design().rfde()
    t0 = time.perf_counter()
    simulate_rfde(A0, A1, 1.0, np.ones(4), 120.0, dt_s=1e-3)
    assert time.perf_counter() - t0 < 10.0  # ≈ 0.2 s here; loose for shared CI machines


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tau_s": 1.0005, "dt_s": 1e-3}, "tau_s = 1.0005 s is not a whole number"),
        ({"tau_s": 1.0, "duration_s": 1.0005}, "duration_s"),
        ({"tau_s": 1.0, "dt_s": 0.0}, "dt_s must be positive"),
        ({"tau_s": -1.0}, "tau_s must be non-negative"),
        ({"tau_s": 1.0, "history": "linear"}, "history"),
        ({"tau_s": 1.0, "x0": [1.0, 2.0]}, "x0 must have shape"),
        ({"tau_s": 1.0, "x0": [math.nan]}, "x0 contains NaN"),
        ({"tau_s": math.inf}, "tau_s must be a finite number"),
    ],
)
def test_bad_input(kwargs, match):
    args = {"x0": [1.0], "duration_s": 1.0} | kwargs
    tau = args.pop("tau_s")
    x0 = args.pop("x0")
    duration = args.pop("duration_s")
    with pytest.raises(AnalysisError, match=match):
        simulate_rfde([[-1.0]], [[-2.0]], tau, x0, duration, **args)
