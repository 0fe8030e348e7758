"""Acceptance runs of the delay-aware design (issue 12; a script, pytest does not collect it).

    python tests/benchmarks/design_acceptance.py [--parts landing w20 wander] [--workers 2]

In-process runs (`run_inprocess`), the design swapped in with dataclasses.replace, on
both cores (multiprocessing fork):

1. landing: `tandem design --delay 6.2`'s K (`delay_aware_design(6.2)`, section IV's
   wander model, the default LQR start) and the default LQR on seed-delay-6.2s (noise,
   wind, drag, the safe landing rule), seeds 1–5, 300 s: touchdown time per seed, landed
   inside the footprint (acceptance ≥ 4 of 5), below deck outside the footprint (must be
   0), descents and aborts, the peak tilt; and `tandem check`'s predicted and observed
   wander of each run (the check's settled window, `tandem.analysis.check`).
2. w20: `tandem design --delay 1`'s K and the default on seed-delay-1s for W20 = 0, 2.5,
   5, 10, 15 kt (`DrydenParams.w20_mps`), seeds 1–5, 120 s, the safe rule: the worst RMS
   xy error over 60–120 s, touchdowns, below deck outside (acceptance: the designed K
   lands in at least as many seeds as the default in every row).
3. wander: predicted vs observed stationary wander, `tests/benchmarks/wander_check.py`
   (its main, seeds 1–5, 300 settled seconds; landing disabled).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from tandem.analysis.check import CHECK_TOPICS, check_run
from tandem.analysis.logformat.reader import RunLog
from tandem.sitl.scenario import load_scenario, with_overrides
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.design import from_gains, lqr_design
from tandem.vehicles.wind import _KT

SEEDS = (1, 2, 3, 4, 5)
W20_KT = (0.0, 2.5, 5.0, 10.0, 15.0)
LANDING_S = 300.0
W20_S = 120.0


def _run_log(rec) -> RunLog:
    sc = rec.scenario
    return RunLog(path="<memory>", scenario=sc.to_dict(), design=sc.design.to_dict(),
                  engine={"engine": rec.engine}, rows=rec.rows, topics={}, truncated=False,
                  last_time_s=rec.end_time_s, max_time_s=rec.end_time_s)  # fmt: skip


def _aggressiveness(rows) -> tuple[float, float]:
    """Peak tilt √(φ² + θ²) (°) after the first 5 s (the start's 10°, 10° excluded), and
    the peak of |u1| (thrust per mass, m/s²): what a real vehicle would have to deliver
    (the SITL's plant has no saturation)."""
    qs = rows["/quad/state"]
    after = qs[qs[:, 0] >= 5.0]
    tilt = float(np.degrees(np.max(np.hypot(after[:, 7], after[:, 9]))))  # φ, θ columns
    cmd = rows["/quad/command"]
    return tilt, float(np.max(np.abs(cmd[:, 1])))


def _landing_job(job):
    name, K, seed = job
    sc = with_overrides(load_scenario("seed-delay-6.2s"), duration_s=LANDING_S, seed=seed)
    sc = dataclasses.replace(sc, design=from_gains(K))
    t0 = time.perf_counter()
    rec = run_inprocess(sc, keep=CHECK_TOPICS)
    wall = time.perf_counter() - t0
    tilt, thrust = _aggressiveness(rec.rows)
    res = check_run(_run_log(rec))
    rel = rec.rows["/relative"]
    return {
        "design": name, "seed": seed, "touchdown_s": rec.touchdown_time_s,
        "below": rec.below_deck_outside_footprint, "descents": rec.descents,
        "aborts": rec.aborts, "tilt_deg": tilt, "thrust_mps2": thrust, "wall_s": wall,
        "final_exy_m": float(rel[-1, 3]), "verdict": res.verdict,
        "predicted_wander_m": res.predicted_wander_m, "observed_wander_m": res.observed_wander_m,
        "wander_note": next((n for n in res.notes if "wander" in n), ""),
    }  # fmt: skip


def _w20_job(job):
    name, K, kt, seed = job
    base = load_scenario("seed-delay-1s")
    sc = with_overrides(base, duration_s=W20_S, seed=seed)
    sc = dataclasses.replace(sc, design=from_gains(K),
                             wind=dataclasses.replace(sc.wind, w20_mps=kt * _KT))  # fmt: skip
    rec = run_inprocess(sc, keep=("/relative", "/quad/state", "/quad/command"))
    rel = rec.rows["/relative"]
    late = rel[rel[:, 0] >= 60.0]
    rms = float(np.sqrt(np.mean(late[:, 1] ** 2 + late[:, 2] ** 2)))
    tilt, thrust = _aggressiveness(rec.rows)
    return {"design": name, "kt": kt, "seed": seed, "rms_60_120_m": rms,
            "touchdown_s": rec.touchdown_time_s, "below": rec.below_deck_outside_footprint,
            "descents": rec.descents, "aborts": rec.aborts, "tilt_deg": tilt,
            "thrust_mps2": thrust}  # fmt: skip


def _pool_map(fn, jobs, workers):
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        return pool.map(fn, jobs, chunksize=1)


def _fmt(v, spec="{:.1f}", none="—"):
    return none if v is None else spec.format(v)


def landing_part(designs: dict, workers: int) -> bool:
    print(f"\n== seed-delay-6.2s, safe rule, {LANDING_S:g} s, seeds {SEEDS[0]}–{SEEDS[-1]} ==")
    jobs = [(n, K, s) for n, K in designs.items() for s in SEEDS]
    rows = _pool_map(_landing_job, jobs, workers)
    ok = True
    for name in designs:
        mine = [r for r in rows if r["design"] == name]
        print(f"\n{name}:")
        print(f"  {'seed':>4} {'touchdown (s)':>13} {'descents':>8} {'aborts':>6} "
              f"{'below-out':>9} {'tilt° >5 s':>10} {'|u1| m/s²':>9} {'final |e| m':>11} "
              f"{'pred wander':>11} "
              f"{'obs wander':>10}  verdict")  # fmt: skip
        for r in mine:
            print(f"  {r['seed']:>4} {_fmt(r['touchdown_s']):>13} {r['descents']:>8} "
                  f"{r['aborts']:>6} {r['below']!s:>9} {r['tilt_deg']:>10.1f} "
                  f"{r['thrust_mps2']:>9.2f} "
                  f"{r['final_exy_m']:>11.3f} {_fmt(r['predicted_wander_m'], '{:.3f}'):>11} "
                  f"{_fmt(r['observed_wander_m'], '{:.3f}'):>10}  {r['verdict']}")  # fmt: skip
            if r["wander_note"]:
                print(f"       {r['wander_note']}")
        landed = sum(r["touchdown_s"] is not None for r in mine)
        below = sum(r["below"] for r in mine)
        print(f"  landed inside the footprint {landed}/{len(mine)}, below deck outside {below}")
        if name == "designed":
            passed = landed >= 4 and below == 0
            ok &= passed
            verdict = "PASS" if passed else "FAIL"
            print(f"  acceptance (≥ 4 of 5 landed, 0 below-outside): {verdict}")
    return ok


def w20_part(designs: dict, workers: int) -> bool:
    print(f"\n== seed-delay-1s, safe rule, {W20_S:g} s, seeds {SEEDS[0]}–{SEEDS[-1]}, by W20 ==")
    jobs = [(n, K, kt, s) for n, K in designs.items() for kt in W20_KT for s in SEEDS]
    rows = _pool_map(_w20_job, jobs, workers)
    print(f"  {'W20':>6} | {'design':>8} | {'worst RMS 60–120 s':>18} | {'touchdowns':>10} | "
          f"{'below-out':>9} | {'touchdown times (s)':<34} | tilt° >5 s | |u1| m/s²")  # fmt: skip
    ok = True
    for kt in W20_KT:
        landed = {}
        for name in designs:
            mine = [r for r in rows if r["design"] == name and r["kt"] == kt]
            worst = max(r["rms_60_120_m"] for r in mine)
            landed[name] = sum(r["touchdown_s"] is not None for r in mine)
            below = sum(r["below"] for r in mine)
            times = " ".join(_fmt(r["touchdown_s"]) for r in mine)
            tilt = max(r["tilt_deg"] for r in mine)
            thrust = max(r["thrust_mps2"] for r in mine)
            print(f"  {kt:>4g}kt | {name:>8} | {worst:>16.3f} m | {landed[name]:>8}/5 | "
                  f"{below:>9} | {times:<34} | {tilt:10.1f} | {thrust:.2f}")  # fmt: skip
        if "designed" in landed and "default" in landed:
            passed = landed["designed"] >= landed["default"]
            ok &= passed
            print(f"  {'':>6} | acceptance (designed lands ≥ default): "
                  f"{'PASS' if passed else 'FAIL'}")  # fmt: skip
    return ok


def wander_part(seeds) -> None:
    from tests.benchmarks import wander_check

    print("\n== predicted vs observed wander (tests/benchmarks/wander_check.py) ==")
    argv = sys.argv
    sys.argv = [wander_check.__file__, "--seeds", *map(str, seeds)]
    try:
        wander_check.main()
    finally:
        sys.argv = argv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["landing", "w20", "wander"],
                    choices=("landing", "w20", "wander"))  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from tandem.analysis.delay_design import delay_aware_design

    default = lqr_design().gain
    verdicts = []
    t0 = time.perf_counter()
    if "landing" in args.parts:
        r = delay_aware_design(6.2)  # tandem design --delay 6.2
        print(f"tandem design --delay 6.2: margin {r.margin_s:.4g} s, rightmost root "
              f"{r.rightmost_per_s:.4f} /s, predicted wander {r.wander.rms_m:.3f} m")  # fmt: skip
        print(f"  K = {np.array2string(r.K, precision=5)}")
        verdicts.append(("landing", landing_part({"designed": r.K, "default": default},
                                                 args.workers)))  # fmt: skip
    if "w20" in args.parts:
        r = delay_aware_design(1.0)  # tandem design --delay 1
        print(f"\ntandem design --delay 1: margin {r.margin_s:.4g} s, rightmost root "
              f"{r.rightmost_per_s:.4f} /s, predicted wander {r.wander.rms_m:.3f} m")  # fmt: skip
        print(f"  K = {np.array2string(r.K, precision=5)}")
        verdicts.append(("w20", w20_part({"designed": r.K, "default": default}, args.workers)))
    if "wander" in args.parts:
        wander_part(SEEDS)
    print(f"\n{time.perf_counter() - t0:.0f} s wall")
    for name, ok in verdicts:
        print(f"acceptance {name}: {'PASS' if ok else 'FAIL'}")


if __name__ == "__main__":
    main()
