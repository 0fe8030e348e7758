"""Read a run's MCAP log fast: its metadata and one float array per topic.

A 120 s, 1 kHz run holds about 1.2 M messages; `json.loads` on each (≈ 12 µs) would
take 15 s, so the reader never touches messages one by one when it need not:

- the file is walked record by record at the top level only (a few thousand records:
  header, schemas, channels, metadata, chunks and their message indexes). The walk
  needs no summary section, so a log whose writer was killed (no summary, no footer,
  maybe a partial last chunk) is read up to its last intact record and flagged
  `truncated`. The chunk's channels come from the MessageIndex records that follow it,
  so chunks of topics nobody asked for are not even decompressed;
- a chunk (zstd, lz4 or uncompressed; its CRC checked when written) whose Message
  records all have one length — every chunk of our writer (`.writer`) — is viewed as
  a numpy structured array: channel ids, log times and payloads in one step;
- a payload with the fixed-width layout of `tandem.analysis.logformat.schema` (keys in column order,
  numbers right-aligned in `NUMBER_WIDTH` characters) is parsed by slicing the number
  fields of all messages at once (`.view("S20").astype(float)`, `null` → NaN).

Anything else (other writers: records of varying length, other key orders, numbers of
other widths) falls back to a per-record walk and `json.loads` per message, columns
matched by name (a missing field is NaN).

Times: `t_s` of each message (the sim time); the MCAP log time is used only where a
message has no `t_s`.

Hostile or damaged files (`RunLog.damage`, `RunLog.cut`): the file is read only if it is
a regular file of at most `MAX_LOG_BYTES`. A chunk is decompressed to at most its
declared uncompressed size (plus one byte, to see that it lies): one declaring more than
`MAX_CHUNK_BYTES`, or more than its compression can expand its bytes to, or whose data
decompress to another size or fail its CRC, is skipped with one line naming its offset.
A message index is used only if it fits its chunk (log times within the chunk's start
and end, record offsets within its size, and its chunk index agreeing); else that chunk
is read record by record, so a damaged index loses no message. The summary (chunk and
metadata indexes, statistics, summary offsets), the footer, the closing magic and any
CRC the writer wrote are checked against the records: what disagrees is one line of
`damage`. Not checked without decompressing: that the index entries point at the
records they name (`tandem log info` reads indexes, not chunks).
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from mcap.opcode import Opcode

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_OUTCOME,
    METADATA_SCENARIO,
    NUMBER_WIDTH,
    TOPICS,
)

__all__ = [
    "EVENT_TOPICS",
    "MAGIC",
    "MAX_CHUNK_BYTES",
    "MAX_LOG_BYTES",
    "RunLog",
    "TopicTimes",
    "column",
    "parse_fixed_width",
    "read_log",
]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
# Topics whose messages are events, not samples at a rate: they have no "gaps" (and only
# the flat topics of the schema, events aside, define where a truncated log stops being
# intact: the Foxglove ones, derived from them, are written later)
EVENT_TOPICS = ("/landing", "/contact", "/params", "/foxglove/log")

_REC_HEAD = 9  # opcode (1) + record length (8)
_MSG_FIXED = 22  # channel (2) + sequence (4) + log time (8) + publish time (8)
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_NULL_FIELD = b"null".rjust(NUMBER_WIDTH)
_NAN_FIELD = b"nan".rjust(NUMBER_WIDTH)
_FLOAT_MAX_INT = int(np.finfo(np.float64).max)  # larger JSON integers overflow float()
_PARSE_BLOCK = 16384  # rows per vectorized parse (keeps the temporaries in cache)
_MAX_OPCODE = 0x0F  # the last opcode of the MCAP specification (DataEnd)
# The largest log read. It is read whole into memory: a 120 s run at 1 kHz with every
# topic is about 55 MB, so this is some 5 hours of such a run.
MAX_LOG_BYTES = 8 << 30
# The largest chunk read (uncompressed), which bounds the memory one decompression takes:
# the writer's chunks are 256 KiB, the mcap library's 1 MiB by default; a chunk declaring
# more is skipped, never allocated.
MAX_CHUNK_BYTES = 256 << 20
# The most a compressed chunk's bytes can expand: an lz4 match grows by at most 255 bytes
# a byte of input, a zstd block of at most 128 KiB takes at least 4 bytes (an RLE block).
# A chunk declaring a larger uncompressed size is lying (refused before decompressing).
_MAX_RATIO = {"lz4": 256, "zstd": 32768}


@dataclass(frozen=True)
class TopicTimes:
    """Per-topic log times as read (s), shape (n,), sorted; and the message encoding."""

    topic: str
    message_encoding: str
    times_s: np.ndarray

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.times_s.size)


@dataclass(frozen=True)
class RunLog:
    """A run read from its log.

    scenario, design, engine: the metadata records (`Scenario.to_dict()`,
    `GainDesign.to_dict()`, {"engine": ...}).
    rows: topic → float array (n, len(TOPICS[topic].columns)), time-ordered, for every
    topic asked for (empty (0, m) when the log has none).
    topics: every channel's log times (also topics that were not parsed, and foreign ones).
    truncated: the file does not end with its footer and the closing magic (the writer did
    not close it, or the file was cut; `cut` says how), or its records could not be read
    up to them; last_time_s is then the time up to which every periodic topic is intact
    (the minimum over them of their last message), max_time_s the latest message read.
    skipped_chunks: chunks that could not be read (refused, or failed their CRC).
    damage: one line per thing found wrong that a cut does not explain: a skipped chunk
    (its offset and why), a message index that does not fit its chunk (the chunk's records
    are read instead, so no message is lost to it), a chunk index, statistics, footer or
    CRC that disagrees with the records. Empty for a log as its writer wrote it.
    outcome: the `outcome` metadata record ({"completed", "ended_by", "end_time_s",
    "detail"}; see `tandem.analysis.logformat.schema`), {} if the log has none.
    """

    path: str
    scenario: dict
    design: dict
    engine: dict
    rows: dict[str, np.ndarray]
    topics: dict[str, TopicTimes]
    truncated: bool
    last_time_s: float
    max_time_s: float
    skipped_chunks: int = 0
    metadata: dict[str, dict] = field(default_factory=dict)
    outcome: dict = field(default_factory=dict)
    damage: tuple[str, ...] = ()
    cut: str = ""  # how a truncated log ends ("no footer", …); "" when not truncated

    def column(self, topic: str, name: str) -> np.ndarray:
        """One column (n,) of a parsed topic."""
        return column(self.rows, topic, name)

    @property
    def state(self) -> str:
        """One word: damaged (anything in `damage`), else truncated, else complete."""
        return "damaged" if self.damage else "truncated" if self.truncated else "complete"


def column(rows: dict[str, np.ndarray], topic: str, name: str) -> np.ndarray:
    """Column `name` (n,) of `rows[topic]` (columns as in `schema.TOPICS`)."""
    return rows[topic][:, TOPICS[topic].columns.index(name)]


# ---------------------------------------------------------------- the file


_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _regular(path: str, mode: int) -> None:
    if not stat.S_ISREG(mode):
        kind = next((k for test, k in _KINDS if test(mode)), "not a file")
        raise AnalysisError(f"{path}: {kind}, not a regular file (a log is read from a file)")


def _read_file(path: str) -> memoryview:
    """The bytes of the log at `path`, read once with a bound: a regular file of at most
    MAX_LOG_BYTES (its size when opened; bytes appended while it is read are not read).
    A FIFO, a device, a socket or a folder is refused (AnalysisError) before a byte is
    read: it could block or never end. Opened non-blocking, so that a FIFO swapped in
    between the stat and the open does not hang the open either (its fstat refuses it)."""
    _regular(path, os.stat(path).st_mode)  # OSError (no such file, no permission): the caller's
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    with open(os.open(path, flags), "rb", buffering=0) as f:
        st = os.fstat(f.fileno())
        _regular(path, st.st_mode)
        if st.st_size > MAX_LOG_BYTES:
            raise AnalysisError(f"{path}: {st.st_size} bytes, more than the {MAX_LOG_BYTES} "
                                "bytes a log is read up to")  # fmt: skip
        try:
            parts = [f.read(st.st_size)]
            got = len(parts[0])
            while got < st.st_size:  # a short read (2 GiB at most a call on Linux)
                more = f.read(st.st_size - got)
                if not more:  # shorter than when opened (cut meanwhile): what is there
                    break
                parts.append(more)
                got += len(more)
            data = parts[0] if len(parts) == 1 else b"".join(parts)
        except MemoryError:
            raise AnalysisError(f"{path}: not enough memory to read its {st.st_size} bytes") \
                from None  # fmt: skip
    return memoryview(data)


# ---------------------------------------------------------------- record walk


@dataclass
class _Chunk:
    """A chunk found by the walk (mutable while the walk runs)."""

    offset: int  # of the Chunk record in the file
    end: int  # just after the record
    start_ns: int  # its header's message_start_time, message_end_time
    end_ns: int
    start: int  # offset of the compressed records in the file
    length: int
    compression: str
    uncompressed_size: int
    crc: int
    index: dict[int, np.ndarray] = field(default_factory=dict)  # channel → log times (ns)
    index_at: dict[int, int] = field(default_factory=dict)  # channel → its MessageIndex record
    index_end: int = 0  # just after its last MessageIndex record (0: none)
    bad: str = ""  # why it cannot be read at all (a skipped chunk)
    trusted: bool = True  # its message indexes passed every check (else: its records are read)


@dataclass(frozen=True)
class _ChunkIndex:
    at: int  # offset of the record
    start_ns: int
    end_ns: int
    chunk_offset: int
    chunk_length: int
    index_offsets: dict[int, int]
    index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


@dataclass(frozen=True)
class _Statistics:
    at: int
    message_count: int
    metadata_count: int
    chunk_count: int
    start_ns: int
    end_ns: int
    channel_counts: dict[int, int]


@dataclass
class _Walk:
    channels: dict[int, tuple[str, str]] = field(default_factory=dict)  # id → (topic, enc)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    loose: list[tuple[int, int, bytes]] = field(default_factory=list)  # messages outside chunks
    metadata_at: dict[int, tuple[str, int]] = field(default_factory=dict)  # offset → name, size
    damage: list[str] = field(default_factory=list)
    # the end: the footer (offset, summary_start, summary_offset_start, summary_crc), and
    # why the file does not end with a footer and the closing magic ("" when it does)
    footer: tuple[int, int, int, int] | None = None
    cut: str = ""
    data_end: tuple[int, int] | None = None  # (offset, data_section_crc) of DataEnd
    summary: list[tuple[int, int, int]] = field(default_factory=list)  # (offset, op, end)
    chunk_indexes: list[_ChunkIndex] = field(default_factory=list)
    statistics: _Statistics | None = None
    metadata_indexes: list[tuple[int, int, int, str]] = field(default_factory=list)
    summary_offsets: list[tuple[int, int, int, int]] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """The walk reached the footer, and the closing magic follows it."""
        return self.footer is not None and not self.cut


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError(f"a string of {n} bytes overruns the record")
    return bytes(buf[pos : pos + n]).decode("utf-8", "replace"), pos + n


def _string_map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    if end > len(buf):
        raise ValueError(f"a map of {n} bytes overruns the record")
    out = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out, end


def _u64_map(buf, pos: int) -> tuple[dict[int, int], int]:
    """A Map<uint16, uint64> (chunk indexes' message index offsets, statistics' counts)."""
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if n % 10 or pos + n > len(buf):
        raise ValueError(f"a map of {n} bytes in a record of {len(buf)}")
    pairs = struct.iter_unpack("<HQ", buf[pos : pos + n])
    return dict(pairs), pos + n


def _channel(buf, pos: int) -> tuple[int, str, str]:
    (cid,) = _U16.unpack_from(buf, pos)
    topic, p = _string(buf, pos + 4)  # skip the schema id (u16)
    enc, _ = _string(buf, p)
    return cid, topic, enc


def _chunk_index(rec, at: int) -> _ChunkIndex:
    t0, t1, off, length = struct.unpack_from("<QQQQ", rec, 0)
    offsets, p = _u64_map(rec, 32)
    (mi_length,) = _U64.unpack_from(rec, p)
    comp, p = _string(rec, p + 8)
    csize, usize = struct.unpack_from("<QQ", rec, p)
    return _ChunkIndex(at, t0, t1, off, length, offsets, mi_length, comp, csize, usize)


def _statistics(rec, at: int) -> _Statistics:
    n, _, _, _, metadata, chunks, t0, t1 = struct.unpack_from("<QHIIIIQQ", rec, 0)
    counts, _ = _u64_map(rec, 42)
    return _Statistics(at, n, metadata, chunks, t0, t1, counts)


def _s(t_ns) -> str:
    return f"{int(t_ns) * 1e-9:.6g} s"


def _message_index(ch: _Chunk, rec, at: int, w: _Walk) -> None:
    """A MessageIndex record of chunk `ch`: its log times kept if they pass the checks a
    reader can make without decompressing the chunk (entries fill the record; log times
    within the chunk's start and end; record offsets within its uncompressed size; one
    index a channel); else the chunk's records are read instead (`_Chunk.trusted`)."""
    cid, n = struct.unpack_from("<HI", rec, 0)
    ch.index_end = at + _REC_HEAD + len(rec)
    if ch.bad:  # not read anyway
        ch.index_at.setdefault(cid, at)
        return
    where = f"message index at byte {at} (channel {cid}) of the chunk at byte {ch.offset}"
    wrong = ""
    if n % 16 or 6 + n != len(rec):
        wrong = f"{n} bytes of entries in a record of {len(rec)}"
    elif cid in ch.index_at:
        wrong = f"a second index of channel {cid}"
    else:
        pairs = np.frombuffer(rec, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
        lo, hi = (pairs.min(axis=0), pairs.max(axis=0)) if n else ((0, 0), (0, 0))
        if n and (int(lo[0]) < ch.start_ns or int(hi[0]) > ch.end_ns):
            wrong = (f"log times {_s(lo[0])} … {_s(hi[0])}, outside the chunk's "
                     f"{_s(ch.start_ns)} … {_s(ch.end_ns)}")  # fmt: skip
        elif n and int(hi[1]) + _REC_HEAD + _MSG_FIXED > ch.uncompressed_size:
            wrong = f"a record offset {int(hi[1])} past the chunk's {ch.uncompressed_size} bytes"
        else:
            ch.index[cid] = pairs[:, 0]
    ch.index_at.setdefault(cid, at)
    if wrong:
        ch.trusted = False
        w.damage.append(f"{where}: {wrong}; the chunk's records are read instead")


def _chunk(rec, at: int, body: int) -> _Chunk:
    try:
        t0, t1, usize, crc = struct.unpack_from("<QQQI", rec, 0)
        comp, p = _string(rec, 28)
        (rlen,) = _U64.unpack_from(rec, p)
    except (struct.error, ValueError) as exc:
        return _Chunk(at, body + len(rec), 0, 0, 0, 0, "", 0, 0, bad=f"malformed header ({exc})")
    ch = _Chunk(at, body + len(rec), t0, t1, body + p + 8, rlen, comp, usize, crc)
    if p + 8 + rlen != len(rec):
        ch.bad = f"its records ({rlen} bytes) do not fill its record ({len(rec) - p - 8} bytes)"
    elif t0 > t1:
        ch.trusted = False  # its message indexes cannot be checked against its times
    return ch


def _tail_is_footer(data: memoryview) -> bool:
    """The file ends with a Footer record and the closing magic."""
    end = len(data) - len(MAGIC) - _REC_HEAD - 20
    if end <= len(MAGIC) or bytes(data[-len(MAGIC) :]) != MAGIC:
        return False
    return data[end] == Opcode.FOOTER and _U64.unpack_from(data, end + 1)[0] == 20


def _stopped(w: _Walk, data: memoryview, pos: int) -> None:
    """The walk cannot go on at `pos`, before any footer: why (`_Walk.cut`, `damage`)."""
    size = len(data)
    if pos < size - len(MAGIC) - _REC_HEAD - 20 and _tail_is_footer(data):
        # a footer is there: something between it and the last record read is not a record
        op = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        w.cut = f"its records are unreadable from byte {pos}"
        w.damage.append(f"unreadable record at byte {pos} (opcode 0x{op:02x}, length {length}): "
                        f"the {size - pos} bytes from it to the end are not read")  # fmt: skip
    elif pos >= size:
        w.cut = "no footer"
    elif pos + _REC_HEAD <= size and (data[pos] == 0 or data[pos] > _MAX_OPCODE):
        w.cut = f"no footer: the {size - pos} bytes from byte {pos} are not records"
    else:
        w.cut = f"no footer: the file ends inside a record at byte {pos}"


def _walk(data: memoryview, path: str) -> _Walk:
    """Top-level records of the file, up to the footer or the last intact record.

    A record whose length field frames it but whose fields do not parse is damage (one
    line in `_Walk.damage`), and the walk goes on after it; a record that is not framed
    (no such opcode, or a length past the end of the file) ends the walk."""
    if len(data) < len(MAGIC) or bytes(data[: len(MAGIC)]) != MAGIC:
        raise AnalysisError(f"{path}: not an MCAP file")
    w = _Walk()
    pos, size = len(MAGIC), len(data)
    last: _Chunk | None = None
    while True:
        if pos + _REC_HEAD > size:
            _stopped(w, data, pos)
            break
        op = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        body = pos + _REC_HEAD
        if op == 0 or op > _MAX_OPCODE or length > size - body:
            _stopped(w, data, pos)  # a partial record (writer killed) or garbage
            break
        rec = data[body : body + length]
        if w.data_end is not None:
            w.summary.append((pos, op, body + length))
        try:
            if op == Opcode.CHANNEL:
                cid, topic, enc = _channel(rec, 0)
                known = w.channels.setdefault(cid, (topic, enc))
                if known != (topic, enc):
                    w.damage.append(f"channel record at byte {pos}: channel {cid} is {topic!r}, "
                                    f"{known[0]!r} before it (that one is kept)")  # fmt: skip
            elif op == Opcode.METADATA:
                name, p = _string(rec, 0)
                w.metadata[name], _ = _string_map(rec, p)
                w.metadata_at[pos] = (name, _REC_HEAD + length)
            elif op == Opcode.CHUNK:
                last = _chunk(rec, pos, body)
                w.chunks.append(last)
                if not last.bad and last.start_ns > last.end_ns:
                    w.damage.append(f"chunk at byte {pos}: message times {_s(last.start_ns)} "
                                    f"… {_s(last.end_ns)} (the start after the end); its "
                                    "records are read, not its message indexes")  # fmt: skip
            elif op == Opcode.MESSAGE_INDEX:
                if last is None:
                    w.damage.append(f"message index at byte {pos} follows no chunk (not used)")
                else:
                    _message_index(last, rec, pos, w)
            elif op == Opcode.MESSAGE:
                cid, _, lt = struct.unpack_from("<HIQ", rec, 0)
                if length < _MSG_FIXED:
                    raise ValueError(f"{length} bytes, fewer than a message's header")
                w.loose.append((cid, lt, bytes(rec[_MSG_FIXED:])))
            elif op == Opcode.DATA_END:
                w.data_end = (pos, _U32.unpack_from(rec, 0)[0])
                last = None
            elif op == Opcode.CHUNK_INDEX:
                w.chunk_indexes.append(_chunk_index(rec, pos))
            elif op == Opcode.STATISTICS:
                w.statistics = _statistics(rec, pos)
            elif op == Opcode.METADATA_INDEX:
                off, mlen = struct.unpack_from("<QQ", rec, 0)
                w.metadata_indexes.append((pos, off, mlen, _string(rec, 16)[0]))
            elif op == Opcode.SUMMARY_OFFSET:
                w.summary_offsets.append((pos, *struct.unpack_from("<BQQ", rec, 0)))
            elif op == Opcode.FOOTER:
                w.footer = (pos, *struct.unpack_from("<QQI", rec, 0))
                if length != 20:
                    w.damage.append(f"footer at byte {pos}: {length} bytes long, not 20")
                _closing(w, data, body + length)
                break
        except (struct.error, ValueError) as exc:
            log.warning("%s: malformed record (opcode %d) at byte %d: %s", path, op, pos, exc)
            w.damage.append(f"malformed record (opcode 0x{op:02x}) at byte {pos}: {exc}")
        pos = body + length
    return w


def _closing(w: _Walk, data: memoryview, pos: int) -> None:
    """What follows the footer: the closing magic, and nothing else."""
    tail = bytes(data[pos : pos + len(MAGIC) + 1])
    if tail == MAGIC:
        return
    if MAGIC.startswith(tail):
        w.cut = (f"the file ends {len(tail)} bytes into its {len(MAGIC)}-byte closing magic"
                 if tail else "no closing magic after the footer")  # fmt: skip
    elif tail.startswith(MAGIC):
        w.damage.append(f"{len(data) - pos - len(MAGIC)} bytes after the closing magic")
    else:
        w.damage.append(f"the {len(data) - pos} bytes after the footer are not the closing magic")


# ------------------------------------------------------------ summary checks


def _check_summary(w: _Walk, data: memoryview) -> None:
    """The summary section and the footer against the records the walk found: damage
    lines in `w.damage`; a chunk whose chunk index disagrees with its times or its message
    indexes gets `trusted = False` (its records are read instead of its indexes)."""
    assert w.footer is not None
    fpos, summary_start, offsets_start, summary_crc = w.footer
    first = w.summary[0][0] if w.summary else fpos
    if summary_start and summary_start != first:
        w.damage.append(f"footer: summary_start {summary_start}, but the summary section "
                        f"starts at byte {first}")  # fmt: skip
    first_offset = next((at for at, op, _ in w.summary if op == Opcode.SUMMARY_OFFSET), fpos)
    if offsets_start and offsets_start != first_offset:
        w.damage.append(f"footer: summary_offset_start {offsets_start}, but the summary "
                        f"offsets start at byte {first_offset}")  # fmt: skip
    if summary_crc and 0 < summary_start <= fpos:
        crc = zlib.crc32(data[summary_start : fpos + _REC_HEAD + 16])
        if crc != summary_crc:
            w.damage.append(f"summary CRC {crc:#010x}, the footer says {summary_crc:#010x}")
    if w.data_end is not None and w.data_end[1]:
        crc = zlib.crc32(data[: w.data_end[0]])
        if crc != w.data_end[1]:
            w.damage.append(f"data section CRC {crc:#010x}, the data end record says "
                            f"{w.data_end[1]:#010x}")  # fmt: skip
    by_offset = {ch.offset: ch for ch in w.chunks}
    indexed = set()
    for ci in w.chunk_indexes:
        ch = by_offset.get(ci.chunk_offset)
        if ch is None:
            w.damage.append(f"chunk index at byte {ci.at} points at byte {ci.chunk_offset}, "
                            "where no chunk starts")  # fmt: skip
            continue
        indexed.add(ch.offset)
        wrong = _chunk_index_wrong(ci, ch)
        if wrong:
            w.damage.append(f"chunk index at byte {ci.at} (the chunk at byte {ch.offset}): "
                            + "; ".join(wrong))  # fmt: skip
    if w.chunk_indexes and len(indexed) < len(w.chunks):
        w.damage.append(f"the summary indexes {len(indexed)} of the {len(w.chunks)} chunks")
    for at, off, size, name in w.metadata_indexes:
        if w.metadata_at.get(off) != (name, size):
            w.damage.append(f"metadata index at byte {at} points at byte {off} ({size} bytes), "
                            f"where no metadata record {name!r} of that size starts")  # fmt: skip
    records = {at: (op, end) for at, op, end in w.summary}
    for at, group, start, length in w.summary_offsets:
        pos, ok = start, start in records
        while ok and pos < start + length:
            op, pos = records.get(pos, (-1, start + length + 1))
            ok = op == group
        if not ok or pos != start + length:
            w.damage.append(f"summary offset at byte {at}: bytes {start} … {start + length} "
                            f"are not a group of opcode 0x{group:02x} records")  # fmt: skip


def _chunk_index_wrong(ci: _ChunkIndex, ch: _Chunk) -> list[str]:
    """How a chunk index differs from its chunk (and, for its times and message index
    offsets, marks the chunk's message indexes as not to be trusted)."""
    wrong = []
    if (ci.start_ns, ci.end_ns) != (ch.start_ns, ch.end_ns):
        wrong.append(f"message times {_s(ci.start_ns)} … {_s(ci.end_ns)}, the chunk's "
                     f"{_s(ch.start_ns)} … {_s(ch.end_ns)}")  # fmt: skip
    if ci.index_offsets != ch.index_at:
        wrong.append(f"message indexes at {_offsets(ci.index_offsets)}, found at "
                     f"{_offsets(ch.index_at)}")  # fmt: skip
    if wrong and ch.trusted:
        ch.trusted = False
        wrong[-1] += "; the chunk's records are read instead"
    pairs = (
        ("chunk_length", ci.chunk_length, ch.end - ch.offset),
        ("message_index_length", ci.index_length, ch.index_end - ch.end if ch.index_end else 0),
        ("compressed_size", ci.compressed_size, ch.length),
        ("uncompressed_size", ci.uncompressed_size, ch.uncompressed_size),
    )
    wrong += [f"{name} {a}, the chunk's {b}" for name, a, b in pairs if a != b]
    if ci.compression != ch.compression:
        wrong.append(f"compression {ci.compression!r}, the chunk's {ch.compression!r}")
    return wrong


def _offsets(m: dict[int, int]) -> str:
    return "{" + ", ".join(f"channel {k}: byte {v}" for k, v in sorted(m.items())) + "}"


def _check_statistics(st: _Statistics, w: _Walk, counts: dict[int, int], span, channels) -> str:
    """How the Statistics record differs from the messages read ("" if it does not)."""
    wrong = []
    total = sum(counts.values())
    if st.message_count != total:
        wrong.append(f"message_count {st.message_count}, the log holds {total}")
    for cid in sorted(set(st.channel_counts) | set(counts)):
        a, b = st.channel_counts.get(cid, 0), counts.get(cid, 0)
        if a != b:
            topic = channels.get(cid, (f"channel {cid}",))[0]
            wrong.append(f"{a} messages on {topic}, the log {b}")
    if total and (st.start_ns, st.end_ns) != span:
        wrong.append(f"message times {_s(st.start_ns)} … {_s(st.end_ns)}, the messages' "
                     f"{_s(span[0])} … {_s(span[1])}")  # fmt: skip
    # (not its schema and channel counts: those records may be inside chunks not read)
    for name, a, b in (
        ("chunk_count", st.chunk_count, len(w.chunks)),
        ("metadata_count", st.metadata_count, len(w.metadata_at)),
    ):
        if a != b:
            wrong.append(f"{name} {a}, the log {b}")
    if len(wrong) > 4:
        wrong[4:] = [f"and {len(wrong) - 4} more"]
    return f"statistics at byte {st.at}: " + "; ".join(wrong) if wrong else ""


# ------------------------------------------------------------- decompression


def _decompress(data: memoryview, ch: _Chunk) -> bytes:
    """A chunk's records, at most its declared uncompressed_size of them: nothing is
    allocated on the word of a length field alone, and decompression stops one byte past
    the declared size. Refused (ValueError naming what is wrong): a declared size over
    MAX_CHUNK_BYTES, or more than the compression can expand its bytes to (`_MAX_RATIO`);
    a compressed frame whose header claims another size than the chunk's; data that
    decompresses to more or to less than declared; a CRC that does not match."""
    raw = data[ch.start : ch.start + ch.length]
    usize = ch.uncompressed_size
    if usize > MAX_CHUNK_BYTES:
        raise ValueError(f"declares {usize} bytes uncompressed (more than the "
                         f"{MAX_CHUNK_BYTES} a chunk is read up to)")  # fmt: skip
    ratio = _MAX_RATIO.get(ch.compression)
    if ratio is not None and usize > ratio * len(raw):
        raise ValueError(f"declares {usize} bytes uncompressed from {len(raw)} bytes of "
                         f"{ch.compression}, which expand {ratio} times at most")  # fmt: skip
    if ch.compression == "":
        if len(raw) != usize:
            raise ValueError(f"holds {len(raw)} bytes, declares {usize} (uncompressed_size)")
        out = bytes(raw)
    elif ch.compression == "zstd":
        out = _zstd(raw, usize)
    elif ch.compression == "lz4":
        out = _lz4(raw, usize)
    else:
        raise ValueError(f"unsupported chunk compression {ch.compression!r}")
    if len(out) > usize:
        raise ValueError(f"{ch.compression} data decompresses to more than the {usize} bytes "
                         "it declares (uncompressed_size)")  # fmt: skip
    if len(out) < usize:
        raise ValueError(f"{ch.compression} data decompresses to {len(out)} bytes, it declares "
                         f"{usize} (uncompressed_size)")  # fmt: skip
    if ch.crc and zlib.crc32(out) != ch.crc:
        raise ValueError("chunk CRC mismatch")
    return out


def _zstd(raw: memoryview, usize: int) -> bytes:
    """zstd frames (one or more) decompressed to at most usize + 1 bytes."""
    try:
        claimed = zstandard.frame_content_size(raw)
    except zstandard.ZstdError:
        claimed = -1  # no frame header: the reader says what is wrong
    if claimed >= 0 and claimed != usize:
        raise ValueError(f"zstd frame claims {claimed} bytes, the chunk header {usize}")
    reader = zstandard.ZstdDecompressor().stream_reader(raw, read_across_frames=True)
    parts, got = [], 0
    while got <= usize:
        part = reader.read(usize + 1 - got)
        if not part:
            break
        parts.append(part)
        got += len(part)
    return b"".join(parts)


def _lz4(raw: memoryview, usize: int) -> bytes:
    """lz4 frames (one or more) decompressed to at most usize + 1 bytes."""
    try:
        import lz4.frame
    except ImportError:
        raise ValueError("lz4 chunk, and the lz4 package is not installed") from None
    rest = bytes(raw)
    claimed = lz4.frame.get_frame_info(rest[:32])["content_size"] if len(rest) >= 7 else 0
    if claimed and claimed != usize:
        raise ValueError(f"lz4 frame claims {claimed} bytes, the chunk header {usize}")
    parts, got = [], 0
    while rest and got <= usize:
        d = lz4.frame.LZ4FrameDecompressor()
        part = d.decompress(rest, max_length=usize + 1 - got)
        parts.append(part)
        got += len(part)
        if not d.eof:  # cut short, or stopped at the bound (more than declared)
            break
        rest = d.unused_data
    return b"".join(parts)


# ------------------------------------------------------------- chunk records


class _Blocks:
    """Messages of one channel: uniform blocks (times, payload rows) and single ones."""

    def __init__(self) -> None:
        self.uniform: list[tuple[np.ndarray, np.ndarray]] = []  # (n,) u8 ns, (n, W) u8
        self.single: list[tuple[int, bytes]] = []


def _records(buf: bytes, out: dict[int, _Blocks], channels: dict, wanted) -> None:
    """Messages of a chunk's records into `out` (by channel), vectorized when uniform."""
    if len(buf) >= _REC_HEAD + _MSG_FIXED and buf[0] == Opcode.MESSAGE:
        (length,) = _U64.unpack_from(buf, 1)
        size = _REC_HEAD + length
        if length >= _MSG_FIXED and len(buf) % size == 0:
            w = length - _MSG_FIXED
            dt = np.dtype(
                [
                    ("op", "u1"),
                    ("len", "<u8"),
                    ("ch", "<u2"),
                    ("seq", "<u4"),
                    ("lt", "<u8"),
                    ("pt", "<u8"),
                    ("data", "u1", (w,)),
                ]
            )
            rec = np.frombuffer(buf, dtype=dt)
            if np.all(rec["op"] == Opcode.MESSAGE) and np.all(rec["len"] == length):
                ch = rec["ch"]
                ids = [int(ch[0])] if np.all(ch == ch[0]) else np.unique(ch).tolist()
                for cid in ids:
                    if wanted is not None and cid in channels and channels[cid][0] not in wanted:
                        continue
                    sel = rec if len(ids) == 1 else rec[ch == cid]
                    out.setdefault(cid, _Blocks()).uniform.append((sel["lt"], sel["data"]))
                return
    pos, size = 0, len(buf)
    while pos + _REC_HEAD <= size:
        op = buf[pos]
        (length,) = _U64.unpack_from(buf, pos + 1)
        body = pos + _REC_HEAD
        if body + length > size:
            raise ValueError("record overruns its chunk")
        if op == 0:  # (zeros: not records, and 9 of their bytes a step would take long)
            raise ValueError(f"no record at byte {pos} of the chunk (opcode 0)")
        if op == Opcode.MESSAGE:
            if length < _MSG_FIXED:
                raise ValueError(f"a message record of {length} bytes in the chunk")
            cid, _, lt = struct.unpack_from("<HIQ", buf, body)
            if wanted is None or cid not in channels or channels[cid][0] in wanted:
                blocks = out.setdefault(cid, _Blocks())
                blocks.single.append((lt, buf[body + _MSG_FIXED : body + length]))
        elif op == Opcode.CHANNEL:
            cid, topic, enc = _channel(buf, body)
            channels[cid] = (topic, enc)
        pos = body + length


# ------------------------------------------------------------------- parsing


def _layout(columns: tuple[str, ...]) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-width message layout: (width, key positions, key bytes, number starts)."""
    key_pos, key_bytes, starts = [], [], []
    pos = 0
    for j, c in enumerate(columns):
        key = (("{" if j == 0 else ",") + f'"{c}":').encode()
        key_pos.extend(range(pos, pos + len(key)))
        key_bytes.extend(key)
        pos += len(key)
        starts.append(pos)
        pos += NUMBER_WIDTH
    key_pos.append(pos)
    key_bytes.append(ord("}"))
    return (
        pos + 1,
        np.array(key_pos, dtype=np.intp),
        np.array(key_bytes, dtype=np.uint8),
        np.array(starts, dtype=np.intp),
    )


def _json_row(payload: bytes, columns: tuple[str, ...], log_time_ns: int) -> list[float]:
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):  # deep nesting: not a row
        obj = None
    if not isinstance(obj, dict):
        return [log_time_ns * 1e-9] + [np.nan] * (len(columns) - 1)
    row = []
    for c in columns:
        v = obj.get(c)
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) > _FLOAT_MAX_INT:
            row.append(math.inf if v > 0 else -math.inf)  # as json reads 1e999: not an error
        else:
            row.append(float(v) if isinstance(v, int | float) and not isinstance(v, bool)
                       else np.nan)  # fmt: skip
    if not np.isfinite(row[0]):
        row[0] = log_time_ns * 1e-9
    return row


def _numbers(fields: np.ndarray) -> np.ndarray:
    """float (n, m) of fixed-width ASCII numbers uint8 (n, m, W); raises ValueError."""
    f = np.ascontiguousarray(fields).view(f"S{NUMBER_WIDTH}")[..., 0]
    null = fields[..., -1] == ord("l")  # "null" is the only token ending in "l"
    if null.any():
        f = f.copy()
        f[null] = _NAN_FIELD
    return f.astype(np.float64)


def parse_fixed_width(
    payload: np.ndarray, columns: tuple[str, ...], log_time_ns: np.ndarray
) -> np.ndarray:
    """float (n, len(columns)) from JSON messages uint8 (n, W) of one length.

    Rows in the fixed-width layout of `tandem.analysis.logformat.schema` are parsed vectorized;
    any other row (other width, key order or number format) by `json.loads`.
    log_time_ns (n,) stands in for a missing t_s.
    """
    n = payload.shape[0]
    m = len(columns)
    out = np.empty((n, m))
    width, key_pos, key_bytes, starts = _layout(columns)
    if payload.shape[1] != width:
        for i in range(n):
            out[i] = _json_row(payload[i].tobytes(), columns, int(log_time_ns[i]))
        return out
    idx = starts[:, None] + np.arange(NUMBER_WIDTH)  # (m, W)
    for s in range(0, n, _PARSE_BLOCK):
        blk = payload[s : s + _PARSE_BLOCK]
        ok = np.all(blk[:, key_pos] == key_bytes, axis=1)
        good = np.nonzero(ok)[0]
        try:
            out[s + good] = _numbers(blk[good][:, idx])
        except ValueError:
            ok[:] = False  # some field is not a plain number: parse this block row by row
        for i in np.nonzero(~ok)[0]:
            out[s + i] = _json_row(blk[i].tobytes(), columns, int(log_time_ns[s + i]))
    return out


def _parse_blocks(topic: str, blocks: _Blocks) -> tuple[np.ndarray, np.ndarray]:
    """(log times int64 (n,), rows (n, m)) of one chunk's messages of a schema topic."""
    columns = TOPICS[topic].columns
    parts, times = [], []
    for lt, payload in blocks.uniform:
        parts.append(parse_fixed_width(payload, columns, lt))
        times.append(lt.astype(np.int64))
    if blocks.single:
        parts.append(np.array([_json_row(bytes(p), columns, int(t)) for t, p in blocks.single]))
        times.append(np.array([t for t, _ in blocks.single], dtype=np.int64))
    return np.concatenate(times), np.concatenate(parts)


def _topic_rows(topic: str, parts: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """All parsed chunks of a topic, time-ordered (by log time, stable)."""
    if not parts:
        return np.empty((0, len(TOPICS[topic].columns)))
    lt = np.concatenate([p[0] for p in parts])
    rows = np.concatenate([p[1] for p in parts])
    if lt.size > 1 and np.any(np.diff(lt) < 0):
        rows = rows[np.argsort(lt, kind="stable")]
    return rows


# ---------------------------------------------------------------------- API


def _metadata_json(w: _Walk, name: str, path: str, required: bool) -> dict:
    rec = w.metadata.get(name)
    if rec is None:
        if required:
            raise AnalysisError(
                f"{path}: no {name!r} metadata record (not a tandem run log, or cut before it)"
            )
        return {}
    try:
        value = json.loads(rec["json"])
    except (KeyError, ValueError, RecursionError):
        raise AnalysisError(f"{path}: metadata {name!r} holds no JSON under key 'json'") from None
    if not isinstance(value, dict):
        raise AnalysisError(f"{path}: metadata {name!r} is not a JSON object")
    return value


def read_log(
    path: str | Path,
    topics: Iterable[str] | None = None,
    *,
    require_metadata: bool = True,
) -> RunLog:
    """Read a run's log: metadata, every channel's times, and rows of `topics`.

    topics: topic names of `tandem.analysis.logformat.schema.TOPICS` to parse (None: all of them;
    an empty tuple: none, only times and metadata). Raises AnalysisError when the file
    is not MCAP, a metadata record is missing (with require_metadata) or a topic is not
    in the schema; FileNotFoundError etc. when it cannot be opened.
    """
    path = str(path)
    wanted = set(TOPICS) if topics is None else set(topics)
    unknown = wanted - set(TOPICS)
    if unknown:
        raise AnalysisError(f"unknown topic(s): {', '.join(sorted(unknown))}")
    data = _read_file(path)
    w = _walk(data, path)
    if w.footer is not None:
        _check_summary(w, data)
    meta = {
        name: _metadata_json(w, name, path, require_metadata)
        for name in (METADATA_SCENARIO, METADATA_DESIGN, METADATA_ENGINE)
    }
    channels = dict(w.channels)
    parsed: dict[int, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    index_times: dict[int, list[np.ndarray]] = defaultdict(list)
    damage = list(w.damage)
    skipped = 0

    def take(found: dict[int, _Blocks], with_times: bool) -> None:
        # parse each chunk at once: only float rows are kept, not the decompressed text
        for cid, b in found.items():
            if with_times:
                lt = [t for t, _ in b.uniform] + [np.array([t for t, _ in b.single], np.uint64)]
                index_times[cid].append(np.concatenate(lt))
            topic = channels.get(cid, ("", ""))[0]
            if topic in wanted:
                parsed[cid].append(_parse_blocks(topic, b))

    def skip(ch: _Chunk, why) -> None:
        nonlocal skipped
        skipped += 1
        log.warning("%s: chunk at byte %d skipped: %s", path, ch.offset, why)
        damage.append(f"chunk at byte {ch.offset} skipped: {why}")

    for ch in w.chunks:
        if ch.bad:
            skip(ch, ch.bad)
            continue
        index = ch.index if ch.trusted else {}  # else: its records, read one by one
        known = bool(index) and all(c in channels for c in index)
        if known:
            for cid, t in index.items():
                index_times[cid].append(t)
            if not any(channels[c][0] in wanted for c in index):
                continue
        found: dict[int, _Blocks] = {}
        try:
            _records(_decompress(data, ch), found, channels, wanted if known else None)
        except (ValueError, zstandard.ZstdError, RuntimeError, struct.error) as exc:
            skip(ch, exc)
            continue
        take(found, with_times=not known)
    loose: dict[int, _Blocks] = {}
    for cid, lt, payload in w.loose:
        loose.setdefault(cid, _Blocks()).single.append((lt, payload))
    take(loose, with_times=True)
    by_topic = {topic: cid for cid, (topic, _) in channels.items()}
    rows = {t: _topic_rows(t, parsed.get(by_topic.get(t, -1), [])) for t in TOPICS if t in wanted}
    times: dict[str, TopicTimes] = {}
    counts: dict[int, int] = {}
    span = [2**64, 0]  # the earliest and latest log time (ns) of every message
    for cid, parts in index_times.items():
        topic, enc = channels.get(cid, (f"<channel {cid}>", ""))
        ns = np.sort(np.concatenate(parts))  # uint64: no wrap to negative times
        counts[cid] = ns.size
        if ns.size:
            span = [min(span[0], int(ns[0])), max(span[1], int(ns[-1]))]
        times[topic] = TopicTimes(topic, enc, ns * 1e-9)
    if w.statistics is not None and w.footer is not None and not skipped:
        wrong = _check_statistics(w.statistics, w, counts, tuple(span), channels)
        if wrong:
            damage.append(wrong)
    last, latest = _intact_until(times, w.complete)
    return RunLog(
        path=path,
        scenario=meta[METADATA_SCENARIO],
        design=meta[METADATA_DESIGN],
        engine=meta[METADATA_ENGINE],
        rows=rows,
        topics=times,
        truncated=not w.complete,
        last_time_s=last,
        max_time_s=latest,
        skipped_chunks=skipped,
        metadata={k: dict(v) for k, v in w.metadata.items()},
        outcome=_metadata_json(w, METADATA_OUTCOME, path, required=False),
        damage=tuple(damage),
        cut=w.cut,
    )


def _intact_until(times: dict[str, TopicTimes], complete: bool) -> tuple[float, float]:
    ends = [tt.times_s[-1] for tt in times.values() if tt.count]
    latest = float(max(ends)) if ends else 0.0
    if complete:
        return latest, latest
    periodic = [
        tt.times_s[-1]
        for name, tt in times.items()
        if tt.count and name in TOPICS and name not in EVENT_TOPICS
    ]
    return (float(min(periodic)) if periodic else latest), latest
