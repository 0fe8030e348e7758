"""The radio's outage check (`Impairments.in_outage`): the union of the outages, found by
bisection among them merged, so that thousands of outages cost next to nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tandem.comms import radio
from tandem.comms.radio import Impairments

N_OUTAGES = 10_000  # the most a run may have (radio.MAX_OUTAGES)


def _brute(outages, t: float) -> bool:
    return any(start <= t < start + length for start, length in outages)


def test_in_outage_is_the_union_of_the_outages_and_fast():
    rng = np.random.default_rng(7)
    # small sets, overlapping, touching, nested, repeated: the check against each in turn
    for _ in range(300):
        n = int(rng.integers(1, 12))
        starts = rng.integers(0, 40, n).astype(float)
        lengths = rng.choice([0.5, 1.0, 2.0, 3.0, 7.5], n)
        outages = tuple(zip(starts.tolist(), lengths.tolist(), strict=True))
        imp = Impairments(outages=outages)
        stamps = np.concatenate([np.arange(-1.0, 52.0, 0.25), starts, starts + lengths])
        for t in stamps.tolist():
            assert imp.in_outage(t) == _brute(outages, t), (outages, t)
    # the most outages a run may have (integer bounds, exact: a grid tells the truth)
    starts = rng.integers(0, 80_000, N_OUTAGES)
    lengths = rng.integers(1, 30, N_OUTAGES)
    cover = np.zeros(80_100, dtype=int)
    np.add.at(cover, starts, 1)
    np.add.at(cover, starts + lengths, -1)
    inside = np.cumsum(cover) > 0  # second s covered by some outage
    imp = Impairments(outages=tuple(zip(starts.astype(float).tolist(),
                                        lengths.astype(float).tolist(), strict=True)))  # fmt: skip
    stamps = rng.uniform(-10.0, 80_090.0, 200_000)
    t0 = time.perf_counter()
    got = [imp.in_outage(t) for t in stamps.tolist()]
    took = time.perf_counter() - t0
    expected = (stamps >= 0) & inside[np.clip(np.floor(stamps).astype(int), 0, None)]
    assert np.array_equal(np.array(got), expected)
    # 200,000 lookups among 10,000 outages: ~0.2 s here; each checked against every outage
    # (as before) took 2e9 comparisons, minutes
    assert took < 5.0


def test_outages_are_bounded_in_number_and_time():
    assert radio.MAX_OUTAGES == N_OUTAGES
    Impairments(outages=((0.0, 1.0),) * N_OUTAGES)
    with pytest.raises(ValueError, match="radio outages: at most 10,000, got 10,001"):
        Impairments(outages=((0.0, 1.0),) * (N_OUTAGES + 1))
    with pytest.raises(ValueError, match="outage start must be finite and in"):
        Impairments(outages=((86_400.5, 1.0),))
    with pytest.raises(ValueError, match="outage length must be finite and > 0 s, at most"):
        Impairments(outages=((0.0, 86_400.5),))
    with pytest.raises(ValueError, match="jitter_s must be at most 86400 s"):
        Impairments(jitter_s=86_400.5)
