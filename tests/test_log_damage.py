"""Damaged, hostile and odd log files: what the reader refuses, and what it still reads.

Every file here is a real log written by the project's writer (`LogWriter`, through
`tests.test_logread.write_rows`, from a 2 s engine run), then damaged byte by byte where
the MCAP records are: a chunk's compressed payload swapped for a decompression bomb, a
message index, chunk index or statistics field overwritten, the file cut. The reader must
stay within a memory bound, name what is wrong in one line, and read what was recorded.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.reader import MAGIC, MAX_CHUNK_BYTES, MAX_LOG_BYTES, read_log
from tandem.analysis.logformat.schema import TOPICS
from tests.conftest import cached_run
from tests.test_logread import write_rows

_TMP = tempfile.TemporaryDirectory(prefix="tandem-test-damage-")
CHUNK, MESSAGE_INDEX, CHUNK_INDEX, STATISTICS, FOOTER, CHANNEL = 0x06, 0x07, 0x08, 0x0B, 0x02, 0x04
BOMB_BYTES = 200 << 20  # what the bomb chunk expands to (its header declares ~256 KiB)
BOMB_MEMORY_BOUND = 64 << 20  # its reading may take this much more than the intact log's


@functools.cache
def base_log() -> Path:
    """seed-delay-1s, 2 s (noise, wind, every topic), as the writer writes it."""
    rec = cached_run("seed-delay-1s", duration_s=2.0)
    sc = rec.scenario
    return write_rows(Path(_TMP.name) / "base.mcap", sc.to_dict(), sc.design.to_dict(), rec.rows)


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an intact log, footer last."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((pos, op, n))
        if op == FOOTER:
            break
        pos += 9 + n
    return out


def _channel_id(data: bytes, topic: str) -> int:
    for pos, op, _ in _records(data):
        if op == CHANNEL:
            (cid,) = struct.unpack_from("<H", data, pos + 9)
            (n,) = struct.unpack_from("<I", data, pos + 13)
            if data[pos + 17 : pos + 17 + n].decode() == topic:
                return cid
    raise AssertionError(f"no channel {topic}")


def _first_chunk_of(data: bytes, topic: str) -> tuple[int, int]:
    """(chunk record offset, its message index record offset): the first chunk of topic."""
    cid = _channel_id(data, topic)
    last = None
    for pos, op, _ in _records(data):
        if op == CHUNK:
            last = pos
        elif op == MESSAGE_INDEX and struct.unpack_from("<H", data, pos + 9)[0] == cid:
            return last, pos
    raise AssertionError(f"no chunk of {topic}")


def _chunk_fields(data: bytes, pos: int) -> tuple[int, int, int]:
    """(uncompressed_size, offset of its records-length field, records length)."""
    body = pos + 9
    (usize,) = struct.unpack_from("<Q", data, body + 16)
    (clen,) = struct.unpack_from("<I", data, body + 28)
    roff = body + 32 + clen
    return usize, roff, struct.unpack_from("<Q", data, roff)[0]


def _with_payload(data: bytes, pos: int, compression: str, payload: bytes,
                  usize: int | None = None) -> bytes:  # fmt: skip
    """The log with the chunk at `pos` holding `payload` (compressed with `compression`),
    its header's other fields (times, CRC, declared size unless `usize`) left as written."""
    body = pos + 9
    head = bytearray(data[body : body + 28])
    if usize is not None:
        struct.pack_into("<Q", head, 16, usize)
    _, roff, rlen = _chunk_fields(data, pos)
    comp = compression.encode()
    rec = bytes(head) + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(payload))
    rec += payload
    return data[:pos] + struct.pack("<BQ", CHUNK, len(rec)) + rec + data[roff + 8 + rlen :]


def _bomb(compression: str) -> bytes:
    """BOMB_BYTES of zeros as one frame that does not say its size (under 1 MB)."""
    if compression == "lz4":
        lz4_frame = pytest.importorskip("lz4.frame")
        return lz4_frame.compress(bytes(BOMB_BYTES), store_size=False)
    import zstandard

    return zstandard.ZstdCompressor(write_content_size=False).compress(bytes(BOMB_BYTES))


# Runs the command and prints the peak RSS (KiB) of it alone: a process's ru_maxrss
# survives exec, so a command forked straight from a pytest worker grown to gigabytes
# would report the worker's size; this small parent forks it instead.
_PEAK = (
    "import resource, subprocess, sys\n"
    "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    "sys.exit(r.returncode)\n"
)


def _tandem(*argv: str, timeout_s: float = 120.0) -> tuple[int, str, int]:
    """Exit status, stderr and peak RSS (bytes) of `tandem argv` alone (`_PEAK`)."""
    p = subprocess.Popen(
        [sys.executable, "-c", _PEAK, sys.executable, "-m", "tandem.sitl.cli", *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
    return p.returncode, err, int(out.strip() or 0) * 1024


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------- decompression bombs


@pytest.mark.parametrize("compression", ["lz4", "zstd"])
def test_a_chunk_expanding_past_its_declared_size_is_refused_in_bounded_memory(
    tmp_path, compression
):
    """A chunk whose frame expands to 200 MB while its header declares ~256 KiB: refused
    (skipped, one line naming its offset) after decompressing one byte past the declared
    size; `tandem check` and `tandem log info` take no more memory than on the intact log.
    (Before: lz4 chunks were decompressed whole, 495 MB peak for `check`.)"""
    data = base_log().read_bytes()
    pos, _ = _first_chunk_of(data, "/quad/state")
    usize = _chunk_fields(data, pos)[0]
    frame = _bomb(compression)
    assert len(frame) < 1 << 20
    bomb = _write(tmp_path, "bomb.mcap", _with_payload(data, pos, compression, frame))
    refusal = (f"chunk at byte {pos} skipped: {compression} data decompresses to more than "
               f"the {usize} bytes it declares")  # fmt: skip

    for argv in (["check"], ["log", "info"]):
        _, _, peak0 = _tandem(*argv, str(base_log()))
        code, err, peak = _tandem(*argv, str(bomb))
        assert peak < peak0 + BOMB_MEMORY_BOUND, (argv, peak0 >> 20, peak >> 20)
        assert code in ((0, 1) if argv == ["check"] else (0,)), err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and refusal in lines[0], err
        assert "Traceback" not in err

    log = read_log(bomb, ("/quad/state",))
    intact = read_log(base_log(), ("/quad/state",)).rows["/quad/state"]
    got = log.rows["/quad/state"]
    assert 0 < got.shape[0] < intact.shape[0]  # the other chunks are read
    np.testing.assert_array_equal(got, intact[intact.shape[0] - got.shape[0] :])
    assert log.skipped_chunks == 1 and log.state == "damaged"
    assert any(d.startswith(refusal) for d in log.damage), log.damage


@pytest.mark.parametrize(
    ("compression", "declared", "why"),
    [
        ("lz4", 300, "which expand 256 times at most"),  # × the compressed size
        ("zstd", MAX_CHUNK_BYTES + 1, f"more than the {MAX_CHUNK_BYTES} a chunk is read up to"),
        ("", 1, "holds"),  # uncompressed: the size is the payload's
    ],
)
def test_a_declared_size_no_payload_can_hold_is_refused_unread(
    tmp_path, caplog, compression, declared, why
):
    """Declared sizes that cannot be true are refused before anything is decompressed:
    over MAX_CHUNK_BYTES, more than the compression can expand to, or an uncompressed
    chunk whose payload is not that long."""
    data = base_log().read_bytes()
    pos, _ = _first_chunk_of(data, "/relative")
    payload = bytes(64)  # never decompressed
    usize = declared * len(payload) if compression == "lz4" else declared
    path = _write(tmp_path, "lie.mcap", _with_payload(data, pos, compression, payload, usize))
    log = read_log(path, ("/relative",))
    line = next(r.getMessage() for r in caplog.records if "skipped" in r.getMessage())
    assert f"chunk at byte {pos} skipped: " in line, line
    assert why in line and f"declares {usize}" in line, line
    assert log.skipped_chunks == 1 and line.split(": ", 1)[1] in log.damage


# ------------------------------------------------------------- not a regular file


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_a_fifo_or_a_device_is_one_line_and_exit_2(tmp_path, kind):
    """A FIFO (its open would block until a writer came) or /dev/zero (read for ever):
    refused before reading, one line, exit 2, by every command that reads a log."""
    if kind == "fifo":
        path = tmp_path / "run.mcap"
        os.mkfifo(path)
        what = "a FIFO (named pipe), not a regular file"
    else:
        path = Path("/dev/zero")
        what = "a character device, not a regular file"
    for argv in (["check"], ["log", "info"], ["log", "export", "--csv", str(tmp_path / "c")]):
        code, err, peak = _tandem(*argv, str(path), timeout_s=60.0)
        assert code == 2, (argv, code, err)
        assert err.strip().splitlines() == [f"tandem {argv[0]}: error: {path}: {what} "
                                             "(a log is read from a file)"]  # fmt: skip
        assert peak < 1 << 30


def test_a_log_over_the_size_bound_is_refused_unread(tmp_path):
    """A regular file larger than MAX_LOG_BYTES (sparse: no disk, no memory) is refused
    by its size, before a byte is read."""
    path = tmp_path / "huge.mcap"
    with open(path, "wb") as f:
        f.write(MAGIC)
        f.truncate(MAX_LOG_BYTES + 1)
    with pytest.raises(AnalysisError, match=f"more than the {MAX_LOG_BYTES} bytes a log is read"):
        read_log(path)


# ------------------------------------------------------------------- damaged indexes


def _overwrite(data: bytes, at: int, fmt: str, *values) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, at, *values)
    return bytes(out)


def _info(path: Path) -> tuple[int, dict, str]:
    """`tandem log info` on path: (exit status of --json, its JSON, the text output)."""
    from tandem.sitl.cli.main import main

    js, text = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(js):
        code = main(["log", "info", str(path), "--json"])
    with contextlib.redirect_stdout(text):
        assert main(["log", "info", str(path)]) == code
    return code, json.loads(js.getvalue()), text.getvalue()


def _state(text: str) -> str:
    return next(ln for ln in text.splitlines() if ln.startswith("state")).split(None, 1)[1]


def _same_times(a, b) -> None:
    assert set(a.topics) == set(b.topics)
    for t in a.topics:
        np.testing.assert_array_equal(a.topics[t].times_s, b.topics[t].times_s, err_msg=t)


def test_a_message_index_with_a_wrong_time_is_damage_and_the_records_are_read(tmp_path):
    """One log time of a message index overwritten (the review's file said times from
    −7.2e7 s): `log info` says DAMAGED and names the index; the times and counts are the
    chunk's records', the rows all there."""
    data = base_log().read_bytes()
    chunk, mi = _first_chunk_of(data, "/relative")
    bad = _write(tmp_path, "mi.mcap", _overwrite(data, mi + 9 + 6 + 16 * 5, "<Q", 0xFFFF << 48))
    log, intact = read_log(bad, ()), read_log(base_log(), ())
    _same_times(log, intact)
    np.testing.assert_array_equal(
        read_log(bad).rows["/relative"], read_log(base_log()).rows["/relative"]
    )
    code, d, text = _info(bad)
    assert code == 0
    assert _state(text) == "DAMAGED (1 problem, below)"
    assert f"damage    message index at byte {mi}" in text
    rel = next(t for t in d["topics"] if t["topic"] == "/relative")
    assert rel["first_s"] == 0.0 and rel["gaps"] == 0

    assert log.state == "damaged" and not log.truncated and log.skipped_chunks == 0
    assert len(log.damage) == 1 and d["state"] == "damaged" and d["damage"] == list(log.damage)
    assert log.damage[0].startswith(f"message index at byte {mi} (channel ")
    assert f"of the chunk at byte {chunk}: log times " in log.damage[0]
    assert log.damage[0].endswith("the chunk's records are read instead")


def test_a_message_index_naming_another_channel_loses_no_rows(tmp_path):
    """A /relative chunk's message index saying /ugv/state: it passes the checks of the
    index alone, but its chunk index disagrees, so the chunk is read record by record and
    no /relative row is lost (trusting it, the reader skipped the chunk: not asked for)."""
    data = base_log().read_bytes()
    _, mi = _first_chunk_of(data, "/relative")
    other = _channel_id(data, "/ugv/state")
    bad = _write(tmp_path, "ch.mcap", _overwrite(data, mi + 9, "<H", other))
    log = read_log(bad, ("/relative",))
    np.testing.assert_array_equal(
        log.rows["/relative"], read_log(base_log(), ("/relative",)).rows["/relative"]
    )
    _same_times(read_log(bad, ()), read_log(base_log(), ()))
    assert log.state == "damaged"
    assert any("the chunk's records are read instead" in d for d in log.damage), log.damage


def _summary_record(data: bytes, opcode: int) -> int:
    return next(pos for pos, op, _ in _records(data) if op == opcode)


@pytest.mark.parametrize(
    ("field", "offset", "value", "says"),
    [
        ("chunk_start_offset", 16, 12345, "points at byte 12345, where no chunk starts"),
        ("message_start_time", 0, 7, "message times 7e-09 s … "),
        ("message_end_time", 8, 1 << 62, "message times 0 s … 4.61169e+09 s"),
    ],
)
def test_a_chunk_index_that_disagrees_with_its_chunk_is_damage(
    tmp_path, field, offset, value, says
):
    """A chunk index whose offset or times were overwritten: damaged, the record named;
    times and rows are the records'."""
    data = base_log().read_bytes()
    ci = _summary_record(data, CHUNK_INDEX)
    bad = _write(tmp_path, f"{field}.mcap", _overwrite(data, ci + 9 + offset, "<Q", value))
    code, d, text = _info(bad)
    assert code == 0 and _state(text).startswith("DAMAGED"), text
    log = read_log(bad)
    _same_times(log, read_log(base_log()))
    assert log.state == d["state"] == "damaged" and not log.truncated, field
    assert log.damage[0].startswith(f"chunk index at byte {ci} ") and says in log.damage[0]


def test_statistics_that_disagree_with_the_messages_are_damage(tmp_path):
    data = base_log().read_bytes()
    st = _summary_record(data, STATISTICS)
    (n,) = struct.unpack_from("<Q", data, st + 9)
    path = _write(tmp_path, "st.mcap", _overwrite(data, st + 9, "<Q", n + 1))
    _, _, text = _info(path)
    assert _state(text).startswith("DAMAGED"), text
    says = f"statistics at byte {st}: message_count {n + 1}, the log holds {n}"
    assert read_log(path, ()).damage == read_log(path).damage == (says,)


# --------------------------------------------------------------------- cut files


@pytest.mark.parametrize(
    ("cut", "says"),
    [
        (1, "the file ends 7 bytes into its 8-byte closing magic"),
        (8, "no closing magic after the footer"),
        (10, "no footer: the file ends inside a record at byte "),
    ],
)
def test_a_log_cut_at_its_end_is_truncated_not_complete(tmp_path, cut, says):
    """Cut by its last byte (before: "complete"), by its magic, inside its footer: every
    record is there, but the file does not end as its writer closed it."""
    data = base_log().read_bytes()
    path = _write(tmp_path, "cut.mcap", data[:-cut])
    log = read_log(path)
    assert log.truncated
    _same_times(log, read_log(base_log()))
    code, d, text = _info(path)
    assert code == 0 and _state(text).startswith(f"TRUNCATED ({says}"), text
    assert log.state == d["state"] == "truncated" and log.damage == ()
    assert log.cut.startswith(says) and d["cut"] == log.cut, log.cut


def test_bytes_after_the_magic_and_a_broken_record_in_the_middle_are_damage(tmp_path):
    data = base_log().read_bytes()
    path = _write(tmp_path, "tail.mcap", data + b"junk")
    assert _state(_info(path)[2]) == "DAMAGED (1 problem, below)"
    log = read_log(path, ())
    assert log.damage == ("4 bytes after the closing magic",) and not log.truncated
    # a record in the middle whose opcode is no MCAP opcode: the footer is there, so not a
    # cut but damage, and what follows it is not read (the log reads as truncated there)
    pos, _ = _first_chunk_of(data, "/ugv/state")
    path = _write(tmp_path, "mid.mcap", _overwrite(data, pos, "<B", 0xEE))
    assert _state(_info(path)[2]).startswith("DAMAGED (1 problem, below), TRUNCATED (")
    log = read_log(path, ())
    assert log.state == "damaged" and log.truncated
    assert log.damage[0].startswith(f"unreadable record at byte {pos} (opcode 0xee")
    assert log.cut == f"its records are unreadable from byte {pos}"


# ------------------------------------------------------------------ intact logs, CRCs


def _mcap_library_log(path: Path, compression, **options) -> Path:
    """A log from the mcap library's writer, with its data and summary CRCs."""
    from mcap.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=400, compression=compression, enable_data_crcs=True, **options)
    w.start()
    sid = w.register_schema("rel", "jsonschema", b"{}")
    cid = w.register_channel("/relative", "json", sid)
    for name in ("scenario", "design", "engine"):
        w.add_metadata(name, {"json": json.dumps({"name": "foreign", "K": []})})
    for k in range(60):
        w.add_message(cid, k * 10_000_000, json.dumps({"t_s": k * 0.01}).encode(), 0)
    w.finish()
    path.write_bytes(buf.getvalue())
    return path


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_intact_logs_are_complete_and_crcs_are_checked(tmp_path, compression):
    from mcap.writer import CompressionType

    path = _mcap_library_log(tmp_path / "lib.mcap", CompressionType[compression.upper()])
    for p in (base_log(), path):
        assert _state(_info(p)[2]) == "complete"
        for topics in ((), None):
            log = read_log(p, topics)
            assert log.state == "complete" and log.damage == () and log.cut == ""
    assert log.topics["/relative"].count == 60
    data = path.read_bytes()
    # one byte of the metadata's JSON (still JSON) changed: the data section CRC says so
    i = data.index(b'"foreign"') + 1
    flipped = _write(tmp_path, "data.mcap", data[:i] + b"F" + data[i + 1 :])
    assert _state(_info(flipped)[2]) == "DAMAGED (1 problem, below)"
    assert read_log(flipped, ()).damage[0].startswith("data section CRC ")
    # one byte of the schema's copy in the summary: the summary CRC says so
    j = data.rindex(b"jsonschema")
    flipped = _write(tmp_path, "summary.mcap", data[:j] + b"J" + data[j + 1 :])
    assert _state(_info(flipped)[2]) == "DAMAGED (1 problem, below)"
    assert read_log(flipped, ()).damage[0].startswith("summary CRC ")


@pytest.mark.parametrize(
    "options",
    [
        {"repeat_channels": False, "repeat_schemas": False},  # channels inside chunks only
        {"use_chunking": False},  # messages outside chunks
        {"use_statistics": False, "use_summary_offsets": False, "enable_crcs": False},
        {"index_types": "NONE"},  # chunks without message indexes nor chunk indexes
    ],
)
def test_other_writers_options_are_not_damage(tmp_path, options):
    """What the MCAP specification leaves optional is not damage: no false alarm."""
    from mcap.writer import CompressionType, IndexType

    if options.get("index_types") == "NONE":
        options = {"index_types": IndexType.NONE}
    path = _mcap_library_log(tmp_path / "opt.mcap", CompressionType.ZSTD, **options)
    for topics in ((), None):
        log = read_log(path, topics)
        assert log.state == "complete" and log.damage == (), (options, log.damage)
        assert log.topics["/relative"].count == 60


def test_every_column_of_the_schema_topics_is_read_back():
    """The base log itself: every topic read, rows as long as its index says."""
    log = read_log(base_log())
    for topic, rows in log.rows.items():
        assert rows.shape[1] == len(TOPICS[topic].columns)
        if rows.size:
            assert rows.shape[0] == log.topics[topic].count
