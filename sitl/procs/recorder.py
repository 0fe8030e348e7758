"""The recorder process: every row every process logs, into one MCAP file per run.

It subscribes to `tandem/log/**` (log topics, `tandem.analysis.logformat.schema`) and to the
controllers' records of the radio samples they used, writes blocks as they
come (at most `FLUSH_S` of wall time or `FLUSH_ROWS` rows held per topic, in
small chunks, so a SIGKILL loses little: the file stays readable up to its last
complete chunk; a batch received twice, byte for byte, is dropped: every row carries its
t_s, so that is always a repeat), and derives two topics by joining streams from different
processes: /relative (quadrotor and UGV true states of the same step) and
/radio (both directions' used samples of the same control step). It ends when
the four vehicle processes and the radio have said they are done and every row
they announced (each done message carries its row counts) has arrived, then writes
summary.json with the same keys as the in-process engine.

How the run ended (`tandem.sitl.sim.summary`: `completed`, `ended_by`, `ended_detail`;
the same in the log's `outcome` metadata record, written just before the footer): the
first cause it hears wins (`_Ending`): `tandem run`'s word on its outcome pipe (a process
it saw die, or the signal that stopped it), a sim's done message that ends with a silent
peer, a producer's Zenoh liveliness token gone before its done message (a death nobody
announced: docker compose, or before the launcher's word), its own SIGINT/SIGTERM/SIGHUP
("interrupted"). Cut short, it stops waiting for the radio and ends once each vehicle
process has either sent its done message or left the Zenoh network (at most
CUT_GRACE_S), takes the rows still in flight (DRAIN_S), and writes everything it
received: the log is complete up to the cut (every physics step it got, /relative joined
up to the last step both sims sent), then summary.json with completed false. (A process
that is still running when the recorder ends, without `tandem run` to stop it, goes on
alone: docker compose, hung processes.) Without any
cause the run ran its course ("duration"), unless a vehicle stream never got a row
(`NO_DATA_TOPICS`, e.g. an access-control list that kept the vehicles' log puts from
the recorder): then ended_by "no_data", completed false, and the detail names the
topics that never arrived (`tandem run` exits 1 with it). The summary's `port_drops`
table (`port_drops`) says what each MAVLink port of the run accepted and dropped.

What it keeps: the rows held for the next block (per topic, at most FLUSH_S or
FLUSH_ROWS), the rows of one side of a join waiting for the other side's (only those of
the stream that leads), the last `RECENT_BATCHES` batches of each key (repeats), and what
the summary reads of the rows (`tandem.sitl.sim.streaming.SummaryStream`: /relative's t_s
and exy_m in an unnamed temporary file beside the log, the first touchdown and
below-deck /contact rows, the /landing counts, each MAVLink port's last /mavlink row,
each topic's row count); every row goes to the log as it comes. So its memory does not
grow with the run's length, and summary.json is the same, number for number, as
`summarize` of every row. `Recording` is all of it but Zenoh: (key, payload) in.

What it drops is counted, per topic (`Rejected`: the summary's and the outcome record's
`rejected` table), a batch at a time (one bad row of a batch and the batch goes): a
payload on a log key that is not whole float64 rows of the topic's columns
("not_whole_rows"), rows whose t_s is not finite, ≥ 0 and at most the run's duration +
`rowcheck.T_SLACK_S` ("bad_time": the log cannot hold them, and the joins key on t_s),
rows with a column out of its kind (`tandem.sitl.procs.rowcheck.RULES`: a code not in its
table, a counter that is not a whole number ≥ 0, a stamp that is not finite:
"bad_value"), rows of a joined stream (/quad/state, /ugv/state, each controller's
radio-use rows) whose step is not after the stream's last one, or more than `JUMP_MAX_S`
of sim time after it (its first: after the run's delay + JUMP_MAX_S) ("out_of_order": the
joins and the summary take each stream in order, and a row far ahead of its stream would
shut out every row of the stream up to it), a batch received again ("repeat"), rows put
on the key of a topic the recorder derives itself, /relative or /radio ("derived_topic":
no process publishes them), rows on a writer's key of a topic several processes write
(`keys.SHARED_LOG_TOPICS`, e.g. tandem/log/mavlink/quad-sim) with another process's or
vehicle's code ("wrong_writer", `options.writer_codes`), a log key that is no topic's,
nor a known writer's, or a done or stopping message of no process of the run (all
counted as topic "(unknown key)", "unknown_key"), a done message that is not one the
recorder can use (`_done_info`: a JSON object of at most DONE_MAX_BYTES, without NaN or
infinities, with row counts, known endings and counters of the right types: "bad_done")
or a process's second one ("repeat"), a stopping message that is not {"signal": a
signal's number} ("bad_stopping"). One warning line per topic at its first rejection,
then at every `REJECT_WARN_EVERY`th.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import signal
import time
from pathlib import Path

import numpy as np
import zenoh

from tandem.analysis.logformat.foxglove import LEVEL_INFO, LEVEL_WARNING
from tandem.analysis.logformat.schema import (
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_OUTCOME,
    METADATA_SCENARIO,
    TOPICS,
)
from tandem.analysis.logformat.writer import LogWriter
from tandem.comms import keys
from tandem.comms.bus import decode_rows
from tandem.comms.errors import CommsError
from tandem.comms.files import write_atomic
from tandem.sitl.procs.common import (
    EXIT_CUT_SHORT,
    Stop,
    open_bus,
    say_ready,
    watch_launcher_word,
)
from tandem.sitl.procs.options import (
    PROCESS_CODE,
    RADIO_USED_COLUMNS,
    SitlOptions,
    writer_codes,
)
from tandem.sitl.procs.priority import release_realtime
from tandem.sitl.procs.rowcheck import RADIO_USED, T_SLACK_S, check_rows, in_order
from tandem.sitl.sim.streaming import SummaryStream
from tandem.sitl.sim.summary import ENDED_BY, NATURAL_ENDS, outcome

__all__ = [
    "NO_DATA_TOPICS",
    "PORTS",
    "PRODUCERS",
    "VEHICLES",
    "Recording",
    "Rejected",
    "port_drops",
    "recorder_main",
]

log = logging.getLogger(__name__)

VEHICLES = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")
PRODUCERS = (*VEHICLES, "radio")
FLUSH_S = 0.5
FLUSH_ROWS = 5000
COMPLETE_TIMEOUT_S = 10.0  # wall seconds to wait for rows announced but not yet in
DIED_GRACE_S = 0.3  # a token gone without a done message: wait this long for a better word
# ... under `tandem run`, whose word (a death it saw, with the signal) is on its way:
# longer, for a launcher slowed by a loaded machine
LAUNCHER_GRACE_S = 2.0
CUT_GRACE_S = 8.0  # cut short: wait at most this long for the vehicles' end (> launcher's 5 s)
DRAIN_S = 0.2  # cut short: then take rows in flight until none came for this long
DRAIN_MAX_S = 1.0  # ... or for at most this long (a process still running keeps sending)
STOPPED_DRAIN_MAX_S = 0.4  # stopped by a signal: the same, for at most this long
_TICK_S = 0.05  # the loop's longest wait for a message
RECENT_BATCHES = 8  # a batch equal to one of the last this many of its key is a repeat
_ALIVE, _WORD = "\0alive", "\0word"  # inbox keys of a liveliness change, a launcher word
REJECT_WARN_EVERY = 1000  # a topic's rejected batches: warn at the first, then every this many
# a joined stream's rows come a step after another (a batch lost on the way leaves a gap):
# a batch whose step jumps more than this much sim time past the stream's last is not its
JUMP_MAX_S = 5.0
# a stream each vehicle process publishes every step: none of it, nothing to judge
NO_DATA_TOPICS = {"/quad/state": "quad-sim", "/ugv/state": "ugv-sim",
                  "/quad/command": "quad-ctrl", "/ugv/command": "ugv-ctrl"}  # fmt: skip


class Rejected:
    """What the recorder dropped, per topic: {topic: {"batches", "rows", "bytes",
    "reasons": {reason: batches}}} (`table`); rows counts the rows of rejected batches
    that were whole rows (a payload of partial rows has none). `add` returns the topic's
    batch count when a warning is due (its first, then every `every`th), else None."""

    def __init__(self, every: int = REJECT_WARN_EVERY) -> None:
        self.every = every
        self.table: dict[str, dict] = {}

    def add(self, topic: str, reason: str, nbytes: int, rows: int = 0) -> int | None:
        r = self.table.setdefault(topic, {"batches": 0, "rows": 0, "bytes": 0, "reasons": {}})
        r["batches"] += 1
        r["rows"] += rows
        r["bytes"] += nbytes
        r["reasons"][reason] = r["reasons"].get(reason, 0) + 1
        n = r["batches"]
        return n if n == 1 or n % self.every == 0 else None


def _valid_rows(data: bytes, ncols: int) -> tuple[np.ndarray | None, str, int]:
    """(rows, "", 0) of a log payload (`tandem.comms.bus.decode_rows`), or (None, reason,
    rows in it): "not_whole_rows", or "bad_time" (a t_s not finite and non-negative)."""
    arr = decode_rows(data, ncols)
    if arr is None:
        return None, "not_whole_rows", 0
    t = arr[:, 0]
    if not np.all(np.isfinite(t) & (t >= 0.0)):
        return None, "bad_time", len(arr)
    return arr, "", 0


class _Joiner:
    """Rows of two streams matched by their step (rint(t_s · scale)), block by block.

    Each stream's steps increase strictly (the recorder takes a stream's rows only in
    order: "out_of_order"), so a row pairs with the other stream's row of its step or,
    once the other stream has passed that step, never. `add` keeps the rows of one side
    and returns the pairs that now have both sides, (rows of a, rows of b) in step order
    (later calls: later steps), and forgets the rows that can no longer pair; so only the
    leading stream holds rows, those ahead of the other, at most `max_held` (its oldest
    go beyond: `lost`, a stream that stopped while the other went on).
    """

    def __init__(self, scale: float, ncols_a: int, ncols_b: int, max_held: int) -> None:
        self.scale = scale
        self.max_held = max_held
        self.held = {"a": np.empty((0, ncols_a)), "b": np.empty((0, ncols_b))}
        self.last: dict[str, int | None] = {"a": None, "b": None}  # each stream's last step
        self.lost = 0

    def steps(self, rows: np.ndarray) -> np.ndarray:
        return np.rint(rows[:, 0] * self.scale).astype(np.int64)

    def add(self, side: str, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        self.held[side] = np.concatenate((self.held[side], rows))
        self.last[side] = int(self.steps(rows[-1:])[0])
        a, b = self.held["a"], self.held["b"]
        ka, kb = self.steps(a), self.steps(b)
        pairs = None
        if len(a) and len(b):
            _, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
            if len(ia):
                pairs = a[ia], b[ib]
        # what the other stream has passed is paired (above) or never will be
        la, lb = self.last["a"], self.last["b"]
        if lb is not None:
            a = a[ka > lb]
        if la is not None:
            b = b[kb > la]
        for s, h in (("a", a), ("b", b)):
            excess = len(h) - self.max_held
            if excess > 0:
                self.lost += excess
            self.held[s] = h[excess:] if excess > 0 else h
        return pairs


class Recording:
    """What the recorder makes of what it hears: `handle(key, payload)` for every message
    of its Zenoh inbox (log rows, radio-use rows, done and stopping messages; liveliness
    changes and the launcher's word as (`_ALIVE`, (name, present)) and (`_WORD`, dict)),
    in the order received. Rows that pass its checks go to the log writer (and the live
    view) in blocks (`flush`) and, for the summary, to a `SummaryStream` (what the summary
    reads, not the rows); what fails is counted in `rejected` (see the module docstring).
    `finish` ends the log (its outcome record) and gives the run's record, `summary` its
    summary. No Zenoh here: tests and fuzzers drive it with (key, bytes) alone.

    sc: the resolved scenario; writer: a `LogWriter` (anything with its `add_rows`,
    `add_event`, `flush`, `metadata` and `last_time_s`); live: a `LiveView` or None;
    spill_dir: where the summary's /relative series is kept (an unnamed file).
    """

    def __init__(self, sc, writer, live=None, spill_dir=None) -> None:
        self.sc = sc
        self.writer = writer
        self.live = live
        self.received: dict[str, int] = {}  # rows per Zenoh key
        self.expected: dict[str, int] = {}  # rows per key the producers said they sent
        self.done: dict[str, dict] = {}
        self.rejected = Rejected()  # batches dropped (repeats, garbage), per topic
        self.end = _Ending()
        self.stream = SummaryStream(spill_dir)
        self.t_max = sc.duration_s + T_SLACK_S  # the latest t_s a row of the run may have
        # rows a key may announce in a done message: a row per physics step of each topic
        # is the most any process sends; ten times that, and slack
        self.max_rows = 10 * (sc.n_steps + 1) + 10_000
        self.derived = {keys.log("/relative"), keys.log("/radio")}  # joined here
        topic_of = {keys.log(n): n for n in TOPICS if n not in keys.SHARED_LOG_TOPICS}
        del topic_of[keys.log("/relative")], topic_of[keys.log("/radio")]
        self.writer_of: dict[str, tuple[int, np.ndarray]] = {}  # a shared topic's key: codes
        for topic, writers in writer_codes().items():
            for process, (col, codes) in writers.items():
                topic_of[keys.log(topic, process)] = topic
                self.writer_of[keys.log(topic, process)] = (col, np.array(codes, dtype=float))
        self.used_ugv, self.used_quad = keys.radio_used("ugv"), keys.radio_used("quad")
        self.rule_of = dict(topic_of)  # key → its `RULES` name (a topic, or RADIO_USED)
        self.rule_of[self.used_ugv] = self.rule_of[self.used_quad] = RADIO_USED
        self.topic_of = topic_of
        self.ncols = {k: len(TOPICS[t].columns) for k, t in topic_of.items()}
        for vehicle in ("quad", "ugv"):
            self.ncols[keys.radio_used(vehicle)] = len(RADIO_USED_COLUMNS)
        quad_cols, ugv_cols = len(TOPICS["/quad/state"].columns), len(TOPICS["/ugv/state"].columns)
        # the sims' lead on each other in lockstep (as the quad-sim bounds the UGV truth)
        ahead = 2 * sc.delay_steps * sc.physics_per_control + 100_000
        self.rel = _Joiner(sc.physics_rate_hz, quad_cols, ugv_cols, ahead)
        self.rad = _Joiner(sc.control_rate_hz, len(RADIO_USED_COLUMNS),
                           len(RADIO_USED_COLUMNS), 2 * sc.delay_steps + 10_000)  # fmt: skip
        self.join_of = {  # a joined stream's key → (its joiner, its side)
            keys.log("/quad/state"): (self.rel, "a"), keys.log("/ugv/state"): (self.rel, "b"),
            self.used_ugv: (self.rad, "a"), self.used_quad: (self.rad, "b"),
        }  # fmt: skip
        self.pending: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}
        self.held = dict.fromkeys(TOPICS, 0)
        self.recent: dict[str, collections.deque] = {}  # the last batches of each key
        self._log_prefix = keys.log("")
        self._internal_prefix = keys.LOG_INTERNAL_ALL[: -len("**")]
        self._deck_top = sc.deck.top_m

    # ------------------------------------------------------------ state

    def complete(self) -> bool:
        """Whether every row the producers announced has arrived."""
        return all(self.received.get(k, 0) >= n for k, n in self.expected.items())

    def flush_due(self) -> bool:
        """Whether a topic holds FLUSH_ROWS rows not yet written."""
        return any(h >= FLUSH_ROWS for h in self.held.values())

    def warn(self, text: str) -> None:
        """A warning of the recorder: its log, and /foxglove/log at the latest sim time."""
        log.warning("recorder: %s", text)
        t_s = max(self.writer.last_time_s.values(), default=0.0)
        self.writer.add_event(t_s, LEVEL_WARNING, "recorder", text)
        if self.live is not None:
            self.live.event(t_s, LEVEL_WARNING, "recorder", text)

    def reject(self, key: str, reason: str, nbytes: int, nrows: int = 0) -> None:
        if reason == "unknown_key":  # one entry for all of them (any number of keys)
            topic = "(unknown key)"
        elif key.startswith(self._internal_prefix):  # (first: tandem/log is its prefix too)
            topic = key[len(self._internal_prefix) :]  # "radio_used/quad"
        elif key.startswith(self._log_prefix + "/"):
            topic = key[len(self._log_prefix) :]  # "/quad/state"
        else:
            topic = key.rsplit("/", 1)[-1]  # a done or stopping message: the process's name
        n = self.rejected.add(topic, reason, nbytes, nrows)
        if n is not None:
            self.warn(f"{topic}: dropped a batch of {nbytes} bytes ({reason}); "
                      f"{n} batch{'es' if n > 1 else ''} of this topic dropped so far")  # fmt: skip

    # ------------------------------------------------------------ rows in

    def put(self, topic: str, arr: np.ndarray) -> None:
        self.pending[topic].append(arr)
        self.held[topic] += len(arr)
        self.stream.add(topic, arr)
        if self.live is not None:  # as it comes (the log takes blocks every FLUSH_S)
            self.live.add_rows(topic, arr)

    def _relative(self, pairs) -> None:
        if pairs is None:
            return
        q, u = pairs  # /quad/state and /ugv/state rows of the same physics steps
        ex, ey = q[:, 1] - u[:, 1], q[:, 3] - u[:, 2]
        self.put("/relative", np.column_stack((q[:, 0], ex, ey, np.hypot(ex, ey),
                                               q[:, 5] - self._deck_top)))  # fmt: skip

    def _radio(self, pairs) -> None:
        if pairs is None:
            return
        ugv_used, quad_used = pairs  # ugv-ctrl used quadrotor samples (q2u), and vice versa
        self.put("/radio", np.column_stack((ugv_used, quad_used[:, 1:3])))

    def flush(self, force_all: bool = False, due: bool = False) -> None:
        """Write the rows held: every topic's (force_all), those of the topics holding
        FLUSH_ROWS, or (due: FLUSH_S passed) every topic holding any."""
        for topic, blocks in self.pending.items():
            if blocks and (force_all or due or self.held[topic] >= FLUSH_ROWS):
                self.writer.add_rows(topic, np.concatenate(blocks))
                blocks.clear()
                self.held[topic] = 0
        self.writer.flush()

    def _check(self, key: str, data: bytes) -> tuple[np.ndarray | None, str, int]:
        """(rows, "", 0) of a batch on a row key that passes every check, else (None,
        reason, rows it holds)."""
        arr, reason, nrows = _valid_rows(data, self.ncols[key])
        if arr is None:
            return arr, reason, nrows
        reason = check_rows(self.rule_of[key], arr, self.t_max)
        if not reason and key in self.writer_of:  # another process's rows on its key
            col, codes = self.writer_of[key]
            if not np.isin(arr[:, col], codes).all():
                reason = "wrong_writer"
        if not reason and key in self.join_of:  # the join needs each stream in order
            joiner, side = self.join_of[key]
            k, last = joiner.steps(arr), joiner.last[side]
            jump = round(JUMP_MAX_S * joiner.scale)
            # (a stream's first row: its first step, or for radio-use rows the first due)
            first_max = round((self.sc.delay_s + JUMP_MAX_S) * joiner.scale)
            if not in_order(k, last, jump, first_max):
                reason = "out_of_order"
        return (None, reason, len(arr)) if reason else (arr, "", 0)

    def handle(self, key: str, data) -> None:
        """Take one message of the inbox (never raises for any bytes on any key)."""
        if key == _ALIVE:
            self.end.token(data[0], data[1], data[0] in self.done)
        elif key == _WORD:
            self.end.word(data.get("ended_by"), data.get("detail"))
        elif key.startswith(keys.STOPPING + "/"):
            self._stopping(key, data)
        elif key.startswith(keys.DONE + "/"):
            self._done(key, data)
        elif key in self.derived:
            self.reject(key, "derived_topic", len(data or b""))
        elif key in self.ncols:
            self._rows(key, data or b"")
        else:  # under tandem/log/**: no topic, or a shared topic without a known writer
            self.reject(key, "unknown_key", len(data or b""))

    def _rows(self, key: str, data: bytes) -> None:
        seen = self.recent.setdefault(key, collections.deque(maxlen=RECENT_BATCHES))
        if data in seen:  # a batch published twice (rows carry t: never legitimate)
            self.reject(key, "repeat", len(data), len(data) // (8 * self.ncols[key]))
            return
        arr, reason, nrows = self._check(key, data)
        if arr is None:  # (not kept in `seen`: garbage must not push real batches out)
            self.reject(key, reason, len(data), nrows)
            return
        seen.append(data)
        self.received[key] = self.received.get(key, 0) + len(arr)
        if key in (self.used_ugv, self.used_quad):
            self._radio(self.rad.add("a" if key == self.used_ugv else "b", arr))
            return
        topic = self.topic_of[key]
        self.put(topic, arr)
        if key in self.join_of:
            joiner, side = self.join_of[key]
            self._relative(joiner.add(side, arr))

    def _stopping(self, key: str, data: bytes) -> None:
        name = key.rsplit("/", 1)[-1]
        if name not in PRODUCERS:
            self.reject(key, "unknown_key", len(data or b""))
            return
        signum = _stopping_signal(data)
        if signum is None:
            self.reject(key, "bad_stopping", len(data or b""))
            return
        self.end.word("interrupted", f"{name} was stopped by {signal.Signals(signum).name}")

    def _done(self, key: str, data: bytes) -> None:
        name = key.rsplit("/", 1)[-1]
        if name not in PRODUCERS:  # (no process of the run: would count as one)
            self.reject(key, "unknown_key", len(data or b""))
            return
        if name in self.done:  # (its rows would be expected twice: never complete)
            self.reject(key, "repeat", len(data or b""))
            return
        info = _done_info(data, self.max_rows)
        if info is None:
            self.reject(key, "bad_done", len(data or b""))
            return
        self.done[name] = info
        self.end.done(name, info)
        for k, n in info.get("rows", {}).items():  # (rows announced on a key of no topic,
            if k in self.ncols:  # e.g. a version 2 process's tandem/log/mavlink, never come)
                self.expected[k] = self.expected.get(k, 0) + n

    # ------------------------------------------------------------ the end

    def finish(self, engine: str, wall_s: float):
        """Write what is held, end the log with its outcome record; the run's `RunRecord`
        (its ended_by as the recorder heard it: None when it ran its course)."""
        self.flush(force_all=True)
        rec = self.stream.record(self.sc, engine, wall_s)
        rec.ended_by = self.end.ended_by()
        counts = self.stream.counts
        missing = [t for t in NO_DATA_TOPICS if not counts[t]]
        if rec.ended_by is None and missing:  # nothing to judge: not a run that ran its course
            rec.ended_by = "no_data"
            self.end.detail = _no_data_detail(missing, counts)
        if self.rejected.table:
            self.warn("dropped, per topic: " + ", ".join(
                f"{t} {r['batches']} batches ({r['bytes']} bytes)"
                for t, r in self.rejected.table.items()))  # fmt: skip
        if rec.ended_by == "no_data":
            self.warn(f"run ended with no data: {self.end.detail}")
        elif rec.ended_by is not None:
            self.warn(f"run cut short at t = {rec.end_time_s:.3f} s: {rec.ended_by}"
                      + (f" ({self.end.detail})" if self.end.detail else ""))  # fmt: skip
        else:
            text = f"run ended: {rec.ended_by or 'duration'} at t = {rec.end_time_s:.3f} s"
            self.writer.add_event(rec.end_time_s, LEVEL_INFO, "recorder", text)
            if self.live is not None:
                self.live.event(rec.end_time_s, LEVEL_INFO, "recorder", text)
        self.writer.metadata(METADATA_OUTCOME, {**outcome(rec, self.end.detail),
                                                "rejected": self.rejected.table})  # fmt: skip
        return rec

    def summary(self, rec, log_name: str) -> dict:
        """summary.json of the run (`finish`'s record; the recorder adds its CPU time)."""
        done = self.done
        ports = port_drops(done, self.stream.mavlink())
        summary = self.stream.summary(rec, log_name, detail=self.end.detail, port_drops=ports,
                                      rejected=self.rejected.table)  # fmt: skip
        loop = done.get("quad-sim", {}).get("loop_wall_s")
        summary["loop_wall_s"] = loop  # the sims' stepping alone, without start-up
        # (summarize's real_time_factor: sim time / the recorder's wall time, as in process)
        summary["loop_real_time_factor"] = rec.end_time_s / loop if loop else None
        summary["max_lag_s"] = {n: done.get(n, {}).get("max_lag_s")
                                for n in ("quad-sim", "ugv-sim")}  # fmt: skip
        summary["radio_counts"] = done.get("radio", {}).get("counts")
        # CPU time of each process (the radio's at its end)
        summary["process_cpu_s"] = {name: info.get("cpu_s") for name, info in done.items()}
        return summary

    def close(self) -> None:
        self.stream.close()


def recorder_main(
    opts: SitlOptions, out_dir: Path, force: bool = False, foxglove: str | None = None
) -> int:
    """Record the run into out_dir/run.mcap and out_dir/summary.json (see the module
    docstring for how it ends and what it records of how the run ended).

    foxglove: HOST:PORT where the run is served live as it is received
    (`tandem.sitl.live_view`: bound before the recorder says it is ready, so a taken
    port fails the run before it starts; CommsError, one line)."""
    sc = opts.resolve()
    stop = Stop()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "run.mcap"
    if path.exists() and not force:
        raise CommsError(f"{path} already exists (use --force to overwrite it)")
    engine = "sitl-realtime" if opts.realtime else "sitl-lockstep"
    wall0 = time.perf_counter()
    live = _live_view(foxglove, sc) if foxglove else None
    try:
        writer = LogWriter(path, foxglove=True)  # the flat topics and Foxglove's well-known
        writer.metadata(METADATA_SCENARIO, sc.to_dict())
        writer.metadata(METADATA_DESIGN, sc.design.to_dict())
        writer.metadata(METADATA_ENGINE, {"engine": engine})
    except BaseException:
        if live is not None:  # the view does not outlive a log that could not start
            live.close()
        raise
    rec_state = Recording(sc, writer, live, spill_dir=out_dir)
    handle, done, end = rec_state.handle, rec_state.done, rec_state.end
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    session = None
    try:  # (a failure here still closes the log, the view and the session)
        session = open_bus(opts.endpoint)
        subs = [
            session.declare_subscriber(
                keys.LOG_ALL, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                keys.LOG_INTERNAL_ALL,
                lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())),
            ),
            session.declare_subscriber(
                keys.done("*"), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                keys.stopping("*"), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
            ),
            session.liveliness().declare_subscriber(
                keys.alive("*"), _on_token(inbox), history=True
            ),
        ]
        if watch_launcher_word(lambda word: inbox.put((_WORD, word))):
            rec_state.end.grace_s = LAUNCHER_GRACE_S
        ready_q = session.declare_queryable(
            keys.RECORDER_READY, lambda q: q.reply(keys.RECORDER_READY, "yes")
        )
        complete_q = session.declare_queryable(
            keys.RECORDER_COMPLETE,
            lambda q: q.reply(keys.RECORDER_COMPLETE, "yes" if rec_state.complete() else "no"),
        )
    except BaseException:
        try:
            writer.close()
        finally:
            rec_state.close()
            if live is not None:
                live.close()
            if session is not None:
                session.close()
        raise

    def drain(max_s: float = DRAIN_MAX_S) -> None:
        """Take the rows queued and in flight until none came for DRAIN_S (at most max_s:
        a live process keeps sending)."""
        quiet_until = time.monotonic() + DRAIN_S
        drain_end = time.monotonic() + max_s
        while time.monotonic() < min(quiet_until, drain_end):
            try:
                handle(*inbox.get(timeout=DRAIN_S))
                quiet_until = time.monotonic() + DRAIN_S
            except queue.Empty:
                break

    last_flush = time.monotonic()
    try:
        try:
            say_ready("recorder")
            all_done_at = None
            aborted = False
            while not stop.requested:
                end.settle(done)
                if end.cause is not None and not aborted:  # every process ends with the run
                    aborted = _say_abort(session, end)
                if end.cause is not None:  # cut short: the vehicles' rows up to their end
                    if end.accounted(VEHICLES, done) and rec_state.complete():
                        break
                    if end.waited_s() > CUT_GRACE_S:
                        rec_state.warn(
                            f"run cut short ({end.cause}); not heard the end of "
                            + ", ".join(n for n in VEHICLES if not end.accounted((n,), done))
                            + f" within {CUT_GRACE_S:g} s")  # fmt: skip
                        break
                elif len(done) == len(PRODUCERS):
                    if rec_state.complete():
                        break
                    all_done_at = all_done_at or time.monotonic()
                    if time.monotonic() - all_done_at > COMPLETE_TIMEOUT_S:
                        rec_state.warn("rows missing after every producer was done: " + str({
                            k: n - rec_state.received.get(k, 0)
                            for k, n in rec_state.expected.items()
                            if rec_state.received.get(k, 0) < n}))  # fmt: skip
                        break
                try:
                    key, data = inbox.get(timeout=_TICK_S)
                except queue.Empty:
                    key = None
                if key is not None:
                    handle(key, data)
                now = time.monotonic()
                due = now - last_flush >= FLUSH_S
                if due or rec_state.flush_due():
                    rec_state.flush(due=due)
                    last_flush = now
            if end.cause is not None:  # rows still in flight from the processes' last flush
                drain()
        except KeyboardInterrupt:
            end.interrupted()
            _say_abort(session, end)
            # stopped by a signal (or the launcher's end) with the producers, which flush
            # their last rows as they stop: keep what already arrived and what is in
            # flight (later signals are ignored: `Stop`); briefly: an orphaned process is
            # ended ORPHAN_DEADLINE_S (1.5 s) after the launcher's death
            drain(STOPPED_DRAIN_MAX_S)
        release_realtime()  # the run is over: what follows computes, it does not pace
        rec = rec_state.finish(engine, time.perf_counter() - wall0)
    finally:
        try:
            try:
                writer.close()
            finally:
                if live is not None:
                    live.close()
        finally:  # the session closes whatever happened above (its threads end with it)
            try:
                session.put(keys.done("recorder"), json.dumps({"log": path.name}))
                ready_q.undeclare()
                complete_q.undeclare()
                for s in subs:
                    s.undeclare()
            finally:
                session.close()
    try:
        summary = rec_state.summary(rec, path.name)
    finally:
        rec_state.close()  # (on an error before: closed with the process; it has no name)
    summary["process_cpu_s"]["recorder"] = time.process_time()
    write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return 0 if summary["completed"] else EXIT_CUT_SHORT


DONE_MAX_BYTES = 1 << 20  # a done message longer than this is not one
STOPPING_MAX_BYTES = 1024
_COUNT_MAX = 2**63  # a counter of a done message (port, radio): a whole number below this
_ENDINGS = {e for e in ENDED_BY if not e.endswith(":NAME")} | {
    e.replace("NAME", n) for e in ENDED_BY if e.endswith(":NAME") for n in PRODUCERS
}


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def _is_count(v) -> bool:
    return type(v) is int and 0 <= v < _COUNT_MAX


def _finite_tree(obj) -> bool:
    """Whether no number in a parsed JSON value is a float that is not finite (1e999)."""
    stack = [obj]
    while stack:
        v = stack.pop()
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, float) and not math.isfinite(v):
            return False
    return True


def _counts_ok(table) -> bool:
    """A port's or the link's counters: a JSON object whose `_COUNTS` present are counts."""
    return isinstance(table, dict) and all(_is_count(table[k]) for k in _COUNTS if k in table)


def _done_info(data: bytes | None, max_rows: int) -> dict | None:  # noqa: PLR0911
    """A done message's JSON object, or None unless it is one the recorder can use: at
    most DONE_MAX_BYTES, JSON without NaN or infinities, an object whose `rows` (if
    there) maps keys to row counts 0 .. max_rows, whose `ended_by` (if not null) is one
    of `ENDED_BY` (NAME a process of the run) and `ended_detail` a string; `end_time_s`,
    `loop_wall_s`, `cpu_s` finite numbers ≥ 0 and `max_lag_s` a finite number (or null);
    `ports` an object of objects, `counters` and each port's the link's counts (whole,
    ≥ 0; the port's `address` a string and `detail` an object, or null); the radio's
    `counts` an object of counts. (An empty payload is an object with nothing.)"""
    if data is not None and len(data) > DONE_MAX_BYTES:
        return None
    try:
        info = json.loads(data or b"{}", parse_constant=_no_constant)
    except (ValueError, RecursionError):  # JSONDecodeError, UnicodeDecodeError, NaN
        return None
    if not isinstance(info, dict) or not _finite_tree(info):
        return None
    rows = info.get("rows", {})
    if not isinstance(rows, dict) or not all(
        type(n) is int and 0 <= n <= max_rows for n in rows.values()
    ):
        return None
    ended = info.get("ended_by")
    if ended is not None and not (isinstance(ended, str) and ended in _ENDINGS):
        return None
    if not isinstance(info.get("ended_detail", ""), str | None):
        return None
    for k, low in (("end_time_s", 0.0), ("loop_wall_s", 0.0), ("cpu_s", 0.0),
                   ("max_lag_s", -math.inf)):  # fmt: skip
        v = info.get(k)
        if v is not None and not (type(v) in (int, float) and low <= v):
            return None
    ports = info.get("ports")
    if ports is not None:
        if not isinstance(ports, dict):
            return None
        for port in ports.values():
            if not _counts_ok(port) or not isinstance(port.get("address"), str | None):
                return None
            if not isinstance(port.get("detail"), dict | None):
                return None
    if info.get("counters") is not None and not _counts_ok(info["counters"]):
        return None
    counts = info.get("counts")
    if counts is not None and not (isinstance(counts, dict)
                                   and all(map(_is_count, counts.values()))):  # fmt: skip
        return None
    return info


def _stopping_signal(data: bytes | None) -> int | None:
    """The signal number of a stopping message ({"signal": 15}), or None unless it is one."""
    if not data or len(data) > STOPPING_MAX_BYTES:
        return None
    try:
        msg = json.loads(data, parse_constant=_no_constant)
    except (ValueError, RecursionError):
        return None
    signum = msg.get("signal") if isinstance(msg, dict) else None
    if type(signum) is not int:
        return None
    try:
        signal.Signals(signum)
    except ValueError:
        return None
    return signum


def _say_abort(session: zenoh.Session, end: _Ending) -> bool:
    """Tell every process the run was cut short (keys.ABORT): they end as on SIGTERM."""
    try:
        session.put(keys.ABORT, json.dumps({"ended_by": end.cause, "detail": end.detail}))
    except zenoh.ZError as exc:
        log.warning("recorder: cannot tell the processes the run was cut: %s", exc)
    return True


def _no_data_detail(missing: list[str], counts: dict[str, int]) -> str:
    """The one line of a run with no row of some vehicle stream (`NO_DATA_TOPICS`); counts:
    the rows of each topic that did arrive."""
    names = ", ".join(f"{t} ({NO_DATA_TOPICS[t]})" for t in missing)
    got = ", ".join(f"{t} {n}" for t, n in counts.items() if n) or "none"
    return (f"no row of {names} reached the recorder (rows that did: {got}): nothing to "
            "judge; were the vehicles' log puts blocked (an access-control list)?")  # fmt: skip


def _live_view(address: str, sc):
    """The live view on HOST:PORT (`tandem.sitl.live_view`); CommsError if it cannot start."""
    from tandem.analysis.logformat.foxglove import Geometry
    from tandem.sitl.live_view import LiveView, LiveViewError, parse_address

    try:
        live = LiveView(*parse_address(address), Geometry.from_scenario(sc.to_dict()))
    except LiveViewError as exc:
        raise CommsError(str(exc)) from None
    log.info("recorder: live view on %s", live.url)
    return live


def _on_token(inbox: queue.SimpleQueue):
    """Liveliness callback: (process name, whether its token is present) into the inbox."""

    def on_token(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        inbox.put((_ALIVE, (name, sample.kind == zenoh.SampleKind.PUT)))

    return on_token


class _Ending:
    """How the run ends, from what the recorder hears (first cause wins).

    Causes, definitive at once: the launcher's word (`watch_launcher_word`), a done message
    whose ended_by is not a natural end (a sim's "peer_silent:NAME"), the recorder's own
    stop signal ("interrupted", unless a cause came first). Inferred: a producer's
    liveliness token that goes before its done message is a tentative death, confirmed
    DIED_GRACE_S later if no definitive cause and no done message for it came meanwhile
    (the done message, and `tandem run`'s word, may travel behind the token's end):
    "process_died:NAME", or "bus_lost" when several producers went within that time (the
    recorder's Zenoh router is gone).
    """

    def __init__(self) -> None:
        self.cause: str | None = None
        self.detail: str | None = None
        self.grace_s = DIED_GRACE_S  # how long a tentative death waits for a better word
        self._at = 0.0
        self._gone: dict[str, float] = {}  # producer → when its token went (no done then)
        self._seen: set[str] = set()  # producers whose token we saw

    def _set(self, cause: str, detail: str | None) -> None:
        if self.cause is None:
            self.cause, self.detail, self._at = cause, detail, time.monotonic()

    def word(self, cause: str | None, detail: str | None) -> None:
        if cause:
            self._set(cause, detail)

    def done(self, name: str, info: dict) -> None:
        self._gone.pop(name, None)
        e = info.get("ended_by")
        if isinstance(e, str) and e not in NATURAL_ENDS:
            self._set(e, info.get("ended_detail") or f"{name} ended its loop: {e}")

    def token(self, name: str, present: bool, is_done: bool) -> None:
        if name not in PRODUCERS:
            return
        if present:
            self._seen.add(name)
        elif not is_done:
            self._gone.setdefault(name, time.monotonic())

    def settle(self, done: dict) -> None:
        """Confirm tentative deaths older than DIED_GRACE_S (no done message came)."""
        for name in [n for n in self._gone if n in done]:
            del self._gone[name]
        if self.cause is not None or not self._gone:
            return
        first = min(self._gone.values())
        if time.monotonic() - first < self.grace_s:
            return
        names = sorted(n for n, t in self._gone.items() if t - first < self.grace_s)
        if len(names) > 1:
            self._set("bus_lost", f"{', '.join(names)} left the Zenoh network at once")
        else:
            self._set(f"process_died:{names[0]}",
                      f"{names[0]} left the Zenoh network without its done message")  # fmt: skip

    def interrupted(self) -> None:
        self._set("interrupted", "the recorder was stopped by a signal")

    def accounted(self, names, done: dict) -> bool:
        """Whether each of names has ended: its done message, its token gone, or (once a
        cause is DIED_GRACE_S old) no token ever seen: it never got ready, so sent no row."""
        never = self.cause is not None and self.waited_s() > self.grace_s
        return all(n in done or n in self._gone or (never and n not in self._seen)
                   for n in names)  # fmt: skip

    def waited_s(self) -> float:
        return time.monotonic() - self._at

    def ended_by(self) -> str | None:
        """The cause (None: the run ran its course)."""
        return self.cause


PORTS = {  # summary port name → (the process that owns it, its /mavlink process name)
    "quad-sim/ctrl": ("quad-sim", "quad-sim"),
    "quad-sim/gcs": ("quad-sim", "quad-gcs"),
    "ugv-sim/ctrl": ("ugv-sim", "ugv-sim"),
    "ugv-sim/gcs": ("ugv-sim", "ugv-gcs"),
    "quad-ctrl/sim": ("quad-ctrl", "quad-ctrl"),
    "ugv-ctrl/sim": ("ugv-ctrl", "ugv-ctrl"),
}
_COUNTS = ("tx", "rx", "rx_bad", "rx_stale", "rx_foreign")


def port_drops(done: dict[str, dict], mavlink: np.ndarray) -> dict[str, dict]:
    """The summary's `port_drops`: each MAVLink port of the run with what it accepted and
    dropped.

    Per port (`PORTS`: "quad-sim/ctrl" the quad-sim's controller link, "quad-sim/gcs" its
    ground-station port, ..., "quad-ctrl/sim" the controller's end of the link):
    tx, rx, rx_bad, rx_stale, rx_foreign (as in /mavlink), dropped = rx_bad + rx_stale +
    rx_foreign, `address` (host:port, null if not reported), `source` "done" (the
    process's final counts, with its finer reasons in `reasons`) or "mavlink" (it sent no
    done message: its last /mavlink row, at sim time `as_of_s`). A port with neither is
    left out.
    """
    cols = TOPICS["/mavlink"].columns
    out: dict[str, dict] = {}
    for port, (proc, code_name) in PORTS.items():
        info = done.get(proc)
        counts = None
        if info is not None:
            if port in info.get("ports", {}):
                counts = dict(info["ports"][port])
            elif port.endswith(("/sim", "/ctrl")) and "counters" in info:
                counts = dict(info["counters"])
        if counts is not None:
            entry = {"address": counts.pop("address", None), "source": "done", "as_of_s": None}
            detail = counts.pop("detail", None)
            entry.update({k: int(counts.pop(k, 0)) for k in _COUNTS})
            entry["reasons"] = detail if detail is not None else counts
        else:
            rows = mavlink[mavlink[:, 1] == PROCESS_CODE[code_name]] if len(mavlink) else mavlink
            if not len(rows):
                continue
            last = rows[-1]
            entry = {"address": None, "source": "mavlink", "as_of_s": float(last[0])}
            entry.update({k: int(last[cols.index(k)]) for k in _COUNTS})
        entry["dropped"] = entry["rx_bad"] + entry["rx_stale"] + entry["rx_foreign"]
        out[port] = entry
    return out
