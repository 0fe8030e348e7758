"""The radio emulator's core: a buffered constant delay τ each way, with impairments.

A sample stamped t (sim time, first column of its row) is delivered to the other
vehicle at t + τ, never earlier: the buffer holds it until then. In lockstep the
receiver itself waits for its step's deliveries, so the radio passes samples on at
once and the delay is exact to the step; in real time the radio holds each sample
until the wall clock reaches epoch + t + τ.

Impairments (off by default; a scenario's `[radio]` table, or `tandem run`/`tandem
radio` options), the same in every engine:

- loss: each sample is dropped with probability `loss` (status DROPPED);
- outages: every sample stamped in [start, start + length) of an outage is lost
  (status OUTAGE), both directions;
- jitter: a random extra latency L, uniform in [0, jitter_s], before the buffer. While
  L ≤ τ the buffer absorbs it and the sample is delivered at exactly t + τ; beyond, it
  is late (status LATE): delivered as soon as it arrives, at t + L (in lockstep at the
  first control step at or after t + L).

Fates are drawn per direction in stamp order from their own seeded stream
(`LinkFates`: two uniforms per sample, whatever becomes of it), so a lockstep run is
deterministic and the in-process engine and the SITL radio lose, and delay, the
same samples. Knows nothing of what the rows mean.
"""

from __future__ import annotations

import bisect
import functools
import heapq
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "DELIVERED",
    "DROPPED",
    "LATE",
    "MAX_JITTER_S",
    "MAX_OUTAGES",
    "MAX_OUTAGE_S",
    "OUTAGE",
    "Impairments",
    "LinkFates",
    "LockstepLink",
    "RadioBuffer",
    "link_fates",
]

DELIVERED, LATE, DROPPED, OUTAGE = 0, 1, 2, 3  # /radio/link status codes
_STREAM = 7919  # the radio's stream key beside the run's seed (the plants use others)
_BLOCK = 1024  # uniforms drawn at a time, per direction


# Bounds of the impairments (sim s): jitter and outages within a day, the longest run
# (`tandem.sitl.scenario.MAX_DURATION_S`): a larger value changes nothing a run can show,
# and a jitter of 1e308 s overflows the step arithmetic. Outages: at most 10,000 (one
# every 8.6 s over a day; each is an --outage argument of every SITL process).
MAX_JITTER_S = 86_400.0
MAX_OUTAGE_S = 86_400.0
MAX_OUTAGES = 10_000


@dataclass(frozen=True)
class Impairments:
    """Link impairments (off by default). Times in sim seconds.

    `in_outage` is O(log n): the outages, merged where they overlap, sorted by start,
    searched by bisection (`_spans`, computed once)."""

    jitter_s: float = 0.0  # extra latency, uniform in [0, jitter_s]
    loss: float = 0.0  # probability a sample is dropped
    # (start_s, length_s) each: every sample stamped inside is lost, both directions
    outages: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0.0):
            raise ValueError(f"radio jitter_s must be finite and non-negative, got {self.jitter_s}")
        if self.jitter_s > MAX_JITTER_S:
            raise ValueError(f"radio jitter_s must be at most {MAX_JITTER_S:g} s (a day), "
                             f"got {self.jitter_s:g}")  # fmt: skip
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"radio loss probability must be in [0, 1), got {self.loss}")
        if len(self.outages) > MAX_OUTAGES:
            raise ValueError(f"radio outages: at most {MAX_OUTAGES:,}, got {len(self.outages):,}")
        for out in self.outages:
            if len(out) != 2:
                raise ValueError(f"radio outage must be (start_s, length_s), got {out!r}")
            start, length = out
            if not (math.isfinite(start) and 0.0 <= start <= MAX_OUTAGE_S):
                raise ValueError(f"radio outage start must be finite and in [0, "
                                 f"{MAX_OUTAGE_S:g}] s, got {start:g}")  # fmt: skip
            if not (math.isfinite(length) and 0.0 < length <= MAX_OUTAGE_S):
                raise ValueError(f"radio outage length must be finite and > 0 s, at most "
                                 f"{MAX_OUTAGE_S:g} s, got {length:g}")  # fmt: skip

    @property
    def active(self) -> bool:
        """Whether any impairment is on."""
        return bool(self.loss or self.jitter_s or self.outages)

    @functools.cached_property
    def _spans(self) -> tuple[list[float], list[float]]:
        """(starts, ends) of the outages' union: disjoint [start, end) spans, sorted (those
        that overlap or touch merged: the union of half-open spans is unchanged)."""
        starts: list[float] = []
        ends: list[float] = []
        for start, length in sorted(self.outages):
            end = start + length
            if ends and start <= ends[-1]:
                ends[-1] = max(ends[-1], end)
            else:
                starts.append(start)
                ends.append(end)
        return starts, ends

    def in_outage(self, stamp_s: float) -> bool:
        """Whether a sample stamped stamp_s falls in an outage (O(log n): `_spans`)."""
        starts, ends = self._spans
        i = bisect.bisect_right(starts, stamp_s) - 1
        return i >= 0 and stamp_s < ends[i]


class LinkFates:
    """The fate of each sample on one direction of the link, in stamp order.

    `next(stamp_s)` → (status, extra latency L in s): OUTAGE or DROPPED (L = 0), or
    DELIVERED with L (the caller compares L with τ). Two uniforms are used per sample
    (loss, then jitter) whatever its fate, so an outage does not shift the later draws.
    """

    def __init__(self, impairments: Impairments, seed: int, direction: int) -> None:
        self.imp = impairments
        self._rng = np.random.default_rng([int(seed), _STREAM, int(direction)])
        self._u: list[float] = []
        self._i = 0

    def next(self, stamp_s: float) -> tuple[int, float]:
        if self._i >= len(self._u):
            self._u = self._rng.random(2 * _BLOCK).tolist()
            self._i = 0
        u_loss, u_jitter = self._u[self._i], self._u[self._i + 1]
        self._i += 2
        imp = self.imp
        if imp.outages and imp.in_outage(stamp_s):
            return OUTAGE, 0.0
        if u_loss < imp.loss:
            return DROPPED, 0.0
        return DELIVERED, u_jitter * imp.jitter_s


def link_fates(impairments: Impairments, seed: int) -> tuple[LinkFates, LinkFates]:
    """Both directions' fates (0 quadrotor→UGV, 1 UGV→quadrotor) of a run's seed."""
    return LinkFates(impairments, seed, 0), LinkFates(impairments, seed, 1)


class LockstepLink:
    """One direction in lockstep: the control step each sample is delivered at, or none.

    A sample of the sender's step s (stamp s·Δt_c) with extra latency L is delivered at
    step s + max(N, ⌈L/Δt_c⌉) (N = τ in control steps): at s + N exactly while L ≤ τ,
    later (LATE) beyond. Lists of one step stay in stamp order (samples are pushed in it).
    """

    def __init__(self, delay_steps: int, control_dt_s: float, fates: LinkFates) -> None:
        self.n = int(delay_steps)
        self.dtc = control_dt_s
        self.fates = fates
        self._due: dict[int, list] = {}

    def push(self, seq: int, item) -> tuple[int, int]:
        """The sample of the sender's step `seq` → (status, delivery step; −1 if lost)."""
        status, latency = self.fates.next(seq * self.dtc)
        if status != DELIVERED:
            return status, -1
        step = seq + max(self.n, math.ceil(latency / self.dtc - 1e-9))
        self._due.setdefault(step, []).append(item)
        return (LATE if step > seq + self.n else DELIVERED), step

    def due(self, step: int) -> list:
        """The samples delivered at control step `step` (oldest first), once."""
        return self._due.pop(step, [])


@dataclass
class RadioBuffer:
    """Real time: scheduling of samples for delivery at stamp + τ (wall s since the epoch)."""

    delay_s: float
    fates: tuple[LinkFates, LinkFates] | None = None  # by direction; None: no impairments
    counts: dict = field(
        default_factory=lambda: {"delivered": 0, "late": 0, "dropped": 0, "outage": 0}
    )
    _heap: list = field(default_factory=list)
    _seq: int = 0

    def accept(self, direction: int, row: tuple, now_s: float) -> tuple[float, int]:
        """Take a sample that arrived at now_s; return (due_s, status) and schedule it.

        A lost sample (DROPPED, OUTAGE) is not scheduled; a late one is scheduled for as
        soon as it arrives (after its extra latency).
        """
        due = row[0] + self.delay_s
        latency = 0.0
        if self.fates is not None:
            status, latency = self.fates[direction].next(row[0])
            if status != DELIVERED:
                self.counts["dropped" if status == DROPPED else "outage"] += 1
                return due, status
        arrival = now_s + latency
        status = DELIVERED if arrival <= due else LATE
        heapq.heappush(self._heap, (max(due, arrival), self._seq, direction, row, status))
        self._seq += 1
        return due, status

    def next_time(self) -> float | None:
        """When the next scheduled sample is to be delivered (None if none)."""
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now_s: float) -> list[tuple[int, tuple, int]]:
        """The samples due by now_s: (direction, row, status), oldest first."""
        out = []
        while self._heap and self._heap[0][0] <= now_s:
            _, _, direction, row, status = heapq.heappop(self._heap)
            self.counts["late" if status == LATE else "delivered"] += 1
            out.append((direction, row, status))
        return out
