"""Delay margin of the linear RFDE (11)  ẋ(t) = A0 x(t) + A1 x(t − τ)  (paper section III).

The system, stable at τ = 0 (A0 + A1 Hurwitz), first loses stability at the smallest τ
for which the characteristic equation  det(sI − A0 − A1 e^{−sτ}) = 0  has a root s = jω
on the imaginary axis. With z = e^{−jωτ} (|z| = 1) this means jω is an eigenvalue of
A0 + z A1, hence −jω an eigenvalue of the conjugate A0 + z̄ A1 = A0 + z⁻¹ A1, so

    det((A0 + z A1) ⊗ I + I ⊗ (A0 + z⁻¹ A1)) = 0
    ⇔  det(z² (A1 ⊗ I) + z (A0 ⊗ I + I ⊗ A0) + I ⊗ A1) = 0.

Two methods:

- ``"exact"`` (default; Chen, Gu and Nett 1995): the unit-modulus eigenvalues z of that
  quadratic Kronecker-sum pencil (linearized to a 2n²-size generalized eigenproblem),
  each checked for an imaginary-axis eigenvalue jω (ω > 0) of A0 + z A1 and refined by
  Newton's method on det(jωI − A0 − A1 e^{−jθ}) in (ω, θ). No frequency grid.
- ``"sweep"`` (the paper's Theorem 3.1): the generalized eigenvalues λ of
  (jωI − A0, A1) on a log-spaced frequency grid; a crossing of |λ| = 1 between two grid
  points is refined by `scipy.optimize.brentq`. A grid can miss two crossings that fall
  into one interval, and a crossing below its lowest frequency.

In both, a crossing is (ω, θ, τ) with λ = e^{−jθ}, θ ∈ (0, 2π), τ = θ / ω: the smallest
delay at which s = jω is a root (the others are τ + 2πk/ω). The margin is the smallest
τ over all crossings, `math.inf` when there is none.

Sign convention (checked on ẋ = −x − 2x(t − τ): ω = √3, θ = 2π/3, τ̄ = 2π/(3√3)):
z = e^{−jθ}, so θ = −arg z reduced to [0, 2π).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tandem.analysis.errors import AnalysisError

__all__ = [
    "Crossing",
    "MarginResult",
    "SweepGrid",
    "check_rfde_matrices",
    "delay_margin",
]

Method = Literal["exact", "sweep"]

# Tolerances of the exact method, on the balanced matrices scaled to unit norm (so they are
# relative to the size of A0 and A1).
_UNIT_CIRCLE_TOL = 1e-5  # | |z| − 1 | admitted as a candidate before refinement
_AXIS_TOL = 1e-3  # |Re λ(A0 + z A1)| admitted as a candidate before refinement
_OMEGA_FLOOR = 1e-9  # ω at or below this (relative) is the excluded ω = 0 case
_NEWTON_MAX_ITER = 12
_NEWTON_STEP_TOL = 1e-14
_NEWTON_MAX_MOVE = 1e-3  # a candidate whose refinement wanders further is rejected
_RESIDUAL_TOL = 1e-9  # accepted if σ_min(jωI − A0 − A1 e^{−jθ}) ≤ this (relative)
_DEDUP_TOL = 1e-8  # two crossings closer than this (relative, in ω and θ) are one

# Defaults of the sweep.
_SWEEP_POINTS = 2000
_SWEEP_DECADES = 6.0
_SWEEP_RTOL = 1e-12  # brentq's relative tolerance on ω


@dataclass(frozen=True)
class Crossing:
    """One imaginary-axis root s = jω, reached first at τ = θ/ω with e^{−jθ} = e^{−jωτ}."""

    omega_rad_s: float
    theta_rad: float
    tau_s: float

    def as_tuple(self) -> tuple[float, float, float]:
        """(omega_rad_s, theta_rad, tau_s)."""
        return (self.omega_rad_s, self.theta_rad, self.tau_s)


@dataclass(frozen=True)
class SweepGrid:
    """The frequency grid of the sweep: `points` log-spaced values in [omega_min, omega_max]."""

    omega_min_rad_s: float
    omega_max_rad_s: float
    points: int
    rtol: float  # brentq's relative tolerance on each crossing frequency
    spacing: str = "log"


@dataclass(frozen=True)
class MarginResult:
    """Delay margin of ẋ = A0 x + A1 x(t − τ).

    delay_margin_s: smallest τ with a root on the imaginary axis (math.inf if none).
    crossing_frequency_rad_s: ω of that root (None if the margin is infinite).
    crossings: every crossing found, as (omega_rad_s, theta_rad, tau_s), sorted by tau_s.
    grid: the sweep's frequency grid (None for the exact method).
    tolerance: relative accuracy of each crossing's ω: the Newton step tolerance for the
        exact method, brentq's rtol for the sweep.
    """

    delay_margin_s: float
    crossing_frequency_rad_s: float | None
    method: Method
    crossings: tuple[tuple[float, float, float], ...]
    grid: SweepGrid | None = None
    tolerance: float = _NEWTON_STEP_TOL

    @property
    def stable_for_all_delays(self) -> bool:
        """True when no delay destabilizes the system (infinite margin)."""
        return math.isinf(self.delay_margin_s)


def check_rfde_matrices(A0, A1, *, require_stable: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Validate A0, A1 (each n×n, finite; A0 + A1 Hurwitz if `require_stable`).

    Returns them as float arrays of shape (n, n).

    Raises AnalysisError with a one-line message naming the offending argument.
    """
    out = []
    for name, given in (("A0", A0), ("A1", A1)):
        try:
            M = np.asarray(given, dtype=float)
        except (TypeError, ValueError) as exc:
            raise AnalysisError(f"matrix {name} is not numeric: {exc}") from None
        if M.ndim != 2:
            raise AnalysisError(f"matrix {name} must be 2-dimensional, got {M.ndim} dimensions")
        if M.shape[0] != M.shape[1]:
            raise AnalysisError(f"matrix {name} must be square, got shape {M.shape}")
        if M.shape[0] == 0:
            raise AnalysisError(f"matrix {name} is empty")
        if not np.all(np.isfinite(M)):
            raise AnalysisError(f"matrix {name} contains NaN or infinite entries")
        out.append(M)
    A0, A1 = out
    if A0.shape != A1.shape:
        raise AnalysisError(f"matrices A0 {A0.shape} and A1 {A1.shape} must have the same size")
    if not require_stable:
        return A0, A1
    eig = np.linalg.eigvals(A0 + A1)
    right = eig[np.argmax(eig.real)]
    if right.real >= 0.0:
        raise AnalysisError(
            "A0 + A1 is unstable without delay "
            f"(rightmost eigenvalue {complex(right):.6g} has a non-negative real part)"
        )
    return A0, A1


def delay_margin(
    A0,
    A1,
    method: Method = "exact",
    *,
    points: int = _SWEEP_POINTS,
    decades: float = _SWEEP_DECADES,
) -> MarginResult:
    """Delay margin of ẋ(t) = A0 x(t) + A1 x(t − τ); A0, A1 are n×n real matrices.

    method: "exact" (Kronecker-sum pencil, no grid) or "sweep" (Theorem 3.1 on a grid of
    `points` log-spaced frequencies spanning `decades` decades below the bound
    ω_max = ‖A0‖₂ + ‖A1‖₂, above which no crossing can exist; sweep only).
    Raises AnalysisError for malformed matrices or A0 + A1 not Hurwitz.
    """
    A0, A1 = check_rfde_matrices(A0, A1)
    if method == "exact":
        crossings = _exact_crossings(A0, A1)
        grid = None
        tol = _NEWTON_STEP_TOL
    elif method == "sweep":
        if int(points) != points or points < 2:
            raise AnalysisError(f"points must be an integer ≥ 2, got {points}")
        if not (math.isfinite(decades) and decades > 0.0):
            raise AnalysisError(f"decades must be positive and finite, got {decades}")
        crossings, grid = _sweep_crossings(A0, A1, int(points), float(decades))
        tol = grid.rtol
    else:
        raise AnalysisError(f"method must be 'exact' or 'sweep', got {method!r}")
    crossings = sorted(crossings, key=lambda c: c.tau_s)
    if crossings:
        margin, omega = crossings[0].tau_s, crossings[0].omega_rad_s
    else:
        margin, omega = math.inf, None
    return MarginResult(
        delay_margin_s=margin,
        crossing_frequency_rad_s=omega,
        method=method,
        crossings=tuple(c.as_tuple() for c in crossings),
        grid=grid,
        tolerance=tol,
    )


# ---------------------------------------------------------------------------- exact


def _balanced(A0: np.ndarray, A1: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """A diagonal similarity of (A0, A1) jointly balanced, divided by its scale σ.

    The characteristic roots of the returned pair are those of (A0, A1) divided by σ.
    """
    import scipy.linalg  # lazily: 0.2 s, and every `tandem` command imports this module

    _, (scale, _) = scipy.linalg.matrix_balance(
        np.abs(A0) + np.abs(A1), permute=False, separate=True
    )
    B0 = A0 * (1.0 / scale)[:, None] * scale[None, :]
    B1 = A1 * (1.0 / scale)[:, None] * scale[None, :]
    sigma = max(np.linalg.norm(B0, 1), np.linalg.norm(B1, 1))
    return B0 / sigma, B1 / sigma, sigma


def _pencil_unit_roots(B0: np.ndarray, B1: np.ndarray) -> np.ndarray:
    """Eigenvalues z (near |z| = 1) of z²(B1⊗I) + z(B0⊗I + I⊗B0) + I⊗B1, as an array."""
    import scipy.linalg

    n = B0.shape[0]
    m = n * n
    eye = np.eye(n)
    M2 = np.kron(B1, eye)
    M1 = np.kron(B0, eye) + np.kron(eye, B0)
    M0 = np.kron(eye, B1)
    # First companion linearization: [0 I; −M0 −M1] v = z [I 0; 0 M2] v, v = [y; z y].
    L = np.zeros((2 * m, 2 * m))
    L[:m, m:] = np.eye(m)
    L[m:, :m] = -M0
    L[m:, m:] = -M1
    R = np.zeros((2 * m, 2 * m))
    R[:m, :m] = np.eye(m)
    R[m:, m:] = M2
    alpha, beta = scipy.linalg.eig(L, R, right=False, homogeneous_eigvals=True, check_finite=False)
    ab_alpha, ab_beta = np.abs(alpha), np.abs(beta)
    near = np.abs(ab_alpha - ab_beta) <= _UNIT_CIRCLE_TOL * np.maximum(ab_alpha, ab_beta)
    near &= ab_beta > 0.0
    return alpha[near] / beta[near]


def _refine(
    B0: np.ndarray, B1: np.ndarray, omega: float, theta: float
) -> tuple[float, float] | None:
    """Newton's method on F(ω, θ) = det(jωI − B0 − B1 e^{−jθ}) = 0 over real (ω, θ).

    Uses ∂ log F/∂ω = tr(R j) and ∂ log F/∂θ = tr(R j e^{−jθ} B1) with R = (jωI − B0 −
    B1 e^{−jθ})⁻¹, and solves the 2×2 real system Re/Im of f_ω Δω + f_θ Δθ = −1.
    Returns the refined (ω, θ), or None if it does not converge close to the start.
    """
    n = B0.shape[0]
    eye = np.eye(n)
    omega0, theta0 = omega, theta
    for _ in range(_NEWTON_MAX_ITER):
        e = np.exp(-1j * theta)
        M = 1j * omega * eye - B0 - e * B1
        try:
            Rinv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            break  # exactly singular: on the root
        f_w = 1j * np.trace(Rinv)
        f_t = 1j * e * np.trace(Rinv @ B1)
        J = np.array([[f_w.real, f_t.real], [f_w.imag, f_t.imag]])
        try:
            d_w, d_t = np.linalg.solve(J, np.array([-1.0, 0.0]))
        except np.linalg.LinAlgError:
            return None
        omega += d_w
        theta += d_t
        if abs(omega - omega0) > _NEWTON_MAX_MOVE * max(1.0, omega0) or (
            abs(theta - theta0) > _NEWTON_MAX_MOVE * 2.0 * math.pi
        ):
            return None
        if abs(d_w) <= _NEWTON_STEP_TOL * max(1.0, abs(omega)) and abs(d_t) <= _NEWTON_STEP_TOL:
            break
    # Newton may stall at the rounding level without meeting the step test: the residual
    # test below decides either way.
    M = 1j * omega * eye - B0 - np.exp(-1j * theta) * B1
    smin = np.linalg.svd(M, compute_uv=False)[-1]
    scale = 2.0 + abs(omega)  # ‖B0‖₁, ‖B1‖₁ ≤ 1 after `_balanced`
    if smin > _RESIDUAL_TOL * scale:
        return None
    return omega, theta


def _exact_crossings(A0: np.ndarray, A1: np.ndarray) -> list[Crossing]:
    B0, B1, sigma = _balanced(A0, A1)
    found: list[tuple[float, float]] = []
    for z in _pencil_unit_roots(B0, B1):
        zu = z / abs(z)
        theta0 = (-np.angle(zu)) % (2.0 * math.pi)
        for lam in np.linalg.eigvals(B0 + zu * B1):
            if abs(lam.real) > _AXIS_TOL or lam.imag <= _OMEGA_FLOOR:
                continue  # off the axis, or ω ≤ 0 (ω < 0 is found at z̄ as ω > 0)
            refined = _refine(B0, B1, float(lam.imag), float(theta0))
            if refined is None:
                continue
            omega, theta = refined
            theta %= 2.0 * math.pi
            if omega <= _OMEGA_FLOOR:
                continue  # ω = 0 would need z = 1, i.e. det(A0 + A1) = 0: excluded
            if any(
                abs(omega - w) <= _DEDUP_TOL * max(1.0, w) and _angle_close(theta, t)
                for w, t in found
            ):
                continue
            found.append((omega, theta))
    return [Crossing(float(w * sigma), float(t), float(t / (w * sigma))) for w, t in found]


def _angle_close(a: float, b: float) -> bool:
    d = abs(a - b) % (2.0 * math.pi)
    return min(d, 2.0 * math.pi - d) <= _DEDUP_TOL


# ---------------------------------------------------------------------------- sweep


def _sweep_mu(A0: np.ndarray, A1: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """μ = 1/λ: eigenvalues of (jωI − A0)⁻¹ A1 for each ω; shape (len(omegas), n).

    λ are the generalized eigenvalues of (jωI − A0, A1); μ = 0 stands for λ = ∞.
    """
    n = A0.shape[0]
    M = 1j * omegas[:, None, None] * np.eye(n) - A0[None, :, :]
    return np.linalg.eigvals(np.linalg.solve(M, np.broadcast_to(A1, M.shape)))


def _sweep_crossings(
    A0: np.ndarray, A1: np.ndarray, points: int, decades: float
) -> tuple[list[Crossing], SweepGrid]:
    from scipy.optimize import brentq

    omega_max = (np.linalg.norm(A0, 2) + np.linalg.norm(A1, 2)) * 1.01
    omega_min = omega_max * 10.0**-decades
    grid = SweepGrid(float(omega_min), float(omega_max), points, _SWEEP_RTOL)
    omegas = np.logspace(math.log10(omega_min), math.log10(omega_max), points)
    # The k-th largest |μ| is a continuous function of ω: each crosses 1 where some
    # generalized eigenvalue λ crosses the unit circle.
    with np.errstate(all="ignore"):
        mags = -np.sort(-np.abs(_sweep_mu(A0, A1, omegas)), axis=1) - 1.0
    crossings: list[Crossing] = []
    for k in range(A0.shape[0]):
        g = mags[:, k]
        ok = np.isfinite(g)
        for i in np.flatnonzero(ok[:-1] & ok[1:] & (np.sign(g[:-1]) != np.sign(g[1:]))):

            def h(w: float, k: int = k) -> float:
                mu = _sweep_mu(A0, A1, np.array([w]))[0]
                return float(-np.sort(-np.abs(mu))[k] - 1.0)

            lo, hi = float(omegas[i]), float(omegas[i + 1])
            w = lo if g[i] == 0.0 else brentq(h, lo, hi, xtol=1e-300, rtol=_SWEEP_RTOL)
            mu = _sweep_mu(A0, A1, np.array([w]))[0]
            m = mu[np.argmin(np.abs(np.abs(mu) - 1.0))]
            theta = float(np.angle(m)) % (2.0 * math.pi)  # λ = 1/μ = e^{−jθ}
            if theta == 0.0 or any(
                abs(w - c.omega_rad_s) <= _DEDUP_TOL * w and _angle_close(theta, c.theta_rad)
                for c in crossings
            ):
                continue  # θ = 0 is excluded (A0 + A1 Hurwitz); a grid-point root seen twice
            crossings.append(Crossing(float(w), theta, theta / float(w)))
    return crossings, grid
