"""Delay-aware gain design: K ∈ R^{2×4} chosen for the radio's delay τ.

Problem. For the delayed loop (11)/(13) with gain K (A0(K), A1(K) of
`tandem.vehicles.joint.rfde_matrices`), minimize over K

    decay     J = τ α(K)
    wander    J = ln(σ(K) / 1 m)
    balanced  J = τ α(K) + ½ ln(σ(K) / 1 m)          (the default)

subject to the delay margin m(K) ≥ R τ (R = `robustness`, ≥ 1), where α(K) is the
spectral abscissa at τ (the real part of the rightmost root of det(sI − A0 − A1 e^{−sτ}))
and σ(K) the predicted stationary RMS of the horizontal error e1 (`tandem.analysis.wander`,
section IV's noise, gusts and drag unless given). τα is the decay per delay (−1: e-fold
per τ); the balanced weight ½ trades a factor e of wander (ln σ changing by 1) against a
change of 2/τ in the decay rate, so at τ = 6.2 s, 0.1 /s of decay is worth a 27 %
change of wander.

Scale. The loop has a time-scale symmetry: K_s = diag(s, s⁴) K diag(1, s, s², s³)⁻¹ moves
every root s_k to s·s_k and divides the margin by s, so τα and m/τ are those of the
normalized gain K̃ = K_τ at delay 1. The decay and the margin are computed for K̃ at
τ = 1 (well scaled at any τ); the wander, which has no such symmetry, for K at τ. The
variables are the entries of K̃ divided by those of the first start.

Derivatives. A simple root s of det M(s, K) = 0, M = sI − A0(K) − A1(K) e^{−sτ}, with
right and left null vectors u, v (M u = 0, v* M = 0) moves as

    ∂s/∂K_ij = −(v* (∂M/∂K_ij) u) / (v* (∂M/∂s) u),   ∂M/∂s = I + τ A1 e^{−sτ},
    ∂M/∂K_ij = B e_i e_jᵀ · (1 for the undelayed entries k22, k23, k24; e^{−sτ} else)

(differentiate M(s(K), K) u(K) = 0 and multiply by v*; u, v are the singular vectors of
the smallest singular value of M(s)). ∂α/∂K is the real part for the rightmost root.
The margin's crossing s = jω at τ_c moves with ∂τ_c/∂K = −Re ∂s/∂K / Re ∂s/∂τ, ∂s/∂τ
= −(v* s A1 e^{−sτ} u) / (v* ∂M/∂s u). The wander's gradient is that of its quadrature
sum (`tandem.analysis.wander.joint_wander_gradient`).

Optimizer. α is not differentiable where two root pairs tie for the rightmost, which is
where its minimizers are; BFGS with a weak-Wolfe line search copes (Lewis and Overton
2013, the spectral-abscissa literature's method: HANSO). The constraint is a log
barrier −μ ln(m/(Rτ(1 + δ)) − 1) (μ = 10⁻³, δ = 10⁻³), so every iterate is feasible.
Starts: each given design (default: the default LQR) time-scaled to margin 1.25 Rτ
(feasible whatever its margin), plus `restarts` random perturbations of the first one
(entries × e^{0.3 N(0,1)}, fixed seed: deterministic). Each start runs BFGS for at most
`iterations` steps; the best result is polished by one more run from it. Rates use the
collocation with N = 16 (68×68) inside the loop; the final roots are computed again by
`rightmost_roots` (N = 16, Newton-refined, residual-checked) and the final margin by the
exact method.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import delay_margin
from tandem.analysis.roots import (
    CharacteristicRoot,
    generator_matrix,
    rightmost_roots,
)
from tandem.analysis.wander import WanderModel, WanderResult, joint_wander, joint_wander_gradient
from tandem.vehicles.joint import JOINT_B, rfde_matrices, validate_gain

__all__ = [
    "FINAL_NODES",
    "OBJECTIVES",
    "DelayDesignResult",
    "delay_aware_design",
    "root_sensitivity",
    "time_scaled_gain",
]

Objective = Literal["decay", "wander", "balanced"]
OBJECTIVES = ("decay", "wander", "balanced")
WANDER_WEIGHT = {"decay": 0.0, "wander": 1.0, "balanced": 0.5}
DECAY_WEIGHT = {"decay": 1.0, "wander": 0.0, "balanced": 1.0}

_LOOP_NODES = 16
# The final roots: N = 16 and Newton; the collocation of `tandem roots` (N = 32) gives the
# same rightmost roots for these designs (tests), at 0.3–0.6 s a call where BLAS threads
# contend on a loaded machine (68×68 eigenvalues stay under 5 ms).
FINAL_NODES = 16
_BARRIER_MU = 1e-3
_BARRIER_SLACK = 1e-3
_START_MARGIN_FACTOR = 1.25
_PERTURBATION = 0.3
_SEED = 12
_WANDER_RTOL = 1e-3
_WANDER_PANELS = 150
_ROOT_CANDIDATES = 6
_ROOT_NEWTON_STEPS = 10
_NOW = np.zeros((2, 4), dtype=bool)
_NOW[1, 1:] = True  # the undelayed entries of K (k22, k23, k24)
_POW = np.array([[1, 0, -1, -2], [4, 3, 2, 1]], dtype=float)  # K̃ = K ∘ τ^_POW


def time_scaled_gain(K, s: float) -> np.ndarray:
    """K_s = diag(s, s⁴) K diag(1, s, s², s³)⁻¹ (2×4): every root times s, margin / s."""
    K = validate_gain(K)
    return K * float(s) ** _POW


@dataclass(frozen=True)
class DelayDesignResult:
    """A delay-aware design and its figures.

    K (2×4); tau_s, robustness, objective as asked; margin_s: exact delay margin;
    roots: the rightmost roots at τ (`rightmost_roots`, N = 16); wander: the
    predicted stationary wander (None if it could not be computed); objective_value: J;
    iterations, evaluations: BFGS steps and function evaluations over all starts;
    wall_time_s; start: which start the design came from.
    """

    K: np.ndarray
    tau_s: float
    robustness: float
    objective: str
    margin_s: float
    roots: tuple[CharacteristicRoot, ...]
    wander: WanderResult | None
    objective_value: float
    iterations: int
    evaluations: int
    wall_time_s: float
    start: str
    starts: tuple[str, ...] = field(default=())

    @property
    def rightmost_per_s(self) -> float:
        """Re of the rightmost root at τ (1/s)."""
        return float(self.roots[0].root.real)

    def gains_dict(self) -> dict:
        """{"K": [[4], [4]]}: what `tandem margin --gains` and `[design] K` read."""
        return {"K": [[float(v) for v in row] for row in self.K]}


def _loop_roots(Kt: np.ndarray) -> list[complex]:
    """The rightmost roots (Im ≥ 0) of K̃ at delay 1, rightmost first: the eigenvalues of
    the collocation with N = 16, the rightmost few refined by Newton's method on det Δ.
    """
    A0, A1 = rfde_matrices(Kt)
    eig = np.linalg.eigvals(generator_matrix(A0, A1, 1.0, _LOOP_NODES))
    eig = eig[np.isfinite(eig) & (eig.imag >= -1e-9)]
    eig = eig[np.argsort(-eig.real)][:_ROOT_CANDIDATES]
    eye = np.eye(4)
    out = []
    for s0 in eig:
        s = complex(s0.real, max(s0.imag, 0.0))
        for _ in range(_ROOT_NEWTON_STEPS):
            e = np.exp(-s)
            try:
                t = np.trace(np.linalg.solve(s * eye - A0 - A1 * e, eye + e * A1))
            except np.linalg.LinAlgError:
                break
            if t == 0.0 or not np.isfinite(t):
                break
            step = 1.0 / t
            s -= step
            if abs(step) <= 1e-12 * (1.0 + abs(s)):
                break
        if np.isfinite(s):
            out.append(s)
    return sorted(out, key=lambda z: -z.real) or [complex(np.max(eig.real))]


def _undelayed_abscissa(Kt: np.ndarray) -> tuple[float, np.ndarray]:
    """(max Re λ(A − B K̃), its gradient (2×4)): dλ = −wᴴ B dK v / (wᴴ v)."""
    import scipy.linalg

    A0, A1 = rfde_matrices(Kt)
    lam, W, V = scipy.linalg.eig(A0 + A1, left=True, right=True)
    i = int(np.argmax(lam.real))
    v, w = V[:, i], W[:, i]
    d = -np.outer(w.conj() @ JOINT_B, v) / (w.conj() @ v)
    return float(lam[i].real), d.real


def _null_vectors(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    U, _, Vh = np.linalg.svd(M)
    return Vh[-1].conj(), U[:, -1]


def root_sensitivity(K, tau_s: float, s: complex) -> tuple[np.ndarray, complex]:
    """(∂s/∂K (2×4 complex), ∂s/∂τ) of a simple root s of det(sI − A0 − A1 e^{−sτ})."""
    K = validate_gain(K)
    A0, A1 = rfde_matrices(K)
    e = np.exp(-s * tau_s)
    M = s * np.eye(4) - A0 - A1 * e
    u, v = _null_vectors(M)
    den = v.conj() @ (np.eye(4) + tau_s * e * A1) @ u
    vB = v.conj() @ JOINT_B  # (2,)
    w = np.where(_NOW, 1.0, e)
    ds_dK = -(vB[:, None] * u[None, :] * w) / den
    ds_dtau = -(v.conj() @ (s * e * A1) @ u) / den
    return ds_dK, complex(ds_dtau)


class _Problem:
    """J(x) and its gradient; x = K̃ / scale (entries of the normalized gain)."""

    def __init__(self, tau_s, robustness, objective, model, scale):
        self.tau = tau_s
        self.R = robustness
        self.model = model
        self.scale = scale
        self.wd = DECAY_WEIGHT[objective]
        self.ww = WANDER_WEIGHT[objective]
        self.evaluations = 0

    def gain(self, x: np.ndarray) -> np.ndarray:
        """Physical K at τ of the variables x."""
        return time_scaled_gain(x.reshape(2, 4) * self.scale, 1.0 / self.tau)

    def margin_normalized(self, Kt: np.ndarray):
        A0, A1 = rfde_matrices(Kt)
        if np.max(np.linalg.eigvals(A0 + A1).real) >= 0.0:
            return -math.inf, None
        res = delay_margin(A0, A1)
        if res.stable_for_all_delays:
            return math.inf, None
        omega, _, tc = res.crossings[0]
        ds_dK, ds_dtau = root_sensitivity(Kt, tc, 1j * omega)
        if ds_dtau.real == 0.0:
            return tc, np.zeros((2, 4))
        return tc, -ds_dK.real / ds_dtau.real

    def decay_normalized(self, Kt: np.ndarray):
        """(α, ∂α/∂K̃, the rightmost roots) of K̃ at delay 1."""
        roots = _loop_roots(Kt)
        s = roots[0]
        ds_dK, _ = root_sensitivity(Kt, 1.0, s)
        return s.real, ds_dK.real, roots

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        Kt = x.reshape(2, 4) * self.scale
        if not np.all(np.isfinite(Kt)):
            return math.inf, np.zeros_like(x)
        m, dm = self.margin_normalized(Kt)
        bound = self.R * (1.0 + _BARRIER_SLACK)
        if not m > bound:
            return math.inf, np.zeros_like(x)
        a0, da0 = _undelayed_abscissa(Kt)
        if not a0 < 0.0:
            return math.inf, np.zeros_like(x)
        J = -_BARRIER_MU * math.log(-a0)
        g = -_BARRIER_MU * da0 / a0
        if math.isfinite(m):
            r = m / bound - 1.0
            J -= _BARRIER_MU * math.log(r)
            g -= _BARRIER_MU * dm / (bound * r)
        a, da, roots = self.decay_normalized(Kt)
        if a >= 0.0:  # cannot happen above the margin, but a collocation may say so
            return math.inf, np.zeros_like(x)
        J += self.wd * a
        g += self.wd * da
        if self.ww:
            K = time_scaled_gain(Kt, 1.0 / self.tau)
            try:
                w, dw = joint_wander_gradient(
                    K, self.tau, self.model, rtol=_WANDER_RTOL, max_panels=_WANDER_PANELS,
                    roots=[r / self.tau for r in roots],
                )  # fmt: skip
            except AnalysisError:
                return math.inf, np.zeros_like(x)
            var = w.rms_m**2
            J += self.ww * 0.5 * math.log(var)
            g += self.ww * 0.5 * (dw / var) * self.tau ** (-_POW)  # dK/dK̃ = τ^−POW
        return J, (g * self.scale).ravel()


def _weak_wolfe(fg, x, f, g, d, c1=1e-4, c2=0.9, max_steps=20):
    """A step t along d meeting the weak Wolfe conditions (bisection and doubling)."""
    lo, hi, t = 0.0, math.inf, 1.0
    gd = float(g @ d)
    for _ in range(max_steps):
        xn = x + t * d
        fn, gn = fg(xn)
        if not (fn <= f + c1 * t * gd):
            hi = t
        elif float(gn @ d) < c2 * gd:
            lo = t
        else:
            return t, xn, fn, gn
        t = 0.5 * (lo + hi) if math.isfinite(hi) else 2.0 * lo
    if lo > 0.0:
        xn = x + lo * d
        fn, gn = fg(xn)
        return lo, xn, fn, gn
    return 0.0, x, f, g


def _bfgs(fg, x0, iterations: int) -> tuple[np.ndarray, float, int]:
    """Minimize fg from x0 (finite there): BFGS on the inverse Hessian, weak Wolfe."""
    x = np.asarray(x0, dtype=float)
    f, g = fg(x)
    if not math.isfinite(f):
        return x, f, 0
    n = x.size
    H = np.eye(n) * (0.1 / max(np.linalg.norm(g), 1e-12))
    it = 0
    for it in range(1, iterations + 1):
        d = -H @ g
        if float(g @ d) >= 0.0:
            H = np.eye(n) * (0.1 / max(np.linalg.norm(g), 1e-12))
            d = -H @ g
        t, xn, fn, gn = _weak_wolfe(fg, x, f, g, d)
        if t == 0.0:
            break
        s, y = xn - x, gn - g
        sy = float(s @ y)
        if sy > 1e-16:
            if it == 1:
                H = np.eye(n) * (sy / float(y @ y))
            rho = 1.0 / sy
            V = np.eye(n) - rho * np.outer(s, y)
            H = V @ H @ V.T + rho * np.outer(s, s)
        small = np.linalg.norm(s) <= 1e-7 * (1.0 + np.linalg.norm(x))
        x, f_old, f, g = xn, f, fn, gn
        if small or abs(f_old - f) <= 1e-10 * (1.0 + abs(f)):
            break
    return x, f, it


def delay_aware_design(
    tau_s: float,
    robustness: float = 1.5,
    objective: Objective = "balanced",
    start=None,
    *,
    wander_model: WanderModel | None = None,
    restarts: int = 1,
    iterations: int = 25,
    rescale: bool = True,
) -> DelayDesignResult:
    """A gain K for delay τ (s): see the module docstring for J, the method and its limits.

    start: None (the default LQR), one K (2×4) or a sequence of them, or (label, K) pairs;
    each must stabilize the loop without delay. rescale: time-scale each start to margin
    1.25·Rτ first (else a start must already meet the margin, or a first phase raises
    its margin). wander_model: the noise and gusts of the wander term (default section
    IV's). restarts, iterations: the random starts and the BFGS steps per start (the
    work is fixed, so the result does not depend on the machine's speed). Raises
    AnalysisError (one line) for τ ≤ 0, robustness < 1, an unknown objective, a
    malformed start, or when no design meets the margin (naming the best margin reached).
    """
    t_start = time.perf_counter()
    try:
        tau_s = float(tau_s)
        robustness = float(robustness)
    except (TypeError, ValueError):
        raise AnalysisError("delay and robustness must be numbers") from None
    if not (math.isfinite(tau_s) and tau_s > 0.0):
        raise AnalysisError(f"delay must be positive and finite, got {tau_s:g} s")
    if not (math.isfinite(robustness) and robustness >= 1.0):
        raise AnalysisError(f"robustness must be at least 1, got {robustness:g}")
    if objective not in OBJECTIVES:
        raise AnalysisError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    model = WanderModel() if wander_model is None else wander_model
    starts = _starts(start)
    bound = robustness * tau_s

    # normalized starts, each feasible for the margin
    normalized: list[tuple[str, np.ndarray]] = []
    best_margin = -math.inf
    for label, K in starts:
        Kt = time_scaled_gain(K, tau_s)
        A0, A1 = rfde_matrices(Kt)
        if np.max(np.linalg.eigvals(A0 + A1).real) >= 0.0:
            raise AnalysisError(f"start {label} does not stabilize the loop without delay")
        m = delay_margin(A0, A1).delay_margin_s  # of K̃, in units of τ
        name = label
        if rescale and math.isfinite(m):
            Kt = time_scaled_gain(Kt, m / (_START_MARGIN_FACTOR * robustness))
            name = f"{label} time-scaled ×{m / (_START_MARGIN_FACTOR * robustness):.3g}"
        normalized.append((name, Kt))
        best_margin = max(best_margin, m * tau_s)
    scale = np.maximum(np.abs(normalized[0][1]), 1e-3 * np.max(np.abs(normalized[0][1])))
    problem = _Problem(tau_s, robustness, objective, model, scale)
    rng = np.random.default_rng(_SEED)
    base = normalized[0][1]
    for k in range(restarts):
        noise = np.exp(_PERTURBATION * rng.standard_normal((2, 4)))
        normalized.append((f"perturbation {k + 1} of {normalized[0][0]}", base * noise))

    total_it = 0
    best: tuple[float, np.ndarray, str] | None = None
    for label, Kt in normalized:
        x0 = (Kt / scale).ravel()
        f0, _ = problem(x0)
        if not math.isfinite(f0):
            x0, m_reached = _phase_one(problem, x0, iterations)
            best_margin = max(best_margin, m_reached * tau_s)
            if x0 is None:
                continue
        x, f, it = _bfgs(problem, x0, iterations)
        total_it += it
        if math.isfinite(f) and (best is None or f < best[0]):
            best = (f, x, label)
    if best is None:
        raise AnalysisError(
            f"no feasible design: the best delay margin reached is {best_margin:.4g} s, "
            f"below {robustness:g} × {tau_s:g} s = {bound:.4g} s"
        )
    x, f, it = _bfgs(problem, best[1], iterations)  # polish the best
    total_it += it
    if f < best[0]:
        best = (f, x, best[2])
    f, x, label = best
    K = problem.gain(x)
    A0, A1 = rfde_matrices(K)
    margin = delay_margin(A0, A1).delay_margin_s
    if not margin >= bound:
        raise AnalysisError(
            f"no feasible design: the best delay margin reached is {margin:.4g} s, "
            f"below {robustness:g} × {tau_s:g} s = {bound:.4g} s"
        )
    roots = rightmost_roots(A0, A1, tau_s, count=6, nodes=FINAL_NODES)
    try:
        wander = joint_wander(K, tau_s, model)
    except AnalysisError:
        wander = None
    J = _objective_value(objective, tau_s, roots, wander)
    return DelayDesignResult(
        K=K,
        tau_s=tau_s,
        robustness=robustness,
        objective=objective,
        margin_s=float(margin),
        roots=roots,
        wander=wander,
        objective_value=J,
        iterations=total_it,
        evaluations=problem.evaluations,
        wall_time_s=time.perf_counter() - t_start,
        start=label,
        starts=tuple(lbl for lbl, _ in normalized),
    )


def _objective_value(objective, tau_s, roots, wander) -> float:
    a = tau_s * roots[0].root.real
    if objective == "decay":
        return a
    w = math.log(wander.rms_m) if wander is not None else math.nan
    return DECAY_WEIGHT[objective] * a + WANDER_WEIGHT[objective] * w


def _phase_one(problem: _Problem, x0: np.ndarray, iterations: int):
    """Raise the normalized margin of x0 above R(1 + 2δ) by BFGS on −m/R (at most
    `iterations` steps); returns (x or None, the best normalized margin reached).
    """
    target = problem.R * (1.0 + 2.0 * _BARRIER_SLACK)
    best = [-math.inf, None]

    def fg(x):
        problem.evaluations += 1
        Kt = x.reshape(2, 4) * problem.scale
        m, dm = problem.margin_normalized(Kt)
        if m == -math.inf:
            return math.inf, np.zeros_like(x)
        if m > best[0]:
            best[0], best[1] = m, x.copy()
        if m >= target or dm is None:
            return -2.0, np.zeros_like(x)
        return -m / problem.R, -(dm * problem.scale).ravel() / problem.R

    _bfgs(fg, x0, iterations)
    if best[0] >= target:
        return best[1], best[0]
    return None, best[0]


def _starts(start) -> list[tuple[str, np.ndarray]]:
    if start is None:
        from tandem.vehicles.design import lqr_design

        return [("default LQR", lqr_design().gain)]
    items = start
    try:
        if np.asarray(start, dtype=float).ndim == 2:
            items = [start]  # one matrix
    except (TypeError, ValueError):
        pass  # a sequence of matrices or of (label, K) pairs
    out = []
    for i, item in enumerate(items):
        if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
            label, K = item
        else:
            label, K = f"start {i + 1}", item
        try:
            out.append((label, validate_gain(K)))
        except ValueError as exc:
            raise AnalysisError(f"start {label}: {exc}") from None
    if not out:
        raise AnalysisError("no starting design given")
    return out
