"""The log path's robustness leftovers of issues 10/11, against real processes.

- Garbage on the run's log keys (a Zenoh client with the run's password, `--zenoh-auth`):
  the recorder drops it, counts it per topic in summary.json and in the log's `outcome`
  record, warns once per topic (then every 1000th), and the log is what it is without it.
- A run whose vehicles' log puts never reach the recorder (a real Zenoh access-control
  list denies them): ended_by "no_data", not completed, the detail names the topics;
  `tandem run` exits 1 with that line; `tandem check` has nothing to judge (exit 2).
- `BackgroundLogWriter`'s queue is bounded: with its child process stopped (SIGSTOP: a
  real child that does not keep up), the caller waits once `max_blocks` blocks are queued,
  and goes on, every row written, when the child does.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.analysis.logformat.writer import BackgroundLogWriter, LogWriter
from tandem.sitl.procs.recorder import (
    NO_DATA_TOPICS,
    REJECT_WARN_EVERY,
    Rejected,
    _valid_rows,
)
from tests.test_fault_injection import (  # noqa: F401 (quiet: the undisturbed run, a fixture)
    Net,
    Watch,
    assert_complete,
    assert_same_trajectory,
    quiet,
    started,
)

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
QUAD_COLS = len(TOPICS["/quad/state"].columns)
MEASURED_COLS = len(TOPICS["/quad/measured"].columns)


# --- counting what the recorder drops ---------------------------------------------------------


def test_rejected_counts_per_topic_and_warns_at_the_first_and_every_nth():
    r = Rejected(every=3)
    due = [r.add("/quad/state", "not_whole_rows", 5) for _ in range(7)]
    assert due == [1, None, 3, None, None, 6, None]
    assert r.add("/ugv/state", "bad_time", 64, rows=2) == 1  # a topic of its own
    assert r.table == {
        "/quad/state": {"batches": 7, "rows": 0, "bytes": 35, "reasons": {"not_whole_rows": 7}},
        "/ugv/state": {"batches": 1, "rows": 2, "bytes": 64, "reasons": {"bad_time": 1}},
    }


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted({len(t.columns) for t in TOPICS.values()})),
       st.one_of(st.binary(max_size=400),
                 st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=60).map(
                     lambda v: np.array(v, dtype=np.float64).tobytes())))  # fmt: skip
def test_any_payload_is_whole_rows_with_a_good_time_or_one_reason(ncols, data):
    """Whatever the bytes: rows exactly as sent with every t_s finite and >= 0, or None
    with "not_whole_rows" (no rows) or "bad_time" (the rows it holds); never an error."""
    arr, reason, nrows = _valid_rows(data, ncols)
    whole = bool(data) and len(data) % (8 * ncols) == 0
    if arr is not None:
        assert whole and reason == "" and nrows == 0
        assert arr.shape == (len(data) // (8 * ncols), ncols) and arr.tobytes() == data
        assert np.all(np.isfinite(arr[:, 0]) & (arr[:, 0] >= 0.0))
    elif reason == "not_whole_rows":
        assert not whole and nrows == 0
    else:
        t = np.frombuffer(data, dtype=np.float64).reshape(-1, ncols)[:, 0]
        assert reason == "bad_time" and whole and nrows == len(t)
        assert not np.all(np.isfinite(t) & (t >= 0.0))


def _junk(rng: random.Random) -> tuple[list[tuple[str, bytes]], dict[str, dict]]:
    """Payloads for the run's log keys (topic, bytes) and the table the recorder must make
    of them: partial rows, whole rows with a NaN, infinite or negative t_s, whole rows on
    a topic the recorder derives itself, another writer's rows on a writer's key of a
    shared topic, keys of no topic or writer, and REJECT_WARN_EVERY + 1 partial rows on
    /quad/state (two warnings: the first and the 1000th). (Bad t_s on /quad/measured,
    which only the recorder reads: on /ugv/state it would also reach quad-sim, which
    takes the UGV's truth from that key and, today, fails on a NaN t_s.)"""
    out: list[tuple[str, bytes]] = []
    for _ in range(REJECT_WARN_EVERY + 1):
        n = rng.choice([k for k in range(1, 4 * 8 * QUAD_COLS) if k % (8 * QUAD_COLS)])
        out.append(("/quad/state", rng.randbytes(n)))
    bad_t = []
    for t0 in (float("nan"), float("inf"), -1.0):
        rows = np.full((3, MEASURED_COLS), 1.0)
        rows[1, 0] = t0  # one bad row of three: the whole batch goes
        rows[[0, 2], 0] = (2.0, 2.01)
        bad_t.append(("/quad/measured", rows.tobytes()))
    out += bad_t
    relative = np.zeros((2, len(TOPICS["/relative"].columns)))
    relative[:, 0] = (3.0, 3.01)
    out.append(("/relative", relative.tobytes()))
    # rows of one process on another's key of a shared topic (keys.SHARED_LOG_TOPICS): the
    # ugv-ctrl's key with quad-sim's port code, quad-ctrl's with ugv-ctrl's, a UGV failsafe
    # row on the quad-ctrl's key; then keys the recorder knows no topic or writer of
    mav = np.full((2, len(TOPICS["/mavlink"].columns)), 7.0)
    mav[:, 0] = (4.0, 4.01)
    forged = [("/mavlink/ugv-ctrl", mav.copy()), ("/mavlink/quad-ctrl", mav.copy())]
    forged[0][1][:, 1], forged[1][1][:, 1] = 1.0, (3.0, 4.0)  # (3 alone would be its own)
    failsafe = np.array([[4.0, 2.0, 1.0, 0.5]])
    forged.append(("/failsafe/quad-ctrl", failsafe))
    out += [(t, a.tobytes()) for t, a in forged]
    unknown = [("/mavlink", mav.tobytes()), ("/mavlink/radio", mav.tobytes()),
               ("/no/such/topic", b"x" * 16)]  # fmt: skip
    out += unknown
    # a done message of no process of the run (it would count as one of them)
    done = ("done:old-ctrl", json.dumps({"rows": {"tandem/log/mavlink": 5}}).encode())
    out.append(done)
    unknown.append(done)
    quad = [d for t, d in out if t == "/quad/state"]
    table = {
        "/quad/state": {"batches": len(quad), "rows": 0, "bytes": sum(map(len, quad)),
                        "reasons": {"not_whole_rows": len(quad)}},
        "/quad/measured": {"batches": 3, "rows": 9, "bytes": sum(len(d) for _, d in bad_t),
                       "reasons": {"bad_time": 3}},
        "/relative": {"batches": 1, "rows": 0, "bytes": relative.nbytes,
                      "reasons": {"derived_topic": 1}},
        **{t: {"batches": 1, "rows": len(a), "bytes": a.nbytes, "reasons": {"wrong_writer": 1}}
           for t, a in forged},
        "(unknown key)": {"batches": 4, "rows": 0, "bytes": sum(len(d) for _, d in unknown),
                          "reasons": {"unknown_key": 4}},
    }  # fmt: skip
    return out, table


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_garbage_on_the_log_keys_is_counted_and_the_log_is_unchanged(quiet, tmp_path):  # noqa: F811
    net = Net.free()
    junk, table = _junk(random.Random(11))
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        w.wait_sim_time(2.0, run)
        for topic, data in junk:  # BLOCK: none is dropped on our side
            key = (net.key("ctl/done/" + topic[5:]) if topic.startswith("done:")
                   else net.key("log" + topic))  # fmt: skip
            w.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        assert run.finish() == 0, run.stderr()[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"] is True and summary["ended_by"] == "duration"
    assert summary["rejected"] == table
    log = read_log(tmp_path / "run" / "run.mcap")
    assert log.outcome["rejected"] == table
    rows = log.rows
    assert_complete(rows, 10.0)
    assert_same_trajectory(rows, quiet.rows)  # /quad/state, /ugv/state, /relative, ...
    text = (tmp_path / "run" / "logs" / "recorder.log").read_text()
    warned = [ln for ln in text.splitlines() if "/quad/state: dropped a batch" in ln]
    assert len(warned) == 2, warned  # the first, the 1000th
    assert warned[0].endswith(" (not_whole_rows); 1 batch of this topic dropped so far")
    assert warned[1].endswith(f"; {REJECT_WARN_EVERY} batches of this topic dropped so far")
    assert sum("/quad/measured: dropped a batch" in ln for ln in text.splitlines()) == 1


# --- a run with no data ---------------------------------------------------------------------


def _acl(path: Path, user: str, run_id: str) -> Path:
    """A Zenoh configuration whose access-control list denies every put on the run's log
    keys (the recorder's own subscriptions, the done messages and the radio pass)."""
    path.write_text(json.dumps({"access_control": {
        "enabled": True, "default_permission": "allow",
        "rules": [{"id": "no-log", "messages": ["put"], "flows": ["ingress", "egress"],
                   "permission": "deny", "key_exprs": [f"tandem/{run_id}/log/**"]}],
        "subjects": [{"id": "run", "usernames": [user]}],
        "policies": [{"rules": ["no-log"], "subjects": ["run"]}],
    }}))  # fmt: skip
    return path


@pytest.fixture(scope="module")
def denied(tmp_path_factory) -> tuple[Path, int, str]:
    """A 3 s lockstep run behind an access-control list that denies every put on its
    log keys: (its folder, `tandem run`'s exit status, its stderr)."""
    tmp = tmp_path_factory.mktemp("denied")
    net = Net.free()
    user = Path(net.auth).read_text().split(":", 1)[0]
    acl = _acl(tmp / "acl.json5", user, net.run_id)
    out = tmp / "run"
    with started(out, *net.args(), "--zenoh-config", str(acl), duration_s=3.0) as run:
        rc = run.finish()
    return out, rc, run.stderr()


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_run_whose_log_puts_are_all_denied_is_no_data_not_completed(denied):
    out, _, _ = denied
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is False
    assert summary["ended_by"] == "no_data"
    assert summary["end_time_s"] == 0.0
    detail = summary["ended_detail"]
    names = ", ".join(f"{t} ({p})" for t, p in NO_DATA_TOPICS.items())
    assert detail.startswith(f"no row of {names} reached the recorder (rows that did: /radio ")
    log = read_log(out / "run.mcap")
    assert not log.truncated
    assert log.outcome["completed"] is False and log.outcome["ended_by"] == "no_data"
    assert log.outcome["detail"] == detail
    assert all(not len(log.rows[t]) for t in NO_DATA_TOPICS)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_tandem_run_exits_1_and_tandem_check_has_nothing_to_judge_without_data(denied):
    """(Needs the sitl/cli/run.py and analysis/check.py changes of the robustness note.)"""
    out, rc, stderr = denied
    detail = json.loads((out / "summary.json").read_text())["ended_detail"]
    # tandem run: not a run that ran its course; the one line says why
    assert rc == 1, stderr[-2000:]
    assert f"tandem run: no_data: {detail}" in stderr.splitlines()
    # tandem check: no verdict at all (exit 2, one line), not "undetermined" (exit 1)
    chk = subprocess.run([*TANDEM, "check", str(out / "run.mcap")], capture_output=True,
                         text=True, timeout=60, check=False)  # fmt: skip
    assert chk.returncode == 2, chk.stderr
    (line,) = chk.stderr.strip().splitlines()
    assert (
        line == f"tandem check: error: {out / 'run.mcap'}: nothing to judge: the run "
        f"ended with no_data ({detail})"
    ), line
    assert "Traceback" not in chk.stderr


# --- the bounded queue of the in-process engine's log writer --------------------------------


def _rows(k: int, n: int) -> np.ndarray:
    rows = np.full((n, QUAD_COLS), float(k))
    rows[:, 0] = k * n + np.arange(n)  # t_s, increasing over the blocks
    return rows


@pytest.mark.timeout(120)
@pytest.mark.parametrize("max_blocks", [4, 10_000])
def test_a_stopped_log_child_makes_the_caller_wait_at_max_blocks(tmp_path, max_blocks):
    """64 KB blocks (the pipe takes ~1 MB of them, then the sender thread waits): with the
    child stopped, the caller's add_rows returns until max_blocks wait in the queue, then
    waits (the memory it holds is bounded); 10 000 (no bound in effect) is the control: all
    of them queue at once. SIGCONT: the file is what `LogWriter` writes of the same rows."""
    blocks, n = 120, 64 * 1024 // (8 * QUAD_COLS)
    w = BackgroundLogWriter(tmp_path / "x.mcap", max_blocks=max_blocks)
    calls = [0]

    def feed() -> None:
        for k in range(blocks):
            w.add_rows("/quad/state", _rows(k, n))
            calls[0] += 1

    os.kill(w._proc.pid, signal.SIGSTOP)
    feeder = threading.Thread(target=feed, daemon=True)
    try:
        feeder.start()
        if max_blocks < blocks:
            # the sender fills the pipe, then waits; the caller then stops for good
            deadline, last, since = time.monotonic() + 30, -1, time.monotonic()
            while time.monotonic() - since < 1.0 and time.monotonic() < deadline:
                if calls[0] != last:
                    last, since = calls[0], time.monotonic()
                time.sleep(0.01)
            assert feeder.is_alive() and calls[0] < blocks
            assert len(w._queue) == w.max_queued == max_blocks
        else:
            feeder.join(30)
            assert not feeder.is_alive() and calls[0] == blocks  # nothing held it back
            assert w.max_queued > 4
    finally:
        os.kill(w._proc.pid, signal.SIGCONT)
    feeder.join(60)
    assert not feeder.is_alive() and calls[0] == blocks
    w.close()
    assert w.max_queued <= max_blocks
    ref = LogWriter(tmp_path / "ref.mcap")  # what the same calls write in this process
    for k in range(blocks):
        ref.add_rows("/quad/state", _rows(k, n))
    ref.close()
    assert (tmp_path / "x.mcap").read_bytes() == (tmp_path / "ref.mcap").read_bytes()
