"""The in-process engine: both vehicles, both controllers and an exact radio in one loop.

Explicit Euler at the physics rate (1 kHz by default, section IV); controllers run
every `physics_per_control` steps and hold their inputs in between; the radio is
an exact delay line of τ/Δt_control samples each way, or, with the scenario's radio
impairments, `tandem.comms.radio.LockstepLink`s drawing the same fates as the SITL
radio (every sample then also logged on /radio/link, without a wall time). The
controllers are driven through the one control step (`tandem.sitl.sim.control_step`),
as in the SITL processes. Records every step of every topic (columns in the order of
`tandem.analysis.logformat.schema.TOPICS`) into flat lists; every `flush_steps` they become
arrays, handed to the optional `sink` (a log writer, e.g. in another process)
and kept for the summary and plots: every topic by default, or only those named in `keep`
(`SUMMARY_TOPICS` for the summary alone), so that a long run with a sink holds only what
it needs (the other rows go to the sink and are dropped). Topics of known length (one row
per physics or control step) are kept in one preallocated array, filled in place, not in
blocks joined at the end.

The plants (state, environment, sensors, deck contact) are `tandem.sitl.sim.plants`, shared
with the SITL sim processes.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np

from tandem.analysis.logformat.schema import EVENT_ABORT, EVENT_DESCENT, TOPICS
from tandem.comms.delay_line import DelayLine
from tandem.comms.radio import LockstepLink, link_fates
from tandem.sitl.scenario import Scenario
from tandem.sitl.sim.control_step import QuadStep, UgvStep, build_controllers
from tandem.sitl.sim.plants import QuadPlant, UgvPlant, contact_row

__all__ = ["SUMMARY_TOPICS", "RunRecord", "landing_counts", "run_inprocess"]

# what `tandem.sitl.sim.summary.summarize` reads of a record's rows (its events and counts
# are RunRecord fields, counted whatever is kept); /relative whole, so the numbers are the
# same as with every topic kept
SUMMARY_TOPICS = ("/relative", "/landing", "/contact")


def landing_counts(landing_rows: np.ndarray) -> tuple[int, int]:
    """(descents, aborts) the quadrotor's controller reported on /landing."""
    if not len(landing_rows):
        return 0, 0
    event = landing_rows[:, TOPICS["/landing"].columns.index("event")]
    return int(np.sum(event == EVENT_DESCENT)), int(np.sum(event == EVENT_ABORT))


@dataclass
class RunRecord:
    """What a run produced: rows per topic, events and the outcome."""

    scenario: Scenario
    engine: str
    rows: dict[str, np.ndarray] = field(default_factory=dict)
    touchdown_time_s: float | None = None
    touchdown_offset_m: tuple[float, float] | None = None
    below_deck_outside_footprint: bool = False
    aborts: int = 0
    descents: int = 0
    diverged: bool = False
    diverged_time_s: float | None = None
    wall_s: float = 0.0
    end_time_s: float = 0.0
    # how the run ended when it did not run its course (e.g. "interrupted",
    # "process_died:quad-ctrl"); None: the engine ran to its duration or to divergence
    ended_by: str | None = None


class _Rows:
    """Flat per-topic row buffers, turned into arrays block by block.

    Every block goes to the sink; kept topics also into `blocks` (a list of arrays), or,
    for those whose row count is bounded in advance (`capacity`), into one array filled in
    place (np.empty: pages are resident only once written). /landing is counted as it
    passes, kept or not.
    """

    def __init__(self, sink=None, keep: Collection[str] | None = None,
                 capacity: dict[str, int] | None = None) -> None:  # fmt: skip
        self.sink = sink
        self.flat = {name: [] for name in TOPICS}
        self.keep = frozenset(TOPICS if keep is None else keep)
        unknown = self.keep - set(TOPICS)
        if unknown:
            raise ValueError(f"keep: unknown topics {sorted(unknown)}")
        self.blocks: dict[str, list[np.ndarray]] = {name: [] for name in self.keep}
        self.capacity = {k: v for k, v in (capacity or {}).items() if k in self.keep}
        self.filled: dict[str, np.ndarray] = {}  # topic → its preallocated array
        self.fill = dict.fromkeys(self.capacity, 0)
        self.descents = self.aborts = 0

    def flush(self) -> None:
        for name, flat in self.flat.items():
            if not flat:
                continue
            kept = name in self.keep
            if not kept and self.sink is None:
                flat.clear()  # nobody wants these rows
                continue
            ncol = len(TOPICS[name].columns)
            arr = np.fromiter(flat, dtype=np.float64, count=len(flat)).reshape(-1, ncol)
            flat.clear()
            if self.sink is not None:
                self.sink.add_rows(name, arr)
            if name == "/landing":
                d, a = landing_counts(arr)
                self.descents += d
                self.aborts += a
            if not kept:
                continue
            if name in self.capacity:
                buf = self.filled.get(name)
                if buf is None:
                    buf = self.filled[name] = np.empty((self.capacity[name], ncol))
                i = self.fill[name]
                if i + len(arr) <= len(buf):
                    buf[i : i + len(arr)] = arr
                    self.fill[name] = i + len(arr)
                    continue
                self.blocks[name].append(buf[:i].copy())  # a bound that did not hold: blocks
                del self.capacity[name], self.filled[name]
            self.blocks[name].append(arr)

    def arrays(self) -> dict[str, np.ndarray]:
        """The kept topics' rows (blocks joined one topic at a time, freed as they go)."""
        self.flush()
        out = {}
        for name in TOPICS:
            if name not in self.keep:
                continue
            if name in self.filled:
                out[name] = self.filled.pop(name)[: self.fill[name]]
                continue
            blocks = self.blocks.pop(name)
            ncol = len(TOPICS[name].columns)
            out[name] = np.concatenate(blocks) if blocks else np.empty((0, ncol))
            blocks.clear()
        return out


def run_inprocess(
    scenario: Scenario,
    sink=None,
    flush_steps: int = 10_000,
    divergence_m: float = 1e3,
    progress=None,
    keep: Collection[str] | None = None,
) -> RunRecord:
    """Run the scenario, recording every step; stop early (diverged) past divergence_m.

    sink: anything with `add_rows(topic, array)` (a log writer), fed every flush_steps
    with every topic's rows.
    progress: called as progress(t_s, duration_s) about a hundred times.
    keep: the topics whose rows the record keeps in `rows` (None: every topic); the
    others only go to the sink. `SUMMARY_TOPICS` is what the summary needs: with a sink,
    a run then holds about 40 B per physics step (/relative) instead of ~560 B.
    The record's events, counts and end time do not depend on what is kept.

    The cyclic garbage collector is paused during the loop: the loop makes no reference
    cycles, and its collections of the many short-lived records cost 0.35 s per 120 s run.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _run(scenario, sink, flush_steps, divergence_m, progress, keep)
    finally:
        if enabled:
            gc.enable()


def _run(scenario, sink, flush_steps, divergence_m, progress, keep) -> RunRecord:
    sc = scenario
    wall0 = time.perf_counter()
    dt = sc.dt_s
    ppc = sc.physics_per_control
    qp, up = QuadPlant(sc), UgvPlant(sc)
    n = sc.n_steps
    n_control = n // ppc + 1
    capacity = {"/quad/state": n + 1, "/ugv/state": n + 1, "/relative": n + 1,
                "/environment": n, "/quad/measured": n_control, "/quad/command": n_control,
                "/ugv/measured": n_control, "/ugv/command": n_control, "/joint": n_control,
                "/radio": n_control, "/radio/link": 2 * n_control}  # fmt: skip
    rows = _Rows(sink, keep, capacity)
    R = rows.flat
    emit = {name: flat.extend for name, flat in R.items()}
    quad_ctrl, ugv_ctrl = build_controllers(sc)
    quad_step, ugv_step = QuadStep(quad_ctrl, emit), UgvStep(ugv_ctrl, emit)
    impaired = sc.radio.active
    if impaired:
        fates = link_fates(sc.radio, sc.seed)
        q2u = LockstepLink(sc.delay_steps, sc.control_dt_s, fates[0])
        u2q = LockstepLink(sc.delay_steps, sc.control_dt_s, fates[1])
        r_link = R["/radio/link"]
        tau, nan = sc.delay_steps * sc.control_dt_s, math.nan
    else:
        q2u = DelayLine(sc.delay_steps)
        u2q = DelayLine(sc.delay_steps)
    rec = RunRecord(scenario=sc, engine="inprocess")
    r_qstate, r_ustate, r_rel, r_env, r_radio, r_contact = (
        R["/quad/state"], R["/ugv/state"], R["/relative"], R["/environment"], R["/radio"],
        R["/contact"],
    )  # fmt: skip
    deck_top = sc.deck.top_m
    u = (0.0, 0.0, 0.0, 0.0)
    vc = (0.0, 0.0)
    tick = max(1, n // 100)
    none = ()
    for k in range(n + 1):
        t = k * dt
        qs, us = qp.state, up.state
        # -- record the true state at t
        ex, ey = qs[0] - us[0], qs[2] - us[1]
        exy = math.hypot(ex, ey)
        r_qstate += (t, *qs, 1.0 if qp.landed else 0.0)
        r_ustate += (t, *us)
        r_rel += (t, ex, ey, exy, qs[4] - deck_top)
        if k == n:
            break
        if not exy < divergence_m:  # also catches NaN
            rec.diverged, rec.diverged_time_s = True, t
            break
        # -- control step: the radio delivers the sample pushed τ ago, exactly
        if k % ppc == 0:
            j = k // ppc
            if impaired:
                qout = quad_step(j, t, qp.measure(), qp.landed, tuple(u2q.due(j)))
                uout = ugv_step(j, t, up.measure(), tuple(q2u.due(j)))
                for d, line, sample in ((0, q2u, qout.sample), (1, u2q, uout.sample)):
                    status = line.push(j, sample)[0]
                    r_link += (t, d, t + tau, nan, status)
                u, vc = qout.command, uout.command
                q_in, u_in = quad_step.latest, ugv_step.latest
                if q_in is not None and u_in is not None:
                    r_radio += (t, u_in.t_s, t - u_in.t_s, q_in.t_s, t - q_in.t_s)
            else:
                q_in = u2q.due()
                u_in = q2u.due()
                qout = quad_step(j, t, qp.measure(), qp.landed, none if q_in is None else (q_in,))
                uout = ugv_step(j, t, up.measure(), none if u_in is None else (u_in,))
                q2u.push(qout.sample)
                u2q.push(uout.sample)
                u, vc = qout.command, uout.command
                if q_in is not None and u_in is not None:
                    r_radio += (t, u_in.t_s, t - u_in.t_s, q_in.t_s, t - q_in.t_s)
        # -- plants
        up.step(vc)
        event = qp.step(u, us, up.state)
        r_env += (t, *qp.gust, *qp.drag)
        if event is not None:
            r_contact += contact_row(event, (k + 1) * dt, qp)
            if event == "touchdown":
                rec.touchdown_time_s = (k + 1) * dt
                rec.touchdown_offset_m = qp.touchdown_offset_m
            else:
                rec.below_deck_outside_footprint = True
        if k % flush_steps == flush_steps - 1:
            rows.flush()
        if progress is not None and k % tick == 0:
            progress(t, sc.duration_s)
    rec.rows = rows.arrays()
    rec.descents, rec.aborts = rows.descents, rows.aborts
    rec.end_time_s = float(t)  # the t_s of the last /quad/state and /relative rows
    rec.wall_s = time.perf_counter() - wall0
    return rec
