"""Simulation of the linear RFDE (11)  ẋ(t) = A0 x(t) + A1 x(t − τ)  from an initial function.

Classical RK4 on a uniform grid t_k = k·dt with τ = m·dt (m a whole number, checked), so
every delayed argument of a stage is either a grid point or the midpoint of a grid
interval. Grid values are stored with the one-sided derivatives ẋ(t_k⁻), ẋ(t_k⁺); the
midpoint value comes from the cubic Hermite interpolant on that interval,

    x(t_j + dt/2) ≈ (x_j + x_{j+1})/2 + dt (ẋ_j⁺ − ẋ_{j+1}⁻)/8,

which is fourth-order accurate, as is RK4, so the global error is O(dt⁴).

Initial functions (`history`):

- ``"zero"``: x(θ) = 0 for θ ∈ [−τ, 0) and x(0) = x0. This is the project's choice for
  t < τ: before the peer's first sample is due, each vehicle applies no delayed term.
  The jump of x at θ = 0 makes ẋ jump at t = τ, which is a grid point; each RK4 step
  sees only one side of it (the stage at the end of the step uses x(0⁻) = 0).
- ``"constant"``: x(θ) = x0 for θ ∈ [−τ, 0].

Because the equation is linear, one RK4 step is x_{k+1} = R x_k + h(S1 u1 + S2 u2 + S4 u4)
with u = A1 x(· − τ) at the start, middle and end of the step; the forcing of a whole
block of m steps is known before the block starts, so it is computed vectorized and only
the recursion x_{k+1} = R x_k + g_k is a Python loop.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import check_rfde_matrices

__all__ = ["History", "simulate_rfde"]

History = Literal["zero", "constant"]

_GRID_TOL = 1e-9  # relative tolerance for τ and the duration to be whole numbers of steps
# Below this many steps per delay, blocks of m steps cost more than a per-step loop.
_SHORT_DELAY_STEPS = 16


def _whole_steps(name: str, value_s: float, dt_s: float) -> int:
    m = round(value_s / dt_s)
    if abs(m * dt_s - value_s) > _GRID_TOL * max(value_s, dt_s):
        raise AnalysisError(
            f"{name} = {value_s!r} s is not a whole number of steps dt_s = {dt_s!r} s"
        )
    return int(m)


def _lag_recurrence(
    X: np.ndarray,
    *,
    k0: int,
    K: int,
    m: int,
    R: np.ndarray,
    A0: np.ndarray,
    A1: np.ndarray,
    S1: np.ndarray,
    S2: np.ndarray,
    S4: np.ndarray,
    h: float,
) -> None:
    """Fill X[k0+1..K] in place by the same RK4/Hermite step written as a lag recurrence.

    Valid for k ≥ 2m, where ẋ(t_j⁺) = ẋ(t_j⁻) = A0 x_j + A1 x_{j−m} for every grid value the
    Hermite midpoint uses:  x_{k+1} = R x_k + P0 x_{k−m} + P1 x_{k−m+1} + Q (x_{k−2m} − x_{k−2m+1}).
    """
    G1, G2, G4 = S1 @ A1, S2 @ A1, S4 @ A1
    P0 = G1 + G2 / 2.0 + (h / 8.0) * G2 @ A0
    P1 = G2 / 2.0 + G4 - (h / 8.0) * G2 @ A0
    Q = (h / 8.0) * G2 @ A1
    W = np.hstack([R, P0, P1, Q, -Q])  # (n, 5n)
    offsets = np.array([0, -m, -m + 1, -2 * m, -2 * m + 1])
    for k in range(k0, K):
        X[k + 1] = W @ X[k + offsets].ravel()


def simulate_rfde(
    A0,
    A1,
    tau_s: float,
    x0,
    duration_s: float,
    *,
    dt_s: float = 1e-3,
    history: History = "zero",
) -> tuple[np.ndarray, np.ndarray]:
    """Solve ẋ = A0 x + A1 x(t − τ) on [0, duration_s] from x(0) = x0.

    A0, A1: (n, n); x0: (n,); tau_s and duration_s must be whole multiples of dt_s.
    history: "zero" (x = 0 on [−τ, 0)) or "constant" (x = x0 on [−τ, 0]).
    Returns (t, X): t of shape (K + 1,) with t[k] = k·dt_s, X of shape (K + 1, n).
    Raises AnalysisError for malformed input.
    """
    A0, A1 = check_rfde_matrices(A0, A1, require_stable=False)
    n = A0.shape[0]
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (n,):
        raise AnalysisError(f"x0 must have shape ({n},), got {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise AnalysisError("x0 contains NaN or infinite entries")
    for name, v in (("tau_s", tau_s), ("duration_s", duration_s), ("dt_s", dt_s)):
        if not (isinstance(v, int | float | np.floating | np.integer) and math.isfinite(v)):
            raise AnalysisError(f"{name} must be a finite number, got {v!r}")
    if dt_s <= 0.0:
        raise AnalysisError(f"dt_s must be positive, got {dt_s}")
    if tau_s < 0.0:
        raise AnalysisError(f"tau_s must be non-negative, got {tau_s}")
    if duration_s < 0.0:
        raise AnalysisError(f"duration_s must be non-negative, got {duration_s}")
    if history not in ("zero", "constant"):
        raise AnalysisError(f"history must be 'zero' or 'constant', got {history!r}")
    m = _whole_steps("tau_s", float(tau_s), float(dt_s))
    K = _whole_steps("duration_s", float(duration_s), float(dt_s))
    h = float(dt_s)
    t = np.arange(K + 1) * h
    X = np.empty((K + 1, n))
    X[0] = x0

    # One RK4 step of x' = A0 x + u(t):  x+ = R x + S1 u1 + S2 u2 + S4 u4, from expanding
    # k1..k4 with u1 = u(t_k), u2 = u(t_k + h/2) (stages 2 and 3), u4 = u(t_k + h).
    eye = np.eye(n)
    hA = h * A0
    hA2 = hA @ hA
    hA3 = hA2 @ hA
    R = eye + hA + hA2 / 2.0 + hA3 / 6.0 + hA2 @ hA2 / 24.0
    S1 = h / 6.0 * (eye + hA + hA2 / 2.0 + hA3 / 4.0)
    S2 = h / 6.0 * (4.0 * eye + 2.0 * hA + hA2 / 2.0)
    S4 = h / 6.0 * eye

    if m == 0:
        M = A0 + A1
        hM = h * M
        hM2 = hM @ hM
        P = eye + hM + hM2 / 2.0 + hM2 @ hM / 6.0 + hM2 @ hM2 / 24.0
        x = x0.copy()
        for k in range(K):
            x = P @ x
            X[k + 1] = x
        return t, X

    # Grid values and one-sided derivatives: F_plus[k] = ẋ(t_k⁺), F_minus[k] = ẋ(t_k⁻).
    # They differ only where x(t − τ) jumps, i.e. at t = τ for the zero history. On the
    # history interval the stages see x(θ) = x_hist for θ < 0, including x(0⁻).
    F_plus = np.empty((K + 1, n))
    F_minus = np.empty((K + 1, n))
    x_hist = np.zeros(n) if history == "zero" else x0.copy()
    F_plus[0] = A0 @ x0 + A1 @ x_hist
    F_minus[0] = F_plus[0]  # never used: interval j = −1 is history
    G1, G2, G4 = (S1 @ A1).T, (S2 @ A1).T, (S4 @ A1).T
    A0t, A1t = A0.T, A1.T
    k0 = 0
    while k0 < K:
        if m <= _SHORT_DELAY_STEPS and k0 >= 2 * m:
            _lag_recurrence(X, k0=k0, K=K, m=m, R=R, A0=A0, A1=A1, S1=S1, S2=S2, S4=S4, h=h)
            break
        # Steps k0..k1−1; the delayed interval of step k is j = k − m < k0: all known.
        k1 = min(k0 + m, K)
        j = np.arange(k0, k1) - m
        past = j >= 0
        xs = np.broadcast_to(x_hist, (k1 - k0, n)).copy()  # x((t_k − τ)⁺)
        xm = xs.copy()  # x(t_k + h/2 − τ)
        xe = xs.copy()  # x((t_{k+1} − τ)⁻)
        if np.any(past):
            jp = j[past]
            xs[past] = X[jp]
            xe[past] = X[jp + 1]
            xm[past] = 0.5 * (X[jp] + X[jp + 1]) + h * (F_plus[jp] - F_minus[jp + 1]) / 8.0
        g = xs @ G1 + xm @ G2 + xe @ G4
        x = X[k0]
        for i in range(k1 - k0):
            x = R @ x + g[i]
            X[k0 + 1 + i] = x
        Xn = X[k0 + 1 : k1 + 1]
        F_minus[k0 + 1 : k1 + 1] = Xn @ A0t + xe @ A1t
        jn = j + 1  # x((t_{k+1} − τ)⁺): a grid value once jn ≥ 0 (X[0] = x0 at jn = 0)
        xr = np.where((jn >= 0)[:, None], X[np.maximum(jn, 0)], x_hist[None, :])
        F_plus[k0 + 1 : k1 + 1] = Xn @ A0t + xr @ A1t
        k0 = k1
    return t, X
