"""The MCAP writer (`sitl/mcap_log.py`): number formatting, and files any reader reads.

The files are checked with the `mcap` package's own readers (seeking and
streaming), not with the project's reader, so the writer's hand-built records are
held to the specification.
"""

from __future__ import annotations

import io
import json
import re
import struct
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Footer, Message
from mcap.stream_reader import StreamReader

from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_SCENARIO,
    NUMBER_WIDTH,
    TOPICS,
)
from tandem.analysis.logformat.writer import (
    CHUNK_BYTES,
    LogWriter,
    _message_payloads,
    _payload_width,
    format_numbers,
    write_log,
)
from tandem.sitl.scenario import load_scenario

PROPS = settings(max_examples=300, deadline=None, derandomize=True)
JSON_NUMBER = re.compile(r"^ *-?(0|[1-9][0-9]{0,8})\.[0-9]{9}$")
NULL = "null".rjust(NUMBER_WIDTH)


def _texts(values) -> list[str]:
    out = format_numbers(np.asarray(values, dtype=np.float64).reshape(1, -1))
    assert out.dtype == np.uint8
    assert out.shape == (1, np.size(values), NUMBER_WIDTH)
    return [row.tobytes().decode("ascii") for row in out[0]]


def _check_number(v: float, text: str) -> None:
    assert len(text) == NUMBER_WIDTH
    if not np.isfinite(v) or abs(v) >= 1e9:
        assert text == NULL
        assert json.loads(text) is None
        return
    assert JSON_NUMBER.match(text), repr(text)  # strict JSON grammar, no "-0.000000000"
    parsed = json.loads(text)
    assert isinstance(parsed, float)
    # the decimal text is within half a unit of the 9th decimal of v, plus the float64
    # rounding of |v|·1e9 (at most one ulp of v)
    err = abs(Decimal(text.strip()) - Decimal(float(v)))
    assert err <= Decimal("0.5e-9") + Decimal(float(np.spacing(abs(v)))), (v, text)
    if text.lstrip().startswith("-"):
        assert v < 0 and parsed < 0
    if parsed == 0.0:
        assert not text.lstrip().startswith("-")


finite_below = st.floats(-1e9, 1e9, allow_nan=False, allow_infinity=False, exclude_min=True,
                         exclude_max=True)  # fmt: skip
any_float = st.floats(allow_nan=True, allow_infinity=True)
scales = st.sampled_from([1e-10, 1e-9, 1e-6, 1e-3, 1.0, 1e3, 1e6, 1e8])


@PROPS
@given(v=finite_below)
def test_format_one_number(v):
    _check_number(v, _texts([v])[0])


@PROPS
@given(m=st.floats(-10.0, 10.0), s=scales)
def test_format_numbers_across_magnitudes(m, s):
    v = m * s
    _check_number(v, _texts([v])[0])


@PROPS
@given(vals=st.lists(finite_below | any_float | st.floats(-2000.0, 2000.0), min_size=1,
                     max_size=30))  # fmt: skip
def test_format_many_numbers_in_one_call(vals):
    # one call mixes magnitudes: the digit layout must not depend on the others
    for v, text in zip(vals, _texts(vals), strict=True):
        _check_number(v, text)
        assert text == _texts([v])[0]


@pytest.mark.parametrize(
    ("v", "text"),
    [
        (0.0, "0.000000000"),
        (-0.0, "0.000000000"),
        (-1e-12, "0.000000000"),
        (-4e-10, "0.000000000"),
        (-6e-10, "-0.000000001"),
        (1.5, "1.500000000"),
        (-1.5, "-1.500000000"),
        (-12345.6789, "-12345.678900000"),
        (999.9999999996, "1000.000000000"),
        (-999.9999999996, "-1000.000000000"),
        (0.9999999999, "1.000000000"),
        (1e6, "1000000.000000000"),
        (-123456789.0, "-123456789.000000000"),
    ],
)
def test_format_known_values(v, text):
    assert _texts([v])[0] == text.rjust(NUMBER_WIDTH)


@pytest.mark.parametrize("v", [1e9, -1e9, 1e12, float("nan"), float("inf"), float("-inf")])
def test_format_null(v):
    assert _texts([v, 1.0])[0] == NULL


def test_format_shape_2d():
    out = format_numbers(np.arange(12.0).reshape(3, 4))
    assert out.shape == (3, 4, NUMBER_WIDTH)
    assert out[2, 3].tobytes().decode().strip() == "11.000000000"


@pytest.mark.parametrize("topic", list(TOPICS))
def test_payloads_of_a_topic_have_one_length(topic):
    cols = TOPICS[topic].columns
    rng = np.random.default_rng(3)
    rows = rng.normal(scale=10.0 ** rng.integers(-3, 9, size=(50, len(cols))))
    rows[0, 1] = np.nan
    rows[1, -1] = -0.0
    rows[2, -1] = 5e9
    p = _message_payloads(cols, rows)
    assert p.shape == (50, _payload_width(cols))
    for row, src in zip(p, rows, strict=True):
        msg = json.loads(row.tobytes())
        assert list(msg) == list(cols)
        for c, v in zip(cols, src, strict=True):
            if not np.isfinite(v) or abs(v) >= 1e9:
                assert msg[c] is None
            else:
                assert msg[c] == pytest.approx(v, abs=1e-9, rel=1e-15)


# ---------------------------------------------------------------- files


def _rows(topic: str, n: int, rng, t0: float = 0.0) -> np.ndarray:
    cols = TOPICS[topic].columns
    t = t0 + np.arange(n) * 1e-3
    data = rng.normal(scale=3.0, size=(n, len(cols) - 1))
    return np.column_stack([t, data])


def _expected(v: float):
    return None if not np.isfinite(v) or abs(v) >= 1e9 else v


def _assert_message_matches(data: bytes, row: np.ndarray, cols) -> None:
    msg = json.loads(data)
    assert list(msg) == list(cols)
    for c, v in zip(cols, row, strict=True):
        want = _expected(v)
        if want is None:
            assert msg[c] is None
        else:
            assert msg[c] == pytest.approx(want, abs=1e-9, rel=1e-15)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A file with metadata, several topics (one with a single row, one empty)."""
    rng = np.random.default_rng(11)
    sc = load_scenario("seed-delay-1s")
    rows = {
        "/quad/state": _rows("/quad/state", 700, rng),
        "/ugv/state": _rows("/ugv/state", 300, rng, t0=0.25),
        "/landing": np.array([[12.345678901, 1.0, 0.12, 0.0]]),
        "/environment": np.zeros((0, len(TOPICS["/environment"].columns))),
    }
    rows["/quad/state"][5, 3] = np.nan
    rows["/quad/state"][6, 4] = np.inf
    rows["/quad/state"][7, 5] = -2e9
    rows["/quad/state"][8, 6] = -0.0
    meta = {
        METADATA_SCENARIO: sc.to_dict(),
        METADATA_DESIGN: sc.design.to_dict(),
        METADATA_ENGINE: {"engine": "test"},
    }
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    w = LogWriter(path, chunk_bytes=8192)
    for name, value in meta.items():
        w.metadata(name, value)
    counts = {}
    for topic, r in rows.items():
        # in two calls, so a topic spans several add_rows (and chunks)
        half = len(r) // 2
        counts[topic] = w.add_rows(topic, r[:half]) + w.add_rows(topic, r[half:])
    assert w.add_rows("/radio", []) == 0
    w.close()
    w.close()  # idempotent
    return path, rows, meta, counts


def test_file_summary_counts(written):
    path, rows, _, counts = written
    assert counts == {t: len(r) for t, r in rows.items()}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    stats = summary.statistics
    topic_of = {cid: ch.topic for cid, ch in summary.channels.items()}
    assert set(topic_of.values()) == set(TOPICS)
    got = {topic_of[cid]: n for cid, n in stats.channel_message_counts.items()}
    want = {t: len(rows.get(t, ())) for t in TOPICS}
    assert got == want
    assert stats.message_count == sum(want.values())
    assert stats.metadata_count == 3
    assert stats.chunk_count == len(summary.chunk_indexes) > 4
    assert stats.message_start_time == 0
    assert stats.message_end_time == round(12.345678901 * 1e9)
    for cid, ch in summary.channels.items():
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["required"] == list(TOPICS[ch.topic].columns)
        assert cid == ch.schema_id


def test_file_messages_decode_to_rows(written):
    path, rows, _, _ = written
    seen: dict[str, list] = {t: [] for t in TOPICS}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            seen[channel.topic].append(message)
    for topic in TOPICS:
        want = rows.get(topic, np.zeros((0, 1)))
        msgs = seen[topic]
        assert len(msgs) == len(want), topic
        lengths = {len(m.data) for m in msgs}
        assert len(lengths) <= 1, topic  # every payload of a topic has one length
        cols = TOPICS[topic].columns
        for m, row in zip(msgs, want, strict=True):
            assert m.log_time == round(row[0] * 1e9)
            assert m.publish_time == m.log_time
            _assert_message_matches(m.data, row, cols)
    # log-time order across topics, as a player reads it
    with open(path, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert times == sorted(times)
    assert len(times) == sum(len(r) for r in rows.values())


def test_file_metadata(written):
    path, _, meta, _ = written
    with open(path, "rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert [r.name for r in records] == [METADATA_SCENARIO, METADATA_DESIGN, METADATA_ENGINE]
    for r in records:
        assert list(r.metadata) == ["json"]
        assert json.loads(r.metadata["json"]) == json.loads(json.dumps(meta[r.name]))
    design = json.loads(records[1].metadata["json"])
    assert np.array(design["K"]).shape == (2, 4)


def test_file_streams_with_crcs(written):
    path, rows, _, _ = written
    n = 0
    footer = None
    with open(path, "rb") as f:
        for rec in StreamReader(f, validate_crcs=True).records:
            if isinstance(rec, Message):
                n += 1
            elif isinstance(rec, Footer):
                footer = rec
    assert n == sum(len(r) for r in rows.values())
    assert footer is not None and footer.summary_start > 0


def test_add_rows_rejects_wrong_columns(tmp_path):
    w = LogWriter(tmp_path / "x.mcap")
    try:
        with pytest.raises(ValueError, match="/ugv/state"):
            w.add_rows("/ugv/state", np.zeros((3, 5)))
    finally:
        w.close()


def _stream_messages(data: bytes) -> list[Message]:
    out = []
    try:
        for rec in StreamReader(io.BytesIO(data)).records:
            if isinstance(rec, Message):
                out.append(rec)
    except (EndOfFile, struct.error):
        pass  # the cut: what came before it is what counts
    return out


@pytest.fixture(scope="module")
def long_file(tmp_path_factory):
    rng = np.random.default_rng(5)
    rows = _rows("/ugv/state", 3000, rng)
    path = tmp_path_factory.mktemp("cut") / "run.mcap"
    write_log(path, {"/ugv/state": rows}, {"name": "x"}, {"K": [[0] * 4] * 2}, "test")
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    return rows, data, chunks


def test_default_chunks_hold_whole_file(long_file):
    rows, data, chunks = long_file
    per_chunk = CHUNK_BYTES // (9 + 22 + _payload_width(TOPICS["/ugv/state"].columns))
    assert len(chunks) == -(-len(rows) // per_chunk)
    assert all(c.uncompressed_size <= CHUNK_BYTES for c in chunks)
    assert len(_stream_messages(data)) == len(rows)


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.77, 0.999])
def test_truncated_file_readable_up_to_cut(tmp_path, fraction):
    rng = np.random.default_rng(6)
    rows = _rows("/ugv/state", 3000, rng)
    path = tmp_path / "run.mcap"
    w = LogWriter(path, chunk_bytes=4096)
    w.metadata(METADATA_ENGINE, {"engine": "test"})
    w.add_rows("/ugv/state", rows)
    w.close()
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 10
    data_end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cut = int(data_end * fraction)  # inside the data section
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert 0 < len(complete) < len(chunks)
    n_complete = int(np.sum(np.rint(rows[:, 0] * 1e9) <= complete[-1].message_end_time))
    msgs = _stream_messages(data[:cut])
    assert n_complete <= len(msgs) < len(rows)
    cols = TOPICS["/ugv/state"].columns
    for m, row in zip(msgs, rows, strict=False):  # a prefix, in order
        assert m.log_time == round(row[0] * 1e9)
        _assert_message_matches(m.data, row, cols)
    # cut inside the summary section: every message is there
    assert len(_stream_messages(data[: len(data) - 100])) == len(rows)


def test_flushed_file_readable_while_open(tmp_path):
    # a writer killed before close(): everything flushed so far is readable
    rng = np.random.default_rng(8)
    rows = _rows("/ugv/state", 500, rng)
    path = Path(tmp_path) / "run.mcap"
    w = LogWriter(path, chunk_bytes=4096)
    try:
        w.metadata(METADATA_SCENARIO, {"name": "x"})
        w.add_rows("/ugv/state", rows)
        w.flush()
        msgs = _stream_messages(path.read_bytes())
    finally:
        w.close()
    assert len(msgs) == len(rows)
    assert [m.log_time for m in msgs] == [round(t * 1e9) for t in rows[:, 0]]
