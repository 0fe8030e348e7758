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

What it drops is counted, per topic (`Rejected`: the summary's and the outcome record's
`rejected` table): a payload on a log key that is not whole float64 rows of the topic's
columns ("not_whole_rows"), rows whose t_s is not finite and non-negative ("bad_time":
the log cannot hold them, and the joins key on t_s), a batch received again ("repeat"),
rows put on the key of a topic the recorder derives itself, /relative or /radio
("derived_topic": no process publishes them), rows on a writer's key of a topic several
processes write (`keys.SHARED_LOG_TOPICS`, e.g. tandem/log/mavlink/quad-sim) with
another process's or vehicle's code ("wrong_writer", `options.writer_codes`), a log key
that is no topic's, nor a known writer's, or a done message of no process of the run
(all counted as topic "(unknown key)", "unknown_key"), a done message that is not a JSON
object with integer row counts ("bad_done") or a process's second one ("repeat"). One
warning line per topic at its first rejection, then at every `REJECT_WARN_EVERY`th.
"""

from __future__ import annotations

import collections
import json
import logging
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
from tandem.sitl.sim.summary import NATURAL_ENDS, outcome, record_of_rows, summarize

__all__ = [
    "NO_DATA_TOPICS",
    "PORTS",
    "PRODUCERS",
    "VEHICLES",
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
CUT_GRACE_S = 8.0  # cut short: wait at most this long for the vehicles' end (> launcher's 5 s)
DRAIN_S = 0.2  # cut short: then take rows in flight until none came for this long
DRAIN_MAX_S = 1.0  # ... or for at most this long (a process still running keeps sending)
STOPPED_DRAIN_MAX_S = 0.4  # stopped by a signal: the same, for at most this long
_TICK_S = 0.05  # the loop's longest wait for a message
RECENT_BATCHES = 8  # a batch equal to one of the last this many of its key is a repeat
_ALIVE, _WORD = "\0alive", "\0word"  # inbox keys of a liveliness change, a launcher word
REJECT_WARN_EVERY = 1000  # a topic's rejected batches: warn at the first, then every this many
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
    """Rows of two streams matched by time stamp, block by block (vectorized).

    `add` keeps the rows of one side and returns the pairs that now have both sides:
    (rows of a, rows of b) with equal stamps, in stamp order; unmatched rows wait.
    """

    def __init__(self, scale: float, ncols_a: int, ncols_b: int) -> None:
        self.scale = scale
        self.held = {"a": np.empty((0, ncols_a)), "b": np.empty((0, ncols_b))}

    def add(self, side: str, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        self.held[side] = np.concatenate((self.held[side], rows))
        a, b = self.held["a"], self.held["b"]
        if not len(a) or not len(b):
            return None
        ka = np.rint(a[:, 0] * self.scale).astype(np.int64)
        kb = np.rint(b[:, 0] * self.scale).astype(np.int64)
        _, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
        if not len(ia):
            return None
        pairs = a[ia], b[ib]
        self.held["a"], self.held["b"] = np.delete(a, ia, axis=0), np.delete(b, ib, axis=0)
        return pairs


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
    received: dict[str, int] = {}  # rows per Zenoh key
    expected: dict[str, int] = {}  # rows per key the producers said they sent

    def complete() -> bool:
        return all(received.get(k, 0) >= n for k, n in expected.items())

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
        watch_launcher_word(lambda word: inbox.put((_WORD, word)))
        ready_q = session.declare_queryable(
            keys.RECORDER_READY, lambda q: q.reply(keys.RECORDER_READY, "yes")
        )
        complete_q = session.declare_queryable(
            keys.RECORDER_COMPLETE,
            lambda q: q.reply(keys.RECORDER_COMPLETE, "yes" if complete() else "no"),
        )
    except BaseException:
        try:
            writer.close()
        finally:
            if live is not None:
                live.close()
            if session is not None:
                session.close()
        raise
    derived = {keys.log("/relative"), keys.log("/radio")}  # joined here, published by none
    topic_of = {keys.log(n): n for n in TOPICS if n not in keys.SHARED_LOG_TOPICS}
    del topic_of[keys.log("/relative")], topic_of[keys.log("/radio")]
    writer_of: dict[str, tuple[int, np.ndarray]] = {}  # a shared topic's key: its writer's codes
    for topic, writers in writer_codes().items():
        for process, (col, codes) in writers.items():
            topic_of[keys.log(topic, process)] = topic
            writer_of[keys.log(topic, process)] = (col, np.array(codes, dtype=float))
    ncols = {k: len(TOPICS[t].columns) for k, t in topic_of.items()}
    used_ugv, used_quad = keys.radio_used("ugv"), keys.radio_used("quad")
    for vehicle in ("quad", "ugv"):
        ncols[keys.radio_used(vehicle)] = len(RADIO_USED_COLUMNS)
    pending: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}
    kept: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}
    held = dict.fromkeys(TOPICS, 0)
    done: dict[str, dict] = {}
    recent: dict[str, collections.deque] = {}  # the last batches of each key, as received
    rejected = Rejected()  # batches dropped (repeats, garbage), per topic
    log_prefix, internal_prefix = keys.log(""), keys.LOG_INTERNAL_ALL[: -len("**")]
    end = _Ending()
    deck_top = sc.deck.top_m
    steps_per_s = sc.physics_rate_hz

    def warn(text: str) -> None:
        """A warning of the recorder: its log, and /foxglove/log at the latest sim time."""
        log.warning("recorder: %s", text)
        t_s = max(writer.last_time_s.values(), default=0.0)
        writer.add_event(t_s, LEVEL_WARNING, "recorder", text)
        if live is not None:
            live.event(t_s, LEVEL_WARNING, "recorder", text)

    def reject(key: str, reason: str, nbytes: int, nrows: int = 0) -> None:
        if reason == "unknown_key":  # one entry for all of them (any number of keys)
            topic = "(unknown key)"
        elif key.startswith(log_prefix):
            topic = key[len(log_prefix) :]  # "/quad/state"
        elif key.startswith(internal_prefix):
            topic = key[len(internal_prefix) :]  # "radio_used/quad"
        else:
            topic = key.rsplit("/", 1)[-1]  # a done message: the process's name
        n = rejected.add(topic, reason, nbytes, nrows)
        if n is not None:
            warn(f"{topic}: dropped a batch of {nbytes} bytes ({reason}); "
                 f"{n} batch{'es' if n > 1 else ''} of this topic dropped so far")  # fmt: skip

    def put(topic: str, arr: np.ndarray) -> None:
        pending[topic].append(arr)
        held[topic] += len(arr)
        if live is not None:  # as it comes (the log takes blocks every FLUSH_S)
            live.add_rows(topic, arr)

    def relative(pairs) -> None:
        if pairs is None:
            return
        q, u = pairs  # /quad/state and /ugv/state rows of the same physics steps
        ex, ey = q[:, 1] - u[:, 1], q[:, 3] - u[:, 2]
        put("/relative", np.column_stack((q[:, 0], ex, ey, np.hypot(ex, ey), q[:, 5] - deck_top)))

    def radio(pairs) -> None:
        if pairs is None:
            return
        ugv_used, quad_used = pairs  # ugv-ctrl used quadrotor samples (q2u), and vice versa
        put("/radio", np.column_stack((ugv_used, quad_used[:, 1:3])))

    quad_cols, ugv_cols = len(TOPICS["/quad/state"].columns), len(TOPICS["/ugv/state"].columns)
    rel = _Joiner(steps_per_s, quad_cols, ugv_cols)
    rad = _Joiner(sc.control_rate_hz, len(RADIO_USED_COLUMNS), len(RADIO_USED_COLUMNS))

    def flush(force_all: bool = False) -> None:
        for topic, blocks in pending.items():
            if blocks and (force_all or held[topic] >= FLUSH_ROWS or flush.due):
                arr = np.concatenate(blocks)
                writer.add_rows(topic, arr)
                kept[topic].append(arr)
                blocks.clear()
                held[topic] = 0
        writer.flush()

    def stopping(key: str, data: bytes) -> None:
        name = key.rsplit("/", 1)[-1]
        if name not in PRODUCERS:
            reject(key, "unknown_key", len(data or b""))
        else:
            end.word("interrupted", f"{name} was stopped by {_signal_name(data)}")

    def handle(key: str, data) -> None:
        if key == _ALIVE:
            end.token(data[0], data[1], data[0] in done)
        elif key == _WORD:
            end.word(data.get("ended_by"), data.get("detail"))
        elif key.startswith(keys.STOPPING):
            stopping(key, data)
        elif key.startswith(keys.DONE):
            name = key.rsplit("/", 1)[-1]
            if name not in PRODUCERS:  # (no process of the run: would count as one)
                reject(key, "unknown_key", len(data or b""))
                return
            if name in done:  # (its rows would be expected twice: never complete)
                reject(key, "repeat", len(data or b""))
                return
            try:
                info = json.loads(data or b"{}")
            except ValueError:  # JSONDecodeError, UnicodeDecodeError
                info = None
            rows_info = info.get("rows", {}) if isinstance(info, dict) else None
            if not isinstance(rows_info, dict) or not all(
                isinstance(n, int) for n in rows_info.values()
            ):
                reject(key, "bad_done", len(data or b""))
                return
            done[name] = info
            end.done(name, info)
            for k, n in rows_info.items():  # (rows announced on a key of no topic, e.g. a
                if k in ncols:  # version 2 process's tandem/log/mavlink, never come)
                    expected[k] = expected.get(k, 0) + n
        elif key in derived:
            reject(key, "derived_topic", len(data))
        elif key in ncols:
            seen = recent.setdefault(key, collections.deque(maxlen=RECENT_BATCHES))
            if data in seen:  # a batch published twice (rows carry t: never legitimate)
                reject(key, "repeat", len(data), len(data) // (8 * ncols[key]))
                return
            arr, reason, nrows = _valid_rows(data, ncols[key])
            if arr is not None and key in writer_of:  # another process's rows on its key
                col, codes = writer_of[key]
                if not np.isin(arr[:, col], codes).all():
                    arr, reason, nrows = None, "wrong_writer", len(arr)
            if arr is None:  # (not kept in `seen`: garbage must not push real batches out)
                reject(key, reason, len(data), nrows)
                return
            seen.append(data)
            received[key] = received.get(key, 0) + len(arr)
            if key in (used_ugv, used_quad):
                radio(rad.add("a" if key == used_ugv else "b", arr))
                return
            topic = topic_of[key]
            put(topic, arr)
            if topic == "/quad/state":
                relative(rel.add("a", arr))
            elif topic == "/ugv/state":
                relative(rel.add("b", arr))
        else:  # under tandem/log/**: no topic, or a shared topic without a known writer
            reject(key, "unknown_key", len(data or b""))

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

    flush.due = False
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
                    if end.accounted(VEHICLES, done) and complete():
                        break
                    if end.waited_s() > CUT_GRACE_S:
                        warn(f"run cut short ({end.cause}); not heard the end of "
                             + ", ".join(n for n in VEHICLES if not end.accounted((n,), done))
                             + f" within {CUT_GRACE_S:g} s")  # fmt: skip
                        break
                elif len(done) == len(PRODUCERS):
                    if complete():
                        break
                    all_done_at = all_done_at or time.monotonic()
                    if time.monotonic() - all_done_at > COMPLETE_TIMEOUT_S:
                        warn("rows missing after every producer was done: " + str({
                            k: n - received.get(k, 0) for k, n in expected.items()
                            if received.get(k, 0) < n}))  # fmt: skip
                        break
                try:
                    key, data = inbox.get(timeout=_TICK_S)
                except queue.Empty:
                    key = None
                if key is not None:
                    handle(key, data)
                now = time.monotonic()
                flush.due = now - last_flush >= FLUSH_S
                if flush.due or any(h >= FLUSH_ROWS for h in held.values()):
                    flush()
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
        flush(force_all=True)
        rows = {
            t: np.concatenate(b) if b else np.empty((0, len(TOPICS[t].columns)))
            for t, b in kept.items()
        }
        for t in ("/quad/state", "/ugv/state", "/relative", "/mavlink"):  # blocks interleave
            rows[t] = rows[t][np.argsort(rows[t][:, 0], kind="stable")]
        rec = record_of_rows(sc, engine, rows, time.perf_counter() - wall0)
        rec.ended_by = end.ended_by()
        missing = [t for t in NO_DATA_TOPICS if not len(rows[t])]
        if rec.ended_by is None and missing:  # nothing to judge: not a run that ran its course
            rec.ended_by = "no_data"
            end.detail = _no_data_detail(missing, rows)
        if rejected.table:
            warn("dropped, per topic: " + ", ".join(
                f"{t} {r['batches']} batches ({r['bytes']} bytes)"
                for t, r in rejected.table.items()))  # fmt: skip
        if rec.ended_by == "no_data":
            warn(f"run ended with no data: {end.detail}")
        elif rec.ended_by is not None:
            warn(f"run cut short at t = {rec.end_time_s:.3f} s: {rec.ended_by}"
                 + (f" ({end.detail})" if end.detail else ""))  # fmt: skip
        else:
            text = f"run ended: {rec.ended_by or 'duration'} at t = {rec.end_time_s:.3f} s"
            writer.add_event(rec.end_time_s, LEVEL_INFO, "recorder", text)
            if live is not None:
                live.event(rec.end_time_s, LEVEL_INFO, "recorder", text)
        writer.metadata(METADATA_OUTCOME, {**outcome(rec, end.detail),
                                           "rejected": rejected.table})  # fmt: skip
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
    ports = port_drops(done, rows["/mavlink"])
    summary = summarize(rec, path.name, detail=end.detail, port_drops=ports,
                        rejected=rejected.table)  # fmt: skip
    loop = done.get("quad-sim", {}).get("loop_wall_s")
    summary["loop_wall_s"] = loop  # the sims' stepping alone, without start-up
    # (summarize's real_time_factor: sim time / the recorder's wall time, as in process)
    summary["loop_real_time_factor"] = rec.end_time_s / loop if loop else None
    summary["max_lag_s"] = {n: done.get(n, {}).get("max_lag_s") for n in ("quad-sim", "ugv-sim")}
    summary["radio_counts"] = done.get("radio", {}).get("counts")
    cpu = {name: info.get("cpu_s") for name, info in done.items()}
    cpu["recorder"] = time.process_time()
    summary["process_cpu_s"] = cpu  # CPU time of each process (the radio's at its end)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["completed"] else EXIT_CUT_SHORT


def _signal_name(data: bytes | None) -> str:
    """The name of a stopping message's signal ({"signal": 15}: SIGTERM), or "a signal"."""
    try:
        return signal.Signals(int(json.loads(data or b"{}")["signal"])).name
    except (ValueError, TypeError, KeyError):
        return "a signal"


def _say_abort(session: zenoh.Session, end: _Ending) -> bool:
    """Tell every process the run was cut short (keys.ABORT): they end as on SIGTERM."""
    try:
        session.put(keys.ABORT, json.dumps({"ended_by": end.cause, "detail": end.detail}))
    except zenoh.ZError as exc:
        log.warning("recorder: cannot tell the processes the run was cut: %s", exc)
    return True


def _no_data_detail(missing: list[str], rows: dict[str, np.ndarray]) -> str:
    """The one line of a run with no row of some vehicle stream (`NO_DATA_TOPICS`)."""
    names = ", ".join(f"{t} ({NO_DATA_TOPICS[t]})" for t in missing)
    got = ", ".join(f"{t} {len(r)}" for t, r in rows.items() if len(r)) or "none"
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
        if time.monotonic() - first < DIED_GRACE_S:
            return
        names = sorted(n for n, t in self._gone.items() if t - first < DIED_GRACE_S)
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
        never = self.cause is not None and self.waited_s() > DIED_GRACE_S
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
