"""Delay margin: closed forms, exact vs sweep, the paper's designs, input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import delay_margin
from tandem.analysis.roots import rightmost_roots
from tandem.vehicles.design import lqr_design, place_design

METHODS = ("exact", "sweep")
TAU_BAR = 2.0 * math.pi / (3.0 * math.sqrt(3.0))  # x' = −x − 2x(t − τ)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def scalar_margin(a: float, b: float) -> float:
    """Closed form for x' = a x + b x(t − τ), a + b < 0: ∞ if |b| ≤ |a|, else
    θ = arccos(−a/b) ∈ (0, π), ω = √(b² − a²), τ̄ = θ/ω."""
    if abs(b) <= abs(a):
        return math.inf
    return math.acos(-a / b) / math.sqrt(b * b - a * a)


def random_stable(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A0, A1 with A0 + A1 Hurwitz and, usually, a finite margin."""
    A0 = rng.normal(size=(n, n))
    A1 = rng.normal(size=(n, n)) * rng.choice([1.0, 3.0])
    if rng.random() < 0.3:  # rank-deficient A1, like the joint system's
        A1[rng.integers(1, n + 1) :] = 0.0
    eig = np.linalg.eigvals(A0 + A1)
    A0 = A0 - (eig.real.max() + rng.uniform(0.02, 0.5)) * np.eye(n)
    return A0, A1


@pytest.mark.parametrize("method", METHODS)
def test_closed_form_minus1_minus2(method):
    r = delay_margin([[-1.0]], [[-2.0]], method=method)
    assert r.delay_margin_s == pytest.approx(TAU_BAR, rel=1e-10)
    assert r.crossing_frequency_rad_s == pytest.approx(math.sqrt(3.0), rel=1e-10)
    (w, theta, tau) = r.crossings[0]
    assert theta == pytest.approx(2.0 * math.pi / 3.0, rel=1e-10)
    assert tau == pytest.approx(theta / w, rel=1e-14)
    assert len(r.crossings) == 1
    assert r.method == method
    assert not r.stable_for_all_delays


@pytest.mark.parametrize("method", METHODS)
def test_infinite_margin(method):
    r = delay_margin([[-2.0]], [[1.0]], method=method)
    assert math.isinf(r.delay_margin_s)
    assert r.crossing_frequency_rad_s is None
    assert r.crossings == ()
    assert r.stable_for_all_delays


@pytest.mark.parametrize("method", METHODS)
def test_omega_zero_boundary_is_not_a_crossing(method):
    # |b| = |a|: the only unit root is z = −1 with eigenvalue 0 of A0 + zA1, i.e. ω = 0,
    # which is not a root of the characteristic equation for any τ.
    r = delay_margin([[-1.0]], [[-1.0]], method=method)
    assert math.isinf(r.delay_margin_s)


@pytest.mark.parametrize("method", METHODS)
def test_zero_a1_has_infinite_margin(method):
    assert math.isinf(
        delay_margin([[-1.0, 2.0], [0.0, -3.0]], np.zeros((2, 2)), method).delay_margin_s
    )


@pytest.mark.parametrize("method", METHODS)
def test_pure_delay_integrator(method):
    # x' = −k x(t − τ): τ̄ = π / (2k).
    r = delay_margin([[0.0]], [[-4.0]], method=method)
    assert r.delay_margin_s == pytest.approx(math.pi / 8.0, rel=1e-10)


@settings(max_examples=60, deadline=None)
@given(a=st.floats(-5.0, 5.0), ratio=st.floats(1.01, 6.0))
def test_scalar_closed_form_property(a, ratio):
    b = -ratio * max(abs(a), 0.05)
    expected = scalar_margin(a, b)
    for method in METHODS:
        r = delay_margin([[a]], [[b]], method=method)
        assert r.delay_margin_s == pytest.approx(expected, rel=1e-8), method


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-5.0, -0.1), frac=st.floats(0.0, 0.99), sign=st.sampled_from([-1.0, 1.0]))
def test_scalar_infinite_margin_property(a, frac, sign):
    r = delay_margin([[a]], [[sign * frac * abs(a)]])
    assert math.isinf(r.delay_margin_s)


@pytest.mark.parametrize("method", METHODS)
def test_block_diagonal_is_min_of_blocks(method):
    # Decoupled scalar loops: the margin is the smallest of the scalar closed forms.
    pairs = [(-1.0, -2.0), (0.5, -3.0), (-2.0, 1.0), (-0.3, -0.7)]
    A0 = np.diag([a for a, _ in pairs])
    A1 = np.diag([b for _, b in pairs])
    T = np.array([[1.0, 2.0, 0.0, 1.0], [0.0, 1.0, -1.0, 0.0], [3.0, 0.0, 1.0, 0.0], [0, 0, 1, 2]])
    Ti = np.linalg.inv(T)
    r = delay_margin(T @ A0 @ Ti, T @ A1 @ Ti, method=method)  # similarity: same roots
    expected = min(scalar_margin(a, b) for a, b in pairs)
    assert r.delay_margin_s == pytest.approx(expected, rel=1e-9)
    finite = sorted(scalar_margin(a, b) for a, b in pairs if math.isfinite(scalar_margin(a, b)))
    assert [c[2] for c in r.crossings] == pytest.approx(finite, rel=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_exact_and_sweep_agree_on_random_systems(rng, n):
    finite = 0
    for _ in range(40):
        A0, A1 = random_stable(rng, n)
        e = delay_margin(A0, A1, "exact")
        s = delay_margin(A0, A1, "sweep")
        if math.isinf(e.delay_margin_s):
            assert math.isinf(s.delay_margin_s)
            continue
        finite += 1
        tol = 1e3 * s.tolerance * e.delay_margin_s  # brentq's rtol on ω, with slack
        assert abs(e.delay_margin_s - s.delay_margin_s) <= tol
        assert len(e.crossings) == len(s.crossings)
        for ce, cs in zip(e.crossings, s.crossings, strict=True):
            assert ce[0] == pytest.approx(cs[0], rel=1e-8)
    assert finite >= 10  # the sample really exercises finite margins


def test_time_scaling_and_similarity_invariance(rng):
    for _ in range(20):
        A0, A1 = random_stable(rng, 3)
        m = delay_margin(A0, A1).delay_margin_s
        if math.isinf(m):
            continue
        assert delay_margin(4.0 * A0, 4.0 * A1).delay_margin_s == pytest.approx(m / 4.0, rel=1e-9)
        T = rng.normal(size=(3, 3)) + 3.0 * np.eye(3)
        Ti = np.linalg.inv(T)
        assert delay_margin(T @ A0 @ Ti, T @ A1 @ Ti).delay_margin_s == pytest.approx(m, rel=1e-8)


def _check_is_margin(A0, A1, tau):
    """Independent check by the characteristic roots: on the axis at τ̄, stable just below,
    unstable just above."""
    at = rightmost_roots(A0, A1, tau, count=1)[0]
    assert abs(at.root.real) <= 1e-8
    assert rightmost_roots(A0, A1, 0.99 * tau, count=1)[0].root.real < 0.0
    assert rightmost_roots(A0, A1, 1.01 * tau, count=1)[0].root.real > 0.0


@pytest.mark.parametrize(
    ("poles", "paper_s"),
    [
        ((-1.0, -2.0, -3.0, -4.0), 0.52327),
        ((-10.0, -20.0, -30.0, -40.0), 0.050108),
        ((-0.1, -0.2, -0.3, -0.4), 6.1237),
    ],
)
def test_paper_pole_sets(poles, paper_s):
    A0, A1 = place_design(poles).rfde()
    r = delay_margin(A0, A1)
    _check_is_margin(A0, A1, r.delay_margin_s)
    # Our K is python-control's placement, not the paper's (unknown) K: same order only.
    assert r.delay_margin_s == pytest.approx(paper_s, rel=0.1)
    s = delay_margin(A0, A1, "sweep")
    assert s.delay_margin_s == pytest.approx(r.delay_margin_s, rel=1e-9)


def test_default_lqr_margin():
    A0, A1 = lqr_design().rfde()
    r = delay_margin(A0, A1)
    assert r.delay_margin_s == pytest.approx(6.64, abs=0.01)
    assert r.delay_margin_s > 6.2  # the paper simulates 6.2 s as stable
    _check_is_margin(A0, A1, r.delay_margin_s)


@pytest.mark.parametrize(
    ("A0", "A1", "match"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "A0 must be square"),
        (-np.eye(2), np.zeros((2, 3)), "A1 must be square"),
        (-np.eye(2), np.zeros((3, 3)), "same size"),
        (np.zeros(3), np.zeros(3), "A0 must be 2-dimensional"),
        ([[-1.0, math.nan], [0.0, -1.0]], np.zeros((2, 2)), "A0 contains NaN"),
        (-np.eye(2), [[math.inf, 0.0], [0.0, 0.0]], "A1 contains NaN or infinite"),
        ([["a"]], [[0.0]], "A0 is not numeric"),
        ([[1.0]], [[-0.5]], r"unstable without delay \(rightmost eigenvalue 0\.5"),
        ([[0.0, 1.0], [-1.0, 0.0]], np.zeros((2, 2)), "unstable without delay"),
    ],
)
def test_bad_input(A0, A1, match):
    with pytest.raises(AnalysisError, match=match):
        delay_margin(A0, A1)


def test_bad_method():
    with pytest.raises(AnalysisError, match="method"):
        delay_margin([[-1.0]], [[-2.0]], method="grid")  # type: ignore[arg-type]


def test_sweep_reports_its_grid():
    A0, A1 = lqr_design().rfde()
    r = delay_margin(A0, A1, "sweep", points=500, decades=5.0)
    g = r.grid
    assert g is not None and g.points == 500 and g.spacing == "log"
    assert g.omega_max_rad_s >= np.linalg.norm(A0, 2) + np.linalg.norm(A1, 2)
    assert g.omega_min_rad_s == pytest.approx(g.omega_max_rad_s * 1e-5)
    assert r.tolerance == g.rtol
    assert delay_margin(A0, A1).grid is None
