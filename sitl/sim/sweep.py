"""Delay sweeps: empirical limits of a scenario over delays × seeds × designs × wind levels.

A *job* is one (τ, seed, design, wind level) of a scenario, run by the in-process engine
twice (`run_job`):

- the *class run*, landing disabled (timed trigger, descent at 1e9 s), so that the tail
  is never frozen by a touchdown: its class (`tail_class`), the tail's rate and
  amplitude, and the RMS wander over the settled tail;
- the *landing run*, the scenario's own landing rule: landed, success (touchdown on the
  deck, never below deck height outside its footprint), time to land. It is stopped at
  its first contact event (the engine's sink sees /contact every `LANDING_FLUSH_STEPS`),
  so a run that lands at 50 s costs 50 s, not the whole duration; one that never lands
  costs as much as the class run. Before its descent starts the landing run is the class
  run step for step (same seed), so the two runs cost at most twice one.

The class of a run comes from the *tail* of the class run (`tandem.analysis.trend.
classify_tail`, the one trend rule of the summary and the check), not from the decay of
the initial transient: the tail starts after the predicted transient, its windows are one
period of the rightmost root, and the rate is fitted over the last half of them (at least
three). "converging" (the envelope decays), "bounded" (neither grows nor decays: a limit
cycle, with its amplitude), "diverging", "diverged" (the engine stopped a run past 1 km),
"undetermined" (fewer than three periods after the transient: the run is too short).
A noise floor is not a limit cycle: the tail of a noisy run (noise or wind) at a delay
the linear analysis calls stable, whose RMS is at most `NOISE_FLOOR_FACTOR` × the
predicted stationary wander (`tandem.analysis.wander`), is "converging" (to its noise
floor; `noise_floor` True) whatever its fitted rate (over three windows the envelope of
noise has a rate of either sign, ±0.015 /s at a 7.7 s period). Past the predicted margin
the origin is unstable, so a bounded tail there is a limit cycle whatever its size.

Per (design, wind, τ) over seeds (`aggregate`): landing success rate, time to land
(median, max over the landings), RMS wander (the RMS over seeds of each run's), the worst
class (converging < bounded < undetermined < diverging < diverged) with the largest
bounded amplitude, beside the predicted margin, rightmost root and wander. Empirical
limits (`empirical_limits`): the largest swept τ up to which every seed at every smaller
delay converges, and the largest up to which every seed is converging or bounded.

Jobs run on Dask distributed (`run_jobs_dask`: a LocalCluster by default, or an existing
scheduler), or serially (`run_jobs_serial`); rows are appended to OUT/sweep.csv (one row a
job, `JOB_FIELDS`) and flushed as each job finishes, so an interrupted sweep leaves a
valid table, and a rerun with the same OUT skips the jobs already in it (same `job_key`).
Then OUT/sweep_summary.csv (`SUMMARY_FIELDS`), OUT/sweep_summary.png and OUT/sweep.png
(observed decay rate vs the rightmost root, the first design and wind level).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import logging
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tandem.analysis.error_observation import observe_error
from tandem.analysis.logformat.schema import EVENT_TOUCHDOWN, TOPICS
from tandem.analysis.prediction import Predicted, predict
from tandem.analysis.trend import classify_tail
from tandem.sitl.scenario import Scenario, ScenarioError, with_overrides
from tandem.sitl.sim.engine import run_inprocess

__all__ = [
    "CLASS_ORDER",
    "JOB_FIELDS",
    "LANDING_DISABLED",
    "NOISE_FLOOR_FACTOR",
    "SUMMARY_FIELDS",
    "Design",
    "Job",
    "JobTable",
    "Limits",
    "SweepError",
    "SweepPlan",
    "SweepResult",
    "aggregate",
    "empirical_limit",
    "empirical_limits",
    "job_key",
    "plan_sweep",
    "run_job",
    "run_jobs_dask",
    "run_jobs_serial",
    "run_sweep",
    "sweep_scenario",
    "tail_class",
]

log = logging.getLogger(__name__)

LANDING_DISABLED = "disabled (timed trigger, descent at 1e9 s)"
NOISE_FLOOR_FACTOR = 3.0  # a bounded tail within 3 × the predicted wander is a noise floor
LANDING_FLUSH_STEPS = 1000  # the landing run's sink sees the rows every 1000 physics steps
CLASS_ORDER = ("converging", "bounded", "undetermined", "diverging", "diverged")  # worst last

# sweep.csv's columns, in order; the first seven are the job's key (`job_key`); a None
# value is written as an empty field. Types for reading back: `_FIELD_TYPES`.
JOB_FIELDS = (
    "scenario", "design", "design_id", "wind_w20_mps", "delay_s", "seed", "duration_s",
    "tail_class", "noise_floor", "tail_rate_per_s", "tail_amplitude_m", "tail_window_s",
    "tail_start_s", "rms_wander_m",
    "landed", "landing_success", "time_to_land_s", "touchdown_offset_m",
    "below_deck_outside_footprint",
    "observed_decay_rate_per_s", "rate_source", "fit_decay_rate_per_s",
    "fit_frequency_rad_s", "fit_r_squared", "final_xy_error_m", "max_xy_error_m",
    "diverged", "end_time_s",
    "predicted_margin_s", "predicted_real_part_per_s", "predicted_frequency_rad_s",
    "predicted_stable", "predicted_wander_m", "wall_s",
)  # fmt: skip
KEY_FIELDS = JOB_FIELDS[:7]

# sweep_summary.csv's columns: one row per (scenario, design, wind level, delay)
SUMMARY_FIELDS = (
    "scenario", "design", "design_id", "wind_w20_mps", "delay_s", "duration_s", "seeds",
    "predicted_margin_s", "predicted_real_part_per_s", "predicted_frequency_rad_s",
    "predicted_stable", "predicted_wander_m",
    "landing_success_rate", "landings", "time_to_land_median_s", "time_to_land_max_s",
    "rms_wander_m", "tail_class", "bounded_amplitude_m", "worst_tail_rate_per_s",
    "classes",
)  # fmt: skip

_FLOATS = {
    "wind_w20_mps", "delay_s", "duration_s", "tail_rate_per_s", "tail_amplitude_m",
    "tail_window_s", "tail_start_s", "rms_wander_m", "time_to_land_s", "touchdown_offset_m",
    "observed_decay_rate_per_s", "fit_decay_rate_per_s", "fit_frequency_rad_s",
    "fit_r_squared", "final_xy_error_m", "max_xy_error_m", "end_time_s",
    "predicted_margin_s", "predicted_real_part_per_s", "predicted_frequency_rad_s",
    "predicted_wander_m", "wall_s",
}  # fmt: skip
_BOOLS = {"noise_floor", "landed", "landing_success", "below_deck_outside_footprint",
          "diverged", "predicted_stable"}  # fmt: skip
_FIELD_TYPES = {k: float if k in _FLOATS else bool if k in _BOOLS else str for k in JOB_FIELDS}
_FIELD_TYPES["seed"] = int


class SweepError(ValueError):
    """A sweep that cannot run: bad input, a table of another sweep, no scheduler."""


# ----------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Design:
    """One gain design of a sweep: a label, K (None: the scenario's own) and its id.

    id: the first 12 hex digits of the SHA-256 of K's repr, so that a changed gains file
    under the same label is not taken for a job already in the table.
    """

    label: str
    K: tuple[tuple[float, ...], ...] | None = None


def _design_id(K: np.ndarray) -> str:
    text = repr([[float(v) for v in row] for row in np.asarray(K, dtype=float)])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Job:
    """One job: the class run's scenario (landing disabled), the landing run's, and what
    the worker needs of the prediction (the tail's windows and the noise floor)."""

    key: tuple  # `job_key` of its row
    scenario: Scenario  # landing disabled
    landing_scenario: Scenario  # the scenario's own landing rule
    design: str
    design_id: str
    wind_w20_mps: float
    period_s: float  # the tail's window: the rightmost root's period (5τ for a real root)
    transient_s: float  # the tail starts here
    predicted: dict  # the predicted_* fields of the row


def sweep_scenario(
    sc: Scenario, delay_s: float, seed: int, duration_s: float | None = None
) -> Scenario:
    """The scenario at this delay and seed with landing disabled (checked by with_overrides).

    A delay-aware design keeps its K (redesign=False): a sweep runs one K over delays.
    """
    out = with_overrides(sc, delay_s=delay_s, duration_s=duration_s, seed=seed, redesign=False)
    landing = dataclasses.replace(out.landing, trigger="timed", descent_time_s=1e9)
    return dataclasses.replace(out, landing=landing)


def _with_design_and_wind(base: Scenario, design: Design, w20: float | None) -> Scenario:
    sc = base
    if design.K is not None:
        from tandem.vehicles.design import DesignError, from_gains

        try:
            sc = dataclasses.replace(sc, design=from_gains(np.asarray(design.K)))
        except DesignError as exc:
            raise ScenarioError(f"design {design.label}: {exc}") from None
    if w20 is not None:
        try:
            wind = dataclasses.replace(sc.wind, w20_mps=float(w20))
        except ValueError as exc:
            raise ScenarioError(f"wind level {w20:g} m/s: {exc}") from None
        sc = dataclasses.replace(sc, wind=wind, wind_on=w20 > 0.0)
    return sc


@dataclass(frozen=True)
class SweepPlan:
    """The jobs of a sweep: design-major, then wind level, delay, seed."""

    base: Scenario
    delays_s: tuple[float, ...]
    seeds: tuple[int, ...]  # of the base scenario (see `plan_sweep`)
    designs: tuple[Design, ...]
    winds_mps: tuple[float | None, ...]  # None: the scenario's own wind
    duration_s: float
    jobs: tuple[Job, ...]

    @property
    def scenarios(self) -> tuple[Scenario, ...]:
        """The class runs' scenarios (landing disabled), in job order."""
        return tuple(j.scenario for j in self.jobs)


def plan_sweep(
    base: Scenario,
    delays_s: Sequence[float],
    seed_count: int,
    duration_s: float | None = None,
    *,
    designs: Sequence[Design] = (Design("scenario"),),
    winds_mps: Sequence[float | None] = (None,),
) -> SweepPlan:
    """Every (design, wind level, delay, seed): seeds 1..seed_count, or seed 1 only when
    neither noise nor wind is on at that wind level (every seed gives the same run).

    designs: Design("scenario") is the scenario's own K; others give K (`from_gains`).
    winds_mps: Dryden w20 levels (m/s): a level > 0 turns wind on at that w20, 0 turns it
    off; None keeps the scenario's. Predictions (margin, rightmost root, wander) are
    computed here, once per (design, wind, delay). Raises ScenarioError for a delay, K or
    wind level the scenario rejects, SweepError for an empty axis.
    """
    if not delays_s or seed_count < 1 or not designs or not winds_mps:
        raise SweepError("a sweep needs at least one delay, seed, design and wind level")
    labels = [d.label for d in designs]
    if len(set(labels)) != len(labels):
        raise SweepError(f"design labels must differ: {labels}")
    jobs = []
    preds: dict[tuple[str, float], Predicted] = {}  # one prediction per (K, delay)
    base_seeds: tuple[int, ...] = ()
    duration = float(base.duration_s if duration_s is None else duration_s)
    for design in designs:
        for w20 in winds_mps:
            sc0 = _with_design_and_wind(base, design, w20)
            K = sc0.design.gain
            did = _design_id(K)
            wind_level = float(sc0.wind.w20_mps) if sc0.wind_on else 0.0
            seeds = tuple(range(1, seed_count + 1)) if sc0.noise_on or sc0.wind_on else (1,)
            if not base_seeds:
                base_seeds = seeds
            model = None
            if sc0.noise_on or sc0.wind_on:
                from tandem.analysis.wander import WanderModel

                model = WanderModel.from_scenario(sc0)
            for d in delays_s:
                if (did, d) not in preds:
                    preds[did, d] = predict(K, d)
                p = preds[did, d]
                wander = None
                if model is not None and p.stable:
                    from tandem.analysis.wander import joint_wander

                    try:
                        wander = float(joint_wander(K, d, model).rms_m)
                    except (ValueError, ArithmeticError) as exc:  # not predicted: no floor
                        log.warning("wander at τ = %g s not predicted: %s", d, exc)
                predicted = {
                    "predicted_margin_s": p.delay_margin_s,
                    "predicted_real_part_per_s": p.rightmost_root.real,
                    "predicted_frequency_rad_s": p.rightmost_root.imag,
                    "predicted_stable": p.stable,
                    "predicted_wander_m": wander,
                }
                period = p.period_s or 5.0 * d
                for s in seeds:
                    sc = sweep_scenario(sc0, d, s, duration)
                    landing = with_overrides(sc0, delay_s=d, duration_s=duration, seed=s,
                                             redesign=False)  # fmt: skip
                    key = job_key({"scenario": base.name, "design": design.label,
                                   "design_id": did, "wind_w20_mps": wind_level,
                                   "delay_s": sc.delay_s, "seed": s,
                                   "duration_s": duration})  # fmt: skip
                    jobs.append(Job(key, sc, landing, design.label, did, wind_level, period,
                                    p.transient_s, predicted))  # fmt: skip
    return SweepPlan(base, tuple(float(d) for d in delays_s), base_seeds, tuple(designs),
                     tuple(winds_mps), duration, tuple(jobs))  # fmt: skip


def job_key(row: dict) -> tuple:
    """A job's identity: (scenario, design, design_id, wind_w20_mps, delay_s, seed,
    duration_s), numbers as floats (int seed), as written and read back by the table."""
    return (str(row["scenario"]), str(row["design"]), str(row["design_id"]),
            float(row["wind_w20_mps"]), float(row["delay_s"]), int(row["seed"]),
            float(row["duration_s"]))  # fmt: skip


# ----------------------------------------------------------------------- jobs


def tail_class(
    t_s: np.ndarray,
    exy_m: np.ndarray,
    *,
    period_s: float,
    transient_s: float,
    diverged: bool = False,
    noisy: bool = False,
    predicted_stable: bool = False,
    predicted_wander_m: float | None = None,
) -> dict:
    """The class of a class run from its tail (see the module docstring): a dict with
    tail_class, noise_floor, tail_rate_per_s, tail_amplitude_m, tail_window_s,
    tail_start_s (the fitted windows' start) and rms_wander_m (the RMS of |e| over them).

    t_s, exy_m: (n,). The trend is `classify_tail`'s (windows of period_s from
    transient_s), a noise floor aside.
    """
    out = {"tail_class": "undetermined", "noise_floor": False, "tail_rate_per_s": None,
           "tail_amplitude_m": None, "tail_window_s": period_s, "tail_start_s": None,
           "rms_wander_m": None}  # fmt: skip
    if diverged:
        out["tail_class"] = "diverged"
        return out
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(exy_m, dtype=float)
    tail = classify_tail(t, e, period_s, t_start_s=transient_s)
    if tail is None:
        return out
    settled = e[t >= tail.t_start_s]
    rms = float(np.sqrt(np.mean(settled**2)))
    floor = (noisy and predicted_stable and predicted_wander_m is not None
             and rms <= NOISE_FLOOR_FACTOR * predicted_wander_m)  # fmt: skip
    out.update(tail_class="converging" if floor else tail.trend, noise_floor=floor,
               tail_rate_per_s=tail.rate_per_s, tail_amplitude_m=tail.amplitude_m,
               tail_start_s=tail.t_start_s, rms_wander_m=rms)  # fmt: skip
    return out


class _LandedError(Exception):
    """Raised by `_ContactSink` to stop a landing run at its first contact event."""


class _ContactSink:
    """An engine sink that keeps the first /contact row and stops the run there."""

    EVENT = TOPICS["/contact"].columns.index("event")
    OFFSET = TOPICS["/contact"].columns.index("offset_m")

    def __init__(self) -> None:
        self.first: np.ndarray | None = None

    def add_rows(self, topic: str, rows: np.ndarray) -> None:
        if topic == "/contact" and rows.shape[0]:
            self.first = rows[0]
            raise _LandedError


def _landing(sc: Scenario) -> dict:
    """The landing run: landed, success, time to land, offset, below deck outside."""
    sink = _ContactSink()
    try:
        rec = run_inprocess(sc, sink=sink, flush_steps=LANDING_FLUSH_STEPS, keep=())
        touchdown, below = rec.touchdown_time_s, rec.below_deck_outside_footprint
        offset = None if rec.touchdown_offset_m is None else math.hypot(*rec.touchdown_offset_m)
    except _LandedError:
        row = sink.first
        hit = int(row[_ContactSink.EVENT]) == EVENT_TOUCHDOWN
        touchdown = float(row[0]) if hit else None
        below = not hit
        offset = float(row[_ContactSink.OFFSET]) if hit else None
    return {"landed": touchdown is not None, "landing_success": touchdown is not None and not below,
            "time_to_land_s": touchdown, "touchdown_offset_m": offset,
            "below_deck_outside_footprint": below}  # fmt: skip


def run_job(job: Job) -> dict:
    """Worker: one job's two runs (class, landing) → its row (keys `JOB_FIELDS`).

    Imports nothing: everything it needs is imported with this module, once per worker.
    """
    wall0 = time.perf_counter()
    sc = job.scenario
    rec = run_inprocess(sc, keep=("/relative",))
    rows = rec.rows
    rel = rows["/relative"]
    noisy = sc.noise_on or sc.wind_on
    obs = observe_error(rows, transient_s=job.transient_s, noisy=noisy, period_s=job.period_s)
    cls = tail_class(rel[:, 0], rel[:, 3], period_s=job.period_s, transient_s=job.transient_s,
                     diverged=rec.diverged, noisy=noisy,
                     predicted_stable=job.predicted["predicted_stable"],
                     predicted_wander_m=job.predicted["predicted_wander_m"])  # fmt: skip
    del rows, rel
    landing = _landing(job.landing_scenario)
    fit = obs.fit
    row = dict(zip(KEY_FIELDS, job.key, strict=True))
    row.update(cls)
    row.update(landing)
    row.update(
        observed_decay_rate_per_s=obs.rate_per_s,
        rate_source=obs.rate_source,
        fit_decay_rate_per_s=None if fit is None else fit.decay_rate_per_s,
        fit_frequency_rad_s=None if fit is None else fit.frequency_rad_s,
        fit_r_squared=None if fit is None else fit.r_squared,
        final_xy_error_m=obs.final_xy_error_m,
        max_xy_error_m=obs.max_xy_error_m,
        diverged=rec.diverged,
        end_time_s=rec.end_time_s,
        **job.predicted,
        wall_s=time.perf_counter() - wall0,
    )
    return row


# ---------------------------------------------------------------------- table


def _cell(v) -> str:
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)


def _parse(name: str, text: str):
    if text == "":
        return None
    kind = _FIELD_TYPES[name]
    if kind is bool:
        if text not in ("True", "False"):
            raise ValueError(f"{name}: {text!r} is not True/False")
        return text == "True"
    return kind(text)


class JobTable:
    """OUT/sweep.csv: the rows of the jobs done, appended and flushed one by one.

    Opening an existing table reads its rows (a last line cut by a kill, or any row that
    does not parse, is dropped and the file rewritten without it); a header other than
    `JOB_FIELDS` is a SweepError (a table of another version: use another OUT).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.rows: dict[tuple, dict] = {}
        if self.path.exists() and self.path.stat().st_size > 0:
            self._load()
        else:
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(JOB_FIELDS)

    def _load(self) -> None:
        with open(self.path, newline="") as f:
            text = f.read()
        lines = text.splitlines(keepends=True)
        header = next(csv.reader(lines[:1]), [])
        if tuple(header) != JOB_FIELDS:
            raise SweepError(f"{self.path}: not a job table of this sweep version (its header "
                             "differs); use another --out")  # fmt: skip
        good, bad = [], 0
        complete = text.endswith("\n")
        body = lines[1:]
        for i, cells in enumerate(csv.reader(body)):
            last_cut = i == len(body) - 1 and not complete
            try:
                if last_cut or len(cells) != len(JOB_FIELDS):
                    raise ValueError("cut or malformed")
                row = {k: _parse(k, c) for k, c in zip(JOB_FIELDS, cells, strict=True)}
                good.append(row)
            except (ValueError, KeyError):
                bad += 1
        for row in good:
            self.rows[job_key(row)] = row
        if bad:
            log.warning("%s: dropped %d cut or malformed rows", self.path, bad)
            tmp = self.path.with_suffix(".csv.tmp")
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(JOB_FIELDS)
                for row in good:
                    w.writerow([_cell(row[k]) for k in JOB_FIELDS])
            os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        """Write the row (one write, flushed and fsynced) and remember it."""
        buf = _Line()
        csv.writer(buf).writerow([_cell(row[k]) for k in JOB_FIELDS])
        with open(self.path, "a", newline="") as f:
            f.write(buf.text)
            f.flush()
            os.fsync(f.fileno())
        self.rows[job_key(row)] = row


class _Line:
    text = ""

    def write(self, s: str) -> None:
        self.text += s


# --------------------------------------------------------------------- running


def run_jobs_serial(jobs: Iterable[Job]) -> Iterable[dict]:
    """The jobs' rows, one after the other in this process (the reference for Dask)."""
    for job in jobs:
        yield run_job(job)


def _reachable(address: str) -> None:
    """SweepError at once when nothing listens at a tcp:// address (Client would retry)."""
    if not address.startswith("tcp://"):
        return
    import socket

    from tandem.comms.address import split_host_port

    try:
        host, port = split_host_port(address[len("tcp://") :], "a Dask scheduler address")
        with socket.create_connection((host, port), timeout=3.0):
            pass
    except (OSError, ValueError) as exc:
        raise SweepError(f"no Dask scheduler at {address}: {exc}") from None


def run_jobs_dask(
    jobs: Sequence[Job], *, workers: int = 2, scheduler: str | None = None
) -> Iterable[dict]:
    """The jobs' rows as they finish, on Dask distributed.

    scheduler None: a LocalCluster of `workers` processes (one thread each, on loopback,
    its dashboard on a free loopback port), closed when the iteration ends or is
    interrupted (Ctrl-C), the jobs not finished cancelled; else the address of a running
    scheduler (`dask scheduler`, workers started with `dask worker ADDRESS` on machines
    where tandem is installed): SweepError when none answers there within 5 s.
    """
    if not jobs:
        return
    from dask.distributed import Client, LocalCluster, as_completed

    if scheduler is None:
        quiet = logging.getLogger("distributed")  # the scheduler's INFO lines, in this process
        if quiet.getEffectiveLevel() < logging.WARNING:
            quiet.setLevel(logging.WARNING)
        cluster = LocalCluster(n_workers=min(workers, len(jobs)), threads_per_worker=1,
                               processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0",  # a free loopback port
                               silence_logs=logging.WARNING)  # fmt: skip
        client_of = lambda: Client(cluster)  # noqa: E731
    else:
        _reachable(scheduler)
        cluster = None
        client_of = lambda: Client(scheduler, timeout="5s")  # noqa: E731
    try:
        try:
            client = client_of()
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepError(f"no Dask scheduler at {scheduler}: {exc}") from None
        with client:
            futures = client.map(run_job, list(jobs), pure=False)
            try:
                for fut in as_completed(futures):
                    yield fut.result()
            finally:
                client.cancel(futures)
    finally:
        if cluster is not None:
            cluster.close()


# ------------------------------------------------------------------ aggregate


def _group(row: dict) -> tuple:
    return (row["scenario"], row["design"], row["design_id"], row["wind_w20_mps"],
            row["duration_s"])  # fmt: skip


def aggregate(rows: Iterable[dict]) -> list[dict]:
    """One dict per (scenario, design, wind level, duration, delay), keys `SUMMARY_FIELDS`,
    sorted by group and delay (see the module docstring)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((*_group(r), r["delay_s"]), []).append(r)
    out = []
    for key in sorted(groups):
        rs = sorted(groups[key], key=lambda r: r["seed"])
        r0 = rs[0]
        times = [r["time_to_land_s"] for r in rs if r["landing_success"]]
        rms = [r["rms_wander_m"] for r in rs if r["rms_wander_m"] is not None]
        worst = max((r["tail_class"] for r in rs), key=CLASS_ORDER.index)
        amps = [r["tail_amplitude_m"] for r in rs
                if r["tail_class"] == "bounded" and r["tail_amplitude_m"] is not None]  # fmt: skip
        rates = [r["tail_rate_per_s"] for r in rs if r["tail_rate_per_s"] is not None]
        out.append({
            "scenario": r0["scenario"], "design": r0["design"], "design_id": r0["design_id"],
            "wind_w20_mps": r0["wind_w20_mps"], "delay_s": r0["delay_s"],
            "duration_s": r0["duration_s"], "seeds": len(rs),
            **{k: r0[k] for k in ("predicted_margin_s", "predicted_real_part_per_s",
                                  "predicted_frequency_rad_s", "predicted_stable",
                                  "predicted_wander_m")},
            "landing_success_rate": sum(bool(r["landing_success"]) for r in rs) / len(rs),
            "landings": len(times),
            "time_to_land_median_s": statistics.median(times) if times else None,
            "time_to_land_max_s": max(times) if times else None,
            "rms_wander_m": float(np.sqrt(np.mean(np.square(rms)))) if rms else None,
            "tail_class": worst,
            "bounded_amplitude_m": max(amps) if amps else None,
            "worst_tail_rate_per_s": max(rates) if rates else None,
            "classes": " ".join(f"{r['seed']}:{r['tail_class']}" for r in rs),
        })  # fmt: skip
    return out


@dataclass(frozen=True)
class Limits:
    """Empirical limits of one (design, wind level): converging_s, the largest swept τ
    up to which every seed at every smaller swept delay converges (None: not even the
    smallest), first_not_converging_s the smallest where one does not (None: none);
    bounded_s, first_unbounded_s the same for converging or bounded."""

    design: str
    wind_w20_mps: float
    predicted_margin_s: float
    converging_s: float | None
    first_not_converging_s: float | None
    bounded_s: float | None
    first_unbounded_s: float | None


def _limit(summary: Sequence[dict], ok: Callable[[str], bool]) -> tuple:
    last = None
    for s in sorted(summary, key=lambda s: s["delay_s"]):
        if not ok(s["tail_class"]):
            return last, s["delay_s"]
        last = s["delay_s"]
    return last, None


def empirical_limits(summary: Sequence[dict]) -> list[Limits]:
    """The `Limits` of each (design, wind level) of the aggregate rows."""
    groups: dict[tuple, list[dict]] = {}
    for s in summary:
        groups.setdefault((s["design"], s["wind_w20_mps"]), []).append(s)
    out = []
    for (design, wind), ss in groups.items():
        conv = _limit(ss, lambda c: c == "converging")
        bnd = _limit(ss, lambda c: c in ("converging", "bounded"))
        out.append(Limits(design, wind, ss[0]["predicted_margin_s"], *conv, *bnd))
    return out


def empirical_limit(rows: Sequence[dict]) -> tuple[float | None, float | None]:
    """(last, first_bad) over job rows of one design and wind level: the largest swept
    delay up to which every run converges (bounded does not), and the first where one
    does not; see `Limits`."""
    lim = empirical_limits(aggregate(rows))
    return (lim[0].converging_s, lim[0].first_not_converging_s) if lim else (None, None)


# ---------------------------------------------------------------------- sweep


@dataclass(frozen=True)
class SweepResult:
    """What a sweep found and wrote: rows (one dict a job, `JOB_FIELDS`, sorted), the
    aggregate (`SUMMARY_FIELDS`), limits per (design, wind), files, jobs run and resumed."""

    plan: SweepPlan
    rows: tuple[dict, ...]
    summary: tuple[dict, ...]
    limits: tuple[Limits, ...]
    csv_path: Path
    summary_csv_path: Path
    png_path: Path
    summary_png_path: Path
    jobs_run: int
    jobs_resumed: int
    wall_s: float

    def to_dict(self) -> dict:
        """JSON-ready: the plan, limits, files and the aggregate (job rows are in the CSV)."""
        p = self.plan
        return {
            "scenario": p.base.name,
            "delays_s": list(p.delays_s),
            "seeds": list(p.seeds),
            "designs": [d.label for d in p.designs],
            "wind_w20_mps": list(p.winds_mps),
            "duration_s": p.duration_s,
            "class_run_landing": LANDING_DISABLED,
            "limits": [dataclasses.asdict(lim) for lim in self.limits],
            "jobs": len(p.jobs),
            "jobs_run": self.jobs_run,
            "jobs_resumed": self.jobs_resumed,
            "wall_s": self.wall_s,
            "csv": str(self.csv_path),
            "summary_csv": str(self.summary_csv_path),
            "png": str(self.png_path),
            "summary_png": str(self.summary_png_path),
            "summary": list(self.summary),
        }


def _write_csv(rows: Sequence[dict], fields: Sequence[str], path: Path) -> Path:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for r in rows:
            w.writerow([_cell(r[k]) for k in fields])
    os.replace(tmp, path)
    return path


def run_sweep(
    plan: SweepPlan,
    out_dir: Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    serial: bool = False,
    on_row: Callable[[dict, int, int], None] | None = None,
) -> SweepResult:
    """Run the plan's jobs not yet in out_dir/sweep.csv and write the summary and figures.

    out_dir must exist. serial: in this process (no Dask); else `run_jobs_dask` with
    workers / scheduler. on_row(row, done, total) is called as each job's row is in the
    table (done counts resumed jobs). An interruption (KeyboardInterrupt) propagates after
    the cluster is closed; the table then holds every job finished so far.
    """
    wall0 = time.perf_counter()
    table = JobTable(out_dir / "sweep.csv")
    wanted = {j.key for j in plan.jobs}
    todo = [j for j in plan.jobs if j.key not in table.rows]
    resumed = len(plan.jobs) - len(todo)
    done = resumed
    rows_iter = run_jobs_serial(todo) if serial else run_jobs_dask(
        todo, workers=workers, scheduler=scheduler)  # fmt: skip
    for row in rows_iter:
        table.append(row)
        done += 1
        if on_row is not None:
            on_row(row, done, len(plan.jobs))
    rows = sorted((r for k, r in table.rows.items() if k in wanted), key=job_key)
    summary = aggregate(rows)
    limits = empirical_limits(summary)
    summary_csv = _write_csv(summary, SUMMARY_FIELDS, out_dir / "sweep_summary.csv")
    from tandem.analysis.plots import plot_sweep, plot_sweep_summary

    first = [r for r in rows if _group(r) == _group(rows[0])] if rows else []
    lim0 = (limits[0].converging_s, limits[0].first_not_converging_s) if limits else (None, None)
    margin0 = first[0]["predicted_margin_s"] if first else math.inf
    curve = {r["delay_s"]: r["predicted_real_part_per_s"] for r in first}  # the swept delays
    d_sorted = sorted(curve)
    png = plot_sweep(first, (np.array(d_sorted), [curve[d] for d in d_sorted]), margin0, lim0,
                     out_dir / "sweep.png", plan.base.name)  # fmt: skip
    summary_png = plot_sweep_summary(summary, [dataclasses.asdict(x) for x in limits],
                                     out_dir / "sweep_summary.png", plan.base.name)  # fmt: skip
    return SweepResult(plan, tuple(rows), tuple(summary), tuple(limits), table.path,
                       summary_csv, png, summary_png, len(todo), resumed,
                       time.perf_counter() - wall0)  # fmt: skip
