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
from tandem.comms import keys
from tandem.sitl.procs import recorder as recorder_mod
from tandem.sitl.procs.recorder import (
    NO_DATA_TOPICS,
    REJECT_WARN_EVERY,
    Rejected,
    _valid_rows,
)
from tandem.sitl.procs.rowcheck import RADIO_USED, RULES, T_SLACK_S
from tandem.sitl.scenario import load_scenario, with_overrides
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


# --- what the recorder takes from the bus: every row checked, never a crash -------------------

SHORT_S = 10.0  # the duration of the hand-fed recordings


class _Sink:
    """What `Recording` calls of a log writer; keeps the blocks and the metadata."""

    def __init__(self) -> None:
        self.last_time_s: dict[str, float] = {}
        self.blocks: dict[str, list[np.ndarray]] = {}
        self.meta: dict[str, dict] = {}
        self.events: list[str] = []

    def add_rows(self, topic, rows) -> int:
        self.blocks.setdefault(topic, []).append(np.array(rows))
        self.last_time_s[topic] = float(rows[-1, 0])
        return len(rows)

    def add_event(self, t_s, level, name, text) -> None:
        self.events.append(text)

    def flush(self) -> None:
        pass

    def metadata(self, name, value) -> None:
        self.meta[name] = json.loads(json.dumps(value, allow_nan=False))

    def rows(self, topic: str) -> np.ndarray:
        b = self.blocks.get(topic)
        return np.concatenate(b) if b else np.empty((0, len(TOPICS[topic].columns)))


@pytest.fixture
def recording(tmp_path):
    """A `Recording` of a 10 s seed-delay-1s run, fed by hand (no Zenoh), and its sink."""
    keys.set_run_id(None)
    sc = with_overrides(load_scenario("seed-delay-1s"), duration_s=SHORT_S)
    sink = _Sink()
    rec = recorder_mod.Recording(sc, sink, spill_dir=tmp_path)
    yield rec, sink
    rec.close()


def _valid_row(name: str) -> np.ndarray:
    """A row every rule of `name` takes: t_s 1, each code its first, everything else 0."""
    row = [1.0]
    for kind in RULES[name][1:]:
        row.append(kind[0] if isinstance(kind, tuple) else 0.0)
    return np.array([row])


def _row_key(name: str) -> str:
    if name == RADIO_USED:
        return keys.radio_used("quad")
    if name in keys.SHARED_LOG_TOPICS:
        return keys.log(name, "quad-ctrl" if name == "/failsafe" else "quad-sim")
    return keys.log(name)


def _reasons(rec, topic: str) -> dict[str, int]:
    return rec.rejected.table.get(topic, {}).get("reasons", {})


def test_a_nan_mavlink_counter_row_is_bad_value_and_the_next_row_is_taken(recording):
    """The row that killed the recorder (ValueError in the Foxglove conversion): dropped,
    counted; the quad-sim's next row goes to the log (and to its Foxglove events)."""
    rec, sink = recording
    key = keys.log("/mavlink", "quad-sim")
    bad = np.array([[2.0, 1.0, 100.0, 40.0, np.nan, 0.0, 0.0]])
    rec.handle(key, bad.tobytes())
    assert rec.rejected.table["/mavlink/quad-sim"] == {
        "batches": 1, "rows": 1, "bytes": bad.nbytes, "reasons": {"bad_value": 1}}  # fmt: skip
    good = np.array([[3.0, 1.0, 150.0, 60.0, 2.0, 0.0, 0.0]])
    rec.handle(key, good.tobytes())
    rec.flush(force_all=True)
    np.testing.assert_array_equal(sink.rows("/mavlink"), good)
    assert rec.received == {key: 1}


@pytest.mark.parametrize("t_s", [1e308, np.inf, np.nan, -1.0, SHORT_S + T_SLACK_S + 1e-6])
def test_radio_use_rows_at_a_time_no_run_has_are_bad_time(recording, t_s):
    """t = 1e308 on a controller's radio-use key: rint(t · rate) overflowed int64 and the
    /radio join raised IndexError. Now the batch is "bad_time" (t_s finite, ≥ 0, at most the
    duration + T_SLACK_S) and the join goes on with the rows that follow."""
    rec, sink = recording
    for vehicle in ("quad", "ugv"):
        rows = np.array([[t_s, 0.5, 0.5], [1.0, 0.0, 1.0]])
        rec.handle(keys.radio_used(vehicle), rows.tobytes())
        assert _reasons(rec, f"radio_used/{vehicle}") == {"bad_time": 1}
    for vehicle in ("quad", "ugv"):  # the controllers' real rows still pair
        rows = np.array([[1.0, 0.0, 1.0], [1.001, 0.001, 1.0]])
        rec.handle(keys.radio_used(vehicle), rows.tobytes())
    rec.flush(force_all=True)
    np.testing.assert_array_equal(sink.rows("/radio")[:, 0], [1.0, 1.001])


@pytest.mark.parametrize("name", sorted(RULES))
def test_every_checked_column_refuses_what_its_kind_cannot_hold(recording, name):
    """For each topic (and the radio-use rows): a valid row is taken; the same row with
    any one checked column broken (a code not in its table, NaN, ±inf, a fraction or a
    negative count, a finite column not finite) is dropped with its reason and counted."""
    rec, _ = recording
    key = _row_key(name)
    topic = "radio_used/quad" if name == RADIO_USED else key[len(keys.log("")) :]
    t = 1.0
    breaks = 0
    for col, kind in enumerate(RULES[name]):
        if kind == "real":
            continue
        codes = [np.nan, np.inf, 99.0, kind[0] + 0.5] if isinstance(kind, tuple) else []
        bad_values = {"time": [np.nan, np.inf, -0.5, SHORT_S + 2 * T_SLACK_S, 1e308],
                      "finite": [np.nan, np.inf, -np.inf],
                      "count": [np.nan, np.inf, -1.0, 0.5, 2.0**54]}.get(kind, codes)  # fmt: skip
        for v in bad_values:
            row = _valid_row(name)
            row[0, 0] = t
            row[0, col] = v
            rec.handle(key, row.tobytes())
            breaks += 1
            assert sum(_reasons(rec, topic).values()) == breaks, (col, v)
            reason = "bad_time" if col == 0 else "bad_value"
            assert _reasons(rec, topic).get(reason, 0) >= 1
        t += 0.001
    row = _valid_row(name)
    row[0, 0] = t
    rec.handle(key, row.tobytes())  # taken
    assert sum(_reasons(rec, topic).values()) == breaks
    assert sum(rec.received.values()) == 1


def test_a_params_index_past_its_vehicles_table_is_bad_value(recording):
    from tandem.sitl.procs.vehicle_params import PARAMS

    rec, _ = recording
    key = keys.log("/params", "ugv-sim")
    n = len(PARAMS["ugv"])
    rec.handle(key, np.array([[1.0, 100.0, 2.0, n - 1, 0.1, 0.2]]).tobytes())
    rec.handle(key, np.array([[1.1, 110.0, 2.0, n, 0.1, 0.2]]).tobytes())
    assert rec.received == {key: 1} and _reasons(rec, "/params/ugv-sim") == {"bad_value": 1}


def test_a_joined_stream_out_of_order_is_dropped_and_the_join_goes_on(recording):
    """/quad/state and /ugv/state (and the radio-use rows) are joined by step: a batch
    whose steps do not increase, or start at or before the stream's last one, is
    "out_of_order"; /relative has every step both sims sent, in order."""
    rec, sink = recording
    qcols, ucols = len(TOPICS["/quad/state"].columns), len(TOPICS["/ugv/state"].columns)

    def q(ts):
        r = np.zeros((len(ts), qcols))
        r[:, 0], r[:, 1] = ts, 1.0
        return r.tobytes()

    def u(ts):
        r = np.zeros((len(ts), ucols))
        r[:, 0] = ts
        return r.tobytes()

    qk, uk = keys.log("/quad/state"), keys.log("/ugv/state")
    rec.handle(qk, q([0.0, 0.001, 0.002]))
    rec.handle(qk, q([0.002, 0.003]))  # repeats step 2
    rec.handle(qk, q([0.004, 0.004]))  # a step twice
    rec.handle(qk, q([0.0041]))  # rounds to step 4 as well: still fine (first time)
    rec.handle(uk, u([0.0, 0.001]))
    rec.handle(uk, u([0.0005]))  # rounds to step 0 or 1: before the last
    rec.handle(uk, u([0.002, 0.003, 0.004]))
    assert _reasons(rec, "/quad/state") == {"out_of_order": 2}
    assert _reasons(rec, "/ugv/state") == {"out_of_order": 1}
    rec.flush(force_all=True)
    np.testing.assert_array_equal(sink.rows("/relative")[:, 0], [0.0, 0.001, 0.002, 0.0041])
    # what is left cannot pair: the ugv-sim's step 3 (the quad-sim's was dropped)
    assert len(rec.rel.held["a"]) == len(rec.rel.held["b"]) == 0
    assert rec.stream.relative.n == 4


def test_a_joined_stream_that_jumps_ahead_is_out_of_order(recording):
    """A batch more than JUMP_MAX_S of sim time past its stream's last step (or a stream's
    first batch past the delay + JUMP_MAX_S) is not the stream's next: taken, it would
    shut out every real row up to it. A gap within the bound (a batch lost) is taken."""
    rec, _ = recording
    jump = recorder_mod.JUMP_MAX_S
    qcols = len(TOPICS["/quad/state"].columns)

    def q(ts):
        r = np.zeros((len(ts), qcols))
        r[:, 0] = ts
        return r.tobytes()

    qk = keys.log("/quad/state")
    rec.handle(qk, q([1.0 + jump + 0.01]))  # a first row past delay (1 s) + the bound
    rec.handle(qk, q([0.0, 0.001]))
    rec.handle(qk, q([0.001 + jump + 0.001]))  # one step past the bound
    rec.handle(qk, q([0.002, 0.002 + jump + 0.001]))  # the jump inside a batch
    rec.handle(qk, q([0.001 + jump]))  # at the bound: a gap, taken
    rec.handle(qk, q([0.002 + jump]))
    assert _reasons(rec, "/quad/state") == {"out_of_order": 3}
    assert rec.received == {qk: 4}
    used = np.array([[1.0, 0.0, 1.0]])  # the first radio sample used at t = τ
    rec.handle(keys.radio_used("quad"), used.tobytes())
    assert rec.received[keys.radio_used("quad")] == 1


def test_the_join_holds_only_what_can_still_pair():
    j = recorder_mod._Joiner(1000.0, 2, 2, max_held=5)
    a = np.column_stack((np.arange(10) * 0.001, np.zeros(10)))
    assert j.add("a", a[:8]) is None  # nothing of b yet: held
    assert len(j.held["a"]) == 5 and j.lost == 3  # the bound: the oldest went
    pairs = j.add("b", a[[4, 6]])
    np.testing.assert_array_equal(pairs[0][:, 0], [0.004, 0.006])
    assert len(j.held["a"]) == 1 and len(j.held["b"]) == 0  # step 7 waits; 3, 5 never pair


_GOOD_DONE = {"ended_by": "duration", "end_time_s": 10.0, "cpu_s": 1.0, "loop_wall_s": 2.0,
              "rows": {keys.log("/quad/state"): 10001},
              "ports": {"quad-sim/ctrl": {"address": "127.0.0.1:1", "tx": 3, "rx": 1,
                                          "rx_bad": 0, "rx_stale": 0, "rx_foreign": 0},
                        "quad-sim/gcs": {"address": None, "tx": 3, "rx": 0, "rx_bad": 2,
                                         "rx_stale": 0, "rx_foreign": 1, "detail": {}}},
              "counters": {"tx": 3, "rx": 1}}  # fmt: skip


def _bad_done() -> list[bytes]:
    def with_(**kw) -> bytes:
        return json.dumps({**_GOOD_DONE, **kw}).encode()

    ports = _GOOD_DONE["ports"]
    return [
        b"[" * 100_000,  # RecursionError in json.loads
        b"not json", b"\xff\xfe", b"[1, 2]", b'"text"',
        with_(end_time_s=float("nan")),  # NaN: json.dumps writes it, a strict reader refuses
        b'{"rows": {}, "cpu_s": 1e999}',  # infinity spelled as a number
        b'{"rows": {}, "x": [Infinity]}',
        with_(rows={"k": -1}), with_(rows={"k": True}), with_(rows={"k": 1.5}),
        with_(rows={"k": 10**12}), with_(rows=[1]),
        with_(ended_by="exploded"), with_(ended_by={"x": 1}), with_(ended_by="peer_silent:x"),
        with_(ended_detail=5),
        with_(loop_wall_s="fast"), with_(loop_wall_s=-1.0), with_(cpu_s=True),
        with_(max_lag_s="x"),
        with_(ports=[1]), with_(ports={"quad-sim/ctrl": 5}),
        with_(ports={**ports, "quad-sim/ctrl": {**ports["quad-sim/ctrl"], "tx": -3}}),
        with_(ports={**ports, "quad-sim/ctrl": {**ports["quad-sim/ctrl"], "rx_bad": 1.0}}),
        with_(ports={**ports, "quad-sim/ctrl": {**ports["quad-sim/ctrl"], "address": 7}}),
        with_(ports={**ports, "quad-sim/gcs": {**ports["quad-sim/gcs"], "detail": [1]}}),
        with_(counters={"tx": "3"}), with_(counts={"delivered": -1}), with_(counts=[1]),
        b'{"rows": {}, "pad": "' + b"x" * (recorder_mod.DONE_MAX_BYTES) + b'"}',
    ]  # fmt: skip


@pytest.mark.parametrize("payload", _bad_done(), ids=lambda p: p[:40].decode(errors="replace"))
def test_a_done_message_the_recorder_cannot_use_is_bad_done(recording, payload):
    """Each would have crashed the recorder (json.loads, port_drops' int(), the summary's
    loop_real_time_factor) or put NaN/Infinity into summary.json; now "bad_done", counted
    under the process, and the process's real done message is still taken."""
    rec, _ = recording
    key = keys.done("quad-sim")
    rec.handle(key, payload)
    assert _reasons(rec, "quad-sim") == {"bad_done": 1} and "quad-sim" not in rec.done
    rec.handle(key, json.dumps(_GOOD_DONE).encode())
    assert rec.done["quad-sim"]["loop_wall_s"] == 2.0
    assert rec.expected == {keys.log("/quad/state"): 10001}
    summary = rec.summary(rec.finish("sitl-lockstep", 1.0), "run.mcap")
    json.dumps(summary, allow_nan=False)
    assert summary["port_drops"]["quad-sim/gcs"]["dropped"] == 3


@pytest.mark.parametrize("payload", [b"", b"x", b"[" * 5000, b'{"signal": 1e999}',
                                     b'{"signal": 12345}', b'{"signal": "TERM"}',
                                     b'{"signal": true}', b"[15]"])  # fmt: skip
def test_a_stopping_message_that_names_no_signal_is_bad_stopping(recording, payload):
    """It used to end the run ("interrupted"), whatever it held (and 1e999 raised
    OverflowError); now it is dropped and counted, and a real one still ends the run."""
    rec, _ = recording
    rec.handle(keys.stopping("radio"), payload)
    assert _reasons(rec, "radio") == {"bad_stopping": 1} and rec.end.cause is None
    rec.handle(keys.stopping("radio"), b'{"signal": 15}')
    assert rec.end.cause == "interrupted" and rec.end.detail == "radio was stopped by SIGTERM"


# --- the same, against real processes --------------------------------------------------------


def _forged(net) -> tuple[list[tuple[str, bytes]], dict[str, dict]]:
    """Rows and messages a test client with the run's password puts on the run's keys, and
    the table the recorder must make of them: a /mavlink counter row with a NaN (it killed
    the recorder in the Foxglove conversion), radio-use rows at t = 1e308 (they killed it
    in the /radio join), a /ugv/state row of a step long past (the join takes each stream
    in order; the quad-sim ignores a past pose) and a /quad/state row far ahead, codes out
    of their tables, a done message
    with an infinity and a stopping message without a signal (which used to end the run)."""
    mav = np.array([[2.5, 1.0, 7500.0, 2500.0, np.nan, 0.0, 0.0]])
    used = np.array([[1e308, 1.0, 0.5], [1e308, 2.0, 0.5]])  # (two: IndexError in the join)
    past = np.array([[0.5, 1.0, 2.0, 0.1]])
    ahead = np.zeros((1, len(TOPICS["/quad/state"].columns)))
    ahead[0, 0] = 9.5  # 7 s past the stream: taken, it would shut out the quad-sim's rows
    contact = np.array([[3.0, 7.0, 0.1, 0.2, 0.3]])
    command = np.zeros((1, len(TOPICS["/quad/command"].columns)))
    command[0, 0], command[0, -1] = 3.0, 5.0  # phase 5
    done, stop = b'{"rows": {}, "cpu_s": 1e999}', b'{"signal": "TERM"}'
    out = [(net.key("log/mavlink/quad-sim"), mav.tobytes()),
           (net.key("log_internal/radio_used/quad"), used.tobytes()),
           (net.key("log_internal/radio_used/ugv"), used.tobytes()),
           (net.key("log/ugv/state"), past.tobytes()),
           (net.key("log/quad/state"), ahead.tobytes()),
           (net.key("log/contact"), contact.tobytes()),
           (net.key("log/quad/command"), command.tobytes()),
           (net.key("ctl/done/radio"), done), (net.key("ctl/stopping/radio"), stop)]  # fmt: skip

    def entry(nbytes: int, rows: int, **reasons: int) -> dict:
        return {"batches": sum(reasons.values()), "rows": rows, "bytes": nbytes,
                "reasons": reasons}  # fmt: skip

    table = {
        "/mavlink/quad-sim": entry(mav.nbytes, 1, bad_value=1),
        "radio_used/quad": entry(used.nbytes, 2, bad_time=1),
        "radio_used/ugv": entry(used.nbytes, 2, bad_time=1),
        "/ugv/state": entry(past.nbytes, 1, out_of_order=1),
        "/quad/state": entry(ahead.nbytes, 1, out_of_order=1),
        "/contact": entry(contact.nbytes, 1, bad_value=1),
        "/quad/command": entry(command.nbytes, 1, bad_value=1),
        "radio": entry(len(done) + len(stop), 0, bad_done=1, bad_stopping=1),
    }
    return out, table


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_bad_rows_and_messages_on_the_bus_are_counted_and_the_run_completes(quiet, tmp_path):  # noqa: F811
    """A real lockstep run, and a Zenoh client holding the run's password that puts the
    rows of `_forged` on the run's own keys at sim time 2 s: the recorder (which died on
    the first of them) drops and counts each, the run completes (exit 0, completed,
    "duration"), and the log is the undisturbed run's, bit for bit."""
    net = Net.free()
    forged, table = _forged(net)
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        w.wait_sim_time(2.0, run)
        for key, data in forged:
            w.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        assert run.finish() == 0, run.stderr()[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"] is True and summary["ended_by"] == "duration"
    assert summary["rejected"] == table
    log = read_log(tmp_path / "run" / "run.mcap")
    assert log.outcome["rejected"] == table
    assert_complete(log.rows, 10.0)
    assert_same_trajectory(log.rows, quiet.rows)
    assert np.isfinite(log.rows["/mavlink"]).all()
    text = (tmp_path / "run" / "logs" / "recorder.log").read_text()
    assert "Traceback" not in text
    assert "/mavlink/quad-sim: dropped a batch of 56 bytes (bad_value)" in text


class _Capture:
    """Every log row batch, radio-use batch and done message of a run, as its recorder
    receives them (a Zenoh client of the run's router, opened as soon as it is up, before
    the vehicles publish)."""

    def __init__(self, net) -> None:
        from tandem.comms.bus import BusConfig, open_session

        self.msgs: list[tuple[str, bytes]] = []
        self.session = open_session(BusConfig(endpoint=net.endpoint, auth_file=net.auth))
        put = self.msgs.append
        self.subs = [self.session.declare_subscriber(
            net.key(k), lambda s: put((str(s.key_expr), s.payload.to_bytes())))
            for k in ("log/**", "log_internal/**", "ctl/done/*")]  # fmt: skip

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _whole_rows_summary(sc, msgs, prefix: str) -> dict:
    """summary.json as the recorder computed it before it streamed: every batch kept, the
    joins by step (/relative, /radio), /quad/state, /ugv/state, /relative and /mavlink
    sorted (stable), `record_of_rows`, `summarize`, `port_drops`, the done messages'
    fields; and that every announced row was captured."""
    from tandem.comms.bus import decode_rows
    from tandem.sitl.procs.options import RADIO_USED_COLUMNS
    from tandem.sitl.sim.summary import record_of_rows, summarize

    blocks: dict[str, list[np.ndarray]] = {t: [] for t in TOPICS}
    used: dict[str, list[np.ndarray]] = {"quad": [], "ugv": []}
    done: dict[str, dict] = {}
    counts: dict[str, int] = {}
    for key, data in msgs:
        rest = key[len(prefix) :]
        if rest.startswith("ctl/done/"):
            done[rest.rsplit("/", 1)[1]] = json.loads(data)
            continue
        if rest.startswith("log_internal/radio_used/"):
            arr = decode_rows(data, len(RADIO_USED_COLUMNS))
            used[rest.rsplit("/", 1)[1]].append(arr)
        else:
            topic = "/" + rest[len("log/") :]
            topic = next((t for t in keys.SHARED_LOG_TOPICS if topic.startswith(t + "/")),
                         topic)  # fmt: skip
            arr = decode_rows(data, len(TOPICS[topic].columns))
            blocks[topic].append(arr)
        counts[key] = counts.get(key, 0) + len(arr)
    for name, info in done.items():
        for key, n in info.get("rows", {}).items():
            assert counts.get(key, 0) == n, (name, key, counts.get(key), n)
    rows = {t: np.concatenate(b) if b else np.empty((0, len(TOPICS[t].columns)))
            for t, b in blocks.items()}  # fmt: skip

    def join(a, b, scale):
        ka, kb = (np.rint(x[:, 0] * scale).astype(np.int64) for x in (a, b))
        _, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
        return a[ia], b[ib]

    q, u = join(rows["/quad/state"], rows["/ugv/state"], sc.physics_rate_hz)
    ex, ey = q[:, 1] - u[:, 1], q[:, 3] - u[:, 2]
    rows["/relative"] = np.column_stack((q[:, 0], ex, ey, np.hypot(ex, ey),
                                         q[:, 5] - sc.deck.top_m))  # fmt: skip
    ugv_used, quad_used = join(np.concatenate(used["ugv"]), np.concatenate(used["quad"]),
                               sc.control_rate_hz)  # fmt: skip
    rows["/radio"] = np.column_stack((ugv_used, quad_used[:, 1:3]))
    for t in ("/quad/state", "/ugv/state", "/relative", "/mavlink"):
        rows[t] = rows[t][np.argsort(rows[t][:, 0], kind="stable")]
    rec = record_of_rows(sc, "sitl-lockstep", rows, 1.0)
    out = summarize(rec, "run.mcap", port_drops=recorder_mod.port_drops(done, rows["/mavlink"]),
                    rejected={})  # fmt: skip
    loop = done["quad-sim"].get("loop_wall_s")
    out["loop_wall_s"] = loop
    out["loop_real_time_factor"] = rec.end_time_s / loop if loop else None
    out["max_lag_s"] = {n: done.get(n, {}).get("max_lag_s") for n in ("quad-sim", "ugv-sim")}
    out["radio_counts"] = done["radio"].get("counts")
    return out


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_a_lockstep_runs_summary_is_the_whole_rows_summary(tmp_path):
    """A real 190 s lockstep run at τ = 6.2 s (no touchdown: the error statistics over
    every physics step, the tail fitted over 3 windows of 31 s): its summary.json, made
    from what the recorder keeps now, is the summary the recorder computed from every
    row before (`_whole_rows_summary` of the same bytes, captured from the run's own
    Zenoh keys), field by field (all but the wall and CPU times, which no two runs share)."""
    net = Net.free()
    sc = with_overrides(load_scenario("seed-delay-1s"), delay_s=6.2, duration_s=190.0)
    with started(tmp_path / "run", *net.args(), "--delay", "6.2", duration_s=190.0) as run:
        cap = _Capture(net)
        try:
            assert run.finish(timeout_s=360.0) == 0, run.stderr()[-3000:]
        finally:
            cap.close()
    got = json.loads((tmp_path / "run" / "summary.json").read_text())
    want = _whole_rows_summary(sc, cap.msgs, net.key(""))
    assert want["error_envelope_rate_per_s"] is not None  # the tail was fitted
    assert got["rejected"] == {} and got["completed"] is True
    for k in ("wall_s", "real_time_factor"):
        del got[k], want[k]
    del got["process_cpu_s"]
    assert got == want
