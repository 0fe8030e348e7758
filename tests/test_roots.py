"""Rightmost characteristic roots: Lambert W closed forms, the margin, the LQR design."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.special import lambertw

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import delay_margin
from tandem.analysis.roots import chebyshev_differentiation, rightmost_roots
from tandem.vehicles.design import lqr_design, place_design

TAU_BAR = 2.0 * math.pi / (3.0 * math.sqrt(3.0))


def lambert_root(a: float, b: float, tau: float, k: int = 0) -> complex:
    """Root of s = a + b e^{−sτ} on branch k: s = a + W_k(b τ e^{−aτ}) / τ."""
    return complex(a + lambertw(b * tau * math.exp(-a * tau), k) / tau)


def test_chebyshev_differentiation_is_exact_on_polynomials():
    x, D = chebyshev_differentiation(8)
    f = 3 * x**5 - x**3 + 2 * x - 1
    assert D @ f == pytest.approx(15 * x**4 - 3 * x**2 + 2, abs=1e-11)


def test_tau_zero_gives_undelayed_eigenvalues():
    A0, A1 = lqr_design().rfde()
    roots = rightmost_roots(A0, A1, 0.0, count=4)
    eig = np.linalg.eigvals(A0 + A1)
    assert sorted(r.root.real for r in roots) == pytest.approx(sorted(eig.real), abs=1e-12)
    assert all(r.converged and r.residual < 1e-12 for r in roots)


def test_root_on_axis_at_closed_form_margin():
    r = rightmost_roots([[-1.0]], [[-2.0]], TAU_BAR, count=2)
    assert abs(r[0].root.real) <= 1e-8
    assert r[0].root.imag == pytest.approx(math.sqrt(3.0), rel=1e-10)
    assert r[1].root == pytest.approx(r[0].root.conjugate(), abs=1e-10)


@settings(max_examples=40, deadline=None)
@example(a=0.0, b=-0.2620418725845828, tau=0.05)  # a spurious candidate, seen
@given(a=st.floats(-2.0, 1.0), b=st.floats(-3.0, -0.2), tau=st.floats(0.05, 5.0))
def test_scalar_rightmost_is_principal_lambert_branch(a, b, tau):
    # For a real scalar DDE the principal branch W_0 gives the rightmost root.
    expected = lambert_root(a, b, tau, 0)
    got = rightmost_roots([[a]], [[b]], tau, count=1)[0]
    assert got.converged
    assert got.root.real == pytest.approx(expected.real, abs=1e-9 * (1 + abs(expected)))
    assert abs(got.root.imag) == pytest.approx(abs(expected.imag), abs=1e-9 * (1 + abs(expected)))


def test_scalar_further_branches():
    a, b, tau = -0.5, -1.5, 1.0
    roots = rightmost_roots([[a]], [[b]], tau, count=6)
    got = [r.root for r in roots]
    expected = sorted(
        (lambert_root(a, b, tau, k) for k in (-2, -1, 0, 1, 2)), key=lambda z: -z.real
    )
    for z in expected[:4]:  # the rightmost branches are all listed
        assert min(abs(z - g) for g in got) < 1e-9


@pytest.mark.parametrize(
    "design",
    [lqr_design(), place_design([-1, -2, -3, -4]), place_design([-10, -20, -30, -40])],
    ids=["lqr", "place1", "place10"],
)
def test_rightmost_on_axis_at_margin(design):
    A0, A1 = design.rfde()
    m = delay_margin(A0, A1)
    r = rightmost_roots(A0, A1, m.delay_margin_s, count=2)[0]
    assert abs(r.root.real) <= 1e-8
    assert abs(r.root.imag) == pytest.approx(m.crossing_frequency_rad_s, rel=1e-9)


def test_default_lqr_at_6_2_s():
    A0, A1 = lqr_design().rfde()
    r = rightmost_roots(A0, A1, 6.2, count=2)
    assert r[0].root.real == pytest.approx(-0.0035, abs=1e-4)
    assert r[0].converged and r[0].residual < 1e-12
    # The returned root really is a zero of det(sI − A0 − A1 e^{−sτ}): check with det itself.
    s = r[0].root
    d = np.linalg.det(s * np.eye(4) - A0 - A1 * np.exp(-s * 6.2))
    assert abs(d) < 1e-14


def test_nodes_do_not_change_refined_roots():
    A0, A1 = lqr_design().rfde()
    a = rightmost_roots(A0, A1, 6.2, count=4, nodes=16)
    b = rightmost_roots(A0, A1, 6.2, count=4, nodes=40)
    assert [r.root for r in a] == pytest.approx([r.root for r in b], abs=1e-12)


def test_sorted_and_pairs():
    A0, A1 = lqr_design().rfde()
    roots = rightmost_roots(A0, A1, 3.0, count=6)
    re = [r.root.real for r in roots]
    assert re == sorted(re, reverse=True)
    assert len(roots) == 6


def test_unstable_system_allowed():
    r = rightmost_roots([[1.0]], [[0.5]], 1.0, count=1)[0]
    assert r.root.real == pytest.approx(lambert_root(1.0, 0.5, 1.0).real, abs=1e-10)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tau_s": -1.0}, "tau_s"),
        ({"tau_s": math.nan}, "tau_s"),
        ({"tau_s": 1.0, "count": 0}, "count"),
        ({"tau_s": 1.0, "nodes": 1}, "nodes"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(AnalysisError, match=match):
        rightmost_roots([[-1.0]], [[-2.0]], **kwargs)


def test_bad_matrices():
    with pytest.raises(AnalysisError, match="same size"):
        rightmost_roots(-np.eye(2), np.zeros((3, 3)), 1.0)
