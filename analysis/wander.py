"""Predicted stationary wander: the RMS of the horizontal error e1 under noise and gusts.

The joint error of one axis obeys the RFDE (11) driven by stationary inputs,

    ξ̇(t) = A0 ξ(t) + A1 ξ(t − τ) + Σ_p (inputs),

so its stationary covariance is the squared H2 norm of the delay system from unit white
noise to e1 (Parseval):

    var e1 = (1/π) ∫_0^∞ Σ_p |cᵀ (jωI − A0 − A1 e^{−jωτ})⁻¹ b_p(ω)|² dω,   c = e_0,

where b_p(ω) is input p's column, its forming filter included (`stationary_variance`).

Method. Composite Gauss–Kronrod (G7/K15) on [0, Ω] with Ω = π/Δt (the control rate's
Nyquist frequency: above it the sampled noise has no power), globally adaptive: panels
are bisected until the sum of |K15 − G7| over panels, the error estimate (that of the
embedded 7-point Gauss rule, so an upper estimate for K15), is below rtol times the
integral. The first breakpoints are log-spaced (4 per decade from 10⁻⁶ Ω) and placed
around each of the rightmost characteristic roots a + jb (at b and b ± |a|·{½, 2, 8,
32}), where the integrand has a Lorentzian peak of half-width |a|. The tail beyond Ω is
added from the integrand's asymptote C/ω² (C/Ω), with C/Ω · (‖A0‖ + ‖A1‖)/Ω, a bound of
the asymptote's next term, counted in the error estimate.

The noise model of the joint system (`joint_wander`), per axis (x shown), as the
built-in controllers of `tandem.vehicles.controllers` form their inputs:

- The controllers use the measured joint state ξ + n, n = [n_e, n_v, g θ̃, g n_r]:
  n_e = n_x − n_X (quadrotor and UGV position noise, the same samples in both halves of
  (13)), n_v the velocity noise, θ̃ the attitude estimate's error (ẍ is formed as
  z1 sin θ̂ ≈ g θ̂; the complementary filter gives θ̃' = −L θ̃ + L n_θ + n_θ̇) and n_r
  the rate noise (x⁽³⁾ ≈ g θ̇_m). Each white sequence of σ per sample at the control
  period Δt is white noise of intensity σ² Δt. The law is u = −K_now (ξ + n)(t) −
  K_del (ξ + n)(t − τ), so noise enters through −B (K_now + K_del e^{−jωτ}).
- Gusts: the Dryden forming filter of the axis (u for x, v for y, unit white noise in)
  through drag. Drag −k |v_air| v_air (v_air = v − gust) is replaced by its statistical
  linearization about the quadrotor at rest, k c (gust_x − ẋ) with c = E[∂(|z| z_x)/∂z_x]
  over the Gaussian gust z (Stein's lemma: the least-squares linear fit), which adds
  the damping −k c to the ẋ row of A0. The steady part of the drag of a mean wind gives
  a constant offset of e1, included in the RMS.

Neglected (each second order at the stationary point): the UGV heading noise (it turns
the commanded velocity by the heading error: Ẋ = v̄x cos n_θ + v̄y sin n_θ), products of
noise and state in the feedback linearization (3), the quadrotor's velocity in the drag's
linearization point, the drag's non-linear residual (for zero mean wind 15 % of its
variance, spread to higher frequencies), and the sampled-data effects of the 1 kHz loop
(of order ω Δt at the loop's frequencies ω ≲ 1 rad/s).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import check_rfde_matrices
from tandem.vehicles.joint import JOINT_B, rfde_matrices, validate_gain
from tandem.vehicles.sensors import NoiseParams
from tandem.vehicles.wind import DrydenParams, dryden_scales

__all__ = [
    "DEFAULT_RTOL",
    "WanderModel",
    "WanderResult",
    "drag_linearization",
    "joint_wander",
    "stationary_variance",
]

DEFAULT_RTOL = 1e-6
_MAX_ROUNDS = 40
_MAX_PANELS = 4000
_GAUSS_HERMITE_POINTS = 40

# Gauss–Kronrod 7/15 on [−1, 1] (QUADPACK qk15): Kronrod nodes (the odd ones are Gauss's).
_XGK = np.array([
    0.991455371120812639206854697526329, 0.949107912342758524526189684047851,
    0.864864423359769072789712788640926, 0.741531185599394439863864773280788,
    0.586087235467691130294144845693013, 0.405845151377397166906606412076961,
    0.207784955007898467600689403773245, 0.0,
])  # fmt: skip
_WGK = np.array([
    0.022935322010529224963732008058970, 0.063092092629978553290700663189204,
    0.104790010322250183839876322541518, 0.140653259715525918745189590510238,
    0.169004726639267902826583426598550, 0.190350578064785409913256402421014,
    0.204432940075298892414161999234649, 0.209482141084727828012999174891714,
])  # fmt: skip
_WG = np.array([
    0.129484966168869693270611432679082, 0.279705391489276667901467771423780,
    0.381830050505118944950369775488975, 0.417959183673469387755102040816327,
])  # fmt: skip
_NODES = np.concatenate([-_XGK[:-1], _XGK[::-1]])  # 15 nodes, increasing
_WK = np.concatenate([_WGK[:-1], _WGK[::-1]])
_WG15 = np.zeros(15)
_WG15[[1, 3, 5, 7, 9, 11, 13]] = np.concatenate([_WG[:3], [_WG[3]], _WG[2::-1]])

Inputs = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class QuadratureResult:
    """∫_0^∞ F(ω) dω / π as computed: value, estimated absolute error, nodes used."""

    value: float
    abs_error: float
    nodes: np.ndarray  # (m,) rad/s, the Kronrod nodes of the final panels
    weights: np.ndarray  # (m,) the matching weights (value = Σ w F / π + tail / π)
    tail: float  # the asymptotic tail beyond omega_max (in the value, before the 1/π)
    panels: int


def _integrand(A0, A1, tau_s, inputs: Inputs, c, omega):
    """F(ω) = Σ_p |cᵀ M(jω)⁻¹ b_p(ω)|² for the array omega; also y = M^{-T} c and T."""
    n = A0.shape[0]
    s = 1j * omega
    M = s[:, None, None] * np.eye(n) - A0 - A1 * np.exp(-s * tau_s)[:, None, None]
    y = np.linalg.solve(np.swapaxes(M, 1, 2), np.broadcast_to(c, (len(omega), n))[..., None])
    y = y[..., 0]
    b = inputs(omega)  # (m, n, p)
    T = np.einsum("mn,mnp->mp", y, b)
    return np.sum(T.real**2 + T.imag**2, axis=1), M, y, b, T


def _rightmost(A0, A1, tau_s) -> list[complex]:
    from tandem.analysis.roots import rightmost_roots

    if tau_s == 0.0:
        return [complex(z) for z in np.linalg.eigvals(A0 + A1)]
    return [r.root for r in rightmost_roots(A0, A1, tau_s, count=12, nodes=16)]


def _breakpoints(roots, omega_max):
    pts = [0.0, *np.geomspace(1e-6 * omega_max, omega_max, 24 + 1)]
    for s in roots:
        b, a = abs(s.imag), max(abs(s.real), 1e-12)
        pts.append(b)
        for k in (0.5, 2.0, 8.0, 32.0):
            pts.extend((b - k * a, b + k * a))
    return np.unique(np.clip(np.asarray(pts, dtype=float), 0.0, omega_max))


def stationary_variance(
    A0,
    A1,
    tau_s: float,
    inputs: Inputs,
    omega_max: float,
    *,
    c=None,
    tail_coefficient: float = 0.0,
    rtol: float = DEFAULT_RTOL,
    roots=None,
    max_panels: int = _MAX_PANELS,
) -> QuadratureResult:
    """Stationary variance of cᵀx for ẋ = A0 x + A1 x(t − τ) + Σ_p b_p w_p (unit white w_p).

    A0, A1: n×n with every root of det(sI − A0 − A1 e^{−sτ}) in the open left half plane
    (else the variance is infinite: AnalysisError, from the rightmost roots, N = 16).
    inputs(omega) → (m, n, p) complex: column p is b_p(ω), its forming filter included.
    omega_max: upper limit of the quadrature; tail_coefficient: C of the integrand's
    asymptote F ≈ C/ω² beyond it (tail C/Ω). c: the output row (default e_0).
    roots: the rightmost characteristic roots if known (breakpoints and the stability
    check; else computed); max_panels: stop refining past this many panels.
    Returns the variance (value), its estimated absolute error (the panels' |K15 − G7|
    plus the tail times (‖A0‖ + ‖A1‖)/Ω) and the final nodes and weights.
    """
    A0, A1 = check_rfde_matrices(A0, A1, require_stable=False)
    n = A0.shape[0]
    c = np.eye(n)[0] if c is None else np.asarray(c, dtype=float)
    roots = _rightmost(A0, A1, tau_s) if roots is None else list(roots)
    right = max(roots, key=lambda z: z.real)
    if right.real >= 0.0:
        raise AnalysisError(
            f"the loop is not stable at τ = {tau_s:g} s (rightmost root {right:.4g}): "
            "no stationary variance"
        )
    edges = _breakpoints(roots, omega_max)
    lo, hi = edges[:-1], edges[1:]
    done_val, done_err = 0.0, 0.0
    done_nodes: list[np.ndarray] = []
    done_w: list[np.ndarray] = []
    total_val = total_err = math.inf
    for _ in range(_MAX_ROUNDS):
        half = 0.5 * (hi - lo)
        mid = 0.5 * (hi + lo)
        nodes = (mid[:, None] + half[:, None] * _NODES[None, :]).ravel()
        with np.errstate(all="ignore"):
            F = _integrand(A0, A1, tau_s, inputs, c, nodes)[0].reshape(len(lo), 15)
        if not np.all(np.isfinite(F)):
            raise AnalysisError("the wander integrand is not finite (a root on the axis?)")
        k15 = half * (F @ _WK)
        g7 = half * (F @ _WG15)
        err = np.abs(k15 - g7)
        total_val = done_val + float(np.sum(k15))
        total_err = done_err + float(np.sum(err))
        tol = rtol * abs(total_val + tail_coefficient / omega_max)
        if total_err <= tol or len(lo) > max_panels:
            done_nodes.append(nodes)
            done_w.append((half[:, None] * _WK[None, :]).ravel())
            break
        # bisect the panels above their share of the tolerance; keep the others
        split = err > tol / (len(lo) + 1)
        keep = ~split
        done_val += float(np.sum(k15[keep]))
        done_err += float(np.sum(err[keep]))
        done_nodes.append((mid[keep, None] + half[keep, None] * _NODES[None, :]).ravel())
        done_w.append((half[keep, None] * _WK[None, :]).ravel())
        lo, hi = lo[split], hi[split]
        lo, hi = np.concatenate([lo, 0.5 * (lo + hi)]), np.concatenate([0.5 * (lo + hi), hi])
    tail = tail_coefficient / omega_max
    # the asymptote's next terms are smaller by (‖A0‖ + ‖A1‖)/ω: a bound of the tail's error
    tail_err = tail * min(1.0, (np.linalg.norm(A0, 2) + np.linalg.norm(A1, 2)) / omega_max)
    return QuadratureResult(
        value=(total_val + tail) / math.pi,
        abs_error=(total_err + tail_err) / math.pi,
        nodes=np.concatenate(done_nodes),
        weights=np.concatenate(done_w),
        tail=tail,
        panels=int(sum(len(x) for x in done_nodes) // 15),
    )


# ---------------------------------------------------------------------- the joint system


@dataclass(frozen=True)
class WanderModel:
    """The stationary inputs of the joint loop (see the module docstring).

    noise: σ per sample of the measurements (None: no noise); wind: the Dryden gusts
    (None: still air); drag_per_mass_1pm: k = ½ρCdA/m (0: no drag, so gusts do nothing);
    control_dt_s: the period at which noise is sampled; attitude_crossover_radps: L of
    the quadrotor's complementary filter; gravity_mps2: g (ẍ ≈ g θ̂ about hover).
    The defaults are section IV's (the scenario seed-delay-*).
    """

    noise: NoiseParams | None = NoiseParams()
    wind: DrydenParams | None = DrydenParams()
    drag_per_mass_1pm: float = 0.5 * 1.225 * 0.5 * 0.2027 / 1.5
    control_dt_s: float = 1e-3
    attitude_crossover_radps: float = 1.0
    gravity_mps2: float = 9.81

    @classmethod
    def from_scenario(cls, sc) -> WanderModel:
        """The model of a scenario (`tandem.sitl.scenario.Scenario`, read by attribute:
        noise_on/noise, wind_on/wind, drag_on/quad, control_dt_s, estimator)."""
        return cls(
            noise=sc.noise if sc.noise_on else None,
            wind=sc.wind if sc.wind_on else None,
            drag_per_mass_1pm=sc.quad.drag_per_mass_1pm if sc.drag_on else 0.0,
            control_dt_s=sc.control_dt_s,
            attitude_crossover_radps=sc.estimator.attitude_crossover_radps,
            gravity_mps2=sc.quad.gravity_mps2,
        )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.control_dt_s) and self.control_dt_s > 0.0):
            raise AnalysisError(f"control_dt_s must be positive, got {self.control_dt_s}")
        if not self.attitude_crossover_radps > 0.0:
            raise AnalysisError("attitude_crossover_radps must be positive")
        if not self.drag_per_mass_1pm >= 0.0:
            raise AnalysisError("drag_per_mass_1pm must be non-negative")


@dataclass(frozen=True)
class WanderResult:
    """Predicted stationary RMS of e1: per axis, horizontal, and how it was computed.

    rms_m: √(E e1x² + E e1y²), the horizontal error's RMS; rms_x_m, rms_y_m per axis;
    abs_error_m: the estimated error of rms_m from the quadrature; contributions_m2:
    each input's share of the variance summed over both axes (m²); offset_m: the e1
    offset of the mean wind's drag per axis.
    """

    rms_m: float
    rms_x_m: float
    rms_y_m: float
    abs_error_m: float
    contributions_m2: dict[str, float]
    offset_m: tuple[float, float]
    drag_gain: tuple[float, float]  # c of the statistical linearization, x and y (m/s)


@functools.lru_cache(maxsize=16)
def drag_linearization(wind: DrydenParams) -> tuple[np.ndarray, np.ndarray]:
    """(c, f0): per axis x, y, the gain c = E[∂(|z| z_i)/∂z_i] and the mean E[|z| z_i]
    over the Gaussian air velocity z = gust ~ N(mean wind, diag σ²) (Gauss–Hermite,
    40 points per axis), so drag ≈ k (f0 + c (gust_i − mean_i − ẋ_i)).
    """
    (su, sv, sw), _ = dryden_scales(wind)
    x, w = np.polynomial.hermite_e.hermegauss(_GAUSS_HERMITE_POINTS)
    w = w / w.sum()
    m = np.asarray(wind.mean_wind_mps, dtype=float)
    zx = m[0] + su * x[:, None, None]
    zy = m[1] + sv * x[None, :, None]
    zz = m[2] + sw * x[None, None, :]
    W = w[:, None, None] * w[None, :, None] * w[None, None, :]
    r = np.sqrt(zx**2 + zy**2 + zz**2)
    with np.errstate(all="ignore"):
        rr = np.where(r > 0.0, r, 1.0)
        cx = np.sum(W * (r + np.where(r > 0.0, zx**2 / rr, 0.0)))
        cy = np.sum(W * (r + np.where(r > 0.0, zy**2 / rr, 0.0)))
    fx = np.sum(W * r * zx)
    fy = np.sum(W * r * zy)
    c, f0 = np.array([cx, cy]), np.array([fx, fy])
    c.setflags(write=False)
    f0.setflags(write=False)
    return c, f0


def _dryden_filter(wind: DrydenParams, axis: int, omega: np.ndarray) -> np.ndarray:
    """H(jω) of the Dryden forming filter of gust u (axis 0) or v (axis 1)."""
    (su, sv, _), (lu, lv, _) = dryden_scales(wind)
    s = 1j * omega
    V = wind.airspeed_mps
    if axis == 0:
        t = lu / V
        return su * math.sqrt(2.0 * t) / (1.0 + t * s)
    t = lv / V
    return sv * math.sqrt(t) * (1.0 + math.sqrt(3.0) * t * s) / (1.0 + t * s) ** 2


def _delay_weights(tau_s: float, omega: np.ndarray) -> np.ndarray:
    """W (m, 2, 4): 1 on the undelayed entries of K (row 1, columns 1..3), e^{−jωτ} else."""
    e = np.exp(-1j * omega * tau_s)
    W = np.broadcast_to(e[:, None, None], (len(omega), 2, 4)).copy()
    W[:, 1, 1:] = 1.0
    return W


def _noise_shapes(model: WanderModel) -> tuple[list[str], list[Callable], float]:
    """Names, f_p(ω) → (m, 4) (source p's white noise into the measured ξ), and the
    per-sample variances of the e1 row's 1/ω asymptote (for the tail)."""
    if model.noise is None:
        return [], [], 0.0
    p, dt = model.noise, model.control_dt_s
    g, L = model.gravity_mps2, model.attitude_crossover_radps
    q_e = math.sqrt(2.0 * dt) * p.position_m  # n_x − n_X: two independent sensors
    q_v = math.sqrt(dt) * p.velocity_mps
    q_a = math.sqrt(dt) * p.angle_rad
    q_r = math.sqrt(dt) * p.rate_radps

    def shape(entries):
        def f(om):
            out = np.zeros((len(om), 4), dtype=complex)
            for i, fun in entries:
                out[:, i] = fun(om)
            return out

        return f

    shapes = [
        shape([(0, lambda om: q_e)]),
        shape([(1, lambda om: q_v)]),
        shape([(2, lambda om: q_a * g * L / (1j * om + L))]),  # g θ̃ from the angle noise
        shape([(2, lambda om: q_r * g / (1j * om + L)), (3, lambda om: q_r * g)]),
    ]
    return ["position", "velocity", "angle", "rate"], shapes, 0.0


def _tail(K: np.ndarray, model: WanderModel) -> float:
    """C of F ≈ C/ω² at large ω (one axis): only the UGV's row reaches e1 through one
    integrator, F ≈ Σ_p |K[0, :] f_p(∞)|² / ω²."""
    if model.noise is None:
        return 0.0
    p, dt = model.noise, model.control_dt_s
    g = model.gravity_mps2
    return dt * (
        2.0 * (K[0, 0] * p.position_m) ** 2
        + (K[0, 1] * p.velocity_mps) ** 2
        + (K[0, 3] * g * p.rate_radps) ** 2
    )


def _gust_shape(model: WanderModel, axis: int, kc: float) -> Callable:
    wind = model.wind

    def gust(om):
        out = np.zeros((len(om), 4), dtype=complex)
        out[:, 1] = kc * _dryden_filter(wind, axis, om)
        return out

    return gust


def _inputs(K, tau_s, meas, weights, direct) -> Inputs:
    """Columns −w_p B (K∘W) f_p(ω) for the measurement noises, then the direct inputs."""

    def inputs(om: np.ndarray) -> np.ndarray:
        KW = K[None, :, :] * _delay_weights(tau_s, om)  # (m, 2, 4)
        cols = [
            -w * (np.einsum("mjk,mk->mj", KW, f(om)) @ JOINT_B.T)
            for f, w in zip(meas, weights, strict=True)
        ]
        cols += [g(om) for g in direct]
        return np.stack(cols, axis=2)

    return inputs


@dataclass
class _Integral:
    value: float
    error: float
    columns: dict[str, float]  # variance of each input column
    grad: np.ndarray | None  # d value / dK (2, 4)


def _integrate(K, A0, tau_s, model, names, meas, weights, direct_names, direct, tail, rtol,
               want_gradient, roots=None, max_panels=_MAX_PANELS) -> _Integral:  # fmt: skip
    A1 = rfde_matrices(K)[1]
    omega_max = math.pi / model.control_dt_s
    inputs = _inputs(K, tau_s, meas, weights, direct)
    q = stationary_variance(A0, A1, tau_s, inputs, omega_max, tail_coefficient=tail, rtol=rtol,
                            roots=roots, max_panels=max_panels)  # fmt: skip
    om, w = q.nodes, q.weights
    _, M, y, b, T = _integrand(A0, A1, tau_s, inputs, np.eye(4)[0], om)
    cols = {
        name: float(np.sum(w * (T[:, i].real ** 2 + T[:, i].imag ** 2)) / math.pi)
        for i, name in enumerate([*names, *direct_names])
    }
    grad = None
    if want_gradient:
        # M and the noise columns depend on K through B (K∘W): with x_p = M⁻¹ b_p and f_p
        # the column's measurement shaping (0 for the direct inputs),
        # dT_p/dK_ij = −(yᵀB)_i W_ij (x_p + w_p f_p)_j, y = M^{−T} e_0
        x = np.linalg.solve(M, b)  # (m, 4, p)
        f = np.zeros_like(x)
        for i, (fun, wt) in enumerate(zip(meas, weights, strict=True)):
            f[:, :, i] = wt * fun(om)
        yB = y @ JOINT_B  # (m, 2)
        W = _delay_weights(tau_s, om)
        dT = -yB[:, None, :, None] * W[:, None, :, :] * np.swapaxes(x + f, 1, 2)[:, :, None, :]
        dF = 2.0 * np.sum((np.conj(T)[:, :, None, None] * dT).real, axis=1)  # (m, 2, 4)
        grad = np.einsum("m,mij->ij", w, dF) / math.pi
    return _Integral(q.value, q.abs_error, cols, grad)


def joint_wander(
    K, tau_s: float, model: WanderModel | None = None, *, rtol: float = DEFAULT_RTOL
) -> WanderResult:
    """Predicted stationary RMS of e1 for gain K (2×4) at delay τ (s) under `model`.

    Both axes share K and the noise; they differ in their gust filter (Dryden u for x,
    v for y). Raises AnalysisError for τ < 0, malformed K, or a loop unstable at τ.
    """
    return _joint(K, tau_s, model, rtol, want_gradient=False)[0]


def joint_wander_gradient(
    K,
    tau_s: float,
    model: WanderModel | None = None,
    *,
    rtol: float = 1e-4,
    roots=None,
    max_panels: int = _MAX_PANELS,
) -> tuple[WanderResult, np.ndarray]:
    """`joint_wander` and the gradient d(rms_m²)/dK (2×4, m²) of the quadrature sum
    on its final nodes (the offset of a mean wind's drag is held fixed). roots: the
    loop's rightmost roots at τ if known (for the breakpoints; saves their computation);
    max_panels: a cap on the quadrature's refinement (for an optimizer's inner loop).
    """
    return _joint(K, tau_s, model, rtol, want_gradient=True, roots=roots, max_panels=max_panels)


def _joint(K, tau_s, model, rtol, want_gradient, roots=None, max_panels=_MAX_PANELS):
    try:
        K = validate_gain(K)
    except ValueError as exc:
        raise AnalysisError(str(exc)) from None
    if not (math.isfinite(tau_s) and tau_s >= 0.0):
        raise AnalysisError(f"delay must be finite and non-negative, got {tau_s}")
    model = WanderModel() if model is None else model
    A0, A1 = rfde_matrices(K)
    names, meas, _ = _noise_shapes(model)
    tail = _tail(K, model)
    gusts = model.wind is not None and model.drag_per_mass_1pm > 0.0
    kc = np.zeros(2)
    offset = np.zeros(2)
    c_gain = (0.0, 0.0)
    if gusts:
        c, f0 = drag_linearization(model.wind)
        c_gain = (float(c[0]), float(c[1]))
        kc = model.drag_per_mass_1pm * c
        for axis in (0, 1):
            mean_drag = model.drag_per_mass_1pm * float(f0[axis])
            if mean_drag != 0.0:
                A0d = A0.copy()
                A0d[1, 1] -= kc[axis]
                d = np.zeros(4)
                d[1] = mean_drag
                offset[axis] = float(-np.linalg.solve(A0d + A1, d)[0])
    if not names and not gusts:
        zero = WanderResult(float(np.hypot(*offset)), abs(offset[0]), abs(offset[1]), 0.0, {},
                            (float(offset[0]), float(offset[1])), c_gain)  # fmt: skip
        return zero, (np.zeros((2, 4)) if want_gradient else None)
    parts: list[tuple[_Integral, tuple[float, float]]] = []  # integral, its share per axis
    if kc[0] == kc[1]:  # one integral: the noise columns count for both axes (weight √2)
        A0d = A0.copy()
        A0d[1, 1] -= kc[0]
        dnames, direct = (["gust x", "gust y"], [_gust_shape(model, 0, kc[0]),
                          _gust_shape(model, 1, kc[1])]) if gusts else ([], [])  # fmt: skip
        r2 = math.sqrt(2.0)
        part = _integrate(K, A0d, tau_s, model, names, meas, [r2] * len(meas), dnames, direct,
                          2.0 * tail, rtol, want_gradient, roots, max_panels)  # fmt: skip
        noise = sum(part.columns[n] for n in names)
        var_x = 0.5 * noise + part.columns.get("gust x", 0.0)
        var_y = 0.5 * noise + part.columns.get("gust y", 0.0)
        parts.append(part)
    else:
        var_axes = []
        for axis in (0, 1):
            A0d = A0.copy()
            A0d[1, 1] -= kc[axis]
            dname = ["gust x", "gust y"][axis]
            part = _integrate(K, A0d, tau_s, model, names, meas, [1.0] * len(meas),
                              [dname], [_gust_shape(model, axis, kc[axis])], tail, rtol,
                              want_gradient, roots, max_panels)  # fmt: skip
            var_axes.append(sum(part.columns.values()))
            parts.append(part)
        var_x, var_y = var_axes
    contrib: dict[str, float] = {}
    for part in parts:
        for k, v in part.columns.items():
            key = "gust" if k.startswith("gust") else k
            contrib[key] = contrib.get(key, 0.0) + v
    var_x += offset[0] ** 2
    var_y += offset[1] ** 2
    total = var_x + var_y
    rms = math.sqrt(total)
    err = sum(p.error for p in parts)
    result = WanderResult(
        rms_m=rms,
        rms_x_m=math.sqrt(var_x),
        rms_y_m=math.sqrt(var_y),
        abs_error_m=err / (2.0 * rms) if rms > 0.0 else math.sqrt(err),
        contributions_m2=contrib,
        offset_m=(float(offset[0]), float(offset[1])),
        drag_gain=c_gain,
    )
    grad = sum(p.grad for p in parts) if want_gradient else None
    return result, grad
