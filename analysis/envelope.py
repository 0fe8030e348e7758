"""Growth or decay of an oscillating error from its envelope.

The envelope is the maximum of |e| over consecutive windows; a least-squares line
through log(envelope) against the windows' times gives the exponential rate
(1/s): negative decays, positive grows. Windows should span at least one period
of the slowest oscillation, so each holds one peak.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EnvelopeFit", "envelope_rate", "fit_window_peaks"]


@dataclass(frozen=True)
class EnvelopeFit:
    """Rate (1/s) of log-envelope against time, with what it was fitted on."""

    rate_per_s: float
    window_s: float
    t_start_s: float
    t_end_s: float
    windows: int
    # the rate's standard error (1/s) from the fit's residuals; 0 for three windows or
    # fewer (no residual degree of freedom left to estimate it from)
    rate_se_per_s: float = 0.0


def envelope_rate(
    t_s: np.ndarray, err: np.ndarray, window_s: float, t_start_s: float = 0.0,
    floor: float = 1e-12,
) -> EnvelopeFit | None:  # fmt: skip
    """Fit the exponential rate of the envelope of |err| over t ≥ t_start_s.

    t_s, err: shape (n,). Returns None when fewer than 3 whole windows are available.
    """
    t = np.asarray(t_s, dtype=float)
    e = np.abs(np.asarray(err, dtype=float))
    keep = (t >= t_start_s) & np.isfinite(e)
    t, e = t[keep], e[keep]
    if t.size < 2 or window_s <= 0:
        return None
    n_win = int((t[-1] - t[0]) // window_s)
    if n_win < 3:
        return None
    idx = np.minimum(((t - t[0]) // window_s).astype(int), n_win - 1)
    peaks = np.full(n_win, -np.inf)
    np.maximum.at(peaks, idx, e)
    slope, se = fit_window_peaks(peaks, float(t[0]), window_s, floor)
    return EnvelopeFit(slope, window_s, float(t[0]), float(t[-1]), n_win, se)


def fit_window_peaks(
    peaks: np.ndarray, t0_s: float, window_s: float, floor: float = 1e-12
) -> tuple[float, float]:
    """The rate (1/s) of log(peaks) against the windows' centres (window k covers
    t0_s + [k, k + 1)·window_s), and its standard error (0 for three windows or fewer).
    peaks: shape (n_win,), n_win ≥ 3 (the streamed summary fits its own peaks here too)."""
    n_win = len(peaks)
    centers = t0_s + (np.arange(n_win) + 0.5) * window_s
    y = np.log(np.maximum(peaks, floor))
    (slope, intercept) = np.polyfit(centers, y, 1)
    se = 0.0
    if n_win > 3:
        resid = y - (slope * centers + intercept)
        sxx = float(np.sum((centers - centers.mean()) ** 2))
        se = float(np.sqrt(np.sum(resid**2) / (n_win - 2) / sxx)) if sxx > 0 else 0.0
    return float(slope), se
