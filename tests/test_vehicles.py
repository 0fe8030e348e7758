"""Unit tests of `vehicles/` and `comms/delay_line.py`: oracles, properties, rejections.

Layers (STYLE.md habit 7): closed forms computed here independently of the code
(hover thrust, det A, Dryden scales, LQR by scipy's Riccati solver), property tests
over states with hypothesis (derandomized: fixed seeds), and statistics of seeded
generators.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from tandem.comms.delay_line import DelayLine
from tandem.sitl.scenario import load_scenario
from tandem.vehicles.controller_api import (
    QuadInput,
    QuadMeasurement,
    QuadSample,
    UgvInput,
    UgvMeasurement,
    UgvSample,
)
from tandem.vehicles.controllers import QuadController, UgvController
from tandem.vehicles.design import (
    DesignError,
    design_from_dict,
    from_gains,
    lqr_design,
    place_design,
)
from tandem.vehicles.joint import JOINT_A, JOINT_B, rfde_matrices, split_gain, validate_gain
from tandem.vehicles.landing import (
    EVENT_TOUCHDOWN,
    PHASE_CODE,
    DeckParams,
    LandingParams,
    LandingPhase,
    LandingSupervisor,
    inside_footprint,
)
from tandem.vehicles.quad_linearization import decoupling, linearizing_input, output_derivatives
from tandem.vehicles.quadrotor import QuadParams, hover_thrust, quad_derivative, quad_euler_step
from tandem.vehicles.reference_filter import (
    filter_coefficients,
    filter_euler_step,
    filter_rest_state,
)
from tandem.vehicles.sensors import NoiseParams, measure_quad, measure_ugv, quad_sigmas, ugv_sigmas
from tandem.vehicles.ugv import UgvParams, ugv_euler_step, ugv_linearizing_input
from tandem.vehicles.wind import (
    DrydenParams,
    DrydenState,
    drag_accel,
    dryden_coefficients,
    dryden_euler_step,
    dryden_scales,
)

PROPS = settings(max_examples=150, deadline=None, derandomize=True)

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-0.5, 0.5, allow_nan=False, allow_infinity=False)
rate = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
states = st.lists(finite, min_size=12, max_size=12).map(
    lambda s: [*s[:6], s[6] * 0.01, s[7] * 0.04, s[8] * 0.01, s[9] * 0.04, s[10] * 0.06, s[11]]
)
inputs = st.tuples(
    st.floats(0.0, 30.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)
)
accels = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))


# --------------------------------------------------------------------------- quadrotor (1)


@PROPS
@given(s=states, u=inputs, a=accels, dt=st.floats(1e-4, 0.05))
def test_euler_step_is_state_plus_dt_times_derivative(s, u, a, dt):
    p = QuadParams(arm_length_m=0.7)
    got = np.array(quad_euler_step(s, u, p, a, dt))
    want = np.asarray(s) + dt * quad_derivative(np.asarray(s), np.asarray(u), p, a)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-12)


def test_derivative_matches_model_1_by_hand():
    p = QuadParams(arm_length_m=0.5, gravity_mps2=9.8)
    s = np.array([1, 2, 3, 4, 5, 6, 0.1, 0.2, -0.3, 0.4, 0.5, 0.6])
    u = np.array([10.0, 1.0, -2.0, 3.0])
    d = quad_derivative(s, u, p, (0.1, 0.2, 0.3))
    want = [
        2,
        10 * math.sin(-0.3) + 0.1,
        4,
        -10 * math.sin(0.1) + 0.2,
        6,
        10 * math.cos(0.1) * math.cos(-0.3) - 9.8 + 0.3,
        0.2,
        0.5,
        0.4,
        -1.0,
        0.6,
        3.0,
    ]
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-14)


@PROPS
@given(phi=angle, theta=angle)
def test_hover_thrust_cancels_vertical_acceleration(phi, theta):
    p = QuadParams()
    u1 = hover_thrust(p, phi, theta)
    s = np.zeros(12)
    s[6], s[8] = phi, theta
    assert quad_derivative(s, np.array([u1, 0.0, 0.0, 0.0]), p)[5] == pytest.approx(0.0, abs=1e-12)


def test_level_hover_at_g_is_an_equilibrium():
    p = QuadParams()
    assert hover_thrust(p, 0.0, 0.0) == p.gravity_mps2
    s = [1.0, 0.0, -2.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]
    u = (p.gravity_mps2, 0.0, 0.0, 0.0)
    assert np.all(quad_derivative(np.array(s), np.array(u), p) == 0.0)
    s1 = s
    for _ in range(100):
        s1 = quad_euler_step(s1, u, p, (0.0, 0.0, 0.0), 1e-3)
    assert s1 == s


def test_quad_params_reject_nonpositive():
    with pytest.raises(ValueError, match="mass_kg"):
        QuadParams(mass_kg=0.0)
    with pytest.raises(ValueError, match="arm_length_m"):
        QuadParams(arm_length_m=-1.0)
    assert QuadParams().drag_per_mass_1pm == pytest.approx(0.5 * 1.225 * 0.5 * 0.2027 / 1.5)


# --------------------------------------------------------------------------- linearization (3)

lin_states = st.tuples(
    angle,  # φ
    rate,  # φ̇
    angle,  # θ
    rate,  # θ̇
    st.floats(7.0, 13.0),  # z1 near g
    st.floats(-5.0, 5.0),  # z2
    st.floats(0.2, 2.0),  # l
)
vs = st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0), st.floats(-10.0, 10.0))


def _fourth_derivatives(v, phi, dphi, th, dth, z1, z2, arm, g=9.81):
    """d/dt of (x⁽³⁾, y⁽³⁾, z⁽³⁾) along the state derivative, by central differences."""
    w1, u2, u3 = linearizing_input(v, phi, dphi, th, dth, z1, z2, arm)
    x = np.array([phi, dphi, th, dth, z1, z2])
    xdot = np.array([dphi, arm * u2, dth, arm * u3, z2, w1])
    h = 1e-6 / max(1.0, float(np.max(np.abs(xdot))))

    def third(xx):
        d = output_derivatives(*xx, g)
        return np.array([d[1], d[3], d[5]])

    return (third(x + h * xdot) - third(x - h * xdot)) / (2.0 * h)


@PROPS
@given(x=lin_states, v=vs)
def test_linearizing_input_gives_fourth_derivatives_v(x, v):
    got = _fourth_derivatives(v, *x)
    np.testing.assert_allclose(got, v, rtol=0, atol=2e-5)


@PROPS
@given(x=lin_states)
def test_second_output_derivatives_differentiate_to_third(x):
    # the output map itself: d/dt (ẍ, ÿ, z̈) along the state equals (x⁽³⁾, y⁽³⁾, z⁽³⁾)
    phi, dphi, th, dth, z1, z2, _ = x
    s = np.array([phi, dphi, th, dth, z1, z2])
    sdot = np.array([dphi, 0.0, dth, 0.0, z2, 0.0])
    h = 1e-6
    hi = output_derivatives(*(s + h * sdot), 9.81)
    lo = output_derivatives(*(s - h * sdot), 9.81)
    d = output_derivatives(*s, 9.81)
    for i in (0, 2, 4):
        assert (hi[i] - lo[i]) / (2 * h) == pytest.approx(d[i + 1], abs=1e-6)
    # and ẍ, ÿ, z̈ are the accelerations of model (1) at u1 = z1
    st_ = np.zeros(12)
    st_[6], st_[7], st_[8], st_[9] = phi, dphi, th, dth
    f = quad_derivative(st_, np.array([z1, 0, 0, 0]), QuadParams())
    assert (d[0], d[2], d[4]) == pytest.approx((f[1], f[3], f[5]), abs=1e-12)


@PROPS
@given(x=lin_states)
def test_decoupling_determinant_closed_form(x):
    phi, dphi, th, dth, z1, z2, arm = x
    A, _ = decoupling(phi, dphi, th, dth, z1, z2, arm)
    want = (z1 * arm) ** 2 * (math.cos(phi) ** 2 * math.sin(th) ** 2 + math.cos(th) ** 2)
    assert np.linalg.det(np.array(A)) == pytest.approx(want, rel=1e-9)


@PROPS
@given(x=lin_states, v=vs)
def test_linearizing_input_equals_numpy_solve(x, v):
    A, B = decoupling(*x)
    want = np.linalg.solve(np.array(A), np.asarray(v) - np.asarray(B))
    np.testing.assert_allclose(linearizing_input(v, *x), want, rtol=1e-9, atol=1e-9)


def test_linearizing_input_singular_without_thrust():
    with pytest.raises(ValueError, match="singular"):
        linearizing_input((1.0, 2.0, 3.0), 0.1, 0.0, 0.2, 0.0, 0.0, 1.0, 1.0)


# --------------------------------------------------------------------------- UGV (6), (8)


@PROPS
@given(
    q=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-10.0, 10.0)),
    vbar=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    x_icr=st.floats(0.01, 0.5) | st.floats(-0.5, -0.01),
    dt=st.floats(1e-4, 0.1),
)
def test_ugv_law_8_moves_exactly_by_vbar(q, vbar, x_icr, dt):
    p = UgvParams(x_icr_m=x_icr, x0_m=x_icr)
    vc = ugv_linearizing_input(vbar, q[2], p)
    X, Y, th = ugv_euler_step(list(q), vc, p, dt)
    assert X - q[0] == pytest.approx(dt * vbar[0], abs=1e-12)
    assert Y - q[1] == pytest.approx(dt * vbar[1], abs=1e-12)
    assert th == pytest.approx(q[2] + dt * vc[1], abs=1e-12)


def test_ugv_forward_motion_along_heading():
    p = UgvParams()
    X, Y, th = ugv_euler_step([1.0, 2.0, math.pi / 2], (3.0, 0.0), p, 0.1)
    assert (X, Y, th) == pytest.approx((1.0, 2.3, math.pi / 2), abs=1e-15)


def test_ugv_x0_zero_rejected():
    with pytest.raises(ValueError, match="x0_m"):
        UgvParams(x0_m=0.0)


# --------------------------------------------------------------------------- reference filter


def test_filter_coefficients_binomial():
    assert filter_coefficients(2.0) == (32, 80, 80, 40, 10)
    assert filter_coefficients(1.0) == (1, 5, 10, 10, 5)
    for bad in (0.0, -2.0, float("nan")):
        with pytest.raises(ValueError, match="positive"):
            filter_coefficients(bad)


def _filter_run(command, t_end, dt, r0=0.0):
    c = filter_coefficients(2.0)
    r = filter_rest_state(r0)
    out = [r]
    for _ in range(round(t_end / dt)):
        r = filter_euler_step(r, command, c, dt)
        out.append(r)
    return np.array(out)


def test_filter_step_response_dc_gain_one():
    traj = _filter_run(3.0, 25.0, 1e-3, r0=1.0)
    np.testing.assert_allclose(traj[-1], [3.0, 0, 0, 0, 0], atol=1e-9)
    # rest state stays at rest when commanded its own value
    rest = _filter_run(1.5, 1.0, 1e-3, r0=1.5)
    assert np.all(rest == rest[0])


def test_filter_entries_are_successive_derivatives():
    dt = 1e-3
    traj = _filter_run(1.0, 6.0, dt)
    # forward differences of each entry are the next entry (the Euler step, exactly)
    fd = np.diff(traj[:, :4], axis=0) / dt
    np.testing.assert_allclose(fd, traj[:-1, 1:], rtol=0, atol=1e-9)
    # each entry follows the k-th derivative of the continuous step response
    # r(t) = 1 − e^{−pt} Σ_{j<5} (pt)^j / j!, whose derivative is p⁵ t⁴ e^{−pt} / 4!, to O(dt)
    p = 2.0
    t = np.arange(len(traj)) * dt
    pt = p * t
    analytic = [1.0 - np.exp(-pt) * sum(pt**j / math.factorial(j) for j in range(5))]
    poly = np.polynomial.Polynomial([0, 0, 0, 0, p**5 / 24])  # derivative = poly(t) e^{−pt}
    for _ in range(4):
        analytic.append(poly(t) * np.exp(-pt))
        poly = poly.deriv() - p * poly
    for k in range(5):
        scale = np.max(np.abs(analytic[k]))
        assert np.max(np.abs(traj[:, k] - analytic[k])) < 6e-3 * scale, k


# --------------------------------------------------------------------------- joint system (9), (13)

gains = st.lists(st.floats(0.1, 5.0) | st.floats(-5.0, -0.1), min_size=8, max_size=8).map(
    lambda v: np.array(v).reshape(2, 4)
)


@PROPS
@given(K=gains)
def test_rfde_matrices_sum_and_structure(K):
    A0, A1 = rfde_matrices(K)
    np.testing.assert_allclose(A0 + A1, JOINT_A - JOINT_B @ K, rtol=0, atol=1e-15)
    # A1 nonzero only in rows 0 (UGV, the whole row delayed) and 3 (quadrotor, e1 only)
    assert np.all(A1[1:3] == 0.0)
    np.testing.assert_array_equal(A1[0], K[0])
    np.testing.assert_array_equal(A1[3], [-K[1, 0], 0.0, 0.0, 0.0])
    # A0: the shift matrix, with the quadrotor's undelayed terms in row 3
    np.testing.assert_array_equal(A0[:3], JOINT_A[:3])
    np.testing.assert_array_equal(A0[3], [0.0, -K[1, 1], -K[1, 2], -K[1, 3]])
    K_now, K_del = split_gain(K)
    np.testing.assert_array_equal(K_now + K_del, K)


def test_gain_validation():
    for bad in (np.zeros((4, 2)), np.zeros(8), np.zeros((2, 5)), [[1, 2, 3, 4]]):
        with pytest.raises(ValueError, match="shape"):
            validate_gain(bad)
    K = np.ones((2, 4))
    for v in (np.nan, np.inf):
        K2 = K.copy()
        K2[1, 2] = v
        with pytest.raises(ValueError, match="NaN or infinite"):
            rfde_matrices(K2)


# --------------------------------------------------------------------------- design


def _care_gain(q, r):
    Q, R = np.diag(q), np.diag(r)
    P = scipy.linalg.solve_continuous_are(JOINT_A, JOINT_B, Q, R)
    return np.linalg.solve(R, JOINT_B.T @ P), P


def test_lqr_default_stabilizes_and_matches_riccati():
    d = lqr_design()
    K = d.gain
    assert d.method == "lqr"
    assert max(np.linalg.eigvals(JOINT_A - JOINT_B @ K).real) < 0
    assert max(z.real for z in d.closed_loop_poles) < 0
    K_care, P = _care_gain((1, 1, 1, 1), (1000, 1000))
    np.testing.assert_allclose(K, K_care, rtol=1e-8, atol=1e-12)
    # Riccati residual with the stored K: AᵀP + PA − PBR⁻¹BᵀP + Q = 0
    res = JOINT_A.T @ P + P @ JOINT_A - P @ JOINT_B @ K + np.eye(4)
    assert np.max(np.abs(res)) < 1e-8


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    q=st.lists(st.floats(0.1, 10.0), min_size=4, max_size=4),
    r=st.lists(st.floats(0.1, 1000.0), min_size=2, max_size=2),
    c=st.floats(0.1, 100.0),
)
def test_lqr_matches_care_and_is_scale_invariant(q, r, c):
    K = lqr_design(q, r).gain
    np.testing.assert_allclose(K, _care_gain(q, r)[0], rtol=1e-6, atol=1e-9)
    # scaling Q and R together leaves the optimal gain unchanged
    Kc = lqr_design([c * v for v in q], [c * v for v in r]).gain
    np.testing.assert_allclose(Kc, K, rtol=1e-6, atol=1e-9)


def test_lqr_rejects_bad_weights():
    for q, r in (((1, 1, 1), (1, 1)), ((1, 1, 1, 1), (1,)), ((1, 1, -1, 1), (1, 1))):
        with pytest.raises(DesignError):
            lqr_design(q, r)
    with pytest.raises(DesignError, match="positive"):
        lqr_design((1, 1, 1, 1), (1, 0))
    with pytest.raises(DesignError, match="NaN"):
        lqr_design((1, float("nan"), 1, 1), (1, 1))


@pytest.mark.parametrize(
    "poles", [[-1, -2, -3, -4], [-1 + 1j, -1 - 1j, -2, -3], [-0.5, -0.5, -2, -3]]
)
def test_place_design_places_poles(poles):
    d = place_design(poles)
    eig = np.sort_complex(np.linalg.eigvals(JOINT_A - JOINT_B @ d.gain))
    np.testing.assert_allclose(eig, np.sort_complex(np.array(poles, dtype=complex)), atol=1e-8)
    assert d.poles == tuple(complex(p) for p in poles)


@pytest.mark.parametrize(
    ("poles", "match"),
    [
        ([-1, -2, -3, 4], "negative real parts"),
        ([-1, -2, -3, 0], "negative real parts"),
        ([-1, -2, float("nan"), -4], "NaN"),
        ([-1, -2, -3], "4 poles"),
        ([-1, -2, -3, -4, -5], "4 poles"),
        ([-1, -1, -1, -1], "pole placement failed"),  # multiplicity > rank B
    ],
)
def test_place_design_rejects_bad_poles(poles, match):
    with pytest.raises(DesignError, match=match):
        place_design(poles)


def test_from_gains_rejects_unstable_and_malformed():
    with pytest.raises(DesignError, match="without delay"):
        from_gains([[1, 0, 0, 0], [0, 0, 0, 0]])
    with pytest.raises(DesignError, match="without delay"):
        from_gains(-lqr_design().gain)
    with pytest.raises(DesignError, match="shape"):
        from_gains(np.zeros((2, 3)))
    assert isinstance(DesignError("x"), ValueError)


@pytest.mark.parametrize(
    "make",
    [lqr_design, lambda: place_design([-1 + 1j, -1 - 1j, -2, -3])],
    ids=["lqr", "place"],
)
def test_design_dict_round_trip(make):
    import json

    d = make()
    back = design_from_dict(json.loads(json.dumps(d.to_dict())))
    assert back.K == d.K
    assert back == d
    assert back.closed_loop_poles == pytest.approx(d.closed_loop_poles)
    g = from_gains(d.gain)
    assert design_from_dict(g.to_dict()).K == d.K
    with pytest.raises(DesignError, match="malformed"):
        design_from_dict({"K": d.to_dict()["K"]})


# --------------------------------------------------------------------------- Dryden wind, drag

_FT, _KT = 0.3048, 1852.0 / 3600.0


def test_dryden_scales_mil_f_8785c_at_5m_15kt():
    w20 = 15 * _KT
    (su, sv, sw), (lu, lv, lw) = dryden_scales(DrydenParams(altitude_m=5.0, w20_mps=w20))
    h_ft = 5.0 / _FT
    k = 0.177 + 0.000823 * h_ft
    want_sw = 0.1 * w20
    want_su = want_sw / k**0.4
    want_lu = h_ft / k**1.2 * _FT
    assert sw == pytest.approx(want_sw, rel=1e-12)
    assert su == pytest.approx(want_su, rel=1e-12)
    assert sv == su
    assert lu == pytest.approx(want_lu, rel=1e-12)
    assert lv == lu
    assert lw == pytest.approx(5.0, rel=1e-12)
    # magnitudes, as a sanity check of units: σ_u ≈ 1.5 m/s, L_u ≈ 36.5 m
    assert 1.4 < su < 1.6
    assert 35.0 < lu < 38.0


def test_dryden_params_reject_out_of_model():
    with pytest.raises(ValueError, match="altitude_m"):
        DrydenParams(altitude_m=1.0)
    with pytest.raises(ValueError, match="airspeed_mps"):
        DrydenParams(airspeed_mps=0.0)


def test_dryden_stationary_std_matches_sigma():
    # many independent chains at once (the step is plain arithmetic, so arrays pass
    # through it), each well past its slowest time constant L_u/V ≈ 7.3 s
    p = DrydenParams(altitude_m=5.0, w20_mps=15 * _KT, mean_wind_mps=(1.0, -2.0, 0.5))
    dt = 0.01
    coeffs = dryden_coefficients(p, dt)
    (su, sv, sw), _ = dryden_scales(p)
    rng = np.random.default_rng(20240601)
    chains = 400
    z = np.zeros(chains)
    state = DrydenState(u=z.copy(), v1=z.copy(), v2=z.copy(), w1=z.copy(), w2=z.copy())
    burn, keep = 6000, 6000  # 60 s burn-in, then 60 s sampled every 0.5 s
    samples = []
    for k in range(burn + keep):
        n = rng.standard_normal((3, chains))
        g = dryden_euler_step(state, p, (n[0], n[1], n[2]), coeffs)
        if k >= burn and k % 50 == 0:
            samples.append(np.array(g))
    g = np.array(samples)  # (times, 3, chains)
    means = g.mean(axis=(0, 2))
    stds = (g - np.array(p.mean_wind_mps)[None, :, None]).std(axis=(0, 2))
    np.testing.assert_allclose(stds, [su, sv, sw], rtol=0.10)
    np.testing.assert_allclose(means, p.mean_wind_mps, atol=0.15 * max(su, sw))


def test_dryden_scalar_state_and_zero_wind():
    p = DrydenParams(w20_mps=0.0)
    c = dryden_coefficients(p, 0.01)
    s = DrydenState()
    for _ in range(10):
        assert dryden_euler_step(s, p, (1.0, -1.0, 0.5), c) == (0.0, 0.0, 0.0)


@PROPS
@given(v=st.tuples(finite, finite, finite), w=st.tuples(finite, finite, finite), k=st.floats(0, 1))
def test_drag_is_quadratic_opposing_airspeed(v, w, k):
    a = np.array(drag_accel(v, w, k))
    air = np.asarray(v) - np.asarray(w)
    np.testing.assert_allclose(a, -k * np.linalg.norm(air) * air, rtol=1e-12, atol=1e-12)
    assert np.all(np.array(drag_accel(v, v, k)) == 0.0)


# --------------------------------------------------------------------------- sensors


def test_measurement_noise_std_per_state():
    p = NoiseParams()
    sig = quad_sigmas(p)
    assert sig == (0.1, 0.1, 0.1, 0.1, 0.1, 0.1, *(math.radians(5), math.radians(0.1)) * 3)
    assert ugv_sigmas(p) == (0.1, 0.1, math.radians(5))
    rng = np.random.default_rng(7)
    s = [float(i) for i in range(12)]
    n = 20000
    draws = rng.standard_normal((n, 12))
    meas = np.array([measure_quad(s, tuple(row), sig) for row in draws])
    err = meas - np.array(s)
    np.testing.assert_allclose(err.std(axis=0), sig, rtol=0.05)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * np.array(sig) / math.sqrt(n))
    q = [1.0, -2.0, 0.3]
    um = np.array([measure_ugv(q, tuple(row), ugv_sigmas(p)) for row in draws[:, :3]])
    np.testing.assert_allclose((um - q).std(axis=0), ugv_sigmas(p), rtol=0.05)


def test_measurement_noise_free_and_validation():
    s = [0.5] * 12
    assert measure_quad(s, tuple(range(12)), quad_sigmas(NoiseParams(0, 0, 0, 0))) == s
    with pytest.raises(ValueError, match="angle_rad"):
        NoiseParams(angle_rad=-1.0)
    with pytest.raises(ValueError):
        measure_quad(s, (0.0,) * 11, quad_sigmas(NoiseParams()))


# --------------------------------------------------------------------------- landing


def test_inside_footprint_rotates_into_body_frame():
    deck = DeckParams()  # 1.0 m along body x, 0.8 m along body y
    assert inside_footprint(0.45, 0.0, 0.0, deck)
    assert not inside_footprint(0.55, 0.0, 0.0, deck)
    assert inside_footprint(0.0, 0.35, 0.0, deck)
    assert not inside_footprint(0.0, 0.45, 0.0, deck)
    h = math.pi / 2
    assert inside_footprint(0.0, 0.45, h, deck)  # body (0.45, 0)
    assert not inside_footprint(0.45, 0.0, h, deck)  # body (0, −0.45)
    assert not inside_footprint(0.0, 0.55, h, deck)
    # a body point rotated to any heading stays inside / outside
    for heading in np.linspace(-3, 3, 13):
        c, s = math.cos(heading), math.sin(heading)
        for bx, by, inside in ((0.45, 0.35, True), (0.55, 0.0, False), (0.0, 0.41, False)):
            assert inside_footprint(c * bx - s * by, s * bx + c * by, heading, deck) is inside
    # the margin shrinks every side
    assert not inside_footprint(0.45, 0.0, 0.0, deck, margin_m=0.1)
    assert inside_footprint(0.39, 0.29, 0.0, deck, margin_m=0.1)


def test_timed_trigger_descends_at_descent_time():
    lp = LandingParams(trigger="timed", descent_time_s=2.0, approach_altitude_m=5.0)
    deck = DeckParams()
    sup = LandingSupervisor(lp, deck, 0.01)
    for k in range(400):
        t = k * 0.01
        cmd = sup.update(t, (3.0, 3.0), (1.0, 1.0), 0.0)  # far away: timed ignores it
        if t < 2.0 - 1e-9:
            assert sup.phase is LandingPhase.APPROACH
            assert cmd == 5.0
        elif t >= 2.0:
            assert sup.phase is LandingPhase.DESCENT
            assert cmd == pytest.approx(deck.top_m - lp.press_m)
    assert sup.descent_start_s == pytest.approx(2.0)
    assert sup.descents == 1
    assert sup.aborts == 0


def _safe(**kw):
    dt = 0.01
    lp = LandingParams(**{"filter_s": dt, "settle_s": 0.5, **kw})  # filter_s = dt: no lag
    return LandingSupervisor(lp, DeckParams(), dt), lp, dt


def test_safe_trigger_waits_for_settle_time():
    sup, lp, dt = _safe()
    assert sup.update(0.0, None, None, 0.0) == lp.approach_altitude_m  # no UGV sample yet
    steps_to_settle = None
    for k in range(1, 200):
        sup.update(k * dt, (0.1, 0.1), (0.05, 0.0), 0.0)  # |e| 0.141 < 0.15, speed 0.05 < 0.1
        if sup.phase is LandingPhase.DESCENT:
            steps_to_settle = k
            break
    assert steps_to_settle is not None
    assert 49 <= steps_to_settle <= 51  # settle_s = 0.5 s at dt = 0.01
    assert sup.command_m == pytest.approx(DeckParams().top_m - lp.press_m)
    assert sup.descents == 1


@pytest.mark.parametrize(
    ("pos", "vel"), [((0.2, 0.0), (0.0, 0.0)), ((0.0, 0.0), (0.0, 0.12))], ids=["error", "speed"]
)
def test_safe_trigger_never_descends_over_thresholds(pos, vel):
    sup, _, dt = _safe()
    for k in range(500):
        sup.update(k * dt, pos, vel, 0.0)
    assert sup.phase is LandingPhase.APPROACH
    assert sup.descents == 0


def test_safe_trigger_settle_timer_resets():
    sup, _, dt = _safe()
    t = 0.0
    for k in range(300):
        t = k * dt
        bad = k % 40 == 39  # one excursion every 0.4 s < settle_s
        sup.update(t, (0.3, 0.0) if bad else (0.0, 0.0), (0.0, 0.0), 0.0)
    assert sup.phase is LandingPhase.APPROACH


def test_safe_trigger_error_is_low_passed():
    dt = 0.01
    sup = LandingSupervisor(LandingParams(filter_s=1.0, settle_s=0.5), DeckParams(), dt)
    sup.update(0.0, (0.0, 0.0), (0.0, 0.0), 0.0)
    for k in range(1, 10):  # a jump to 1 m moves the estimate by only 1 % per step
        sup.update(k * dt, (1.0, 0.0), (0.0, 0.0), 0.0)
    assert sup._err[0] == pytest.approx(1.0 - 0.99**9)


def _descending(sup, dt):
    k = 0
    while sup.phase is not LandingPhase.DESCENT:
        sup.update(k * dt, (0.0, 0.0), (0.0, 0.0), 0.0)
        k += 1
        assert k < 1000
    return k


def test_safe_trigger_aborts_near_the_edge_and_retries():
    sup, lp, dt = _safe(abort_margin_m=0.1)
    k = _descending(sup, dt)
    # inside the shrunk deck (0.4 × 0.3 half-sizes): keeps descending
    sup.update(k * dt, (0.35, 0.0), (0.0, 0.0), 0.0)
    assert sup.phase is LandingPhase.DESCENT
    assert not sup.just_aborted
    # at heading 90° the inertial y offset runs along body x (half-size 0.4): still in
    sup.update((k + 1) * dt, (0.0, 0.35), (0.0, 0.0), math.pi / 2)
    assert sup.phase is LandingPhase.DESCENT
    # at heading 0 the same offset is 0.35 along body y > 0.3: abort
    cmd = sup.update((k + 2) * dt, (0.0, 0.35), (0.0, 0.0), 0.0)
    assert sup.phase is LandingPhase.APPROACH
    assert sup.just_aborted
    assert sup.aborts == 1
    assert cmd == lp.approach_altitude_m
    sup.update((k + 3) * dt, (0.0, 0.0), (0.0, 0.0), 0.0)
    assert not sup.just_aborted
    # settles again and descends a second time
    _descending(sup, dt)
    assert sup.descents == 2
    assert sup.descent_start_s is not None
    sup.update(0.0, (0.45, 0.0), (0.0, 0.0), 0.0)
    assert sup.aborts == 2


def test_touchdown_latches_landed():
    sup, lp, dt = _safe()
    sup.touchdown()
    for k in range(5):
        cmd = sup.update(k * dt, (5.0, 5.0), (1.0, 1.0), 0.0)
        assert sup.phase is LandingPhase.LANDED
        assert cmd == pytest.approx(DeckParams().top_m - lp.press_m)
    assert sup.aborts == 0


def test_landing_params_validation():
    with pytest.raises(ValueError, match="trigger"):
        LandingParams(trigger="soon")
    with pytest.raises(ValueError, match="filter_s"):
        LandingParams(filter_s=0.0)
    with pytest.raises(ValueError, match="width_m"):
        DeckParams(width_m=0.0)


# --------------------------------------------------------------------------- controllers

K_LQR = lqr_design().gain
S0 = [5.0, 0.0, 4.0, 0.0, 5.0, 0.0, 0.17, 0.0, 0.17, 0.0, 0.17, 0.0]


def _scenario(delay_steps: int, dt: float, s0=S0):
    """A scenario with control period dt, τ = delay_steps·dt and initial state s0."""
    rate = round(1.0 / dt)
    base = load_scenario("ideal-delay-1s")
    return dataclasses.replace(
        base, control_rate_hz=rate, physics_rate_hz=rate, delay_s=delay_steps * dt,
        quad_position_m=(s0[0], s0[2], s0[4]),
        quad_attitude_deg=tuple(math.degrees(s0[i]) for i in (6, 8, 10)),
    )  # fmt: skip


def _quad_ctrl(delay_steps=5, dt=1e-3):
    sc = _scenario(delay_steps, dt)
    return QuadController(sc, {}), sc.quad, sc.quad_initial_state()


def _quad_in(j, dt, s, ugv=None, on_deck=False, latest=None):
    peer = () if ugv is None else (ugv,)
    return QuadInput(j, j * dt, QuadMeasurement(*s), on_deck, peer, ugv or latest)


def _ugv_in(j, dt, own, quad=None):
    return UgvInput(j, j * dt, UgvMeasurement(*own), () if quad is None else (quad,), quad)


def test_ugv_controller_stands_still_before_first_sample():
    ugv = UgvController(_scenario(3, 1e-3), {})
    for k in range(10):
        out = ugv.step(_ugv_in(k, 1e-3, [1.0, 2.0, 0.7]))
        assert out.command == (0.0, 0.0)
        assert out.report[:2] == (0.0, 0.0) and out.report.failsafe == 0
        assert out.sample == UgvSample(k, k * 0.001, 1.0, 2.0, 0.7, 0.0, 0.0)


def test_ugv_controller_law_13_and_stop_on_landed():
    n, dt = 3, 0.01
    ugv = UgvController(_scenario(n, dt), {})
    k11, k12, k13, k14 = ugv.k1
    own = [[0.1 * k, -0.2 * k, 0.3] for k in range(12)]
    for k in range(n):
        ugv.step(_ugv_in(k, dt, own[k]))
    quad = QuadSample(0, 0.0, 5.0, 0.5, 0.1, 0.01, 4.0, -0.5, -0.1, 0.02, 5.0, False)
    out = ugv.step(_ugv_in(n, dt, own[n], quad))
    e1x, e1y = 5.0 - own[0][0], 4.0 - own[0][1]  # own pose at the sample's stamp
    vbx = -(k11 * e1x + k12 * 0.5 + k13 * 0.1 + k14 * 0.01)
    vby = -(k11 * e1y + k12 * -0.5 + k13 * -0.1 + k14 * 0.02)
    assert out.report[:2] == pytest.approx((vbx, vby), rel=1e-14)
    assert out.command == pytest.approx(
        ugv_linearizing_input((vbx, vby), 0.3, UgvParams()), rel=1e-14
    )
    assert (out.sample.vbar_x_mps, out.sample.vbar_y_mps) == pytest.approx((vbx, vby))
    # a sample saying "landed" stops the UGV for good
    landed = quad._replace(seq=1, t_s=dt, landed=True)
    out = ugv.step(_ugv_in(n + 1, dt, own[n + 1], landed))
    assert out.command == (0.0, 0.0)
    assert ugv.stopped
    out = ugv.step(_ugv_in(n + 2, dt, own[n + 2], quad._replace(seq=2, t_s=2 * dt)))
    assert out.command == (0.0, 0.0)


def test_quad_controller_uses_zero_e1_before_first_sample():
    ctrl, p, s0 = _quad_ctrl()
    _, k22, k23, k24 = K_LQR[1]
    out = ctrl.step(_quad_in(0, 1e-3, s0))
    r = out.report
    assert (r.e1x_delayed_m, r.e1y_delayed_m) == (0.0, 0.0)
    ax, jx, ay, jy, *_ = output_derivatives(
        s0[6], s0[7], s0[8], s0[9], hover_thrust(p, s0[6], s0[8]), 0.0, p.gravity_mps2
    )
    assert r.v1 == pytest.approx(-(k22 * s0[1] + k23 * ax + k24 * jx), rel=1e-14)
    assert r.v2 == pytest.approx(-(k22 * s0[3] + k23 * ay + k24 * jy), rel=1e-14)
    assert (out.sample.seq, out.sample.t_s, out.sample.x_m, out.sample.vx_mps) == (
        0,
        0.0,
        s0[0],
        s0[1],
    )
    assert out.sample.ax_mps2 == pytest.approx(ax)
    assert out.sample.landed is False
    assert out.command.u1_mps2 == hover_thrust(p, s0[6], s0[8])
    assert r.event == 0 and math.isnan(r.est_error_m)


def test_quad_controller_attitude_filter_exact_without_noise():
    dt = 1e-3
    ctrl, p, s = _quad_ctrl(delay_steps=50, dt=dt)
    for k in range(400):
        ugv = UgvSample(k - 50, (k - 50) * dt, 0.0, 1.0, 0.7, 0.1, -0.1) if k >= 50 else None
        out = ctrl.step(_quad_in(k, dt, s, ugv))
        s = quad_euler_step(s, out.command, p, (0.0, 0.0, 0.0), dt)
        # the estimate after step k is the attitude it will use at step k + 1
        assert ctrl.att == (s[6], s[8], s[10])
    assert abs(s[7]) > 1e-3  # the attitude did move: the check was not trivial


def test_quad_controller_landed_cuts_motors_and_reports_touchdown():
    ctrl, _, s0 = _quad_ctrl()
    out = ctrl.step(_quad_in(0, 1e-3, s0, on_deck=True))
    assert out.command == (0.0, 0.0, 0.0, 0.0)
    assert out.sample.landed is True
    assert ctrl.phase is LandingPhase.LANDED
    assert (
        out.report.event == EVENT_TOUCHDOWN and out.report.phase == PHASE_CODE[LandingPhase.LANDED]
    )
    assert ctrl.step(_quad_in(1, 1e-3, s0, on_deck=True)).report.event == 0  # reported once


def test_builtin_controllers_take_no_params():
    sc = _scenario(3, 1e-3)
    with pytest.raises(ValueError, match="takes no params"):
        QuadController(sc, {"gain": 1.0})
    with pytest.raises(ValueError, match="takes no params"):
        UgvController(sc, {"gain": 1.0})


# --------------------------------------------------------------------------- delay line


@PROPS
@given(n=st.integers(1, 40), seq=st.lists(st.integers(), max_size=120))
def test_delay_line_shifts_by_exactly_n(n, seq):
    d = DelayLine(n)
    for k, x in enumerate(seq):
        due = d.due()
        if k < n:
            assert due is None
        else:
            assert due == (k - n, seq[k - n])
        d.push((k, x))


@pytest.mark.parametrize("n", [0, -1])
def test_delay_line_rejects_nonpositive(n):
    with pytest.raises(ValueError, match="at least one step"):
        DelayLine(n)


def test_care_solver_is_at_least_as_accurate_as_scipys():
    from tandem.vehicles.design import solve_care

    Q, R = np.eye(4), 1000.0 * np.eye(2)
    ours = solve_care(JOINT_A, JOINT_B, Q, R)
    ref = scipy.linalg.solve_continuous_are(JOINT_A, JOINT_B, Q, R)

    def residual(P):
        return np.max(np.abs(JOINT_A.T @ P + P @ JOINT_A
                             - P @ JOINT_B @ np.linalg.solve(R, JOINT_B.T @ P) + Q))  # fmt: skip

    assert residual(ours) <= residual(ref)
    np.testing.assert_allclose(ours, ref, rtol=1e-11)
    with pytest.raises(ValueError):
        solve_care(JOINT_A, JOINT_B, np.zeros((4, 4)), R)  # nothing to stabilize towards
