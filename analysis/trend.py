"""Trend of an error from its fitted exponential rate: converging, bounded or diverging.

One rule for every caller (the run summary, the log check, the delay sweep): a rate
(1/s) above +`STEADY_RATE_PER_S` grows, below −`STEADY_RATE_PER_S` decays, and in
between the error neither grows nor decays: it is bounded (a noise floor or a sustained
oscillation).

`classify_tail` applies the rule to the *tail* of a run, not to the decay of its
initial transient: beyond the delay margin the origin is unstable but drag
(amplitude-dependent damping) bounds the oscillation, whose envelope keeps shrinking
for a while as it settles onto its limit cycle; over the last windows it no longer
does, and the run is a *bounded* oscillation of a stated amplitude.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from tandem.analysis.envelope import envelope_rate

__all__ = [
    "STEADY_RATE_PER_S",
    "TailClass",
    "TailTrend",
    "Trend",
    "classify_tail",
    "classify_trend",
]  # fmt: skip

STEADY_RATE_PER_S = 1e-3  # |rate| below this (1/s): neither growing nor decaying

Trend = Literal["diverged", "diverging", "bounded", "converging"]


def classify_trend(rate_per_s: float | None, *, diverged: bool = False) -> Trend | None:
    """The trend of an error whose exponential rate is rate_per_s (1/s).

    diverged: the run was stopped because the error blew up (the rate is then ignored).
    None when there is no rate and no divergence (too little signal to tell).
    """
    if diverged:
        return "diverged"
    if rate_per_s is None:
        return None
    if rate_per_s > STEADY_RATE_PER_S:
        return "diverging"
    if rate_per_s < -STEADY_RATE_PER_S:
        return "converging"
    return "bounded"


TailClass = Trend
MIN_TAIL_WINDOWS = 3  # whole envelope windows a tail must hold to be classified
FIT_WINDOWS = 4  # the rate is fitted on the last half of them, at least this many (if there)


@dataclass(frozen=True)
class TailTrend:
    """What the tail of a run's error does (`classify_tail`)."""

    trend: TailClass
    rate_per_s: float | None  # the envelope's rate over the fitted windows (1/s)
    amplitude_m: float | None  # the envelope over the last window: the largest |e| there
    window_s: float
    t_start_s: float  # the fitted windows span [t_start_s, t_end_s]
    t_end_s: float
    windows: int
    rate_se_per_s: float = 0.0  # the rate's standard error (see `classify_tail`)


def classify_tail(
    t_s: np.ndarray,
    err: np.ndarray,
    window_s: float,
    *,
    t_start_s: float | None = None,
    diverged: bool = False,
) -> TailTrend | None:
    """The trend of an error from the tail of a run.

    The tail is t ≥ t_start_s (default: the second half of the span). Its envelope is
    the largest |err| in consecutive windows of window_s (at least a period of the
    slowest oscillation); the exponential rate r is fitted (`envelope_rate`) over the
    last half of the tail's windows (at least `FIT_WINDOWS` when the tail has them, all
    of a tail of `MIN_TAIL_WINDOWS`), with its standard error s (from the fit's
    residuals; 0 with three windows). r − 2s > +STEADY_RATE_PER_S:
    diverging; r + 2s < −STEADY_RATE_PER_S: converging; otherwise bounded (a limit cycle
    or a noise floor: a noise-driven envelope scatters, and its rate is not told from
    zero), with its amplitude (the envelope over the last window).
    None: the tail holds fewer than `MIN_TAIL_WINDOWS` whole windows (too short to tell),
    unless diverged (the run was stopped because the error blew up).
    """
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(err, dtype=float)
    if diverged:
        return TailTrend("diverged", None, None, window_s, float(t[-1]), float(t[-1]), 0)
    if t.size < 2 or not window_s > 0.0:
        return None
    start = 0.5 * (t[0] + t[-1]) if t_start_s is None else float(t_start_s)
    n = int((t[-1] - start) // window_s)
    if n < MIN_TAIL_WINDOWS:
        return None
    k = min(n, max(FIT_WINDOWS, n // 2))
    # the last k whole windows, ending at the last sample; one sample period earlier, so
    # that the first sample kept is not after the cut (else one window too few)
    fit_start = t[-1] - k * window_s - float(np.median(np.diff(t[-16:])))
    fit = envelope_rate(t, e, window_s, t_start_s=fit_start)
    if fit is None:
        return None
    last = np.abs(e[t >= t[-1] - window_s])
    amplitude = float(np.max(last[np.isfinite(last)])) if np.isfinite(last).any() else None
    rate, se = fit.rate_per_s, fit.rate_se_per_s
    if rate - 2.0 * se > STEADY_RATE_PER_S:
        trend: TailClass = "diverging"
    elif rate + 2.0 * se < -STEADY_RATE_PER_S:
        trend = "converging"
    else:
        trend = "bounded"
    return TailTrend(trend, rate, amplitude, window_s, fit.t_start_s, fit.t_end_s,
                     fit.windows, se)  # fmt: skip
