"""Rightmost characteristic roots of ẋ(t) = A0 x(t) + A1 x(t − τ).

The roots are the zeros of the characteristic matrix Δ(s) = sI − A0 − A1 e^{−sτ}.
They are first approximated by the eigenvalues of a Chebyshev collocation of the
infinitesimal generator of the solution semigroup (Breda, Maset and Vermiglio 2005):
the state is the history x(θ), θ ∈ [−τ, 0], sampled at the N + 1 Chebyshev points
θ_j = (τ/2)(cos(jπ/N) − 1), so θ_0 = 0 and θ_N = −τ. The generator acts as d/dθ on
the history (rows j = 1..N, the Chebyshev differentiation matrix) and as the equation
itself at θ = 0 (row 0: A0 x(0) + A1 x(−τ)). The rightmost eigenvalues converge
spectrally in N; each is then refined by Newton's method on det Δ(s)
(s ← s − 1 / tr(Δ(s)⁻¹ Δ'(s)), Δ'(s) = I + τ A1 e^{−sτ}) and reported with its
relative residual σ_min(Δ(s)) / (|s| + ‖A0‖₂ + ‖A1‖₂ |e^{−sτ}|).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import check_rfde_matrices

__all__ = [
    "DEFAULT_NODES",
    "CharacteristicRoot",
    "characteristic_residual",
    "chebyshev_differentiation",
    "generator_matrix",
    "rightmost_roots",
]

DEFAULT_NODES = 32  # N: the collocation has N + 1 Chebyshev points on [−τ, 0]
_NEWTON_MAX_ITER = 30
_NEWTON_STEP_TOL = 1e-13  # relative to 1 + |s|
_DEDUP_TOL = 1e-8  # relative to 1 + |s|
_CONVERGED_RESIDUAL = 1e-10


@dataclass(frozen=True)
class CharacteristicRoot:
    """One root s (1/s) of det(sI − A0 − A1 e^{−sτ}), its relative residual and whether
    Newton's refinement converged (step below 1e-13·(1 + |s|) and residual below 1e-10).
    """

    root: complex
    residual: float
    converged: bool


def chebyshev_differentiation(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points x_j = cos(jπ/N), j = 0..N, and the (N+1)×(N+1) matrix D with
    (D f)(x_j) = f'(x_j) for every polynomial f of degree ≤ N (Trefethen, Spectral
    Methods in MATLAB, cheb.m).
    """
    if N < 1:
        raise AnalysisError(f"nodes must be at least 1, got {N}")
    x = np.cos(np.pi * np.arange(N + 1) / N)
    c = np.ones(N + 1)
    c[0] = c[-1] = 2.0
    c *= (-1.0) ** np.arange(N + 1)
    dX = x[:, None] - x[None, :]
    D = np.outer(c, 1.0 / c) / (dX + np.eye(N + 1))
    D -= np.diag(D.sum(axis=1))
    return x, D


def generator_matrix(A0, A1, tau_s: float, nodes: int = DEFAULT_NODES) -> np.ndarray:
    """The n(N+1)×n(N+1) collocation of the infinitesimal generator (N = `nodes`, τ > 0).

    Block j of the state is x(θ_j); block row 0 is [A0, 0, …, 0, A1], block rows
    1..N are (2/τ) D[j, :] ⊗ I.
    """
    A0 = np.asarray(A0, dtype=float)
    A1 = np.asarray(A1, dtype=float)
    n = A0.shape[0]
    _, D = chebyshev_differentiation(nodes)
    G = np.kron((2.0 / tau_s) * D, np.eye(n))
    G[:n, :] = 0.0
    G[:n, :n] = A0
    G[:n, -n:] += A1
    return G


def characteristic_residual(A0: np.ndarray, A1: np.ndarray, tau_s: float, s: complex) -> float:
    """σ_min(Δ(s)) / (|s| + ‖A0‖₂ + ‖A1‖₂ |e^{−sτ}|): the relative backward error of s."""
    n = A0.shape[0]
    e = np.exp(-s * tau_s)
    M = s * np.eye(n) - A0 - A1 * e
    smin = float(np.linalg.svd(M, compute_uv=False)[-1])
    scale = abs(s) + np.linalg.norm(A0, 2) + np.linalg.norm(A1, 2) * abs(e)
    return smin / scale if scale > 0.0 else smin


def _newton(A0: np.ndarray, A1: np.ndarray, tau_s: float, s: complex) -> tuple[complex, bool]:
    """Newton's method on det Δ(s) from s; returns (s, step test met)."""
    n = A0.shape[0]
    eye = np.eye(n)
    for _ in range(_NEWTON_MAX_ITER):
        e = np.exp(-s * tau_s)
        M = s * eye - A0 - A1 * e
        dM = eye + tau_s * e * A1
        try:
            t = np.trace(np.linalg.solve(M, dM))
        except np.linalg.LinAlgError:
            return s, True  # exactly singular: on a root
        if t == 0.0 or not np.isfinite(t):
            return s, False
        step = 1.0 / t
        s = s - step
        if not np.isfinite(s):
            return s, False
        if abs(step) <= _NEWTON_STEP_TOL * (1.0 + abs(s)):
            return s, True
    return s, False


def rightmost_roots(
    A0, A1, tau_s: float, count: int = 6, *, nodes: int = DEFAULT_NODES
) -> tuple[CharacteristicRoot, ...]:
    """The `count` rightmost roots of det(sI − A0 − A1 e^{−sτ}) (A0, A1 n×n, τ = tau_s ≥ 0).

    Sorted by decreasing real part, then decreasing imaginary part (both members of a
    complex pair are listed). For τ = 0 they are the eigenvalues of A0 + A1 (at most n).
    `nodes` is N of the collocation (N + 1 points); raise it for roots with |s|τ ≫ N.
    A0 + A1 need not be Hurwitz. Raises AnalysisError for malformed input.
    """
    A0, A1 = check_rfde_matrices(A0, A1, require_stable=False)
    try:
        tau_s = float(tau_s)
    except (TypeError, ValueError):
        raise AnalysisError(f"tau_s must be a number, got {tau_s!r}") from None
    if not (math.isfinite(tau_s) and tau_s >= 0.0):
        raise AnalysisError(f"tau_s must be finite and non-negative, got {tau_s}")
    if int(count) != count or count < 1:
        raise AnalysisError(f"count must be a positive integer, got {count}")
    if int(nodes) != nodes or nodes < 2:
        raise AnalysisError(f"nodes must be an integer ≥ 2, got {nodes}")
    count, nodes = int(count), int(nodes)
    if tau_s == 0.0 or not np.any(A1):
        candidates = np.linalg.eigvals(A0 + A1)
    else:
        candidates = np.linalg.eigvals(generator_matrix(A0, A1, tau_s, nodes))
    candidates = candidates[np.isfinite(candidates)]
    candidates = candidates[np.lexsort((-candidates.imag, -candidates.real))]
    roots: list[CharacteristicRoot] = []
    for s0 in candidates[: 2 * count + 4]:
        s, step_ok = _newton(A0, A1, tau_s, complex(s0))
        if not np.isfinite(s):
            s, step_ok = complex(s0), False
        if any(abs(s - r.root) <= _DEDUP_TOL * (1.0 + abs(s)) for r in roots):
            continue
        residual = characteristic_residual(A0, A1, tau_s, s)
        roots.append(
            CharacteristicRoot(
                complex(s), float(residual), bool(step_ok and residual <= _CONVERGED_RESIDUAL)
            )
        )
    # A candidate Newton cannot refine is a spurious eigenvalue of the collocation (seen:
    # 0.76 + 2.5j for s = −0.262 e^{−0.05 s}); it is reported only to fill `count`.
    good = sorted((r for r in roots if r.converged), key=lambda r: (-r.root.real, -r.root.imag))
    bad = sorted((r for r in roots if not r.converged), key=lambda r: (-r.root.real, -r.root.imag))
    return tuple((good + bad)[:count])
