"""The MCAP writer (`analysis/logformat/writer.py`): number formatting, files any reader reads.

The files are checked with the `mcap` package's own readers (seeking and
streaming), not with the project's reader, so the writer's hand-built records are
held to the specification; and byte for byte against the writer as it was before it
was sped up (kept below as a slow reference), edge values included.
"""

from __future__ import annotations

import io
import json
import re
import struct
import zlib
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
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
    BackgroundLogWriter,
    LogWriter,
    _crc32,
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


# ------------------------------------------------ byte identity with the reference writer
#
# The writer before it was sped up (numbers formatted by 3-digit groups of bytes, one
# Message record array per chunk), kept verbatim as the reference: the fast writer,
# and the background one, must write the very same bytes.


def _ref_lut(blank_zero: str) -> np.ndarray:
    if not blank_zero:
        return np.array([list(f"{k:03d}".encode()) for k in range(1000)], dtype=np.uint8)
    rows = [f"{k:3d}".encode() if k else blank_zero.encode() for k in range(1000)]
    return np.array([list(r) for r in rows], dtype=np.uint8)


_REF_LUT = np.concatenate([_ref_lut(""), _ref_lut("   "), _ref_lut("  0")])
_REF_EDGES = 10.0 ** np.arange(1, 9)
_REF_NULL = np.frombuffer(b"null".rjust(NUMBER_WIDTH), dtype=np.uint8)


def _ref_format_numbers(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v) & (np.abs(v) < 1e9)
    scaled = np.rint(np.where(ok, np.abs(v), 0.0) * 1e9)
    ip = np.floor(scaled / 1e9)
    fp = scaled - ip * 1e9
    fix = fp < 0
    ip[fix] -= 1
    fp[fix] += 1e9
    fix = fp >= 1e9
    ip[fix] += 1
    fp[fix] -= 1e9

    def split(x):
        hi = np.floor(x / 1e6)
        mid = np.floor((x - hi * 1e6) / 1e3)
        lo = x - hi * 1e6 - mid * 1e3
        return hi.astype(np.intp), mid.astype(np.intp), lo.astype(np.intp)

    f1, f2, f3 = split(fp)
    out = np.empty((*v.shape, NUMBER_WIDTH), dtype=np.uint8)
    out[..., 0:7] = ord(" ")
    if ip.max(initial=0.0) < 1000.0:
        out[..., 7:10] = _REF_LUT[ip.astype(np.intp) + 2000]
    else:
        i1, i2, i3 = split(ip)
        out[..., 1:4] = _REF_LUT[i1 + 1000]
        out[..., 4:7] = _REF_LUT[i2 + np.where(i1 > 0, 0, 1000)]
        out[..., 7:10] = _REF_LUT[i3 + np.where(ip >= 1000, 0, 2000)]
    out[..., 10] = ord(".")
    out[..., 11:14] = _REF_LUT[f1]
    out[..., 14:17] = _REF_LUT[f2]
    out[..., 17:20] = _REF_LUT[f3]
    neg = (v < 0) & (scaled > 0)
    if neg.any():
        idx = np.nonzero(neg)
        n_int = 1 + np.searchsorted(_REF_EDGES, ip[idx], side="right")
        out[(*idx, 9 - n_int)] = ord("-")
    bad = ~ok
    if bad.any():
        out[bad] = _REF_NULL
    return out


def _ref_payloads(columns: tuple[str, ...], rows: np.ndarray) -> np.ndarray:
    nums = _ref_format_numbers(rows)
    keys = [(("{" if j == 0 else ",") + f'"{c}":').encode() for j, c in enumerate(columns)]
    width = sum(len(k) for k in keys) + NUMBER_WIDTH * len(columns) + 1
    out = np.empty((rows.shape[0], width), dtype=np.uint8)
    pos = 0
    for j, key in enumerate(keys):
        out[:, pos : pos + len(key)] = np.frombuffer(key, np.uint8)
        pos += len(key)
        out[:, pos : pos + NUMBER_WIDTH] = nums[:, j, :]
        pos += NUMBER_WIDTH
    out[:, pos] = ord("}")
    return out


class _ReferenceWriter:
    """The writer as it was, whole (header, chunks, message indexes, summary)."""

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES, level: int = 1) -> None:
        self._f = open(path, "wb")  # noqa: SIM115
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._chunk_bytes = chunk_bytes
        self._schemas, self._channels, self._chunk_indexes, self._metadata_indexes = [], {}, [], []
        self._counts, self._seq, self._t0, self._t1 = {}, 0, None, 0
        self._f.write(b"\x89MCAP0\r\n")
        b = RecordBuilder()
        Header(profile="", library="tandem").write(b)
        for i, topic in enumerate(TOPICS.values(), start=1):
            s = Schema(id=i, name=topic.name, encoding="jsonschema", data=topic.json_schema())
            c = Channel(id=i, topic=topic.name, message_encoding="json", metadata={}, schema_id=i)
            s.write(b)
            c.write(b)
            self._schemas.append(s)
            self._channels[topic.name] = c
            self._counts[i] = 0
        self._f.write(b.end())

    def metadata(self, name: str, value: dict) -> None:
        b = RecordBuilder()
        Metadata(name=name, metadata={"json": json.dumps(value)}).write(b)
        data = b.end()
        self._metadata_indexes.append(
            MetadataIndex(offset=self._f.tell(), length=len(data), name=name)
        )
        self._f.write(data)

    def add_rows(self, topic: str, rows) -> int:
        arr = np.asarray(rows, dtype=np.float64)
        if arr.size == 0:
            return 0
        cols = TOPICS[topic].columns
        ch = self._channels[topic].id
        per_chunk = max(1, self._chunk_bytes // (9 + 22 + _payload_width(cols)))
        t_ns = np.rint(arr[:, 0] * 1e9).astype(np.uint64)
        for start in range(0, arr.shape[0], per_chunk):
            block = slice(start, start + per_chunk)
            self._chunk(ch, t_ns[block], _ref_payloads(cols, arr[block]))
        self._counts[ch] += arr.shape[0]
        return arr.shape[0]

    def _chunk(self, ch: int, t_ns: np.ndarray, payload: np.ndarray) -> None:
        n, w = payload.shape
        rec = np.zeros(n, dtype=np.dtype([
            ("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
            ("lt", "<u8"), ("pt", "<u8"), ("data", "u1", (w,)),
        ]))  # fmt: skip
        rec["op"] = Opcode.MESSAGE
        rec["len"] = 22 + w
        rec["ch"] = ch
        rec["seq"] = np.arange(self._seq, self._seq + n, dtype=np.uint64).astype(np.uint32)
        rec["lt"] = t_ns
        rec["pt"] = t_ns
        rec["data"] = payload
        self._seq += n
        records = rec.tobytes()
        compressed = self._zstd.compress(records)
        t_start, t_end = int(t_ns.min()), int(t_ns.max())
        self._t0 = t_start if self._t0 is None else min(self._t0, t_start)
        self._t1 = max(self._t1, t_end)
        chunk_start = self._f.tell()
        head = struct.pack("<QQQI", t_start, t_end, len(records), zlib.crc32(records))
        comp = b"zstd"
        body = head + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(compressed))
        self._f.write(struct.pack("<BQ", Opcode.CHUNK, len(body) + len(compressed)))
        self._f.write(body)
        self._f.write(compressed)
        chunk_len = self._f.tell() - chunk_start
        idx = np.zeros(n, dtype=[("t", "<u8"), ("off", "<u8")])
        idx["t"] = t_ns
        idx["off"] = np.arange(n, dtype=np.uint64) * np.uint64(9 + 22 + w)
        ib = idx.tobytes()
        mi_start = self._f.tell()
        self._f.write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(ib), ch, len(ib)))
        self._f.write(ib)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_start,
                message_end_time=t_end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_len,
                message_index_offsets={ch: mi_start},
                message_index_length=self._f.tell() - mi_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(records),
            )
        )

    def close(self) -> None:
        b = RecordBuilder()
        DataEnd(data_section_crc=0).write(b)
        self._f.write(b.end())
        summary_start = self._f.tell()
        sb = RecordBuilder()
        offsets = []

        def group(opcode, records):
            start = sb.count
            for r in records:
                r.write(sb)
            if sb.count > start:
                offsets.append(SummaryOffset(opcode, summary_start + start, sb.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t0 or 0,
            message_end_time=self._t1,
            channel_message_counts=dict(self._counts),
        )])  # fmt: skip
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        self._f.write(sb.end())
        fb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=0).write(
            fb
        )
        self._f.write(fb.end())
        self._f.write(b"\x89MCAP0\r\n")
        self._f.close()


_ULP_BELOW_1E9 = float(np.nextafter(1e9, 0.0))
EDGE_VALUES = np.array([
    0.0, -0.0, 1.0, -1.0, 5e-324, -5e-324, 1e-300, 1e-12, -1e-12,
    # the 9th decimal's rounding: below, at (half to even, of the float64 product) and above
    4e-10, 4.999999e-10, 5e-10, 5.000001e-10, 6e-10, -4e-10, -5e-10, -6e-10,
    1.5e-9, 2.5e-9, -2.5e-9, 0.0000000015, 1.0000000005, 1.0000000015, -1.0000000005,
    0.1234567895, 123.4567890125, -123.4567890125, 0.9999999995, 0.9999999994999,
    9.9999999995, 99.9999999995, 999.9999999995, 999.9999999996, -999.9999999996,
    999.999999999, 1000.0, -1000.0, 1000.0000000004, 9999.9999999995, 12345.6789,
    0.1, 0.2, 0.3, 1 / 3, -2 / 3, 2.675, 10.0, 100.0, 1e6, -1e6, 2**53 / 1e9,
    9007199.254740993, 123456789.123456789, -123456789.0, 99999999.99999999,
    _ULP_BELOW_1E9, -_ULP_BELOW_1E9, 1e9, -1e9, 1e9 + 1, 1e12, -1e300, 1e308,
    np.inf, -np.inf, np.nan, -np.nan,
])  # fmt: skip


def _edge_rows(topic: str, n: int, rng, t0: float = 0.0) -> np.ndarray:
    """Rows of a topic whose numbers are the edge values, random floats of every
    magnitude (and sign, and random bit patterns: NaN payloads, subnormals, huge)."""
    m = len(TOPICS[topic].columns)
    data = rng.normal(size=(n, m - 1)) * 10.0 ** rng.integers(-12, 10, size=(n, m - 1))
    bits = rng.integers(0, 2**63, size=(n, m - 1), dtype=np.int64) * rng.choice([1, -1], (n, 1))
    pick = rng.random((n, m - 1))
    data = np.where(pick < 0.1, bits.view(np.float64), data)
    data = np.where(pick > 0.8, rng.choice(EDGE_VALUES, size=(n, m - 1)), data)
    if n >= 200:  # a chunk's worth in which every value is small (the writer's common case)
        data[100:200] = rng.normal(scale=50.0, size=data[100:200].shape)
    flat = data.reshape(-1)
    flat[: EDGE_VALUES.size] = EDGE_VALUES[: flat.size]
    t = t0 + np.arange(n) * 1e-3
    return np.column_stack([t, data])


def test_edge_values_formatted_as_the_reference():
    for v in EDGE_VALUES:
        want = _ref_format_numbers(np.array([[v]]))
        assert format_numbers(np.array([[v]])).tobytes() == want.tobytes(), v
        # and in one call with values of other magnitudes
        mixed = np.array([[v, 1.5, -2e3, np.nan, v]])
        assert format_numbers(mixed).tobytes() == _ref_format_numbers(mixed).tobytes(), v


@PROPS
@given(vals=st.lists(any_float | finite_below | st.floats(-2000.0, 2000.0) | scales, min_size=1,
                     max_size=40))  # fmt: skip
def test_format_numbers_equals_reference(vals):
    v = np.array(vals, dtype=np.float64).reshape(1, -1)
    assert format_numbers(v).tobytes() == _ref_format_numbers(v).tobytes()


@PROPS
@given(m=st.floats(-10.0, 10.0), s=scales, k=st.integers(0, 20))
def test_format_numbers_near_half_units_equals_reference(m, s, k):
    # x.xxxxxxxxx5 and its float64 neighbours, at every magnitude
    base = np.round(m * s, 9) + 5e-10
    v = np.array([[base + i * np.spacing(base) for i in range(-k, k + 1)]])
    assert format_numbers(v).tobytes() == _ref_format_numbers(v).tobytes()


def test_random_bit_patterns_formatted_as_the_reference():
    rng = np.random.default_rng(21)
    bits = rng.integers(-(2**63), 2**63 - 1, size=(2000, 7), dtype=np.int64, endpoint=True)
    v = bits.view(np.float64)
    assert format_numbers(v).tobytes() == _ref_format_numbers(v).tobytes()


def _write_edge_file(writer, seed: int) -> None:
    rng = np.random.default_rng(seed)
    writer.metadata(METADATA_SCENARIO, {"name": "edge", "x": [1.5, -0.0]})
    writer.metadata(METADATA_ENGINE, {"engine": "test"})
    t0 = 0.0
    for rep in range(2):  # every topic twice: a topic spans several add_rows and chunks
        for i, topic in enumerate(TOPICS):
            n = [1, 7, 333, 1200][(i + rep) % 4]
            writer.add_rows(topic, _edge_rows(topic, n, rng, t0=t0))
            t0 += 0.4
    writer.add_rows("/radio", np.zeros((0, len(TOPICS["/radio"].columns))))


@pytest.mark.parametrize("chunk_bytes", [1, 500, 8192, CHUNK_BYTES])
def test_file_bytes_equal_the_reference_writer(tmp_path, chunk_bytes):
    ref, new = tmp_path / "ref.mcap", tmp_path / "new.mcap"
    for cls, path in ((_ReferenceWriter, ref), (LogWriter, new)):
        w = cls(path, chunk_bytes=chunk_bytes)
        _write_edge_file(w, seed=chunk_bytes)
        w.close()
    assert new.read_bytes() == ref.read_bytes()


def test_file_of_a_run_equals_the_reference_writer(tmp_path):
    # smooth, realistic rows of every topic in blocks as the engine hands them over
    rng = np.random.default_rng(4)
    paths = (tmp_path / "ref.mcap", tmp_path / "new.mcap")
    blocks = []
    for k in range(3):
        for topic, t in TOPICS.items():
            n = 2000
            walk = np.cumsum(rng.normal(scale=1e-3, size=(n, len(t.columns) - 1)), axis=0)
            blocks.append((topic, np.column_stack([k * 2.0 + np.arange(n) * 1e-3, walk])))
    for cls, path in zip((_ReferenceWriter, LogWriter), paths, strict=True):
        w = cls(path)
        w.metadata(METADATA_ENGINE, {"engine": "test"})
        for topic, rows in blocks:
            w.add_rows(topic, rows)
        w.close()
    assert paths[1].read_bytes() == paths[0].read_bytes()


# ---------------------------------------------------------------- background writer


def _message_count(path: Path) -> int:
    with open(path, "rb") as f:
        return make_reader(f).get_summary().statistics.message_count


def test_background_writer_writes_the_same_bytes(tmp_path):
    fg, bg = tmp_path / "fg.mcap", tmp_path / "bg.mcap"
    w = LogWriter(fg, chunk_bytes=8192)
    _write_edge_file(w, seed=3)
    w.close()
    b = BackgroundLogWriter(bg, chunk_bytes=8192)
    _write_edge_file(b, seed=3)
    b.flush()  # everything so far is in the file, readable while the writer is open
    assert len(_stream_messages(bg.read_bytes())) == _message_count(fg)
    b.close()
    b.close()  # idempotent
    assert bg.read_bytes() == fg.read_bytes()


def test_background_writer_checks_rows_in_the_caller(tmp_path):
    w = BackgroundLogWriter(tmp_path / "x.mcap")
    try:
        with pytest.raises(ValueError, match="/ugv/state"):
            w.add_rows("/ugv/state", np.zeros((3, 5)))
        with pytest.raises(ValueError, match="t_s"):
            w.add_rows("/ugv/state", np.array([[np.nan, 0.0, 0.0, 0.0]]))
        rows = np.array([[0.5, 1.0, 2.0, 3.0]])
        assert w.add_rows("/ugv/state", rows) == 1
        rows[:] = -7.0  # the writer took a copy
        assert w.add_rows("/ugv/state", []) == 0
    finally:
        w.close()
    with pytest.raises(ValueError, match="closed"):
        w.add_rows("/ugv/state", np.array([[1.0, 1.0, 2.0, 3.0]]))
    with open(tmp_path / "x.mcap", "rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages()]
    assert [json.loads(m.data)["X_m"] for m in msgs] == [1.0]


def test_background_writer_reports_a_failing_child(tmp_path):
    w = BackgroundLogWriter(tmp_path / "x.mcap", level=23)  # zstd refuses the level
    w.add_rows("/ugv/state", np.array([[0.5, 1.0, 2.0, 3.0]]))
    with pytest.raises(RuntimeError, match="level"):
        w.close()


def test_background_writer_unwritable_path_fails_at_once(tmp_path):
    with pytest.raises(OSError):
        BackgroundLogWriter(tmp_path / "missing" / "x.mcap")


def test_chunk_crc_is_zlibs():
    rng = np.random.default_rng(2)
    for n in (0, 1, 3, 8, 15, 16, 17, 64, 1000, 4097, CHUNK_BYTES - 1, CHUNK_BYTES + 1):
        a = rng.integers(0, 256, n + 5, dtype=np.uint8)
        view = memoryview(a)[3 : 3 + n]  # unaligned, as a chunk's records are
        assert _crc32(view) == zlib.crc32(view), n
