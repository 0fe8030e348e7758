"""One damped sinusoid fitted to an error on all its axes at once (variable projection).

e_k(t) ≈ e^{σ(t − t0)} (a_k cos ω(t − t0) + b_k sin ω(t − t0)) + c_k on each axis k: the
decay rate σ and frequency ω are shared, the amplitudes and offsets are per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from tandem.analysis.envelope import envelope_rate

__all__ = ["FIT_MAX_POINTS", "FIT_MIN_PERIODS", "FIT_MIN_R2", "DecayFit", "fit_decay", "good_fit"]

FIT_MIN_R2 = 0.9  # a damped sinusoid must explain this much of the window's variance ...
FIT_MIN_PERIODS = 0.75  # ... over at least this many of its periods
FIT_MAX_POINTS = 6000  # the window is decimated to about this many samples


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
