"""Write a run as one MCAP file with the topics of `tandem.analysis.logformat.schema`, fast.

Every physics step of every topic is a JSON message (JSON-schema channels that
Foxglove plots), yet a 120 s, 1 kHz run (9 M numbers, 1.2 M messages, 315 MB of
JSON) must be written in well under a second. Python's per-message cost (formatting
~0.2–0.5 µs per float, ~3.6 µs per `mcap.Writer.add_message`) would make that
~10 s, so this writer builds whole chunks with numpy instead:

- numbers are fixed point with 9 decimals, right-aligned in a fixed-width field
  padded with spaces (valid JSON): 1 nm, 1 nrad, 1 ns resolution; values that are
  not finite or not below 1e9 in magnitude are written as `null`;
- so every message of a topic has the same length: the Message records of a topic
  live in one reusable byte buffer whose constant bytes (opcode, lengths, channel,
  keys, padding) are written once; per block only the sequence numbers, times and
  the digits are stored into it, as whole 8-byte words: a number's text is two
  uint64 words looked up in tables by integer arithmetic on round(|v|·1e9) (about
  15 ns a number all told, where formatting 3-digit groups of bytes took 160);
  the rare number that is not finite or has 4 or more integer digits is formatted
  by the general (slower) path and patched in; a chunk is formatted at a time,
  so the buffer and the temporaries stay in cache;
- chunks are small (`CHUNK_BYTES` uncompressed) and zstd-compressed (the most of
  the time left: ~0.4–0.6 s of a 120 s run's 0.7 s); the summary
  (schemas, channels, statistics, chunk and metadata indexes) follows the MCAP
  specification, so any MCAP reader reads the file.

`BackgroundLogWriter` is the same writer in a child process: the producer (the
simulation loop) only copies its arrays into a pipe (~0.04 s for a 120 s run), and
the formatting and zstd (~0.7 s of CPU, zstd the most of it) run on another core
at the same time; the file is byte-for-byte the one `LogWriter` writes from the
same calls. (Not a thread: the numpy calls would each wait for the GIL that the
pure-Python simulation loop holds, and slow it down.)

With `foxglove=True` the same file also carries Foxglove's well-known messages
(`tandem.analysis.logformat.foxglove`: transforms, scene, map fixes, events) at 30 Hz of
sim time, JSON of varying length, derived from the rows and written in their own chunks
(one topic per chunk, so a reader of the flat topics never decompresses them): about
40 µs per 30 Hz frame, 0.15 s of a 120 s run.

`tandem.analysis.logformat.reader` parses such messages back with numpy (and falls back to
`json.loads` for messages of any other shape).
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import json
import struct
import threading
from collections.abc import Mapping
from functools import cache
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

try:  # installed with pymavlink: the same CRC-32 as zlib's, ~15x as fast (4 µs a chunk)
    from fastcrc.crc32 import iso_hdlc as _crc32
except ImportError:  # pragma: no cover
    from zlib import crc32 as _crc32

from tandem.analysis.logformat.foxglove import (
    WELL_KNOWN,
    FoxgloveDeriver,
    FoxgloveMessage,
    Geometry,
    schema_data,
)
from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_OUTCOME,
    METADATA_SCENARIO,
    NUMBER_WIDTH,
    TOPICS,
)

__all__ = ["CHUNK_BYTES", "BackgroundLogWriter", "LogWriter", "format_numbers", "write_log"]

MAGIC = b"\x89MCAP0\r\n"
CHUNK_BYTES = 256 * 1024  # uncompressed; a killed writer loses at most one chunk
_LIMIT = 1e9  # nine integer digits
_NULL = np.frombuffer(b"null".rjust(NUMBER_WIDTH), dtype=np.uint8)
_HEAD = 9 + 22  # a Message record before its payload: opcode, length, channel, seq, 2 times
_WORD_A, _WORD_B = 4, 12  # offsets of the two 8-byte words of a number's text in its field
_FAST_BELOW = 1e12  # round(|v|·1e9) below this: at most 3 integer digits, the tables' range
_MSG_HEAD = struct.Struct("<BQHIQQ")  # a Message record before its payload


# ---------------------------------------------------------------- number text


def _words(chars: np.ndarray) -> np.ndarray:
    """uint8 (k, 8) ASCII → the little-endian uint64 (k,) that stores those bytes."""
    return np.ascontiguousarray(chars, dtype=np.uint8).view("<u8").reshape(-1)


def _build_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The word tables of the fast path.

    A[q + 10000·negative], q = 10·(integer part) + first decimal (integer part < 1000):
    bytes 4..11 of the field, "  -123.4" (integer part right-aligned with its sign,
    the point, the first decimal; bytes 0..3 are spaces). HI[k], LO[k], k < 10000:
    decimals 2–5 and 6–9, "0123" in the low and in the high four bytes of bytes 12..19.
    """
    q = np.arange(10_000)
    ip = q // 10
    chars = np.full((2, 10_000, 8), ord(" "), dtype=np.uint8)
    chars[:, :, 3] = np.where(ip >= 100, 48 + ip // 100, 32)
    chars[:, :, 4] = np.where(ip >= 10, 48 + (ip // 10) % 10, 32)
    chars[:, :, 5] = 48 + ip % 10
    chars[:, :, 6] = ord(".")
    chars[:, :, 7] = 48 + q % 10
    n_int = 1 + (ip >= 10) + (ip >= 100)
    chars[1, q, 5 - n_int] = ord("-")
    digits = np.zeros((10_000, 8), dtype=np.uint8)
    for i, p in enumerate((1000, 100, 10, 1)):
        digits[:, i] = 48 + (q // p) % 10
    hi = _words(digits)
    return _words(chars.reshape(-1, 8)), hi, hi << np.uint64(32)


_TAB_A, _TAB_HI, _TAB_LO = _build_tables()


def _number_words(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The text of float64 numbers `v` as two uint64 words each (bytes 4..11, 12..19).

    Returns (A, B, special): `special` (bool like v, or None when there are none)
    marks the numbers the words do not hold (not finite, or 1000 or more in
    magnitude after rounding): their whole field must come from `_format_general`.
    Bytes 0..3 of every other field are spaces.

    Exact: s = round(|v|·1e9) is computed as the general path does (one float64
    multiply, round half to even), then split into digits with integer arithmetic.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # |v| > 1.8e299, signalling NaN: null
        x = np.multiply(v, 1e9)
    np.rint(x, out=x)
    special = None
    if not (x.max(initial=0.0) < _FAST_BELOW and x.min(initial=0.0) > -_FAST_BELOW):
        special = ~(np.abs(x) < _FAST_BELOW)  # NaN too
        x[special] = 0.0
    s = x.astype(np.int64)
    neg = s < 0  # so -0.0 and values rounding to zero get no sign
    np.abs(s, out=s)
    q = s // 100_000_000  # 10·integer part + first decimal
    s -= q * 100_000_000  # decimals 2–9
    np.add(q, 10_000, out=q, where=neg)
    hi = s // 10_000
    s -= hi * 10_000
    b = _TAB_HI.take(hi)
    b |= _TAB_LO.take(s)
    return _TAB_A.take(q), b, special


@cache
def _general_tables() -> np.ndarray:
    """Rows "000".."999" in three styles (zero-padded, blank-leading, units digit kept)."""

    def lut(blank_zero: str) -> np.ndarray:
        if not blank_zero:
            return np.array([list(f"{k:03d}".encode()) for k in range(1000)], dtype=np.uint8)
        rows = [f"{k:3d}".encode() if k else blank_zero.encode() for k in range(1000)]
        return np.array([list(r) for r in rows], dtype=np.uint8)

    return np.concatenate([lut(""), lut("   "), lut("  0")])


_DIGIT_EDGES = 10.0 ** np.arange(1, 9)  # 10 .. 1e8


def _format_general(values: np.ndarray) -> np.ndarray:
    """ASCII of float64 `values` (any shape, any value) as fields: uint8 (..., W).

    The digit groups are computed in float64, exact for integers below 2⁵³. Slower
    than `_number_words` (about 150 ns a number); used for what that leaves out.
    """
    lut = _general_tables()
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v) & (np.abs(v) < _LIMIT)
    scaled = np.rint(np.where(ok, np.abs(v), 0.0) * 1e9)  # integer-valued, < 1e18
    ip = np.floor(scaled / 1e9)
    fp = scaled - ip * 1e9
    # floor(x / 1e9) can be off by one when scaled is just below a multiple of 1e9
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
    i1, i2, i3 = split(ip)
    out = np.empty((*v.shape, NUMBER_WIDTH), dtype=np.uint8)
    out[..., 0] = ord(" ")
    out[..., 1:4] = lut[i1 + 1000]
    out[..., 4:7] = lut[i2 + np.where(i1 > 0, 0, 1000)]
    out[..., 7:10] = lut[i3 + np.where(ip >= 1000, 0, 2000)]
    out[..., 10] = ord(".")
    out[..., 11:14] = lut[f1]
    out[..., 14:17] = lut[f2]
    out[..., 17:20] = lut[f3]
    neg = (v < 0) & (scaled > 0)
    if neg.any():
        idx = np.nonzero(neg)
        n_int = 1 + np.searchsorted(_DIGIT_EDGES, ip[idx], side="right")
        out[(*idx, 9 - n_int)] = ord("-")
    bad = ~ok
    if bad.any():
        out[bad] = _NULL
    return out


def format_numbers(values: np.ndarray) -> np.ndarray:
    """ASCII of float64 `values` (n, m) as fixed-width JSON numbers: uint8 (n, m, W).

    Fixed point with `NUMBER_DECIMALS` decimals, right-aligned, sign just before the
    first digit; `null` for non-finite values and magnitudes of 1e9 or more.
    """
    v = np.ascontiguousarray(values, dtype=np.float64)
    a, b, special = _number_words(v.reshape(-1))
    out = np.empty((v.size, NUMBER_WIDTH), dtype=np.uint8)
    out[:, :_WORD_A] = ord(" ")
    out[:, _WORD_A:_WORD_B] = a.view(np.uint8).reshape(-1, 8)
    out[:, _WORD_B:] = b.view(np.uint8).reshape(-1, 8)
    if special is not None:
        out[special] = _format_general(v.reshape(-1)[special])
    return out.reshape(*v.shape, NUMBER_WIDTH)


# ---------------------------------------------------------------- message records


def _keys(columns: tuple[str, ...]) -> list[bytes]:
    return [(("{" if j == 0 else ",") + f'"{c}":').encode() for j, c in enumerate(columns)]


def _payload_width(columns: tuple[str, ...]) -> int:
    """Length in bytes of every message of a topic with these columns."""
    return sum(len(k) for k in _keys(columns)) + NUMBER_WIDTH * len(columns) + 1


def _number_starts(columns: tuple[str, ...]) -> list[int]:
    """Offsets of the number fields in a payload."""
    starts, pos = [], 0
    for key in _keys(columns):
        pos += len(key)
        starts.append(pos)
        pos += NUMBER_WIDTH
    return starts


def _message_payloads(columns: tuple[str, ...], rows: np.ndarray) -> np.ndarray:
    """uint8 (n, L): the JSON text of each row, all of one length L."""
    nums = format_numbers(rows)
    out = np.empty((rows.shape[0], _payload_width(columns)), dtype=np.uint8)
    pos = 0
    for j, key in enumerate(_keys(columns)):
        out[:, pos : pos + len(key)] = np.frombuffer(key, np.uint8)
        pos += len(key)
        out[:, pos : pos + NUMBER_WIDTH] = nums[:, j, :]
        pos += NUMBER_WIDTH
    out[:, pos] = ord("}")
    return out


class _Records:
    """A reusable buffer of Message records of one channel, and strided views into it.

    The constant bytes are written once; `fill` stores the variable ones for up to
    `capacity` rows. The views are unaligned but in cache.
    """

    def __init__(self, ch: int, columns: tuple[str, ...], capacity: int) -> None:
        w = _payload_width(columns)
        self.size = _HEAD + w
        self.capacity = capacity
        tmpl = np.zeros(self.size, dtype=np.uint8)
        tmpl[0] = Opcode.MESSAGE
        tmpl[1:9] = np.frombuffer(struct.pack("<Q", 22 + w), np.uint8)
        tmpl[9:11] = np.frombuffer(struct.pack("<H", ch), np.uint8)
        payload = b"".join(k + b" " * NUMBER_WIDTH for k in _keys(columns)) + b"}"
        tmpl[_HEAD:] = np.frombuffer(payload, np.uint8)
        self.template = tmpl
        self.buf = np.empty((capacity, self.size), dtype=np.uint8)
        self.buf[:] = tmpl
        self.dirty = False  # a patched field left bytes 0..3 that are not spaces
        raw = self.buf.reshape(-1)

        def view(offset: int, dtype) -> np.ndarray:
            return np.ndarray((capacity,), dtype, buffer=raw, offset=offset, strides=(self.size,))

        self.seq = view(11, "<u4")
        self.lt = view(15, "<u8")
        self.pt = view(23, "<u8")
        starts = [_HEAD + s for s in _number_starts(columns)]
        self.word_a = [view(s + _WORD_A, "<u8") for s in starts]
        self.word_b = [view(s + _WORD_B, "<u8") for s in starts]
        self.field = [view(s, f"V{NUMBER_WIDTH}") for s in starts]
        self.index = np.arange(capacity, dtype=np.uint64)
        self.offsets = self.index * np.uint64(self.size)

    def fill(self, rows: np.ndarray, t_ns: np.ndarray, seq0: int) -> None:
        """Store rows (n ≤ capacity, m) with their log times and sequence numbers from seq0."""
        n = rows.shape[0]
        if self.dirty:
            self.buf[:] = self.template
            self.dirty = False
        self.seq[:n] = (np.uint64(seq0) + self.index[:n]).astype(np.uint32)
        self.lt[:n] = t_ns
        self.pt[:n] = t_ns
        cols = np.ascontiguousarray(rows.T)  # (m, n): each column's words contiguous
        a, b, special = _number_words(cols)
        for j in range(cols.shape[0]):
            self.word_a[j][:n] = a[j]
            self.word_b[j][:n] = b[j]
        if special is not None:
            for j in np.nonzero(special.any(axis=1))[0]:
                (idx,) = np.nonzero(special[j])
                self.field[j][idx] = _format_general(cols[j, idx]).view(f"V{NUMBER_WIDTH}")[:, 0]
            self.dirty = True


# ---------------------------------------------------------------- the file


class LogWriter:
    """An MCAP file being written: schemas and channels of every topic, then blocks.

    foxglove: also the Foxglove well-known topics (`tandem.analysis.logformat.foxglove`:
    /foxglove/tf, /foxglove/scene, /foxglove/quad/fix, /foxglove/ugv/fix at 30 Hz of sim
    time, /foxglove/log), derived from the rows as they are added (the deck and arm
    sizes from the `scenario` metadata record) and written one chunk per topic, when
    `CHUNK_BYTES` are held, at `flush` and at `close`. Both engines' logs have them
    (`tandem run`); off by default, so the flat format alone stays the writer's default.
    """

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES, level: int = 1,
                 foxglove: bool = False) -> None:  # fmt: skip
        self.path = Path(path)
        self._f = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._chunk_bytes = chunk_bytes
        self._schemas: list[Schema] = []
        self._channels: dict[str, Channel] = {}
        self._records: dict[str, _Records] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._seq = 0
        self.last_time_s: dict[str, float] = {}  # topic → the t_s of its last row written
        self._t0: int | None = None
        self._t1 = 0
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
        # the Foxglove well-known topics (`tandem.analysis.logformat.foxglove`), after them
        self._fox = FoxgloveDeriver() if foxglove else None
        self._fox_pending: dict[str, list[FoxgloveMessage]] = {}
        self._fox_bytes: dict[str, int] = {}
        if foxglove:
            schema_ids: dict[str, int] = {}
            for topic, name in WELL_KNOWN.items():
                if name not in schema_ids:
                    schema_ids[name] = len(self._schemas) + 1
                    s = Schema(id=schema_ids[name], name=name, encoding="jsonschema",
                               data=schema_data(name))  # fmt: skip
                    s.write(b)
                    self._schemas.append(s)
                cid = len(self._channels) + 1
                c = Channel(id=cid, topic=topic, message_encoding="json", metadata={},
                            schema_id=schema_ids[name])  # fmt: skip
                c.write(b)
                self._channels[topic] = c
                self._counts[cid] = 0
                self._fox_pending[topic], self._fox_bytes[topic] = [], 0
        self._f.write(MAGIC + b.end())

    def metadata(self, name: str, value: dict) -> None:
        """A metadata record holding `value` as JSON under the key "json" (`outcome`: also
        each value as text under its own key, `tandem.analysis.logformat.schema`)."""
        self._metadata_json(name, json.dumps(value))

    def _metadata_json(self, name: str, text: str) -> None:
        if name == METADATA_SCENARIO and self._fox is not None:  # the deck's and arm's sizes
            self._fox.set_geometry(Geometry.from_scenario(json.loads(text)))
        b = RecordBuilder()
        Metadata(name=name, metadata=_metadata_map(name, text)).write(b)
        data = b.end()
        self._metadata_indexes.append(
            MetadataIndex(offset=self._f.tell(), length=len(data), name=name)
        )
        self._f.write(data)

    def add_rows(self, topic: str, rows) -> int:
        """Write rows of one topic (t_s first, the topic's column order); returns the count."""
        arr = _checked_rows(topic, rows)
        if arr.shape[0] == 0:
            return 0
        self._add_checked(topic, arr)
        self.last_time_s[topic] = float(arr[-1, 0])
        return arr.shape[0]

    def _add_checked(self, topic: str, arr: np.ndarray) -> None:
        ch = self._channels[topic].id
        cols = TOPICS[topic].columns
        size = _HEAD + _payload_width(cols)
        per_chunk = max(1, self._chunk_bytes // size)
        recs = self._records.get(topic)
        if recs is None:  # a chunk's worth: formatted chunk by chunk, the buffer stays in cache
            recs = self._records[topic] = _Records(ch, cols, per_chunk)
        t_ns = np.rint(arr[:, 0] * 1e9).astype(np.uint64)
        raw = memoryview(recs.buf.reshape(-1))
        for start in range(0, arr.shape[0], per_chunk):
            block = slice(start, start + per_chunk)
            n = min(per_chunk, arr.shape[0] - start)
            recs.fill(arr[block], t_ns[block], self._seq)
            self._seq += n
            self._chunk(ch, t_ns[block], raw[: n * size], recs.offsets[:n])
        self._counts[ch] += arr.shape[0]
        if self._fox is not None:
            self._queue_foxglove(self._fox.add(topic, arr))

    def add_event(self, t_s: float, level: int, name: str, text: str) -> None:
        """A foxglove.Log message on /foxglove/log at sim time t_s (level: the
        `foxglove.LEVEL_*`; name: the process it is about). Nothing without foxglove."""
        if self._fox is not None:
            self._queue_foxglove([self._fox.event(t_s, level, name, text)])

    def _queue_foxglove(self, msgs: list[FoxgloveMessage]) -> None:
        """Hold derived messages per topic; a topic's chunk is written once it is full."""
        for m in msgs:
            self._fox_pending[m.topic].append(m)
            self._fox_bytes[m.topic] += len(m.payload) + _MSG_HEAD.size
        for topic, size in self._fox_bytes.items():
            if size >= self._chunk_bytes:
                self._write_foxglove(topic)

    def _write_foxglove(self, topic: str) -> None:
        """The held messages of one Foxglove topic as one chunk (in log-time order)."""
        msgs = sorted(self._fox_pending[topic], key=lambda m: m.log_time_ns)
        self._fox_pending[topic], self._fox_bytes[topic] = [], 0
        if not msgs:
            return
        ch = self._channels[topic].id
        parts, offsets, pos = [], [], 0
        for m in msgs:
            parts.append(
                _MSG_HEAD.pack(
                    Opcode.MESSAGE,
                    22 + len(m.payload),
                    ch,
                    self._seq & 0xFFFFFFFF,
                    m.log_time_ns,
                    m.log_time_ns,
                )
            )
            parts.append(m.payload)
            offsets.append(pos)
            pos += _MSG_HEAD.size + len(m.payload)
            self._seq += 1
        t_ns = np.fromiter((m.log_time_ns for m in msgs), dtype=np.uint64, count=len(msgs))
        self._chunk(ch, t_ns, b"".join(parts), np.array(offsets, dtype=np.uint64))
        self._counts[ch] += len(msgs)

    def _flush_foxglove(self) -> None:
        for topic in self._fox_pending:
            self._write_foxglove(topic)

    def _chunk(self, ch: int, t_ns: np.ndarray, records, offsets: np.ndarray) -> None:
        n = t_ns.shape[0]
        compressed = self._zstd.compress(records)
        t_start, t_end = int(t_ns.min()), int(t_ns.max())
        self._t0 = t_start if self._t0 is None else min(self._t0, t_start)
        self._t1 = max(self._t1, t_end)
        chunk_start = self._f.tell()
        head = struct.pack("<QQQI", t_start, t_end, len(records), _crc32(records))
        body = head + b"\x04\x00\x00\x00zstd" + struct.pack("<Q", len(compressed))
        self._f.write(struct.pack("<BQ", Opcode.CHUNK, len(body) + len(compressed)) + body)
        self._f.write(compressed)
        mi_start = self._f.tell()
        idx = np.empty((n, 2), dtype="<u8")
        idx[:, 0] = t_ns
        idx[:, 1] = offsets
        ib = idx.tobytes()
        self._f.write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(ib), ch, len(ib)) + ib)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_start,
                message_end_time=t_end,
                chunk_start_offset=chunk_start,
                chunk_length=mi_start - chunk_start,
                message_index_offsets={ch: mi_start},
                message_index_length=self._f.tell() - mi_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(records),
            )
        )

    def flush(self) -> None:
        """Push what is written to the OS (the file is readable up to here if killed)."""
        self._flush_foxglove()
        self._f.flush()

    def close(self) -> None:
        """Write DataEnd, the summary section and the footer; close the file."""
        if self._f.closed:
            return
        self._flush_foxglove()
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
        self._f.write(MAGIC)
        self._f.close()


def _metadata_map(name: str, text: str) -> dict[str, str]:
    """A metadata record's string map: the JSON under "json"; for `outcome` also each
    value as text under its own key (JSON spelling: "true", "false"; null left out)."""
    out = {"json": text}
    if name == METADATA_OUTCOME:
        for k, v in json.loads(text).items():
            if v is not None:
                out[k] = v if isinstance(v, str) else json.dumps(v)
    return out


def _checked_rows(topic: str, rows) -> np.ndarray:
    """rows as a float64 array (n, m) of the topic's columns; ValueError if they are not."""
    arr = np.asarray(rows, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, len(TOPICS[topic].columns))
    cols = TOPICS[topic].columns
    if arr.ndim != 2 or arr.shape[1] != len(cols):
        raise ValueError(f"{topic}: rows must have {len(cols)} columns, got {arr.shape}")
    if not np.all(np.isfinite(arr[:, 0]) & (arr[:, 0] >= 0.0)):
        raise ValueError(f"{topic}: t_s must be finite and non-negative")
    return arr


# ---------------------------------------------------------------- in a child process

# Parent → child: a 16-byte header (kind, topic index, columns, payload length), then
# the payload: float64 rows, or a metadata name (u16 length first) and its JSON text.
# Child → parent: kind and the length of a text (the traceback of a failure), then it.
_MSG = struct.Struct("<cBH4xQ")
_REPLY = struct.Struct("<cQ")
_ROWS, _META, _FLUSH, _CLOSE, _ERROR = b"R", b"M", b"F", b"C", b"E"
_TOPIC_NAMES = tuple(TOPICS)
_PIPE_BYTES = 1 << 20  # asked of the kernel for the data pipe (fewer wake-ups)
_CHILD = "from tandem.analysis.logformat.writer import _serve; _serve()"
# blocks (one add_rows or metadata call each) the parent holds for the child at most; a
# caller that would queue more waits. A lockstep in-process run queues a flush's ~16
# blocks (≤ 1.1 MB each) at a time, and the child keeps up: 8 queued at most in 120 s, 9
# in 3600 s (measured); 64 bounds the parent's extra memory at ~70 MB when it does not.
QUEUE_BLOCKS = 64


class BackgroundLogWriter:
    """`LogWriter`'s interface, the writing done by a child process on another core.

    `add_rows` checks the rows (the same ValueErrors as `LogWriter`), copies them and
    returns at once; a thread of this process passes them down a pipe, so a busy
    child does not block the caller, up to a point: with `max_blocks` blocks (calls of
    `add_rows` and `metadata`) queued and not yet in the pipe, the caller waits for room
    (back-pressure: a child that falls behind slows the caller down instead of letting
    its memory grow without bound). `max_queued` is the most blocks ever queued. `flush`
    waits until the child has written and flushed everything sent before it; `close`
    waits for the whole file and raises RuntimeError (with the child's traceback) if the
    child failed. The file is byte-for-byte what `LogWriter` writes from the same calls.
    If this process exits without `close`, the file is still finished (at exit, or by
    the child when its input closes).

    The child is a fresh interpreter (`sys.executable`, this process's `sys.path`),
    started at once: its ~0.2 s of imports overlap with the caller's work.
    """

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES, level: int = 1,
                 foxglove: bool = False, max_blocks: int = QUEUE_BLOCKS) -> None:  # fmt: skip
        import os
        import subprocess
        import sys

        self.path = Path(path)
        open(self.path, "ab").close()  # fail here, not in the child, if it cannot be written
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                _CHILD,
                str(self.path),
                str(chunk_bytes),
                str(level),
                str(int(foxglove)),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            env=env,
        )
        _grow_pipe(self._proc.stdin.fileno())
        if max_blocks < 1:
            raise ValueError(f"max_blocks must be at least 1, got {max_blocks}")
        self._queue: collections.deque = collections.deque()  # sent in order; None: the end
        self._room = threading.Condition()  # guards _queue: an item queued, or taken
        self.max_blocks = max_blocks
        self.max_queued = 0  # the most blocks queued at once
        self._send_error: Exception | None = None
        self.last_time_s: dict[str, float] = {}  # topic → the t_s of its last row queued
        self._failure = ""
        self._closed = False
        self._sender = threading.Thread(target=self._send_loop, name="tandem-log-send", daemon=True)
        self._sender.start()
        atexit.register(self.close)

    def _send_loop(self) -> None:
        out = self._proc.stdin
        try:
            while (item := self._take()) is not None:
                if self._send_error is not None:
                    continue  # the child is gone: drop the rest, close() reports why
                try:
                    for part in item:
                        _write_all(out, part)
                except Exception as exc:  # reported by the caller's next call
                    self._send_error = exc
        finally:
            with contextlib.suppress(OSError):
                out.close()  # the child finishes the file on end of input

    def _put(self, kind: bytes, payload=b"", topic: int = 0, m: int = 0) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the log writer is closed")
        if self._send_error is not None:
            raise RuntimeError(f"{self.path}: the log writer process is gone: {self._reply()}")
        self._enqueue((_MSG.pack(kind, topic, m, len(payload)), payload), wait=True)

    def _enqueue(self, item, wait: bool) -> None:
        """Queue an item for the sender; wait: first until fewer than max_blocks are queued
        (the sender takes items whatever happens: a broken pipe makes it drop them)."""
        with self._room:
            while wait and len(self._queue) >= self.max_blocks:
                self._room.wait()
            self._queue.append(item)
            if wait:  # (close's two items, beyond the bound, are not blocks)
                self.max_queued = max(self.max_queued, len(self._queue))
            self._room.notify_all()

    def _take(self):
        with self._room:
            while not self._queue:
                self._room.wait()
            item = self._queue.popleft()
            self._room.notify_all()
            return item

    def metadata(self, name: str, value: dict) -> None:
        """A metadata record holding `value` as JSON under the key "json"."""
        key = name.encode()
        self._put(_META, struct.pack("<H", len(key)) + key + json.dumps(value).encode())

    def add_rows(self, topic: str, rows) -> int:
        """Queue rows of one topic (t_s first, the topic's column order); returns the count."""
        arr = _checked_rows(topic, rows)
        n, m = arr.shape
        if n:  # a copy (tobytes): the caller may reuse its array
            self._put(_ROWS, arr.tobytes(), _TOPIC_NAMES.index(topic), m)
            self.last_time_s[topic] = float(arr[-1, 0])
        return n

    def _reply(self) -> str:
        """Wait for the child's next reply: "" for an acknowledgement, else why it failed."""
        if not self._failure:
            try:
                kind, n = _REPLY.unpack(_read_exactly(self._proc.stdout, _REPLY.size))
                if kind == _ERROR:
                    self._failure = _read_exactly(self._proc.stdout, n).decode(errors="replace")
            except (EOFError, OSError):
                self._failure = f"it exited with code {self._proc.wait()} and no word"
        return self._failure

    def flush(self) -> None:
        """Wait until everything sent so far is written and pushed to the OS."""
        self._put(_FLUSH)
        if err := self._reply():
            raise RuntimeError(f"{self.path}: the log writer process failed:\n{err}")

    def close(self) -> None:
        """Finish the file (everything queued, then the summary); wait for the child."""
        if self._closed:
            return
        atexit.unregister(self.close)
        self._enqueue((_MSG.pack(_CLOSE, 0, 0, 0),), wait=False)  # (at most 2 over the bound)
        self._enqueue(None, wait=False)
        self._closed = True
        self._sender.join()
        err = self._reply()
        self._proc.wait()
        self._proc.stdout.close()
        if err:
            raise RuntimeError(f"{self.path}: the log writer process failed:\n{err}")


def _grow_pipe(fd: int) -> None:
    """Ask for a bigger pipe buffer (Linux; harmless elsewhere or if refused)."""
    with contextlib.suppress(ImportError, OSError):
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), _PIPE_BYTES)


def _write_all(f, data) -> None:
    view = memoryview(data)
    while view:
        view = view[f.write(view) :]


def _read_exactly(f, n: int) -> bytearray:
    """n bytes from the raw stream f; EOFError if it ends first."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            raise EOFError
        got += k
    return buf


def _serve() -> None:
    """The child: a LogWriter fed from stdin until told to close or stdin closes."""
    import os
    import signal
    import sys
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    path, chunk_bytes, level = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    foxglove = sys.argv[4:5] == ["1"]
    inp = open(0, "rb", buffering=0, closefd=False)  # noqa: SIM115 (the process's own)
    out = open(1, "wb", buffering=0, closefd=False)  # noqa: SIM115
    sys.stdout = sys.stderr  # a stray print must not garble the replies
    w = None
    try:
        w = LogWriter(Path(path), chunk_bytes, level, foxglove)
        while True:
            try:
                kind, topic, m, n = _MSG.unpack(_read_exactly(inp, _MSG.size))
                payload = _read_exactly(inp, n)
            except EOFError:
                break  # the parent is gone without close(): finish the file
            if kind == _ROWS:
                rows = np.frombuffer(payload, dtype=np.float64).reshape(-1, m)
                w._add_checked(_TOPIC_NAMES[topic], rows)
            elif kind == _META:
                (k,) = struct.unpack_from("<H", payload)
                w._metadata_json(payload[2 : 2 + k].decode(), payload[2 + k :].decode())
            elif kind == _FLUSH:
                w.flush()
                _write_all(out, _REPLY.pack(_FLUSH, 0))
            elif kind == _CLOSE:
                break
        w.close()
        _write_all(out, _REPLY.pack(_CLOSE, 0))
    except BaseException:
        text = traceback.format_exc()
        try:
            if w is not None:
                w.close()
        except Exception:
            text += "\nand then, closing the file:\n" + traceback.format_exc()
        with contextlib.suppress(OSError):
            data = text.encode()
            _write_all(out, _REPLY.pack(_ERROR, len(data)) + data)
        code = 1
    else:
        code = 0
    # the file is closed and the parent told: skip the interpreter's ~20 ms of teardown
    sys.stderr.flush()
    os._exit(code)


def write_log(
    path: Path, rows: Mapping[str, list], scenario: dict, design: dict, engine: str
) -> Path:
    """Write a whole run: metadata first, then every topic's rows."""
    w = LogWriter(path)
    try:
        w.metadata(METADATA_SCENARIO, scenario)
        w.metadata(METADATA_DESIGN, design)
        w.metadata(METADATA_ENGINE, {"engine": engine})
        for topic, topic_rows in rows.items():
            w.add_rows(topic, topic_rows)
    finally:
        w.close()
    return Path(path)
