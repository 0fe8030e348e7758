"""The radio's buffering rules, without transport: exact due steps, duplicates, order."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from tandem.comms.radio import DELIVERED, DROPPED, LATE, Impairments, RadioBuffer
from tandem.sitl.procs.controller import RadioIn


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
    rows = [[float(k), k * dt, 10.0 * k] for k in range(10)]  # seq, stamp, value
    # out of order, with a duplicate of step 6
    batches = [rows[5:10], [rows[6]], rows[0:5]]
    rin = RadioIn(_Batches(batches), tuple, dt, timeout_s=0.01)
    assert rin.exact(4)[0][2] == 40.0
    assert rin.exact(7)[0][2] == 70.0
    assert rin.duplicates == 1
    with pytest.raises(OSError, match="step 42"):
        rin.exact(42)


def test_real_time_uses_the_newest_sample_not_later_than_t_minus_tau():
    dt = 0.01
    rows = [[float(k), k * dt] for k in range(100)]
    rin = RadioIn(_Batches([rows]), tuple, dt, timeout_s=0.01)
    got = rin.released(t_s=0.555, tau_s=0.3)
    assert [r[0] for r in got] == list(range(26))  # stamps ≤ 0.555 − 0.3 < 0.26, in order
    assert rin.released(t_s=0.555, tau_s=0.3) == ()  # each is delivered once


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
