"""Check a logged run against what the delay analysis predicts for its design and τ.

Predicted (from the log's design K alone): A0, A1 of (11), the exact delay margin, the
rightmost characteristic roots at the run's nominal delay τ, stable ⇔ τ < margin.

Observed (from the log's rows):

- the radio (`/radio`): the realized delay of each direction (mean, p99, max); a sample
  is *late* (*early*) when its delay exceeds (falls short of) τ by more than half a
  control step; a control step at t ≥ τ (a `/quad/command` time) without a `/radio` row
  is *dropped*. The analysis assumes a constant delay (section III): any late, early or
  dropped sample makes the run inconsistent, and the reason names the delay.
- the relative position error (`/relative`): a damped sinusoid fitted on both axes at
  once by variable projection (see `fit_decay`) over the *fit window*: from half of the
  free span (the span before touchdown, divergence or the log's end, and before the
  error falls under `FIT_FLOOR_M`) or the predicted transient, whichever is later, to
  the end of the free span. Its decay rate σ and frequency ω are the observed mode.
- observed stability: diverged → unstable; else, when the fit explains the error
  (R² ≥ `FIT_MIN_R2`), σ > `MARGINAL_RATE_PER_S` unstable, σ < −that stable, marginal
  (None) between; else (noise-driven error) the same bands on the envelope rate.
- for runs without noise and wind: the largest deviation of the logged error from the
  RFDE (11) simulated with the engine's initial function (ξ = 0 before t = 0, ξ(0)
  from the first logged states, z1 = hover thrust, z2 = 0), up to the free span's end.

Verdict: "consistent" when every check passes, "inconsistent" when one fails (the
reasons say which), "undetermined" when the log cannot decide (too short, no fit).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np
from scipy.optimize import least_squares

from tandem.analysis.envelope import envelope_rate
from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.reader import RunLog, column
from tandem.analysis.logformat.schema import EVENT_TOUCHDOWN, TOPICS
from tandem.analysis.margin import delay_margin
from tandem.analysis.rfde_sim import simulate_rfde
from tandem.analysis.roots import rightmost_roots

__all__ = [
    "CHECK_TOPICS",
    "FIT_FLOOR_M",
    "FIT_MIN_PERIODS",
    "FIT_MIN_R2",
    "MARGINAL_RATE_PER_S",
    "RATE_ABS_TOL_PER_S",
    "RATE_REL_TOL",
    "RFDE_ABS_TOL_M",
    "RFDE_REL_TOL",
    "CheckResult",
    "DecayFit",
    "DelayStats",
    "ErrorObservation",
    "Finding",
    "Predicted",
    "RadioCheck",
    "Reason",
    "RfdeComparison",
    "check_radio",
    "check_run",
    "compare_rfde",
    "fit_decay",
    "good_fit",
    "observe_error",
    "predict",
    "rate_tolerance",
]

# Topics `check_run` reads (pass to `read_log` to skip the others).
CHECK_TOPICS = ("/relative", "/radio", "/quad/state", "/ugv/state", "/landing", "/quad/command")

RATE_REL_TOL = 0.10  # observed σ within 10 % of the rightmost root's real part ...
RATE_ABS_TOL_PER_S = 0.002  # ... or within 0.002 /s, whichever is larger (near zero)
MARGINAL_RATE_PER_S = 1e-3  # |σ| below this: neither growing nor decaying (the summary's band)
FIT_MIN_R2 = 0.9  # a damped sinusoid must explain this much of the window's variance ...
FIT_MIN_PERIODS = 0.75  # ... over at least this many of its periods
FIT_FLOOR_M = 1e-6  # the window ends where |e| stays below 1 µm (1000 × the log's 1 nm)
FIT_MAX_POINTS = 6000  # the window is decimated to about this many samples
TRANSIENT_E_FOLDS = 5.0  # faster modes must have decayed e^5 relative to the slowest
RFDE_REL_TOL = 0.01  # |e_log − e_rfde| ≤ 1 % of max |e_rfde| over the span ...
RFDE_ABS_TOL_M = 0.01  # ... + 1 cm (the engine's Euler steps against RK4)
RFDE_MAX_DT_S = 0.01  # the RFDE is integrated with τ/m ≤ 10 ms steps (RK4), interpolated
DIVERGED_M = 1e3  # the engine stops a run whose error passes 1 km


class Finding(Enum):
    """Why a run is not consistent with the prediction (value: readable message)."""

    DELAY = "realized radio delay differs from the nominal τ"
    DROPPED = "control steps without a delivered radio sample"
    STABILITY = "observed stability differs from the prediction"
    DECAY_RATE = "observed decay rate differs from the rightmost root's real part"
    FIT = "the error is not a damped oscillation"
    RFDE = "the error deviates from the delay equation (11)"
    TOO_SHORT = "the log is too short to decide"


@dataclass(frozen=True)
class Reason:
    """One finding with its numbers; `fails` False means it leaves the verdict undetermined."""

    finding: Finding
    message: str
    fails: bool = True


@dataclass(frozen=True)
class Predicted:
    """What the analysis predicts for a design at delay τ.

    rightmost_root: the root with the largest real part (1/s; of a pair, the one with
    positive imaginary part); roots: the rightmost few, sorted by decreasing real part.
    """

    delay_s: float
    delay_margin_s: float  # math.inf when stable for every delay
    crossing_frequency_rad_s: float | None
    rightmost_root: complex
    roots: tuple[complex, ...]
    stable: bool
    transient_s: float  # when the faster modes have decayed (see `predict`)


@dataclass(frozen=True)
class DelayStats:
    """Realized delays of one radio direction (s) against the nominal τ."""

    count: int
    mean_s: float | None
    p99_s: float | None
    max_s: float | None
    min_s: float | None
    late: int
    early: int


@dataclass(frozen=True)
class RadioCheck:
    """Both directions, and control steps at t ≥ τ with no `/radio` row."""

    nominal_delay_s: float
    tolerance_s: float  # half a control step
    q2u: DelayStats
    u2q: DelayStats
    expected_steps: int
    dropped: int

    @property
    def constant(self) -> bool:
        """Every expected sample arrived, exactly τ late (to half a control step)."""
        return (
            self.dropped == 0
            and all(d.late == 0 and d.early == 0 for d in (self.q2u, self.u2q))
            and min(self.q2u.count, self.u2q.count) > 0
        )


@dataclass(frozen=True)
class DecayFit:
    """e_k(t) ≈ e^{σ(t − t0)} (a_k cos ω(t − t0) + b_k sin ω(t − t0)) + c_k on each axis k.

    amplitude_m, offset_m: per axis (√(a²+b²) at t0, and c), shapes (k,).
    r_squared: 1 − residual / variance over the window (all axes together).
    """

    decay_rate_per_s: float
    frequency_rad_s: float
    r_squared: float
    t_start_s: float
    t_end_s: float
    samples: int
    amplitude_m: tuple[float, ...]
    offset_m: tuple[float, ...]
    seed_rate_per_s: float
    seed_frequency_rad_s: float

    @property
    def periods(self) -> float:
        """Oscillation periods spanned by the window."""
        return (self.t_end_s - self.t_start_s) * self.frequency_rad_s / (2 * math.pi)


@dataclass(frozen=True)
class ErrorObservation:
    """The relative position error as observed: its fit, extremes and landing."""

    fit: DecayFit | None
    envelope_rate_per_s: float | None
    final_xy_error_m: float
    max_xy_error_m: float
    landed: bool
    touchdown_time_s: float | None
    diverged: bool
    free_end_s: float
    stable: bool | None  # None: marginal, or too short to tell


@dataclass(frozen=True)
class RfdeComparison:
    """Logged error against the RFDE from the same initial function (noise and wind off)."""

    max_deviation_m: float
    max_rfde_error_m: float
    tolerance_m: float
    t_end_s: float
    judged: bool  # False when drag is on (the RFDE has no drag): reported only


@dataclass(frozen=True)
class CheckResult:
    """The verdict on one log and everything it rests on."""

    verdict: str  # "consistent", "inconsistent" or "undetermined"
    reasons: tuple[Reason, ...]
    notes: tuple[str, ...]
    scenario: str
    predicted: Predicted
    radio: RadioCheck
    observed: ErrorObservation
    rfde: RfdeComparison | None
    rate_tolerance_per_s: float
    truncated: bool
    last_time_s: float

    def to_dict(self) -> dict:
        """JSON-ready (complex numbers as [re, im], infinities as None)."""
        p, o, r = self.predicted, self.observed, self.radio
        fit = o.fit
        return _clean(
            {
                "verdict": self.verdict,
                "reasons": [x.message for x in self.reasons],
                "reason_codes": [x.finding.name.lower() for x in self.reasons],
                "notes": list(self.notes),
                "scenario": self.scenario,
                "truncated": self.truncated,
                "last_time_s": self.last_time_s,
                "predicted": {
                    "delay_s": p.delay_s,
                    "delay_margin_s": p.delay_margin_s,
                    "crossing_frequency_rad_s": p.crossing_frequency_rad_s,
                    "rightmost_root": p.rightmost_root,
                    "roots": list(p.roots),
                    "stable": p.stable,
                    "transient_s": p.transient_s,
                },
                "observed": {
                    "delay_s": {
                        "nominal": r.nominal_delay_s,
                        "tolerance": r.tolerance_s,
                        # both directions together: the mean, the p99 and max of the worse one
                        "mean": _mean2(r.q2u, r.u2q),
                        "p99": _max2(r.q2u.p99_s, r.u2q.p99_s),
                        "max": _max2(r.q2u.max_s, r.u2q.max_s),
                        "q2u": asdict(r.q2u),
                        "u2q": asdict(r.u2q),
                        "expected_steps": r.expected_steps,
                        "dropped": r.dropped,
                    },
                    "decay_rate_per_s": None if fit is None else fit.decay_rate_per_s,
                    "frequency_rad_s": None if fit is None else fit.frequency_rad_s,
                    "fit": None if fit is None else {**asdict(fit), "periods": fit.periods},
                    "envelope_rate_per_s": o.envelope_rate_per_s,
                    "final_xy_error_m": o.final_xy_error_m,
                    "max_xy_error_m": o.max_xy_error_m,
                    "stable": o.stable,
                    "diverged": o.diverged,
                    "landed": o.landed,
                    "touchdown_time_s": o.touchdown_time_s,
                    "free_end_s": o.free_end_s,
                },
                "rfde": None if self.rfde is None else asdict(self.rfde),
                "rate_tolerance_per_s": self.rate_tolerance_per_s,
            }
        )


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, complex):
        return [_clean(v.real), _clean(v.imag)]
    if isinstance(v, np.floating | np.integer | np.bool_):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _mean2(a: DelayStats, b: DelayStats) -> float | None:
    n = a.count + b.count
    if n == 0:
        return None
    return ((a.mean_s or 0.0) * a.count + (b.mean_s or 0.0) * b.count) / n


def _max2(a: float | None, b: float | None) -> float | None:
    vals = [v for v in (a, b) if v is not None]
    return max(vals) if vals else None


def rate_tolerance(predicted_rate_per_s: float) -> float:
    """Allowed |σ_observed − σ_predicted| (1/s): 10 % of |σ_predicted|, at least 0.002 /s."""
    return max(RATE_REL_TOL * abs(predicted_rate_per_s), RATE_ABS_TOL_PER_S)


# ------------------------------------------------------------------ prediction


def predict(K: np.ndarray, delay_s: float) -> Predicted:
    """Margin, rightmost roots and stability of the delayed loop (13) with gain K (2, 4).

    transient_s: τ + 5 / gap, where gap is the distance in real part from the rightmost
    root to the next root that decays faster: by then the faster modes have shrunk e^5
    relative to the slowest (zero gap → no transient bound: 0).
    """
    from tandem.vehicles.joint import rfde_matrices

    A0, A1 = rfde_matrices(K)
    margin = delay_margin(A0, A1, method="exact")
    roots = tuple(r.root for r in rightmost_roots(A0, A1, delay_s, count=6))
    first = roots[0]
    slower = [r.real for r in roots if r.real < first.real - 1e-9]
    gap = first.real - slower[0] if slower else 0.0
    transient = delay_s + TRANSIENT_E_FOLDS / gap if gap > 0 else 0.0
    return Predicted(
        delay_s=float(delay_s),
        delay_margin_s=float(margin.delay_margin_s),
        crossing_frequency_rad_s=margin.crossing_frequency_rad_s,
        rightmost_root=complex(first.real, abs(first.imag)),
        roots=roots,
        stable=bool(delay_s < margin.delay_margin_s),
        transient_s=float(transient),
    )


# ------------------------------------------------------------------------ fit


def _seed_frequency(t: np.ndarray, E: np.ndarray) -> float:
    """ω (rad/s) of the largest FFT peak of the mean-removed window (both axes summed)."""
    n = t.size
    dt = (t[-1] - t[0]) / max(n - 1, 1)
    X = E - E.mean(axis=0)
    nfft = 1 << math.ceil(math.log2(8 * n))
    power = np.sum(np.abs(np.fft.rfft(X * np.hanning(n)[:, None], n=nfft, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(nfft, dt) * 2 * math.pi
    low = 2 * math.pi / (t[-1] - t[0])  # below one period per window: not an oscillation
    power[freqs < 0.5 * low] = 0.0
    return float(freqs[int(np.argmax(power))]) if np.any(power > 0) else 0.0


def _varpro(t: np.ndarray, E: np.ndarray, sigma: float, omega: float):
    """Residual (n, k) and coefficients (3, k) of the best a, b, c for σ, ω."""
    ex = np.exp(np.clip(sigma * t, -700.0, 700.0))
    B = np.stack([ex * np.cos(omega * t), ex * np.sin(omega * t), np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(B, E, rcond=None)
    return E - B @ coef, coef


def fit_decay(
    t_s: np.ndarray, e_m: np.ndarray, t_start_s: float, t_end_s: float
) -> DecayFit | None:
    """Fit one damped sinusoid (shared σ, ω; per-axis amplitude, phase, offset) to e_m.

    t_s: (n,); e_m: (n, k) (e.g. the x and y error). Variable projection: for given
    (σ, ω) the amplitudes and offsets are linear least squares, so only σ and ω are
    searched (scipy least_squares, trust region), from several seeds: the FFT peak
    (and ×0.7, ×1.4) with the envelope rate, keeping the smallest residual. The window
    is decimated to at most FIT_MAX_POINTS samples. None when the window holds fewer
    than 20 samples.
    """
    t = np.asarray(t_s, dtype=float)
    E = np.asarray(e_m, dtype=float)
    if E.ndim == 1:
        E = E[:, None]
    keep = (t >= t_start_s) & (t <= t_end_s) & np.all(np.isfinite(E), axis=1)
    t, E = t[keep], E[keep]
    step = max(1, t.size // FIT_MAX_POINTS)
    t, E = t[::step], E[::step]
    if t.size < 20:
        return None
    t0 = float(t[0])
    span = float(t[-1] - t0)
    if span <= 0:
        return None
    tn = t - t0
    scale = float(np.sqrt(np.mean((E - E.mean(axis=0)) ** 2))) or 1.0
    En = E / scale
    w0 = _seed_frequency(t, E)
    period = 2 * math.pi / w0 if w0 > 0 else span / 3
    env = envelope_rate(t, np.sqrt(np.sum((E - E.mean(axis=0)) ** 2, axis=1)), period, t0)
    s0 = env.rate_per_s if env is not None else 0.0

    def resid(p):
        r, _ = _varpro(tn, En, p[0] / span, p[1] / span)
        return r.ravel()

    best = None
    for w in {w0, 0.7 * w0, 1.4 * w0}:
        x0 = np.array([np.clip(s0 * span, -40, 40), w * span])
        try:
            sol = least_squares(
                resid,
                x0,
                bounds=([-50.0, 0.0], [50.0, np.inf]),
                x_scale=[1.0, max(1.0, x0[1])],
                xtol=1e-12,
                ftol=1e-12,
            )
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    sigma, omega = best.x[0] / span, best.x[1] / span
    r, coef = _varpro(tn, En, sigma, omega)
    var = np.sum((En - En.mean(axis=0)) ** 2)
    r2 = 1.0 - float(np.sum(r**2) / var) if var > 0 else 0.0
    return DecayFit(
        decay_rate_per_s=float(sigma),
        frequency_rad_s=float(omega),
        r_squared=r2,
        t_start_s=t0,
        t_end_s=float(t[-1]),
        samples=int(t.size),
        amplitude_m=tuple(float(v) for v in np.hypot(coef[0], coef[1]) * scale),
        offset_m=tuple(float(v) for v in coef[2] * scale),
        seed_rate_per_s=float(s0),
        seed_frequency_rad_s=float(w0),
    )


def good_fit(fit: DecayFit | None) -> bool:
    """The fit explains the window (R² ≥ FIT_MIN_R2) over ≥ FIT_MIN_PERIODS periods."""
    return fit is not None and fit.r_squared >= FIT_MIN_R2 and fit.periods >= FIT_MIN_PERIODS


def _touchdown(rows: dict[str, np.ndarray]) -> float | None:
    land = rows.get("/landing")
    if land is not None and land.shape[0]:
        hit = land[column(rows, "/landing", "event") == EVENT_TOUCHDOWN]
        if hit.shape[0]:
            return float(hit[0, 0])
    qs = rows.get("/quad/state")
    if qs is not None and qs.shape[0]:
        on = np.nonzero(column(rows, "/quad/state", "landed") > 0.5)[0]
        if on.size:
            return float(qs[on[0], 0])
    return None


def observe_error(
    rows: dict[str, np.ndarray],
    transient_s: float = 0.0,
    *,
    noisy: bool = False,
    divergence_m: float = DIVERGED_M,
) -> ErrorObservation:
    """The observed error of a run's rows (/relative, and /landing or /quad/state).

    The free span ends at touchdown, at divergence (|e| ≥ divergence_m or not finite) or
    at the last row; the fit window (see the module docstring) starts at the later of
    half the free span (cut where |e| stays below FIT_FLOOR_M) and transient_s.
    Stability comes from the fit's σ when `good_fit`, else from the envelope rate
    (`tandem.analysis.envelope`, windows of one fitted period over the fit window, or over the
    whole free span when that holds fewer than 3 windows).
    noisy: the run has noise or wind, so an error that neither grows nor decays (a noise
    floor) counts as stable; without them it is marginal (stable None).
    """
    rel = rows["/relative"]
    if rel.shape[0] < 2:
        raise AnalysisError("the log has fewer than two /relative rows")
    t = rel[:, 0]
    E = rel[:, 1:3]
    exy = column(rows, "/relative", "exy_m")
    touchdown = _touchdown(rows)
    bad = np.nonzero(~(exy < divergence_m))[0]
    diverged = bad.size > 0
    free_end = float(t[-1])
    if touchdown is not None:
        free_end = min(free_end, touchdown)
    if diverged:
        free_end = min(free_end, float(t[bad[0]]))
    free = t <= free_end
    above = np.nonzero(free & (exy >= FIT_FLOOR_M))[0]
    fit_end = float(t[above[-1]]) if above.size else float(t[0])
    fit_start = max(0.5 * fit_end, transient_s)
    if fit_start > fit_end - 0.25 * fit_end:  # the transient bound leaves too little: halve
        fit_start = 0.5 * fit_end
    fit = fit_decay(t, E, fit_start, fit_end) if fit_end > t[0] else None
    window = fit.t_end_s - fit.t_start_s if fit is not None else 0.0
    env_w = 2 * math.pi / fit.frequency_rad_s if fit and fit.frequency_rad_s > 0 else window / 3
    env = envelope_rate(t[free], exy[free], env_w, fit_start) if env_w > 0 else None
    if env is None and free_end > t[0]:  # too few periods in the window: the whole free span
        env = envelope_rate(t[free], exy[free], min(env_w, free_end / 4) or free_end / 4)
    env_rate = None if env is None else env.rate_per_s
    if diverged:
        stable: bool | None = False
    else:
        use_fit = good_fit(fit)
        rate = fit.decay_rate_per_s if use_fit else env_rate
        if rate is None:
            stable = None
        elif rate > MARGINAL_RATE_PER_S:
            stable = False
        elif rate < -MARGINAL_RATE_PER_S:
            stable = True
        else:
            stable = True if noisy else None  # bounded by the noise floor / marginal
    return ErrorObservation(
        fit=fit,
        envelope_rate_per_s=env_rate,
        final_xy_error_m=float(exy[-1]),
        max_xy_error_m=float(np.nanmax(exy)),
        landed=touchdown is not None,
        touchdown_time_s=touchdown,
        diverged=diverged,
        free_end_s=free_end,
        stable=stable,
    )


# ---------------------------------------------------------------------- radio


def _delay_stats(delay: np.ndarray, tau: float, tol: float) -> DelayStats:
    d = delay[np.isfinite(delay)]
    if d.size == 0:
        return DelayStats(0, None, None, None, None, 0, 0)
    return DelayStats(
        count=int(d.size),
        mean_s=float(np.mean(d)),
        p99_s=float(np.percentile(d, 99)),
        max_s=float(np.max(d)),
        min_s=float(np.min(d)),
        late=int(np.count_nonzero(d > tau + tol)),
        early=int(np.count_nonzero(d < tau - tol)),
    )


def check_radio(rows: dict[str, np.ndarray], delay_s: float, control_dt_s: float) -> RadioCheck:
    """Realized delays of `/radio` against τ; dropped control steps at t ≥ τ.

    Control steps are the `/quad/command` times (or, without that topic, every control
    period from τ to the last `/relative` time).
    """
    tol = 0.5 * control_dt_s
    radio = rows.get("/radio", np.empty((0, len(TOPICS["/radio"].columns))))
    q2u = _delay_stats(column({"/radio": radio}, "/radio", "q2u_delay_s"), delay_s, tol)
    u2q = _delay_stats(column({"/radio": radio}, "/radio", "u2q_delay_s"), delay_s, tol)
    cmd = rows.get("/quad/command")
    if cmd is not None and cmd.shape[0]:
        steps = np.rint(cmd[:, 0] / control_dt_s).astype(np.int64)
    else:
        t_end = float(rows["/relative"][-1, 0])
        steps = np.arange(0, math.floor(t_end / control_dt_s + 1e-9) + 1, dtype=np.int64)
    first = round(delay_s / control_dt_s)
    steps = np.unique(steps[steps >= first])
    ok = np.isfinite(radio[:, 2]) & np.isfinite(radio[:, 4]) if radio.shape[0] else []
    have = np.unique(np.rint(radio[ok, 0] / control_dt_s).astype(np.int64))
    dropped = int(steps.size - np.count_nonzero(np.isin(steps, have)))
    return RadioCheck(delay_s, tol, q2u, u2q, int(steps.size), dropped)


# ----------------------------------------------------------------------- RFDE


def compare_rfde(
    rows: dict[str, np.ndarray], K: np.ndarray, delay_s: float, scenario: dict, t_end_s: float
) -> tuple[float, float]:
    """(max |e_log − e_rfde|, max |e_rfde|) in m over t ≤ t_end_s, both axes.

    The RFDE starts from ξ(0) of the first /quad/state and /ugv/state rows (z1 = hover
    thrust at the initial attitude, z2 = 0) with ξ = 0 before (the engine's choice), and
    is integrated by `simulate_rfde` with steps τ/m ≤ RFDE_MAX_DT_S, linearly interpolated
    to the log's times.
    """
    from tandem.vehicles.joint import joint_states, rfde_matrices
    from tandem.vehicles.quadrotor import QuadParams, hover_thrust

    try:
        quad = QuadParams(**scenario.get("quad", {}))
    except (TypeError, ValueError) as exc:
        raise AnalysisError(f"scenario metadata: bad quad parameters: {exc}") from None
    qs0 = rows["/quad/state"][0, 1:13].tolist()
    us0 = rows["/ugv/state"][0, 1:4].tolist()
    z1 = hover_thrust(quad, qs0[6], qs0[8])
    xi = joint_states(qs0, us0, z1, 0.0, quad.gravity_mps2)
    A0, A1 = rfde_matrices(K)
    m = max(1, math.ceil(delay_s / RFDE_MAX_DT_S - 1e-9))
    dt = delay_s / m
    n = math.ceil(t_end_s / dt - 1e-9)
    rel = rows["/relative"]
    sel = rel[:, 0] <= t_end_s + 1e-9
    t_log = rel[sel, 0]
    dev = scale = 0.0
    for axis, xi0 in enumerate(xi):
        tg, X = simulate_rfde(A0, A1, delay_s, xi0, n * dt, dt_s=dt, history="zero")
        pred = np.interp(t_log, tg, X[:, 0])
        dev = max(dev, float(np.max(np.abs(rel[sel, 1 + axis] - pred))))
        scale = max(scale, float(np.max(np.abs(X[:, 0]))))
    return dev, scale


# ---------------------------------------------------------------------- check


def _scenario_field(sc: dict, name: str, kind=float):
    try:
        v = sc[name]
        return bool(v) if kind is bool else kind(v)
    except (KeyError, TypeError, ValueError):
        raise AnalysisError(f"scenario metadata has no valid {name!r}") from None


def _cut(rows: dict[str, np.ndarray], t_end_s: float) -> dict[str, np.ndarray]:
    return {k: v[v[:, 0] <= t_end_s + 1e-9] for k, v in rows.items()}


def check_run(log: RunLog) -> CheckResult:
    """Check one run log (read with at least CHECK_TOPICS); see the module docstring."""
    from tandem.vehicles.joint import validate_gain

    sc = log.scenario
    tau = _scenario_field(sc, "delay_s")
    control_dt = 1.0 / _scenario_field(sc, "control_rate_hz")
    noise, wind = _scenario_field(sc, "noise_on", bool), _scenario_field(sc, "wind_on", bool)
    drag = bool(sc.get("drag_on", False))
    try:  # (not design_from_dict: it imports python-control, 1.4 s, for a check done below)
        K = validate_gain(log.design["K"])
    except (KeyError, TypeError, ValueError) as exc:
        raise AnalysisError(f"design metadata: no valid gain matrix K ({exc})") from None
    for topic in ("/relative", "/quad/state", "/ugv/state"):
        if topic not in log.rows or log.rows[topic].shape[0] < 2:
            raise AnalysisError(f"{log.path}: no {topic} rows to check")
    rows = _cut(log.rows, log.last_time_s) if log.truncated else dict(log.rows)
    reasons: list[Reason] = []
    notes: list[str] = []
    if log.truncated:
        notes.append(
            f"log truncated (writer did not close it): checked up to {log.last_time_s:.3f} s"
        )
    if log.skipped_chunks:
        notes.append(f"{log.skipped_chunks} damaged chunk(s) skipped")

    pred = predict(K, tau)
    radio = check_radio(rows, tau, control_dt)
    for name, d in (("quadrotor→UGV", radio.q2u), ("UGV→quadrotor", radio.u2q)):
        if d.late or d.early:
            reasons.append(
                Reason(
                    Finding.DELAY,
                    (
                        f"radio delay {name}: mean {d.mean_s:.6g} s, max {d.max_s:.6g} s, min "
                        f"{d.min_s:.6g} s against the nominal τ = {tau:g} s; {d.late} late "
                        f"and {d.early} early of {d.count} samples (by more than "
                        f"{radio.tolerance_s:g} s)"
                    ),
                )
            )
    if radio.dropped:
        reasons.append(
            Reason(
                Finding.DROPPED,
                (
                    f"radio: {radio.dropped} of {radio.expected_steps} control steps after τ "
                    f"= {tau:g} s had no delivered sample"
                ),
            )
        )
    if radio.expected_steps == 0:
        reasons.append(Reason(Finding.TOO_SHORT, f"the log ends before τ = {tau:g} s", False))

    obs = observe_error(rows, transient_s=pred.transient_s, noisy=noise or wind)
    fit = obs.fit
    sigma_pred = pred.rightmost_root.real
    tol = rate_tolerance(sigma_pred)
    ideal = not noise and not wind
    fit_ok = good_fit(fit)
    if obs.stable is None:
        if obs.diverged or fit is None:
            reasons.append(
                Reason(Finding.TOO_SHORT, "too little error signal to call stability", False)
            )
        else:
            notes.append(f"observed error is marginal (rate within ±{MARGINAL_RATE_PER_S:g} /s)")
    elif obs.stable != pred.stable:
        reasons.append(
            Reason(
                Finding.STABILITY,
                (
                    f"predicted {'stable' if pred.stable else 'unstable'} (τ = {tau:g} s, margin "
                    f"{pred.delay_margin_s:.6g} s) but the error is "
                    f"{'decaying' if obs.stable else 'growing'}"
                ),
            )
        )
    if fit_ok:
        diff = fit.decay_rate_per_s - sigma_pred
        if abs(diff) > tol:
            reasons.append(
                Reason(
                    Finding.DECAY_RATE,
                    (
                        f"fitted decay rate {fit.decay_rate_per_s:.6g} /s against the rightmost "
                        f"root's real part {sigma_pred:.6g} /s (difference {diff:+.3g}, tolerance "
                        f"±{tol:.3g})"
                    ),
                )
            )
    elif fit is None:
        reasons.append(Reason(Finding.TOO_SHORT, "no fit window (too few samples)", False))
    elif ideal:
        reasons.append(
            Reason(
                Finding.FIT,
                (
                    f"a damped sinusoid explains R² = {fit.r_squared:.3f} of the error over "
                    f"{fit.t_start_s:.1f}–{fit.t_end_s:.1f} s ({fit.periods:.2f} periods); "
                    f"need R² ≥ {FIT_MIN_R2} over ≥ {FIT_MIN_PERIODS} period"
                ),
                fails=fit.periods >= FIT_MIN_PERIODS,
            )
        )
    else:
        notes.append(
            f"decay rate not compared: noise/wind-driven error (fit R² = {fit.r_squared:.3f}, "
            f"{fit.periods:.2f} periods)"
        )

    rfde = None
    if ideal:
        dev, scale = compare_rfde(rows, K, tau, sc, obs.free_end_s)
        rtol = RFDE_REL_TOL * scale + RFDE_ABS_TOL_M
        rfde = RfdeComparison(dev, scale, rtol, obs.free_end_s, judged=not drag)
        if dev > rtol:
            if drag:
                notes.append(f"deviation from the RFDE {dev:.3g} m (drag on: not judged)")
            else:
                reasons.append(
                    Reason(
                        Finding.RFDE,
                        (
                            f"logged error deviates from the RFDE (11) by up to {dev:.4g} m over "
                            f"0–{obs.free_end_s:.1f} s (tolerance {rtol:.3g} m)"
                        ),
                    )
                )
    if any(r.fails for r in reasons):
        verdict = "inconsistent"
    elif reasons:
        verdict = "undetermined"
    else:
        verdict = "consistent"
    return CheckResult(
        verdict=verdict,
        reasons=tuple(reasons),
        notes=tuple(notes),
        scenario=str(sc.get("name", "")),
        predicted=pred,
        radio=radio,
        observed=obs,
        rfde=rfde,
        rate_tolerance_per_s=tol,
        truncated=log.truncated,
        last_time_s=log.last_time_s,
    )
