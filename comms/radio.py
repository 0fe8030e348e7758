"""The radio emulator's core: a buffered constant delay τ each way, with impairments.

A sample stamped t (sim time, first column of its row) is delivered to the other
vehicle at t + τ, never earlier: the buffer holds it until then. In lockstep the
receiver itself waits for the sample stamped exactly t − τ, so the radio passes
samples on at once and the delay is exact to the step; in real time the radio
holds each sample until the wall clock reaches epoch + t + τ.

Impairments (robustness runs): a random extra latency before the buffer, uniform
in [0, jitter_s] (absorbed while it is below τ; beyond, the sample is late), and
loss with probability `loss` (the sample is dropped). Knows nothing of what the
rows mean.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

__all__ = ["DELIVERED", "DROPPED", "LATE", "Impairments", "RadioBuffer"]

DELIVERED, LATE, DROPPED = 0, 1, 2


@dataclass(frozen=True)
class Impairments:
    """Optional link impairments (off by default)."""

    jitter_s: float = 0.0  # extra latency, uniform in [0, jitter_s]
    loss: float = 0.0  # probability a sample is dropped

    def __post_init__(self) -> None:
        if self.jitter_s < 0.0:
            raise ValueError("radio jitter must be non-negative")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError("radio loss probability must be in [0, 1)")


@dataclass
class RadioBuffer:
    """Scheduling of samples for delivery at stamp + τ (wall seconds since the epoch)."""

    delay_s: float
    impairments: Impairments = Impairments()
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    counts: dict = field(default_factory=lambda: {"delivered": 0, "late": 0, "dropped": 0})
    _heap: list = field(default_factory=list)
    _seq: int = 0

    def accept(self, direction: int, row: tuple, now_s: float) -> tuple[float, int]:
        """Take a sample that arrived at now_s; return (due_s, status) and schedule it.

        A dropped sample is not scheduled; a late one is scheduled for as soon as it
        arrives (after its jitter).
        """
        imp = self.impairments
        if imp.loss and self.rng.random() < imp.loss:
            self.counts["dropped"] += 1
            return row[0] + self.delay_s, DROPPED
        arrival = now_s + (self.rng.uniform(0.0, imp.jitter_s) if imp.jitter_s else 0.0)
        due = row[0] + self.delay_s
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
