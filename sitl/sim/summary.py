"""The summary of a run (summary.json and `--json`): the same keys for every engine.

How the run ended, in every summary (and in the log's `outcome` metadata record, the
same values: `outcome`):

- `ended_by`, one of `ENDED_BY`: "duration" (it ran to its duration), "diverged" (the
  in-process engine stops once the error passes 1 km; the SITL does not stop there),
  "interrupted" (SIGINT, SIGTERM or SIGHUP to `tandem run` or to the recorder, Ctrl-C),
  "process_died:NAME" (a process of the run ended without its done message: killed,
  crashed, or stopped on its own), "peer_silent:NAME" (a sim got no answer from NAME, its
  controller or the ugv-sim, for --peer-timeout wall seconds, and ended the run),
  "overloaded" (real time: a sim stayed more than 0.1 s behind the wall clock for
  --overload-limit wall seconds in a row, and ended the run; `tandem.sitl.procs.sims`),
  "bus_lost" (several processes vanished from Zenoh at once and nobody said why: the
  recorder lost its Zenoh router), "not_ready:NAME" (`tandem run`: NAME was not ready
  within 60 s), "no_data" (the SITL recorder got no row of a vehicle process's stream,
  e.g. an access-control list blocked its log puts: nothing to judge; the detail names
  the topics). A run does not stop at touchdown: no "touchdown".
- `completed`: ended_by is "duration" or "diverged" (`NATURAL_ENDS`): the run ran its
  course; false: cut short, and the log holds what was recorded up to the cut.
- `ended_detail`: one line saying who saw what (e.g. "quad-ctrl was killed by SIGKILL"),
  or null.
- `port_drops`: the SITL's MAVLink ports, each with what it accepted and dropped
  (`tandem.sitl.procs.recorder.port_drops`); {} for the in-process engine, which has no
  ports.
- `real_time_factor`: end_time_s / wall_s, the sim time over the wall time of the whole run
  (the in-process engine's, log writing included; `tandem run`'s SITL, the start-up of its
  processes included: the two figures it prints on one line). The SITL's summary also has
  `loop_wall_s`, the quad-sim's stepping alone (from its first step), and
  `loop_real_time_factor` = end_time_s / loop_wall_s (about 1 for a real-time run that kept
  up); `tandem run` sets both factors.
- `rejected`: what the SITL recorder dropped, per topic (`tandem.sitl.procs.recorder.
  Rejected`: batches, rows, bytes, reasons); {} when nothing was (and for the in-process
  engine, which receives nothing).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from tandem.analysis.logformat.reader import column
from tandem.analysis.logformat.schema import EVENT_BELOW_DECK, EVENT_TOUCHDOWN
from tandem.analysis.trend import classify_tail

if TYPE_CHECKING:
    from tandem.sitl.sim.engine import RunRecord

__all__ = ["ENDED_BY", "NATURAL_ENDS", "ended_by", "outcome", "record_of_rows", "summarize"]

ENDED_BY = ("duration", "diverged", "interrupted", "process_died:NAME", "process_hung:NAME",
            "peer_silent:NAME",
            "overloaded", "bus_lost", "not_ready:NAME", "no_data")  # fmt: skip
NATURAL_ENDS = ("duration", "diverged")


def record_of_rows(sc, engine: str, rows: dict, wall_s: float) -> RunRecord:
    """A RunRecord of recorded rows (the SITL recorder's, or a log read back), for
    `summarize`: the same fields as the engine's, events taken from /contact and /landing,
    the end from the last /relative row."""
    from tandem.sitl.sim.engine import RunRecord, landing_counts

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


def ended_by(rec: RunRecord) -> str:
    """How the run ended: `rec.ended_by`, or (None) "diverged" / "duration"."""
    if rec.ended_by:
        return rec.ended_by
    return "diverged" if rec.diverged else "duration"


def outcome(rec: RunRecord, detail: str | None = None) -> dict:
    """The `outcome` metadata record of the run's log (the summary's same facts)."""
    e = ended_by(rec)
    return {"completed": e in NATURAL_ENDS, "ended_by": e, "end_time_s": rec.end_time_s,
            "detail": detail}  # fmt: skip


def summarize(
    rec: RunRecord, log_path: str | None, *, detail: str | None = None,
    port_drops: dict | None = None, rejected: dict | None = None,
) -> dict:  # fmt: skip
    """Summary dict of a `RunRecord` (see the README for each key).

    detail: `ended_detail`; port_drops: the SITL's per-port table (None: {}, no ports);
    rejected: the SITL recorder's dropped batches per topic (None: {}).
    A run cut short before its first /relative row has null error statistics.
    """
    sc = rec.scenario
    rows = rec.rows
    t = column(rows, "/relative", "t_s")
    exy = column(rows, "/relative", "exy_m")
    empty = not len(t)
    if empty:  # nothing recorded: null error statistics
        t, exy = np.zeros(1), np.zeros(1)
    half = t >= 0.5 * t[-1]
    # trend of the error envelope before any touchdown, over the second half of that span
    t_free = rec.touchdown_time_s if rec.touchdown_time_s is not None else t[-1]
    free = t <= t_free
    window = max(20.0, 5.0 * sc.delay_s)
    # (`tandem.analysis.trend.classify_tail`); none: the run landed, or is too short to tell
    tail = None
    if free.sum() >= 2:
        tail = classify_tail(t[free], exy[free], window, t_start_s=0.5 * t_free,
                             diverged=rec.diverged)  # fmt: skip
    rate = None if tail is None else tail.rate_per_s
    trend = None if tail is None else tail.trend
    if trend is None:
        trend = "landed" if rec.touchdown_time_s is not None else "too short to tell"
    end = rec.end_time_s
    ending = outcome(rec, detail)
    return {
        "scenario": sc.name,
        "engine": rec.engine,
        "delay_s": sc.delay_s,
        "dt_s": sc.dt_s,
        "control_dt_s": sc.control_dt_s,
        "duration_s": sc.duration_s,
        "end_time_s": end,
        "wall_s": rec.wall_s,
        "real_time_factor": (end / rec.wall_s) if rec.wall_s > 0 else math.inf,
        "seed": sc.seed,
        "environment": {"noise": sc.noise_on, "wind": sc.wind_on, "drag": sc.drag_on},
        "design": {"method": sc.design.method, "K": [list(r) for r in sc.design.K]},
        "completed": ending["completed"],
        "ended_by": ending["ended_by"],
        "ended_detail": detail,
        "final_xy_error_m": None if empty else float(exy[-1]),
        "max_xy_error_m": None if empty else float(np.max(exy)),
        "rms_xy_error_m": None if empty else float(np.sqrt(np.mean(exy**2))),
        "rms_xy_error_second_half_m": None if empty else float(np.sqrt(np.mean(exy[half] ** 2))),
        "error_envelope_rate_per_s": rate,
        "trend": trend,
        "tail_amplitude_m": None if tail is None else tail.amplitude_m,
        "diverged": rec.diverged,
        "diverged_time_s": rec.diverged_time_s,
        "landed": rec.touchdown_time_s is not None,
        "touchdown_time_s": rec.touchdown_time_s,
        "touchdown_offset_m": None
        if rec.touchdown_offset_m is None
        else [float(v) for v in rec.touchdown_offset_m],
        "landing_trigger": sc.landing.trigger,
        "descents": rec.descents,
        "aborts": rec.aborts,
        "below_deck_outside_footprint": rec.below_deck_outside_footprint,
        "port_drops": {} if port_drops is None else port_drops,
        "rejected": {} if rejected is None else rejected,
        "log": log_path,
    }
