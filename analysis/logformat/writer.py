"""Write a run as one MCAP file with the topics of `tandem.analysis.logformat.schema`, fast.

Every physics step of every topic is a JSON message (JSON-schema channels that
Foxglove plots), yet a 120 s, 1 kHz run must be written in well under a second.
Python's per-message cost (formatting ~0.2–0.5 µs per float, ~3.6 µs per
`mcap.Writer.add_message`) would make that ~10 s, so this writer builds whole
chunks with numpy instead:

- numbers are fixed point with 9 decimals, right-aligned in a fixed-width field
  padded with spaces (valid JSON): 1 nm, 1 nrad, 1 ns resolution; values that are
  not finite or not below 1e9 in magnitude are written as `null`;
- so every message of a topic has the same length, and the Message records of a
  block, their MessageIndex and the chunk are assembled as arrays;
- chunks are small (`CHUNK_BYTES` uncompressed) and zstd-compressed; the summary
  (schemas, channels, statistics, chunk and metadata indexes) follows the MCAP
  specification, so any MCAP reader reads the file.

`tandem.analysis.logformat.reader` parses such messages back with numpy (and falls back to
`json.loads` for messages of any other shape).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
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

from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_SCENARIO,
    NUMBER_WIDTH,
    TOPICS,
)

__all__ = ["CHUNK_BYTES", "LogWriter", "format_numbers", "write_log"]

MAGIC = b"\x89MCAP0\r\n"
CHUNK_BYTES = 256 * 1024  # uncompressed; a killed writer loses at most one chunk
_LIMIT = 1e9  # nine integer digits
_NULL = np.frombuffer(b"null".rjust(NUMBER_WIDTH), dtype=np.uint8)


def _lut(blank_zero: str) -> np.ndarray:
    """Rows "000".."999": zero-padded (blank_zero="") or with leading zeros as spaces."""
    if not blank_zero:
        return np.array([list(f"{k:03d}".encode()) for k in range(1000)], dtype=np.uint8)
    rows = [f"{k:3d}".encode() if k else blank_zero.encode() for k in range(1000)]
    return np.array([list(r) for r in rows], dtype=np.uint8)


# three tables, indexed by group + 1000·table: 0 zero-padded, 1 blank-leading
# (0 → "   "), 2 blank-leading with a units digit (0 → "  0")
_LUT = np.concatenate([_lut(""), _lut("   "), _lut("  0")])
_DIGIT_EDGES = 10.0 ** np.arange(1, 9)  # 10 .. 1e8


def format_numbers(values: np.ndarray) -> np.ndarray:
    """ASCII of float64 `values` (n, m) as fixed-width JSON numbers: uint8 (n, m, W).

    Fixed point with `NUMBER_DECIMALS` decimals, right-aligned, sign just before the
    first digit; `null` for non-finite values and magnitudes of 1e9 or more. The
    digit groups are computed in float64, exact for integers below 2⁵³.
    """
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
    out = np.empty((*v.shape, NUMBER_WIDTH), dtype=np.uint8)
    out[..., 0:7] = ord(" ")
    if ip.max(initial=0.0) < 1000.0:  # the common case: no digits beyond the units group
        out[..., 7:10] = _LUT[ip.astype(np.intp) + 2000]
    else:
        i1, i2, i3 = split(ip)
        out[..., 1:4] = _LUT[i1 + 1000]
        out[..., 4:7] = _LUT[i2 + np.where(i1 > 0, 0, 1000)]
        out[..., 7:10] = _LUT[i3 + np.where(ip >= 1000, 0, 2000)]
    out[..., 10] = ord(".")
    out[..., 11:14] = _LUT[f1]
    out[..., 14:17] = _LUT[f2]
    out[..., 17:20] = _LUT[f3]
    neg = (v < 0) & (scaled > 0)
    if neg.any():
        idx = np.nonzero(neg)
        n_int = 1 + np.searchsorted(_DIGIT_EDGES, ip[idx], side="right")
        out[(*idx, 9 - n_int)] = ord("-")
    bad = ~ok
    if bad.any():
        out[bad] = _NULL
    return out


def _keys(columns: tuple[str, ...]) -> list[bytes]:
    return [(("{" if j == 0 else ",") + f'"{c}":').encode() for j, c in enumerate(columns)]


def _payload_width(columns: tuple[str, ...]) -> int:
    """Length in bytes of every message of a topic with these columns."""
    return sum(len(k) for k in _keys(columns)) + NUMBER_WIDTH * len(columns) + 1


def _message_payloads(columns: tuple[str, ...], rows: np.ndarray) -> np.ndarray:
    """uint8 (n, L): the JSON text of each row, all of one length L."""
    nums = format_numbers(rows)
    keys = _keys(columns)
    width = _payload_width(columns)
    out = np.empty((rows.shape[0], width), dtype=np.uint8)
    pos = 0
    for j, key in enumerate(keys):
        out[:, pos : pos + len(key)] = np.frombuffer(key, np.uint8)
        pos += len(key)
        out[:, pos : pos + NUMBER_WIDTH] = nums[:, j, :]
        pos += NUMBER_WIDTH
    out[:, pos] = ord("}")
    return out


class LogWriter:
    """An MCAP file being written: schemas and channels of every topic, then blocks."""

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES, level: int = 1) -> None:
        self.path = Path(path)
        self._f = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._chunk_bytes = chunk_bytes
        self._schemas: list[Schema] = []
        self._channels: dict[str, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._seq = 0
        self._t0: int | None = None
        self._t1 = 0
        self._f.write(MAGIC)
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
        """A metadata record holding `value` as JSON under the key "json"."""
        b = RecordBuilder()
        Metadata(name=name, metadata={"json": json.dumps(value)}).write(b)
        data = b.end()
        self._metadata_indexes.append(
            MetadataIndex(offset=self._f.tell(), length=len(data), name=name)
        )
        self._f.write(data)

    def add_rows(self, topic: str, rows) -> int:
        """Write rows of one topic (t_s first, the topic's column order); returns the count."""
        arr = np.asarray(rows, dtype=np.float64)
        if arr.size == 0:
            return 0
        cols = TOPICS[topic].columns
        if arr.ndim != 2 or arr.shape[1] != len(cols):
            raise ValueError(f"{topic}: rows must have {len(cols)} columns, got {arr.shape}")
        if not np.all(np.isfinite(arr[:, 0]) & (arr[:, 0] >= 0.0)):
            raise ValueError(f"{topic}: t_s must be finite and non-negative")
        ch = self._channels[topic].id
        size = 9 + 22 + _payload_width(cols)
        per_chunk = max(1, self._chunk_bytes // size)
        t_ns = np.rint(arr[:, 0] * 1e9).astype(np.uint64)
        for start in range(0, arr.shape[0], per_chunk):
            block = slice(start, start + per_chunk)  # formatted per chunk: stays in cache
            self._chunk(ch, t_ns[block], _message_payloads(cols, arr[block]))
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

    def flush(self) -> None:
        """Push what is written to the OS (the file is readable up to here if killed)."""
        self._f.flush()

    def close(self) -> None:
        """Write DataEnd, the summary section and the footer; close the file."""
        if self._f.closed:
            return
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
