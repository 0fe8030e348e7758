"""The realized radio delay of a logged run against its nominal τ, and what the radio did.

`/radio` holds, per control step, the stamp of the newest peer sample each controller had
(what it used): the step's realized delay is t − stamp. A step is *late* (*early*) when
that delay exceeds (falls short of) τ by more than half a control step: it used an older
sample than the one stamped t − τ (one that had not arrived), or a newer one (causality
broken); a control step at t ≥ τ (a `/quad/command` time) without a `/radio` row is
*dropped*. `/radio/link` (the SITL radio; the in-process engine with impairments) holds
every sample the radio carried with its status: delivered, late, dropped (random loss)
or lost in an outage; consecutive outage samples are reported as spans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tandem.analysis.logformat.reader import column
from tandem.analysis.logformat.schema import TOPICS

__all__ = ["DelayStats", "LinkCounts", "RadioCheck", "check_radio", "link_counts"]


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
class LinkCounts:
    """What the radio did with one direction's samples (`/radio/link` statuses)."""

    carried: int
    delivered: int
    late: int
    dropped: int  # random loss
    outage: int  # lost in an outage
    outage_spans_s: tuple[tuple[float, float], ...]  # (first, last) stamps of each outage


@dataclass(frozen=True)
class RadioCheck:
    """Both directions, and control steps at t ≥ τ with no `/radio` row."""

    nominal_delay_s: float
    tolerance_s: float  # half a control step
    q2u: DelayStats
    u2q: DelayStats
    expected_steps: int
    dropped: int
    # /radio/link by direction (None: the log has no such rows, e.g. an unimpaired
    # in-process run)
    q2u_link: LinkCounts | None = None
    u2q_link: LinkCounts | None = None

    @property
    def late_s(self) -> float:
        """The worst lateness of a step over both directions (s, 0 without late steps)."""
        tau = self.nominal_delay_s
        worst = [d.max_s - tau for d in (self.q2u, self.u2q) if d.late and d.max_s is not None]
        return max(worst, default=0.0)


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


def link_counts(link: np.ndarray, direction: int, control_dt_s: float) -> LinkCounts:
    """`/radio/link` rows of one direction (0 quadrotor→UGV, 1 UGV→quadrotor) counted."""
    rows = link[link[:, 1] == direction]
    status = rows[:, 4]
    out = np.sort(rows[status == 3, 0])
    spans = []
    if out.size:
        breaks = np.nonzero(np.diff(out) > 1.5 * control_dt_s)[0]
        starts = np.concatenate(([0], breaks + 1))
        ends = np.concatenate((breaks, [out.size - 1]))
        spans = [(float(out[a]), float(out[b])) for a, b in zip(starts, ends, strict=True)]
    return LinkCounts(
        carried=int(rows.shape[0]),
        delivered=int(np.count_nonzero(status == 0)),
        late=int(np.count_nonzero(status == 1)),
        dropped=int(np.count_nonzero(status == 2)),
        outage=int(out.size),
        outage_spans_s=tuple(spans),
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
    link = rows.get("/radio/link")
    q_link = u_link = None
    if link is not None and link.shape[0]:
        q_link, u_link = link_counts(link, 0, control_dt_s), link_counts(link, 1, control_dt_s)
    return RadioCheck(delay_s, tol, q2u, u2q, int(steps.size), dropped, q_link, u_link)
