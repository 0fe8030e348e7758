"""The recorder process: every row every process logs, into one MCAP file per run.

It subscribes to `tandem/log/**` (log topics, `tandem.analysis.logformat.schema`) and to the
controllers' records of the radio samples they used, writes blocks as they
come (at most `FLUSH_S` of wall time or `FLUSH_ROWS` rows held per topic, in
small chunks, so a SIGKILL loses little: the file stays readable up to its last
complete chunk), and derives two topics by joining streams from different
processes: /relative (quadrotor and UGV true states of the same step) and
/radio (both directions' used samples of the same control step). It ends when
the four vehicle processes and the radio have said they are done and every row
they announced (each done message carries its row counts) has arrived, then writes
summary.json with the same keys as the in-process engine.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from pathlib import Path

import numpy as np

from tandem.analysis.logformat.schema import (
    EVENT_BELOW_DECK,
    EVENT_TOUCHDOWN,
    METADATA_DESIGN,
    METADATA_ENGINE,
    METADATA_SCENARIO,
    TOPICS,
)
from tandem.analysis.logformat.writer import LogWriter
from tandem.comms import keys
from tandem.comms.bus import decode_rows
from tandem.comms.errors import CommsError
from tandem.sitl.procs.common import Stop, open_bus, say_ready
from tandem.sitl.procs.options import RADIO_USED_COLUMNS, SitlOptions
from tandem.sitl.sim.engine import RunRecord, landing_counts
from tandem.sitl.sim.summary import summarize

__all__ = ["PRODUCERS", "recorder_main"]

log = logging.getLogger(__name__)

PRODUCERS = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl", "radio")
FLUSH_S = 0.5
FLUSH_ROWS = 5000
COMPLETE_TIMEOUT_S = 10.0  # wall seconds to wait for rows announced but not yet in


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


def recorder_main(opts: SitlOptions, out_dir: Path, force: bool = False) -> int:
    """Record the run into out_dir/run.mcap and out_dir/summary.json."""
    sc = opts.resolve()
    stop = Stop()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "run.mcap"
    if path.exists() and not force:
        raise CommsError(f"{path} already exists (use --force to overwrite it)")
    engine = "sitl-realtime" if opts.realtime else "sitl-lockstep"
    wall0 = time.perf_counter()
    writer = LogWriter(path)
    writer.metadata(METADATA_SCENARIO, sc.to_dict())
    writer.metadata(METADATA_DESIGN, sc.design.to_dict())
    writer.metadata(METADATA_ENGINE, {"engine": engine})
    session = open_bus(opts.endpoint)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    subs = [
        session.declare_subscriber(
            keys.LOG_ALL, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
        ),
        session.declare_subscriber(
            keys.LOG_INTERNAL_ALL, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
        ),
        session.declare_subscriber(
            keys.done("*"), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
        ),
    ]
    ready_q = session.declare_queryable(
        keys.RECORDER_READY, lambda q: q.reply(keys.RECORDER_READY, "yes")
    )
    received: dict[str, int] = {}  # rows per Zenoh key
    expected: dict[str, int] = {}  # rows per key the producers said they sent

    def complete() -> bool:
        return all(received.get(k, 0) >= n for k, n in expected.items())

    complete_q = session.declare_queryable(
        keys.RECORDER_COMPLETE,
        lambda q: q.reply(keys.RECORDER_COMPLETE, "yes" if complete() else "no"),
    )
    ncols = {keys.log(name): len(t.columns) for name, t in TOPICS.items()}
    used_ugv, used_quad = keys.radio_used("ugv"), keys.radio_used("quad")
    for vehicle in ("quad", "ugv"):
        ncols[keys.radio_used(vehicle)] = len(RADIO_USED_COLUMNS)
    pending: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}
    kept: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}
    held = dict.fromkeys(TOPICS, 0)
    done: dict[str, dict] = {}
    deck_top = sc.deck.top_m
    steps_per_s = sc.physics_rate_hz

    def put(topic: str, arr: np.ndarray) -> None:
        pending[topic].append(arr)
        held[topic] += len(arr)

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

    flush.due = False
    last_flush = time.monotonic()
    try:
        say_ready("recorder")
        all_done_at = None
        while not stop.requested:
            if len(done) == len(PRODUCERS):
                if complete():
                    break
                all_done_at = all_done_at or time.monotonic()
                if time.monotonic() - all_done_at > COMPLETE_TIMEOUT_S:
                    log.warning("rows missing after every producer was done: %s", {
                        k: n - received.get(k, 0) for k, n in expected.items()
                        if received.get(k, 0) < n})  # fmt: skip
                    break
            try:
                key, data = inbox.get(timeout=FLUSH_S)
            except queue.Empty:
                key = None
            if key is not None and key.startswith(keys.DONE):
                info = json.loads(data or b"{}")
                done[key.rsplit("/", 1)[-1]] = info
                for k, n in info.get("rows", {}).items():
                    expected[k] = expected.get(k, 0) + n
            elif key is not None and key in ncols:
                arr = decode_rows(data, ncols[key])
                if arr is None:
                    continue
                received[key] = received.get(key, 0) + len(arr)
                if key in (used_ugv, used_quad):
                    radio(rad.add("a" if key == used_ugv else "b", arr))
                    continue
                topic = key[len(keys.log("")) :]
                put(topic, arr)
                if topic == "/quad/state":
                    relative(rel.add("a", arr))
                elif topic == "/ugv/state":
                    relative(rel.add("b", arr))
            now = time.monotonic()
            flush.due = now - last_flush >= FLUSH_S
            if flush.due or any(h >= FLUSH_ROWS for h in held.values()):
                flush()
                last_flush = now
        flush(force_all=True)
    except KeyboardInterrupt:
        flush(force_all=True)
    finally:
        writer.close()
        session.put(keys.done("recorder"), json.dumps({"log": str(path)}))
        ready_q.undeclare()
        complete_q.undeclare()
        for s in subs:
            s.undeclare()
        session.close()
    rows = {
        t: np.concatenate(b) if b else np.empty((0, len(TOPICS[t].columns)))
        for t, b in kept.items()
    }
    for t in ("/quad/state", "/ugv/state", "/relative"):  # blocks may interleave
        rows[t] = rows[t][np.argsort(rows[t][:, 0], kind="stable")]
    rec = _record(sc, engine, rows, time.perf_counter() - wall0)
    if len(rows["/relative"]):
        summary = summarize(rec, str(path))
        loop = done.get("quad-sim", {}).get("loop_wall_s")
        summary["loop_wall_s"] = loop  # the sims' stepping alone, without start-up
        if loop:
            summary["real_time_factor"] = rec.end_time_s / loop
        summary["radio_counts"] = done.get("radio", {}).get("counts")
        cpu = {name: info.get("cpu_s") for name, info in done.items()}
        cpu["recorder"] = time.process_time()
        summary["process_cpu_s"] = cpu  # CPU time of each process (the radio's at its end)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def _record(sc, engine: str, rows: dict, wall_s: float) -> RunRecord:
    """A RunRecord of the SITL run, for `summarize` (the same fields as the engine's)."""
    rec = RunRecord(scenario=sc, engine=engine, rows=rows, wall_s=wall_s)
    contact = rows["/contact"]
    event = contact[:, 1] if len(contact) else contact
    touch = contact[event == EVENT_TOUCHDOWN] if len(contact) else contact
    if len(touch):
        rec.touchdown_time_s = float(touch[0, 0])
        rec.touchdown_offset_m = (float(touch[0, 2]), float(touch[0, 3]))
    rec.below_deck_outside_footprint = bool(len(contact) and np.any(event == EVENT_BELOW_DECK))
    rec.descents, rec.aborts = landing_counts(rows["/landing"])
    rel = rows["/relative"]
    rec.end_time_s = float(rel[-1, 0]) if len(rel) else 0.0
    return rec
