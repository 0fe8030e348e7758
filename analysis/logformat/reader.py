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
"""

from __future__ import annotations

import json
import logging
import math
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
# The largest chunk read (uncompressed): the writer's are 256 KiB, the mcap library's
# 1 MiB by default; a length field claiming more is refused, never allocated.
MAX_CHUNK_BYTES = 1 << 30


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
    truncated: no footer (the writer did not close the file); last_time_s is then the time
    up to which every periodic topic is intact (the minimum over them of their last
    message), max_time_s the latest message read.
    skipped_chunks: chunks that could not be decompressed or failed their CRC.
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

    def column(self, topic: str, name: str) -> np.ndarray:
        """One column (n,) of a parsed topic."""
        return column(self.rows, topic, name)


def column(rows: dict[str, np.ndarray], topic: str, name: str) -> np.ndarray:
    """Column `name` (n,) of `rows[topic]` (columns as in `schema.TOPICS`)."""
    return rows[topic][:, TOPICS[topic].columns.index(name)]


# ---------------------------------------------------------------- record walk


@dataclass
class _Chunk:
    """A chunk found by the walk (mutable while the walk runs)."""

    start: int  # offset of the compressed records in the file
    length: int
    compression: str
    uncompressed_size: int
    crc: int
    index: dict[int, np.ndarray] = field(default_factory=dict)  # channel → log times (ns)


@dataclass
class _Walk:
    channels: dict[int, tuple[str, str]] = field(default_factory=dict)  # id → (topic, enc)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    loose: list[tuple[int, int, bytes]] = field(default_factory=list)  # messages outside chunks
    complete: bool = False


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return bytes(buf[pos : pos + n]).decode("utf-8", "replace"), pos + n


def _string_map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out, end


def _channel(buf, pos: int) -> tuple[int, str, str]:
    (cid,) = _U16.unpack_from(buf, pos)
    topic, p = _string(buf, pos + 4)  # skip the schema id (u16)
    enc, _ = _string(buf, p)
    return cid, topic, enc


def _walk(data: memoryview, path: str) -> _Walk:
    """Top-level records of the file, up to the footer or the last intact record."""
    if len(data) < len(MAGIC) or bytes(data[: len(MAGIC)]) != MAGIC:
        raise AnalysisError(f"{path}: not an MCAP file")
    w = _Walk()
    pos, size = len(MAGIC), len(data)
    last: _Chunk | None = None
    while pos + _REC_HEAD <= size:
        op = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        body = pos + _REC_HEAD
        if op == 0 or op > 0x0F or body + length > size:
            break  # a partial record (writer killed) or garbage after the last record
        try:
            if op == Opcode.CHANNEL:
                cid, topic, enc = _channel(data, body)
                w.channels[cid] = (topic, enc)
            elif op == Opcode.METADATA:
                name, p = _string(data, body)
                w.metadata[name], _ = _string_map(data, p)
            elif op == Opcode.CHUNK:
                usize, crc = struct.unpack_from("<QI", data, body + 16)
                comp, p = _string(data, body + 28)
                (rlen,) = _U64.unpack_from(data, p)
                last = _Chunk(p + 8, rlen, comp, usize, crc)
                if p + 8 + rlen > body + length:
                    break
                w.chunks.append(last)
            elif op == Opcode.MESSAGE_INDEX and last is not None:
                (cid,) = _U16.unpack_from(data, body)
                (n,) = _U32.unpack_from(data, body + 2)
                pairs = np.frombuffer(data, dtype="<u8", count=n // 8, offset=body + 6)
                last.index[cid] = pairs[0::2]
            elif op == Opcode.MESSAGE:
                cid, _, lt = struct.unpack_from("<HIQ", data, body)
                w.loose.append((cid, lt, bytes(data[body + _MSG_FIXED : body + length])))
            elif op == Opcode.FOOTER:
                w.complete = True
                break
            elif op == Opcode.DATA_END:
                last = None
        except (struct.error, ValueError) as exc:
            log.warning("%s: malformed record (opcode %d) at byte %d: %s", path, op, pos, exc)
            break
        pos = body + length
    return w


def _decompress(data: memoryview, ch: _Chunk) -> bytes:
    """A chunk's records. Nothing is allocated on the word of a length field alone: a
    chunk claiming more than MAX_CHUNK_BYTES, or a compressed frame whose header claims
    another size than the chunk's, is refused (ValueError) before decompressing."""
    raw = data[ch.start : ch.start + ch.length]
    if ch.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk claims {ch.uncompressed_size} bytes uncompressed "
                         f"(more than {MAX_CHUNK_BYTES})")  # fmt: skip
    if ch.compression == "":
        out = bytes(raw)
    elif ch.compression == "zstd":
        try:
            claimed = zstandard.frame_content_size(raw)
        except zstandard.ZstdError:
            claimed = -1  # no frame header: decompress() says what is wrong
        if claimed >= 0 and claimed != ch.uncompressed_size:
            raise ValueError(f"zstd frame claims {claimed} bytes, the chunk header "
                             f"{ch.uncompressed_size}")  # fmt: skip
        out = zstandard.ZstdDecompressor().decompress(raw, max_output_size=ch.uncompressed_size)
    elif ch.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise ValueError("lz4 chunk, and the lz4 package is not installed") from None
        claimed = lz4.frame.get_frame_info(bytes(raw[:32]))["content_size"] if len(raw) >= 7 \
            else 0  # fmt: skip
        if claimed and claimed != ch.uncompressed_size:
            raise ValueError(f"lz4 frame claims {claimed} bytes, the chunk header "
                             f"{ch.uncompressed_size}")  # fmt: skip
        out = lz4.frame.decompress(bytes(raw))
    else:
        raise ValueError(f"unsupported chunk compression {ch.compression!r}")
    if len(out) != ch.uncompressed_size:
        raise ValueError("uncompressed size differs from the chunk header")
    if ch.crc and zlib.crc32(out) != ch.crc:
        raise ValueError("chunk CRC mismatch")
    return out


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
        if op == Opcode.MESSAGE:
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
    with open(path, "rb") as f:
        data = memoryview(f.read())
    w = _walk(data, path)
    meta = {
        name: _metadata_json(w, name, path, require_metadata)
        for name in (METADATA_SCENARIO, METADATA_DESIGN, METADATA_ENGINE)
    }
    channels = dict(w.channels)
    parsed: dict[int, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    index_times: dict[int, list[np.ndarray]] = defaultdict(list)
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

    for ch in w.chunks:
        known = bool(ch.index) and all(c in channels for c in ch.index)
        if known:
            for cid, t in ch.index.items():
                index_times[cid].append(t)
            if not any(channels[c][0] in wanted for c in ch.index):
                continue
        found: dict[int, _Blocks] = {}
        try:
            _records(_decompress(data, ch), found, channels, wanted if known else None)
        except (ValueError, zstandard.ZstdError, RuntimeError, struct.error) as exc:
            skipped += 1
            log.warning("%s: chunk at byte %d skipped: %s", path, ch.start, exc)
            continue
        take(found, with_times=not known)
    loose: dict[int, _Blocks] = {}
    for cid, lt, payload in w.loose:
        loose.setdefault(cid, _Blocks()).single.append((lt, payload))
    take(loose, with_times=True)
    by_topic = {topic: cid for cid, (topic, _) in channels.items()}
    rows = {t: _topic_rows(t, parsed.get(by_topic.get(t, -1), [])) for t in TOPICS if t in wanted}
    times: dict[str, TopicTimes] = {}
    for cid, parts in index_times.items():
        topic, enc = channels.get(cid, (f"<channel {cid}>", ""))
        t = np.sort(np.concatenate(parts).astype(np.int64)) * 1e-9
        times[topic] = TopicTimes(topic, enc, t)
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
