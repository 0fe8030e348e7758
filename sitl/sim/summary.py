"""The summary of a run (summary.json and `--json`): the same keys for every engine."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from tandem.analysis.envelope import envelope_rate
from tandem.analysis.logformat.reader import column
from tandem.analysis.trend import classify_trend

if TYPE_CHECKING:
    from tandem.sitl.sim.engine import RunRecord

__all__ = ["summarize"]


def summarize(rec: RunRecord, log_path: str | None) -> dict:
    """Summary dict of a `RunRecord` (see the README for each key)."""
    sc = rec.scenario
    rows = rec.rows
    t = column(rows, "/relative", "t_s")
    exy = column(rows, "/relative", "exy_m")
    half = t >= 0.5 * t[-1]
    # trend of the error envelope before any touchdown, over the second half of that span
    t_free = rec.touchdown_time_s if rec.touchdown_time_s is not None else t[-1]
    free = t <= t_free
    window = max(20.0, 5.0 * sc.delay_s)
    fit = envelope_rate(t[free], exy[free], window, t_start_s=0.5 * t_free)
    rate = None if fit is None else fit.rate_per_s
    # (`tandem.analysis.trend`); no rate: the run landed, or is too short to tell
    trend = classify_trend(rate, diverged=rec.diverged)
    if trend is None:
        trend = "landed" if rec.touchdown_time_s is not None else "too short to tell"
    end = rec.end_time_s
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
        "final_xy_error_m": float(exy[-1]),
        "max_xy_error_m": float(np.max(exy)),
        "rms_xy_error_m": float(np.sqrt(np.mean(exy**2))),
        "rms_xy_error_second_half_m": float(np.sqrt(np.mean(exy[half] ** 2))),
        "error_envelope_rate_per_s": rate,
        "trend": trend,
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
        "log": log_path,
    }
