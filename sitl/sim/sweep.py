"""Delay sweeps: a scenario run by the in-process engine at each delay (and seed), the
error's observed decay rate against the rightmost characteristic root.

Landing is disabled in every run (timed trigger, descent at 1e9 s) so that the error is
never frozen by a touchdown and its decay can be fitted over the whole run. A sweep
writes OUT/sweep.csv (one row a run, `SWEEP_FIELDS`) and OUT/sweep.png.
"""

from __future__ import annotations

import csv
import dataclasses
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tandem.analysis.error_observation import observe_error
from tandem.analysis.plots import plot_sweep
from tandem.analysis.prediction import Predicted, predict
from tandem.analysis.roots import rightmost_roots
from tandem.sitl.scenario import Scenario, with_overrides
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.joint import rfde_matrices

__all__ = [
    "LANDING_DISABLED",
    "SWEEP_FIELDS",
    "SweepPlan",
    "SweepResult",
    "empirical_limit",
    "plan_sweep",
    "run_sweep",
    "sweep_scenario",
]

LANDING_DISABLED = "disabled (timed trigger, descent at 1e9 s)"

# sweep.csv's columns, in order (a None value is written as an empty field)
SWEEP_FIELDS = (
    "delay_s",
    "seed",
    "observed_decay_rate_per_s",
    "predicted_real_part_per_s",
    "predicted_stable",
    "observed_stable",
    "observed_trend",
    "final_xy_error_m",
    "landed",
    "rate_source",
    "fit_decay_rate_per_s",
    "fit_frequency_rad_s",
    "fit_r_squared",
    "envelope_rate_per_s",
    "predicted_frequency_rad_s",
    "max_xy_error_m",
    "diverged",
    "end_time_s",
    "wall_s",
)


@dataclass(frozen=True)
class SweepPlan:
    """The runs of a sweep: the base scenario, and one scenario per (delay, seed)."""

    base: Scenario
    delays_s: tuple[float, ...]
    seeds: tuple[int, ...]
    scenarios: tuple[Scenario, ...]  # delay-major: every seed of the first delay, ...


@dataclass(frozen=True)
class SweepResult:
    """What a sweep found and wrote; runs: one dict a run, keys as `SWEEP_FIELDS`."""

    plan: SweepPlan
    predicted_margin_s: float
    empirical_limit_s: float | None
    first_unstable_delay_s: float | None
    csv_path: Path
    png_path: Path
    runs: tuple[dict, ...]

    def to_dict(self) -> dict:
        """JSON-ready summary (the runs in full)."""
        p = self.plan
        return {
            "scenario": p.base.name,
            "delays_s": list(p.delays_s),
            "seeds": list(p.seeds),
            "duration_s": p.scenarios[0].duration_s,
            "landing": LANDING_DISABLED,
            "predicted_margin_s": self.predicted_margin_s,
            "empirical_limit_s": self.empirical_limit_s,
            "first_unstable_delay_s": self.first_unstable_delay_s,
            "csv": str(self.csv_path),
            "png": str(self.png_path),
            "runs": list(self.runs),
        }


def sweep_scenario(
    sc: Scenario, delay_s: float, seed: int, duration_s: float | None = None
) -> Scenario:
    """The scenario at this delay and seed with landing disabled (checked by with_overrides)."""
    out = with_overrides(sc, delay_s=delay_s, duration_s=duration_s, seed=seed)
    landing = dataclasses.replace(out.landing, trigger="timed", descent_time_s=1e9)
    return dataclasses.replace(out, landing=landing)


def plan_sweep(
    base: Scenario, delays_s: Sequence[float], seed_count: int, duration_s: float | None = None
) -> SweepPlan:
    """Seeds 1..seed_count at every delay; seed 1 only when neither noise nor wind is on
    (every seed gives the same run). Raises ScenarioError for a delay the scenario rejects.
    """
    seeds = tuple(range(1, seed_count + 1)) if base.noise_on or base.wind_on else (1,)
    scs = tuple(sweep_scenario(base, d, s, duration_s) for d in delays_s for s in seeds)
    return SweepPlan(base, tuple(delays_s), seeds, scs)


def _run_one(job: tuple[Scenario, float]) -> dict:
    """Worker: one run (scenario, predicted transient in s) and its observed error."""
    sc, transient_s = job
    wall0 = time.perf_counter()
    rec = run_inprocess(sc)
    obs = observe_error(rec.rows, transient_s=transient_s, noisy=sc.noise_on or sc.wind_on)
    fit = obs.fit
    trend = obs.trend or "unknown"
    return {
        "delay_s": sc.delay_s,
        "seed": sc.seed,
        "observed_decay_rate_per_s": obs.rate_per_s,
        "rate_source": obs.rate_source,
        "fit_decay_rate_per_s": None if fit is None else fit.decay_rate_per_s,
        "fit_frequency_rad_s": None if fit is None else fit.frequency_rad_s,
        "fit_r_squared": None if fit is None else fit.r_squared,
        "envelope_rate_per_s": obs.envelope_rate_per_s,
        "observed_trend": trend,
        "observed_stable": trend in ("converging", "steady"),
        "final_xy_error_m": obs.final_xy_error_m,
        "max_xy_error_m": obs.max_xy_error_m,
        "diverged": obs.diverged,
        "landed": obs.landed,
        "end_time_s": rec.end_time_s,
        "wall_s": time.perf_counter() - wall0,
    }


def empirical_limit(rows: Sequence[dict]) -> tuple[float | None, float | None]:
    """(last, first_bad): the largest swept delay up to which every run (all seeds, all
    smaller delays) is converging or steady, and the smallest delay with a run that is not.

    last is None when already the smallest delay fails; first_bad None when none fails.
    """
    delays = sorted({r["delay_s"] for r in rows})
    last = None
    for d in delays:
        if all(r["observed_stable"] for r in rows if r["delay_s"] == d):
            last = d
        else:
            return last, d
    return last, None


def _collect(results: Iterable[dict], on_run: Callable[[dict], None] | None) -> list[dict]:
    rows = []
    for row in results:
        rows.append(row)
        if on_run is not None:
            on_run(row)
    return rows


def _run_all(
    jobs: list[tuple[Scenario, float]], workers: int, on_run: Callable[[dict], None] | None
) -> list[dict]:
    if workers == 1 or len(jobs) == 1:
        return _collect(map(_run_one, jobs), on_run)
    with multiprocessing.get_context("fork").Pool(min(workers, len(jobs))) as pool:
        return _collect(pool.imap_unordered(_run_one, jobs), on_run)


def _write_csv(rows: Sequence[dict], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SWEEP_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in SWEEP_FIELDS})
    return path


def _predicted_curve(K: np.ndarray, delays_s: Sequence[float]) -> tuple[np.ndarray, list[float]]:
    """The rightmost root's real part (1/s) on 121 delays spanning the swept ones."""
    lo, hi = min(delays_s), max(delays_s)
    d_fine = np.linspace(lo, hi, 121) if hi > lo else np.array([lo])
    A0, A1 = rfde_matrices(K)
    return d_fine, [rightmost_roots(A0, A1, float(d), count=1)[0].root.real for d in d_fine]


def run_sweep(
    plan: SweepPlan,
    out_dir: Path,
    *,
    workers: int = 2,
    on_run: Callable[[dict], None] | None = None,
) -> SweepResult:
    """Run the plan (forked worker processes), write out_dir/sweep.csv and sweep.png.

    out_dir must exist. on_run is called with each run's row as it finishes (in finishing
    order); the result's runs are sorted by delay and seed.
    """
    K = plan.base.design.gain
    preds: dict[float, Predicted] = {d: predict(K, d) for d in plan.delays_s}
    jobs = [(sc, preds[sc.delay_s].transient_s) for sc in plan.scenarios]
    rows = _run_all(jobs, workers, on_run)
    rows.sort(key=lambda r: (r["delay_s"], r["seed"]))
    for r in rows:
        p = preds[r["delay_s"]]
        r["predicted_real_part_per_s"] = p.rightmost_root.real
        r["predicted_frequency_rad_s"] = p.rightmost_root.imag
        r["predicted_stable"] = p.stable
    margin = preds[plan.delays_s[0]].delay_margin_s
    limit = empirical_limit(rows)
    csv_path = _write_csv(rows, out_dir / "sweep.csv")
    curve = _predicted_curve(K, plan.delays_s)
    png = plot_sweep(rows, curve, margin, limit, out_dir / "sweep.png", plan.base.name)
    return SweepResult(plan, margin, limit[0], limit[1], csv_path, png, tuple(rows))
