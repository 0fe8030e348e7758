"""The relative position error of a run as observed: its decay, extremes, landing, trend.

The error (`/relative`) is fitted with one damped sinusoid (`tandem.analysis.decay_fit`)
over the *fit window*: from half of the free span (the span before touchdown, divergence
or the log's end, and before the error falls under `FIT_FLOOR_M`) or the predicted
transient, whichever is later, to the end of the free span. The trend rests on the fit's
σ when the fit explains the error (`good_fit`: R² ≥ 0.9 over ≥ 0.75 period), else on the
tail of the free span (`tandem.analysis.trend.classify_tail`: the envelope over windows
of one period of the dominant mode, at least three of them after the fit window's start),
else on the decay over the whole free span when it holds two periods: the largest error
over its last period against that over its first (`DECADE`: ≤ 1/10 converging, ≥ 10
diverging; a noisy run that lands decays to its noise floor this way). A span too short
for all three (a 5 s or 10 s run at τ = 1 s: a fraction of a period) has no trend:
stability is not called, it is undetermined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tandem.analysis.decay_fit import DecayFit, fit_decay, good_fit
from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.reader import column
from tandem.analysis.logformat.schema import EVENT_TOUCHDOWN
from tandem.analysis.trend import TailTrend, Trend, classify_tail, classify_trend

__all__ = [
    "DECADE",
    "DIVERGED_M",
    "FIT_FLOOR_M",
    "ErrorObservation",
    "observe_error",
    "observed_rate",
]

FIT_FLOOR_M = 1e-6  # the window ends where |e| stays below 1 µm (1000 × the log's 1 nm)
DECADE = 10.0  # first-period / last-period error ratio of a decay over the free span
DIVERGED_M = 1e3  # the engine stops a run whose error passes 1 km


def observed_rate(fit: DecayFit | None, envelope_rate_per_s: float | None) -> float | None:
    """The error's rate (1/s): the fit's σ when `good_fit`, else the envelope rate."""
    return fit.decay_rate_per_s if good_fit(fit) else envelope_rate_per_s


@dataclass(frozen=True)
class ErrorObservation:
    """The relative position error as observed: its fit, extremes and landing."""

    fit: DecayFit | None
    envelope_rate_per_s: float | None  # the tail's (`tail`), None without one
    final_xy_error_m: float
    max_xy_error_m: float
    landed: bool
    touchdown_time_s: float | None
    diverged: bool
    free_end_s: float
    stable: bool | None  # None: marginal, or too short to tell
    tail: TailTrend | None = None  # the free span's tail (None: fewer than 3 periods)

    @property
    def rate_per_s(self) -> float | None:
        """The rate the trend rests on (see `observed_rate`)."""
        return observed_rate(self.fit, self.envelope_rate_per_s)

    @property
    def rate_source(self) -> str:
        """Where the rate comes from: "fit" (the fit's σ) or "envelope"."""
        return "fit" if good_fit(self.fit) else "envelope"

    trend: Trend | None = None  # what stability rests on (see `observe_error`)

    @property
    def amplitude_m(self) -> float | None:
        """The tail's amplitude (the largest |e| over its last window), None without a tail."""
        return None if self.tail is None else self.tail.amplitude_m


def _touchdown(rows: dict[str, np.ndarray]) -> float | None:
    """The plant's touchdown (/contact; /landing in logs before it existed, /quad/state)."""
    for topic in ("/contact", "/landing"):
        land = rows.get(topic)
        if land is not None and land.shape[0]:
            hit = land[column(rows, topic, "event") == EVENT_TOUCHDOWN]
            if hit.shape[0]:
                return float(hit[0, 0])
    qs = rows.get("/quad/state")
    if qs is not None and qs.shape[0]:
        on = np.nonzero(column(rows, "/quad/state", "landed") > 0.5)[0]
        if on.size:
            return float(qs[on[0], 0])
    return None


def _decade_trend(t: np.ndarray, exy: np.ndarray, period_s: float) -> Trend | None:
    """Converging (diverging) when the largest error over the span's last period is a
    tenth (ten times) of that over its first; None for a span of less than two periods."""
    if t.size < 2 or t[-1] - t[0] < 2.0 * period_s:
        return None
    first = np.nanmax(exy[t <= t[0] + period_s])
    last = np.nanmax(exy[t >= t[-1] - period_s])
    if last * DECADE <= first:
        return "converging"
    if last >= DECADE * first:
        return "diverging"
    return None


def _stable(trend: Trend | None, noisy: bool) -> bool | None:
    if trend == "bounded":
        return True if noisy else None  # bounded by the noise floor / marginal
    return None if trend is None else trend == "converging"


def observe_error(
    rows: dict[str, np.ndarray],
    transient_s: float = 0.0,
    *,
    noisy: bool = False,
    period_s: float | None = None,
    divergence_m: float = DIVERGED_M,
) -> ErrorObservation:
    """The observed error of a run's rows (/relative, and /landing or /quad/state).

    The free span ends at touchdown, at divergence (|e| ≥ divergence_m or not finite) or
    at the last row; the fit window (see the module docstring) starts at the later of
    half the free span (cut where |e| stays below FIT_FLOOR_M) and transient_s.
    Stability comes from the trend (`tandem.analysis.trend`) of the fit's σ when
    `good_fit`, else from the free span's tail (`classify_tail` with windows of period_s,
    the dominant mode's period, or of the fitted period without it, starting at the fit
    window): diverged or diverging → unstable, converging → stable; no trend (fewer than
    three periods and no good fit) → not called (None).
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
    window = period_s
    if window is None and fit is not None and fit.frequency_rad_s > 0:
        window = 2 * math.pi / fit.frequency_rad_s
    tail = None
    if window and free.sum() >= 2:
        tail = classify_tail(t[free], exy[free], window, t_start_s=fit_start)
    env_rate = None if tail is None else tail.rate_per_s
    if diverged:
        trend = "diverged"
    elif good_fit(fit):
        trend = classify_trend(fit.decay_rate_per_s)
    elif tail is not None:
        trend = tail.trend
    else:
        trend = _decade_trend(t[free], exy[free], window) if window else None
    return ErrorObservation(
        fit=fit,
        envelope_rate_per_s=env_rate,
        final_xy_error_m=float(exy[-1]),
        max_xy_error_m=float(np.nanmax(exy)),
        landed=touchdown is not None,
        touchdown_time_s=touchdown,
        diverged=diverged,
        free_end_s=free_end,
        stable=_stable(trend, noisy),
        tail=tail,
        trend=trend,
    )
