"""The realized radio delay of a logged run against its nominal τ.

A sample is *late* (*early*) when its delay exceeds (falls short of) τ by more than half
a control step; a control step at t ≥ τ (a `/quad/command` time) without a `/radio` row
is *dropped*. The analysis assumes a constant delay (section III): any late, early or
dropped sample means the run is not the system the analysis describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tandem.analysis.logformat.reader import column
from tandem.analysis.logformat.schema import TOPICS

__all__ = ["DelayStats", "RadioCheck", "check_radio"]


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
