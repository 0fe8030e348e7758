"""The radio's buffering rules, without transport: exact due steps, duplicates, order."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from tandem.comms.radio import DELIVERED, DROPPED, LATE, Impairments, RadioBuffer
from tandem.sitl.procs.vehicles import _RadioIn


class _Batches:
    """Stands in for a RowSubscriber's queue of already-decoded batches (no transport)."""

    def __init__(self, batches) -> None:
        self.bad = 0
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        for b in batches:
            self.q.put(("k", np.asarray(b, dtype=float)))

    def recv(self, timeout_s=None):
        try:
            return self.q.get_nowait()
        except queue.Empty:
            return None

    def try_recv(self):
        return self.recv()


def test_the_receiver_uses_exactly_the_sample_due_and_counts_duplicates():
    dt = 0.001
    rows = [[k * dt, float(k)] for k in range(10)]
    # out of order, with a duplicate of step 6
    batches = [rows[5:10], [rows[6]], rows[0:5]]
    rin = _RadioIn(_Batches(batches), dt, timeout_s=0.01)
    assert rin.exact(4)[1] == 4.0
    assert rin.exact(7)[1] == 7.0
    assert rin.duplicates == 1
    with pytest.raises(OSError, match="stamped step 42"):
        rin.exact(42)


def test_real_time_uses_the_newest_sample_not_later_than_t_minus_tau():
    dt = 0.01
    rin = _RadioIn(_Batches([[[k * dt, float(k)] for k in range(100)]]), dt, timeout_s=0.01)
    row = rin.latest_due(t_s=0.555, tau_s=0.3)
    assert row[0] == pytest.approx(0.25)  # stamp 0.25 ≤ 0.555 − 0.3 < 0.26


def test_radio_buffer_holds_until_due_and_counts_impairments():
    buf = RadioBuffer(1.0)
    assert buf.accept(0, (2.0, 1.0), now_s=2.1) == (3.0, DELIVERED)
    assert buf.pop_due(2.99) == []
    assert buf.pop_due(3.0) == [(0, (2.0, 1.0), DELIVERED)]
    lossy = RadioBuffer(1.0, Impairments(loss=0.5), np.random.default_rng(1))
    statuses = [lossy.accept(0, (float(k), 0.0), now_s=float(k))[1] for k in range(1000)]
    assert 400 < statuses.count(DROPPED) < 600
    late = RadioBuffer(0.01, Impairments(jitter_s=0.05), np.random.default_rng(2))
    got = [late.accept(1, (float(k), 0.0), now_s=float(k))[1] for k in range(200)]
    assert LATE in got and DELIVERED in got
    with pytest.raises(ValueError):
        Impairments(loss=1.0)
