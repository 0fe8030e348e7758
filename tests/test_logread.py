"""tandem.analysis.logformat.reader: the fast reader against writers and broken files.

The helpers here (`write_rows`, `ideal_log`, `forged_log`) write logs once per test
session and are shared by tests/test_check.py and tests/test_log_cli.py.
"""

from __future__ import annotations

import functools
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.reader import EVENT_TOPICS, parse_fixed_width, read_log
from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_SCENARIO,
    TOPICS,
)
from tandem.analysis.logformat.writer import LogWriter, _message_payloads
from tests.conftest import cached_run

_TMP = tempfile.TemporaryDirectory(prefix="tandem-test-logs-")
BLOCK_STEPS = 10_000  # the engine hands the writer blocks of this many steps


def write_rows(
    path: Path, scenario: dict, design: dict, rows: dict[str, np.ndarray], block_s: float = 10.0
) -> Path:
    """Write rows like the engine's sink does: every topic block by block in time."""
    w = LogWriter(path)
    try:
        w.metadata(METADATA_SCENARIO, scenario)
        w.metadata(METADATA_DESIGN, design)
        w.metadata(METADATA_ENGINE, {"engine": "inprocess"})
        blocks = {topic: np.floor(r[:, 0] / block_s + 1e-9) for topic, r in rows.items()}
        last = max(int(b.max()) for b in blocks.values() if b.size)
        for k in range(last + 1):
            for topic, r in rows.items():
                w.add_rows(topic, r[blocks[topic] == k])
    finally:
        w.close()
    return path


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d))


@functools.cache
def ideal_log() -> Path:
    """ideal-delay-1s (120 s, every topic) written as an MCAP log, once per session."""
    rec = cached_run("ideal-delay-1s")
    sc = rec.scenario
    return write_rows(Path(_TMP.name) / "ideal.mcap", sc.to_dict(), sc.design.to_dict(), rec.rows)


def forged_rows(rows: dict[str, np.ndarray], delay_s: float) -> dict[str, np.ndarray]:
    """The same rows with /radio claiming every sample arrived `delay_s` late."""
    out = dict(rows)
    radio = rows["/radio"].copy()
    cols = TOPICS["/radio"].columns
    for stamp, delay in (("q2u_stamp_s", "q2u_delay_s"), ("u2q_stamp_s", "u2q_delay_s")):
        radio[:, cols.index(delay)] = delay_s
        radio[:, cols.index(stamp)] = radio[:, 0] - delay_s
    out["/radio"] = radio
    return out


@functools.cache
def forged_log() -> Path:
    """ideal-delay-1s whose metadata says τ = 1 s but whose /radio rows say 2 s."""
    rec = cached_run("ideal-delay-1s")
    sc = rec.scenario
    return write_rows(
        Path(_TMP.name) / "forged.mcap",
        sc.to_dict(),
        sc.design.to_dict(),
        forged_rows(rec.rows, 2.0),
    )


@functools.cache
def truncated_log() -> Path:
    """The ideal log cut in the middle of its bytes (a killed writer)."""
    data = ideal_log().read_bytes()
    path = Path(_TMP.name) / "truncated.mcap"
    path.write_bytes(data[: len(data) // 2])
    return path


# ---------------------------------------------------------------------------- tests


def test_reads_back_what_the_writer_wrote(run_of):
    rec = run_of("ideal-delay-1s")
    log = read_log(ideal_log())
    assert not log.truncated
    assert log.state == "complete" and log.damage == () and log.cut == ""
    assert log.scenario == _jsonable(rec.scenario.to_dict())
    assert log.design == _jsonable(rec.scenario.design.to_dict())
    assert log.engine == {"engine": "inprocess"}
    for topic, rows in rec.rows.items():
        got = log.rows[topic]
        assert got.shape == rows.shape, topic
        # fixed point with 9 decimals: half a nanounit
        np.testing.assert_allclose(got, rows, rtol=0, atol=5.1e-10, err_msg=topic)
        if rows.size:
            assert log.topics[topic].count == rows.shape[0]
    assert log.last_time_s == pytest.approx(rec.end_time_s)


def test_topics_subset_parses_only_those_but_times_all():
    log = read_log(ideal_log(), ("/relative",))
    assert set(log.rows) == {"/relative"}
    assert set(log.topics) == {t for t, r in cached_run("ideal-delay-1s").rows.items() if r.size}
    none = read_log(ideal_log(), ())
    assert none.rows == {}
    assert none.topics["/quad/state"].count == log.rows["/relative"].shape[0]


def test_null_and_out_of_range_values_read_as_nan(tmp_path):
    rows = {"/relative": np.array([[0.0, np.nan, 1e9, -np.inf, -0.5], [0.001, 1.0, 2.0, 3.0, 4.0]])}
    path = write_rows(tmp_path / "n.mcap", {"name": "x"}, {"K": []}, rows)
    got = read_log(path, ("/relative",)).rows["/relative"]
    assert np.isnan(got[0, 1:4]).all()
    np.testing.assert_allclose(got[0, 4], -0.5)
    np.testing.assert_allclose(got[1], rows["/relative"][1])


def test_parse_fixed_width_falls_back_per_row():
    cols = TOPICS["/ugv/state"].columns
    rows = np.array([[0.0, 1.5, -2.25, 3.0], [0.001, -1e-9, 7.0, 8.0]])
    payload = _message_payloads(cols, rows).copy()
    # rewrite row 1's X_m field as an exponent, same width: not the fixed layout
    text = payload[1].tobytes().decode()
    field = text.split('"X_m":')[1][:20]
    payload[1] = np.frombuffer(text.replace(field, "-1e-9".rjust(20)).encode(), np.uint8)
    got = parse_fixed_width(payload, cols, np.array([0, 1_000_000]))
    np.testing.assert_allclose(got, rows, atol=1e-12)


def _foreign_log(path: Path, with_metadata: bool = True) -> Path:
    """A log from mcap's own writer: JSON of other shapes, keys in another order."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=300)
    w.start()
    sid = w.register_schema("rel", "jsonschema", b"{}")
    cid = w.register_channel("/relative", "json", sid)
    if with_metadata:
        w.add_metadata(METADATA_SCENARIO, {"json": json.dumps({"name": "foreign"})})
        w.add_metadata(METADATA_DESIGN, {"json": json.dumps({"K": []})})
        w.add_metadata(METADATA_ENGINE, {"json": json.dumps({"engine": "other"})})
    for k in range(50):
        msg = {"ex_m": k * 0.5, "t_s": k * 0.01, "exy_m": float(k), "ey_m": -k}
        if k % 7 == 0:
            msg["extra"] = "text"  # varying length
        w.add_message(cid, int(k * 1e7), json.dumps(msg).encode(), int(k * 1e7))
    w.finish()
    path.write_bytes(buf.getvalue())
    return path


def test_reads_other_writers_by_json(tmp_path):
    log = read_log(_foreign_log(tmp_path / "f.mcap"), ("/relative",))
    rel = log.rows["/relative"]
    assert rel.shape == (50, 5)
    np.testing.assert_allclose(rel[:, 0], np.arange(50) * 0.01)
    np.testing.assert_allclose(rel[:, 1], np.arange(50) * 0.5)
    np.testing.assert_allclose(rel[:, 2], -np.arange(50))
    assert np.isnan(rel[:, 4]).all()  # height_above_deck_m missing
    assert not log.truncated and log.damage == ()  # its indexes and CRCs check out


def test_truncated_log_is_read_up_to_the_break(run_of):
    rec = run_of("ideal-delay-1s")
    log = read_log(truncated_log())
    assert log.truncated and log.state == "truncated" and log.damage == ()
    assert log.cut.startswith("no footer: the file ends inside a record at byte ")
    assert 10.0 < log.last_time_s < rec.end_time_s - 10.0
    assert log.max_time_s >= log.last_time_s
    for topic, rows in log.rows.items():
        n = rows.shape[0]
        np.testing.assert_allclose(rows, rec.rows[topic][:n], atol=5.1e-10, err_msg=topic)
        if topic not in EVENT_TOPICS and rec.rows[topic].size:
            assert rows[-1, 0] >= log.last_time_s - 1e-9


def test_cut_inside_a_chunk_and_at_odd_places(tmp_path):
    data = ideal_log().read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: len(data) // 3 + 12345])
    assert read_log(p, ("/relative",)).truncated
    p.write_bytes(data[:3000])  # inside the header records, before the metadata
    with pytest.raises(AnalysisError, match="metadata"):
        read_log(p)
    assert read_log(p, require_metadata=False).truncated


def test_not_mcap_and_missing_metadata(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"PK\x03\x04 not an mcap file at all")
    with pytest.raises(AnalysisError, match="not an MCAP file"):
        read_log(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(AnalysisError, match="not an MCAP file"):
        read_log(empty)
    with pytest.raises(AnalysisError, match="metadata"):
        read_log(_foreign_log(tmp_path / "nometa.mcap", with_metadata=False))
    with pytest.raises(AnalysisError, match="unknown topic"):
        read_log(ideal_log(), ("/nope",))
