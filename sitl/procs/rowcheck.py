"""What a row on the run's bus may hold: the recorder's checks, column by column.

Every log topic's columns (`tandem.analysis.logformat.schema.TOPICS`) and the controllers'
radio-use rows (`RADIO_USED_COLUMNS`) have a kind (`RULES`):

- "time": t_s, the sim time: finite, ≥ 0 and at most the run's duration + `T_SLACK_S`
  (nothing of a run is later; the log's time stamps and the joins key on it) — else the
  batch is "bad_time";
- a tuple of codes: the column is one of them ("landed" 0/1, /quad/command "phase",
  /radio/link "direction" and "status", /mavlink "process", /failsafe "vehicle" and
  "state", /landing and /contact "event", /params "vehicle");
- "count": a whole number, 0 ≤ v ≤ 2^53 (/mavlink's counters, /landing "aborts",
  /params "step" and "param_index", the latter also below the size of its vehicle's
  parameter table);
- "finite": any finite number (the radio samples' stamps and delays, /radio/link
  "due_s", /params' old and new values: all computed from finite times or
  range-checked values; /ugv/state's pose, which the quad-sim takes for the deck contact
  only when finite);
- "real": any float64, NaN and ±inf included (physical quantities: a diverging run's
  states may overflow, and the log writes a value it cannot hold as null; /landing
  "est_error_m" and /failsafe "peer_age_s" are NaN when there is none; /radio/link
  "forward_wall_s" is NaN without a wall clock).

A column that breaks its kind makes the batch "bad_value" (`check_rows`: the first reason
found, t_s first). The derived topics (/relative, /radio) have no rules: no process
publishes them (the recorder drops them as "derived_topic").
"""

from __future__ import annotations

import numpy as np

from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.procs.options import PROCESS_CODE, RADIO_USED_COLUMNS

__all__ = ["COUNT_MAX", "RADIO_USED", "RULES", "T_SLACK_S", "check_rows", "in_order"]

T_SLACK_S = 1.0  # a row's t_s may pass the run's duration by this much at most
COUNT_MAX = float(2**53)  # the largest whole number float64 holds exactly
RADIO_USED = "radio_used"  # the rules' name of the controllers' radio-use rows

_VEHICLES = (1.0, 2.0)  # /failsafe and /params "vehicle": 1 quadrotor, 2 UGV


def _param_limits() -> dict[float, int]:
    from tandem.sitl.procs.vehicle_params import PARAMS, VEHICLE_CODE

    return {float(VEHICLE_CODE[v]): len(PARAMS[v]) for v in PARAMS}


def _rules() -> dict[str, tuple]:
    from tandem.analysis.logformat.schema import PHASE_APPROACH, PHASE_DESCENT, PHASE_LANDED
    from tandem.comms.radio import DELIVERED, DROPPED, LATE, OUTAGE
    from tandem.vehicles.landing import (
        EVENT_ABORT,
        EVENT_BELOW_DECK,
        EVENT_DESCENT,
        EVENT_TOUCHDOWN,
    )

    phases = (float(PHASE_APPROACH), float(PHASE_DESCENT), float(PHASE_LANDED))
    special = {
        "/quad/state": {"landed": (0.0, 1.0)},
        # (the quad-sim, which takes the UGV's true pose from these rows, drops one that is
        # not finite: the deck contact cannot use it)
        "/ugv/state": dict.fromkeys(("X_m", "Y_m", "heading_rad"), "finite"),
        "/quad/command": {"phase": phases},
        "/radio/link": {"direction": (0.0, 1.0), "due_s": "finite", "forward_wall_s": "real",
                        "status": tuple(map(float, (DELIVERED, LATE, DROPPED, OUTAGE)))},
        "/mavlink": {"process": tuple(float(c) for c in sorted(PROCESS_CODE.values())),
                     **dict.fromkeys(("tx", "rx", "rx_bad", "rx_stale", "rx_foreign"),
                                     "count")},
        "/failsafe": {"vehicle": _VEHICLES, "state": (0.0, 1.0, 2.0), "peer_age_s": "real"},
        "/landing": {"event": tuple(map(float, (EVENT_DESCENT, EVENT_ABORT, EVENT_TOUCHDOWN))),
                     "est_error_m": "real", "aborts": "count"},
        "/params": {"step": "count", "vehicle": _VEHICLES, "param_index": "count",
                    "old_value": "finite", "new_value": "finite"},
        "/contact": {"event": tuple(map(float, (EVENT_TOUCHDOWN, EVENT_BELOW_DECK)))},
    }  # fmt: skip
    out: dict[str, tuple] = {}
    for name, topic in TOPICS.items():
        if name in ("/relative", "/radio"):  # derived by the recorder: never taken
            continue
        cols = special.get(name, {})
        out[name] = ("time", *(cols.get(c, "real") for c in topic.fields))
    out[RADIO_USED] = ("time", *("finite" for _ in RADIO_USED_COLUMNS[1:]))
    return out


RULES: dict[str, tuple] = _rules()
_PARAM_LIMITS = _param_limits()
_PARAM_VEHICLE = TOPICS["/params"].columns.index("vehicle")
_PARAM_INDEX = TOPICS["/params"].columns.index("param_index")


def check_rows(name: str, rows: np.ndarray, t_max: float) -> str:
    """The empty string if every row of `rows` (n, the columns of `name`: a topic of
    `RULES` or `RADIO_USED`) keeps its rules, else the first reason: "bad_time" or
    "bad_value"."""
    t = rows[:, 0]
    if not np.all((t >= 0.0) & (t <= t_max)):  # (NaN fails both)
        return "bad_time"
    for col, kind in enumerate(RULES[name]):
        if kind in ("time", "real"):
            continue
        v = rows[:, col]
        if kind == "finite":
            ok = np.isfinite(v)
        elif kind == "count":
            ok = (v >= 0.0) & (v <= COUNT_MAX) & (np.floor(v) == v)
        else:  # codes
            ok = np.isin(v, kind)
        if not np.all(ok):
            return "bad_value"
    if name == "/params":  # the index within its vehicle's table
        vehicle = rows[:, _PARAM_VEHICLE]  # (1 or 2: checked above)
        limit = np.where(vehicle == _VEHICLES[0], _PARAM_LIMITS[_VEHICLES[0]],
                         _PARAM_LIMITS[_VEHICLES[1]])  # fmt: skip
        if not np.all(rows[:, _PARAM_INDEX] < limit):
            return "bad_value"
    return ""


def in_order(steps: np.ndarray, last: int | None, jump: int, first_max: int) -> bool:
    """Whether a batch of a stream's rows, `steps` (their rint(t_s · rate), in the order
    received), can be the stream's next: each step after the one before by 1 .. jump, the
    first after the stream's `last` by 1 .. jump (a batch lost on the way leaves a gap),
    or, the stream's first batch (last None), at most `first_max`. (A row of a step not
    after the last is a repeat or another writer's; one far ahead would, taken, shut out
    every row of the stream up to it.)"""
    if not len(steps):
        return True
    step = np.diff(steps)
    if np.any(step <= 0) or np.any(step > jump):
        return False
    return bool(steps[0] <= first_max if last is None else 0 < steps[0] - last <= jump)
