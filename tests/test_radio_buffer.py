"""The radio's buffering rules, without transport: exact due steps, duplicates, order."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from tandem.comms.radio import (
    DELIVERED,
    DROPPED,
    LATE,
    OUTAGE,
    Impairments,
    LinkFates,
    LockstepLink,
    RadioBuffer,
    link_fates,
)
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
    dt, n = 0.001, 3
    rows = [[float(k), k * dt, 10.0 * k] for k in range(10)]  # seq, stamp, value
    batches = [rows[0:5], [rows[4]], rows[5:10]]  # with a duplicate of step 4
    rin = RadioIn(_Batches(batches), tuple, dt, timeout_s=0.01)
    assert [r[2] for r in rin.exact(n, n)] == [0.0]
    assert [r[2] for r in rin.exact(4 + n, n)] == [40.0]  # older ones are dropped
    assert [r[2] for r in rin.exact(7 + n, n)] == [70.0]
    assert rin.duplicates == 1
    with pytest.raises(OSError, match="step 42"):
        rin.exact(42 + n, n)


def test_slots_give_each_step_its_samples_ahead_of_time():
    dt, n = 0.01, 2
    # the radio's slots, filed by the decoder before the receiver gets there: step 2 got
    # seq 0; step 3 nothing (seq 1 late); step 4 seq 1 (late) and seq 2; a repeat of seq 2
    slots = {2: [(0, 0.0)], 3: [], 4: [(1, 0.01), (2, 0.02)], 5: [(2, 0.02)]}
    rin = RadioIn(_Batches([]), tuple, dt, timeout_s=0.01, slots=slots)
    assert rin.exact(2, n) == ((0, 0.0),)
    assert rin.exact(3, n) == ()
    assert rin.exact(4, n) == ((1, 0.01), (2, 0.02))
    assert rin.exact(5, n) == () and rin.duplicates == 1
    assert not slots
    with pytest.raises(OSError, match="step 4"):
        rin.exact(6, n)


def test_fates_are_seeded_per_direction_and_do_not_shift_with_outages():
    def draws(imp, seed, direction):
        fates = LinkFates(imp, seed, direction)
        return [fates.next(k * 0.01) for k in range(3000)]  # across the 1024-sample blocks

    imp = Impairments(loss=0.3, jitter_s=0.05)
    a = draws(imp, 5, 0)
    assert a == draws(imp, 5, 0)  # deterministic
    assert a != draws(imp, 5, 1)  # each direction its own stream
    assert a != draws(imp, 6, 0)
    b = draws(Impairments(loss=0.3, jitter_s=0.05, outages=((1.0, 0.5),)), 5, 0)
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        assert y == ((OUTAGE, 0.0) if 100 <= k < 150 else x)
    assert 0.25 < sum(s == DROPPED for s, _ in a) / len(a) < 0.35
    assert 0.0 <= min(x for s, x in a if s == DELIVERED) < max(x for _, x in a) <= 0.05


def test_lockstep_link_delivers_on_time_late_or_never():
    dtc, n = 0.01, 5
    q2u, _ = link_fates(Impairments(jitter_s=0.1, loss=0.2), seed=3)
    link = LockstepLink(n, dtc, q2u)
    delivered: dict[int, list] = {}
    statuses = []
    for s in range(400):
        status, step = link.push(s, s)
        statuses.append(status)
        if status in (DELIVERED, LATE):
            assert step == s + n if status == DELIVERED else step > s + n
        else:
            assert step == -1
        got = link.due(s + n)  # the receiver's step s + n: every sample due there, once
        assert got == sorted(got)
        for g in got:
            delivered.setdefault(g, []).append(s + n)
    assert {DELIVERED, LATE, DROPPED} <= set(statuses)
    assert all(len(v) == 1 for v in delivered.values())
    late = [s for s, st in enumerate(statuses) if st == LATE]
    assert all(delivered[s][0] > s + n for s in late if s in delivered)
    assert all(s not in delivered for s, st in enumerate(statuses) if st == DROPPED)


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
    lossy = RadioBuffer(1.0, link_fates(Impairments(loss=0.5), 1))
    statuses = [lossy.accept(0, (float(k), 0.0), now_s=float(k))[1] for k in range(1000)]
    assert 400 < statuses.count(DROPPED) < 600
    late = RadioBuffer(0.01, link_fates(Impairments(jitter_s=0.05), 2))
    got = [late.accept(1, (float(k), 0.0), now_s=float(k))[1] for k in range(200)]
    assert LATE in got and DELIVERED in got
    with pytest.raises(ValueError):
        Impairments(loss=1.0)
