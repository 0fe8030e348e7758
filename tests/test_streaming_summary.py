"""The summary of rows taken as they come (`tandem.sitl.sim.streaming`) is the summary of
the whole rows, to the bit: `SummaryStream` against `record_of_rows` + `summarize` over
every row (what the SITL recorder computed when it kept every row), on runs made up to
reach every branch (no touchdown, a touchdown before or inside the tail, a diverging, a
converging and a bounded tail, NaN and infinite errors, runs too short for a tail, no
row at all), in blocks of many sizes, with the read-back blocks as small as numpy's own
pairwise blocks (128 rows) and at their default size.

The recorder's own run against the old computation on the same bytes, with real
processes: tests/test_recorder_robustness.py
(test_a_lockstep_runs_summary_is_the_whole_rows_summary).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tandem.analysis.logformat.schema import EVENT_BELOW_DECK, EVENT_TOUCHDOWN, TOPICS
from tandem.sitl.procs.recorder import port_drops
from tandem.sitl.scenario import load_scenario, with_overrides
from tandem.sitl.sim import streaming
from tandem.sitl.sim.streaming import SummaryStream, pairwise_sum
from tandem.sitl.sim.summary import record_of_rows, summarize

REL = len(TOPICS["/relative"].columns)


@pytest.mark.parametrize("leaf", [128, 136, 1000, 1 << 15])
def test_pairwise_sum_is_numpys_sum_whatever_the_pieces(leaf):
    """numpy's float64 sum of a contiguous array (pairwise, `pairwise_sum`'s docstring),
    reproduced from pieces of at most `leaf` values: equal as doubles for every length
    (values spread over 12 decades, so that any other order of the additions would
    round differently)."""
    rng = np.random.default_rng(leaf)
    for n in [0, 1, 7, 8, 9, 127, 128, 129, 255, 256, 257, 1000, 4097, 65_537, 250_001]:
        x = (rng.standard_normal(n) * 10.0 ** rng.integers(-6, 6, n)) ** 2
        calls = []

        def block(i, m, x=x, calls=calls):
            assert m <= leaf
            calls.append(m)
            return x[i : i + m].copy()

        got = pairwise_sum(block, 0, n, leaf)
        assert got == float(np.add.reduce(x)), n
        assert np.sqrt(np.float64(0.0 + got) / np.intp(max(n, 1))) == np.sqrt(
            np.mean(x) if n else 0.0
        )
        if n > leaf:
            assert len(calls) > 1
        if n > 3:  # an inner range, as the second half's
            lo = n // 3
            assert pairwise_sum(block, lo, n - lo, leaf) == float(np.add.reduce(x[lo:]))


def test_pairwise_sum_refuses_pieces_smaller_than_numpys():
    with pytest.raises(ValueError, match="at least 128"):
        pairwise_sum(lambda i, m: np.zeros(m), 0, 10, 64)


def _scenario(delay_s: float = 1.0, duration_s: float = 400.0):
    return with_overrides(load_scenario("seed-delay-1s"), delay_s=delay_s,
                          duration_s=duration_s)  # fmt: skip


def _run(kind: str, n: int, rng) -> dict[str, np.ndarray]:
    """Rows of a made-up run of n physics steps (1 ms): /relative, /contact, /landing,
    /mavlink (the topics the summary and port_drops read)."""
    t = np.arange(n) * 0.001
    s = t + 1.0
    if kind == "converging":
        e = 5.0 * np.exp(-0.01 * s) * np.abs(np.sin(0.7 * s)) + 1e-3 * rng.random(n)
    elif kind == "diverging":
        e = 0.1 * np.exp(0.01 * s) * np.abs(np.sin(0.7 * s))
    else:  # bounded, a noise floor
        e = 1.0 + 0.5 * np.abs(np.sin(0.9 * s)) + 0.05 * rng.standard_normal(n)
    rel = np.zeros((n, REL))
    rel[:, 0], rel[:, 3] = t, e
    rel[:, 1], rel[:, 2] = 0.6 * e, 0.8 * e
    contact = np.empty((0, 5))
    landing = np.empty((0, 4))
    if n:
        contact = np.array([[t[n // 3], EVENT_BELOW_DECK, 0.5, 0.6, 0.78],
                            [t[n // 2], EVENT_TOUCHDOWN, 0.1, -0.2, 0.22],
                            [t[-1], EVENT_TOUCHDOWN, 0.3, 0.3, 0.42]])  # fmt: skip
        landing = np.array([[t[n // 4], 1.0, 0.4, 0.0], [t[-1], 2.0, np.nan, 1.0],
                            [t[n // 3], 1.0, 0.2, 1.0]])  # fmt: skip
    mav = np.array([[1.0, 1, 10, 3, 0, 0, 0], [1.0, 3, 3, 10, 1, 0, 0],
                    [2.0, 1, 20, 6, 0, 0, 2], [2.0, 1, 21, 7, 0, 0, 2],  # equal t: the later
                    [0.5, 5, 1, 0, 0, 0, 0]], dtype=float)  # fmt: skip
    return {"/relative": rel, "/contact": contact, "/landing": landing, "/mavlink": mav}


def _whole(sc, rows: dict[str, np.ndarray], touchdown: bool) -> tuple[object, dict]:
    full = {t: np.empty((0, len(c.columns))) for t, c in TOPICS.items()}
    full.update(rows)
    if not touchdown:
        full["/contact"] = full["/contact"][full["/contact"][:, 1] != EVENT_TOUCHDOWN]
    for t in ("/relative", "/mavlink"):
        full[t] = full[t][np.argsort(full[t][:, 0], kind="stable")]
    rec = record_of_rows(sc, "sitl-lockstep", full, 12.5)
    return rec, full


def _streamed(sc, rows: dict[str, np.ndarray], touchdown: bool, rng, tmp_path):
    stream = SummaryStream(tmp_path)
    contact = rows["/contact"]
    if not touchdown:
        contact = contact[contact[:, 1] != EVENT_TOUCHDOWN]
    feed = {**rows, "/contact": contact}
    for topic, r in feed.items():
        i = 0
        while i < len(r):  # blocks of many sizes
            m = int(rng.choice([1, 2, 7, 100, 999, 5000, 40_000]))
            stream.add(topic, r[i : i + m])
            i += m
    return stream


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, va in a.items():
        vb = b[k]
        if isinstance(va, float) and math.isnan(va):
            assert isinstance(vb, float) and math.isnan(vb), k
        else:
            assert va == vb, (k, va, vb)


CASES = [  # kind, steps, touchdown, what to break, delay
    ("converging", 400_001, False, None, 1.0),
    ("diverging", 300_000, False, None, 1.0),
    ("bounded", 250_000, False, None, 1.0),
    ("bounded", 250_000, True, None, 1.0),  # touchdown at 125 s: the tail before it
    ("converging", 400_001, True, None, 1.0),
    ("bounded", 300_000, False, "nan_end", 1.0),  # the last rows NaN: fewer rows kept
    ("bounded", 300_000, False, "nan_inside", 1.0),
    ("diverging", 300_000, False, "inf", 1.0),
    ("converging", 300_000, False, "nan_all_tail", 1.0),
    ("bounded", 390_000, False, None, 6.2),  # windows of 31 s
    ("bounded", 70_000, False, None, 1.0),  # too short for a tail
    ("bounded", 15, False, None, 1.0),  # fewer rows than the median's 16
    ("bounded", 2, True, None, 1.0),
    ("bounded", 1, False, None, 1.0),
    ("bounded", 0, False, None, 1.0),  # no /relative row at all
]


@pytest.mark.parametrize("block", [128, 1 << 15])
@pytest.mark.parametrize(("kind", "n", "touchdown", "breaks", "delay"), CASES)
def test_the_streamed_summary_is_the_whole_rows_summary(
    kind, n, touchdown, breaks, delay, block, monkeypatch, tmp_path
):
    monkeypatch.setattr(streaming, "BLOCK_ROWS", block)
    rng = np.random.default_rng(n + block)
    sc = _scenario(delay, duration_s=max(1.0, n / 1000.0))
    rows = _run(kind, n, rng)
    rel = rows["/relative"]
    if breaks == "nan_end":
        rel[-500:, 3] = np.nan
    elif breaks == "nan_inside":
        rel[rng.integers(0, n, 300), 3] = np.nan
    elif breaks == "inf":
        rel[n // 2, 3] = np.inf
    elif breaks == "nan_all_tail":
        rel[n // 2 :, 3] = np.nan
    rec_whole, full = _whole(sc, rows, touchdown)
    want = summarize(rec_whole, "run.mcap", port_drops={}, rejected={})
    stream = _streamed(sc, rows, touchdown, rng, tmp_path)
    try:
        rec = stream.record(sc, "sitl-lockstep", 12.5)
        got = stream.summary(rec, "run.mcap", port_drops={}, rejected={})
    finally:
        stream.close()
    _same(got, want)
    assert (rec.touchdown_time_s, rec.descents, rec.aborts, rec.end_time_s) == (
        rec_whole.touchdown_time_s, rec_whole.descents, rec_whole.aborts, rec_whole.end_time_s
    )  # fmt: skip
    assert rec.below_deck_outside_footprint == rec_whole.below_deck_outside_footprint
    assert port_drops({}, stream.mavlink()) == port_drops({}, full["/mavlink"])
    assert stream.counts["/relative"] == n
    if n > 200_000 and breaks is None:  # the cases meant to reach the tail do
        assert want["error_envelope_rate_per_s"] is not None or touchdown


def test_relative_rows_out_of_order_are_counted_not_taken(tmp_path):
    stream = SummaryStream(tmp_path)
    rows = np.zeros((6, REL))
    rows[:, 0] = (0.0, 0.001, 0.001, 0.003, 0.002, 0.004)
    rows[:, 3] = np.arange(6.0)
    stream.add("/relative", rows[:3])
    stream.add("/relative", rows[3:])
    assert stream.unordered == 2 and stream.relative.n == 4
    np.testing.assert_array_equal(stream.relative.read(0, 4)[:, 0], [0, 0.001, 0.003, 0.004])
    assert stream.relative.first_index(0.003) == 2
    assert stream.relative.first_index(0.003, strict=True) == 3
    stream.close()
