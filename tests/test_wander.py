"""Predicted stationary wander (issue 12 item 2): the quadrature against a closed form and
against a time-domain simulation of the linear delay loop with white noise; monotone checks.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tandem.analysis.errors import AnalysisError
from tandem.analysis.wander import (
    WanderModel,
    drag_linearization,
    joint_wander,
    joint_wander_gradient,
    stationary_variance,
)
from tandem.vehicles.design import lqr_design
from tandem.vehicles.joint import JOINT_A, JOINT_B, split_gain
from tandem.vehicles.sensors import NoiseParams
from tandem.vehicles.wind import DrydenParams, dryden_coefficients


@pytest.mark.parametrize(("a", "tau"), [(1.0, 0.5), (1.0, 1.2), (0.3, 2.0)])
def test_scalar_delay_equation_has_the_closed_form_variance(a, tau):
    # dX = −a X(t − τ) dt + dW: var = (1 + sin aτ) / (2a cos aτ) (Küchler and Mensch 1992)
    exact = (1.0 + math.sin(a * tau)) / (2.0 * a * math.cos(a * tau))
    q = stationary_variance(
        np.zeros((1, 1)), -a * np.ones((1, 1)), tau,
        lambda om: np.ones((len(om), 1, 1), dtype=complex), 1e4, tail_coefficient=1.0,
    )  # fmt: skip
    assert q.value == pytest.approx(exact, rel=1e-6)
    assert abs(q.value - exact) <= q.abs_error


def test_unstable_loop_has_no_stationary_variance():
    with pytest.raises(AnalysisError, match="not stable"):
        stationary_variance(
            np.zeros((1, 1)), -np.ones((1, 1)), 2.0,
            lambda om: np.ones((len(om), 1, 1), dtype=complex), 1e3,
        )  # fmt: skip


def _simulate(K, tau, model, dt, paths, t_end, t_settle, seed=5):
    """Euler simulation of the linear loop the prediction models, `paths` at once: the
    controllers see ξ + n (position, velocity, g·θ̃ of the complementary filter, rate
    noise), the gust drives ẋ through the linearized drag k c (gust − ẋ)."""
    rng = np.random.default_rng(seed)
    K_now, K_del = split_gain(K)
    p = model.noise
    g, L = model.gravity_mps2, model.attitude_crossover_radps
    kc = model.drag_per_mass_1pm * drag_linearization(model.wind)[0][0]
    coeffs = dryden_coefficients(model.wind, dt)
    D = round(tau / dt)
    xi = np.zeros((paths, 4))
    theta_err = np.zeros(paths)
    hist = np.zeros((D, paths, 4))  # measured ξ of the last D steps (ring buffer)
    u = np.zeros(paths)  # the Dryden u filter's state, per path
    ku, _, _, _, _, au, *_ = coeffs
    sq = []
    for k in range(round(t_end / dt)):
        n = rng.standard_normal((paths, 6))
        meas = xi.copy()
        meas[:, 0] += math.sqrt(2.0) * p.position_m * n[:, 0]
        meas[:, 1] += p.velocity_mps * n[:, 1]
        meas[:, 2] += g * theta_err
        meas[:, 3] += g * p.rate_radps * n[:, 3]
        delayed = hist[k % D].copy() if k >= D else np.zeros((paths, 4))
        hist[k % D] = meas
        cmd = -(meas @ K_now.T) - (delayed @ K_del.T)  # (paths, 2)
        # the Dryden u filter (x axis), as vehicles.wind integrates it
        u = u + au * (n[:, 4] / math.sqrt(dt) - u)
        gust_x = ku * u
        dxi = xi @ JOINT_A.T + cmd @ JOINT_B.T
        dxi[:, 1] += kc * (gust_x - xi[:, 1])
        theta_err = theta_err + dt * (
            p.rate_radps * n[:, 3] + L * (p.angle_rad * n[:, 2] - theta_err)
        )
        xi = xi + dt * dxi
        if k * dt >= t_settle:
            sq.append(float(np.mean(xi[:, 0] ** 2)))
    return math.sqrt(np.mean(sq))


def test_prediction_matches_a_time_simulation_of_the_linear_loop():
    # the x axis of the default LQR at τ = 1 s, noise sampled at 10 ms: 300 paths of 100 s
    # after 40 s settling give the RMS to ≈ 1.5 % (1σ); Euler at 10 ms adds ≈ 1 %; 5 % bound
    dt = 0.01
    model = WanderModel(control_dt_s=dt)
    K = lqr_design().gain
    predicted = joint_wander(K, 1.0, model).rms_x_m
    observed = _simulate(K, 1.0, model, dt, paths=300, t_end=140.0, t_settle=40.0)
    assert observed == pytest.approx(predicted, rel=0.05)


def test_wander_scales_and_grows_as_it_should():
    K = lqr_design().gain
    quiet = WanderModel(noise=None, wind=None)
    assert joint_wander(K, 1.0, quiet).rms_m == 0.0
    noise = WanderModel(wind=None)
    double = WanderModel(wind=None, noise=NoiseParams(0.2, 0.2, 2 * math.radians(5.0),
                                                      2 * math.radians(0.1)))  # fmt: skip
    assert joint_wander(K, 1.0, double).rms_m == pytest.approx(
        2.0 * joint_wander(K, 1.0, noise).rms_m, rel=1e-6
    )
    by_delay = [joint_wander(K, tau).rms_m for tau in (0.5, 1.0, 3.0, 6.2)]
    assert by_delay == sorted(by_delay)
    by_wind = [
        joint_wander(K, 1.0, WanderModel(noise=None, wind=DrydenParams(w20_mps=w))).rms_m
        for w in (0.5, 1.3, 3.0)
    ]
    assert by_wind == sorted(by_wind)
    assert by_wind[0] > 0.0


def test_gradient_matches_finite_differences():
    K = lqr_design().gain
    result, grad = joint_wander_gradient(K, 1.0, rtol=1e-10)
    for i, j in ((0, 0), (0, 2), (1, 0), (1, 3)):
        h = 1e-6 * max(abs(K[i, j]), 1e-3)
        Kp, Km = K.copy(), K.copy()
        Kp[i, j] += h
        Km[i, j] -= h
        fd = (joint_wander(Kp, 1.0, rtol=1e-10).rms_m ** 2
              - joint_wander(Km, 1.0, rtol=1e-10).rms_m ** 2) / (2.0 * h)  # fmt: skip
        assert grad[i, j] == pytest.approx(fd, rel=1e-5)
    assert result.rms_m > 0.0
