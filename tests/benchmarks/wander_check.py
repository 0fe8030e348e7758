"""Predicted vs observed stationary wander (a script; pytest does not collect it).

    python tests/benchmarks/wander_check.py [--seeds 1 2 3 4 5] [--hold-s 300]
                                            [--designs default designed]

For the scenario seed-delay-1s (noise, Dryden gusts and drag on, τ = 1 s) with landing
disabled (the timed trigger, its descent time beyond the run), for the default LQR and
the delay-aware design (`tandem.analysis.delay_design.delay_aware_design` at τ = 1 s,
balanced): the predicted RMS of the horizontal error e1 (`tandem.analysis.wander`) and
the RMS observed in in-process runs over their settled part, per seed and pooled
(the RMS over every settled sample of every seed). The settled part starts once the
initial error (|e1(0)| ≈ 5.8 m) has decayed below 1 % of the predicted RMS at the
rightmost root's rate (at least 20 s); each run then lasts `--hold-s` more seconds.
Acceptance (issue 12): the pooled observed RMS within 25 % of the prediction.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from tandem.analysis.roots import rightmost_roots
from tandem.analysis.wander import WanderModel, joint_wander
from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.design import lqr_design
from tandem.vehicles.joint import rfde_matrices

_SCENARIO = "seed-delay-1s"
_TOLERANCE = 0.25


def _scenario_file(folder: Path, K: np.ndarray, seed: int, duration_s: float) -> Path:
    base = load_scenario(_SCENARIO)
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in K)
    text = f"""name = "{_SCENARIO}-hover"
description = "{_SCENARIO} with landing disabled (wander check)"

[run]
delay_s = {base.delay_s!r}
duration_s = {duration_s!r}
seed = {seed}

[environment]
noise = {str(base.noise_on).lower()}
wind = {str(base.wind_on).lower()}
drag = {str(base.drag_on).lower()}

[design]
method = "given"
K = [{rows}]

[landing]
trigger = "timed"
descent_time_s = {10.0 * duration_s!r}
"""
    path = folder / f"hover-{seed}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _observed(K: np.ndarray, seed: int, settle_s: float, duration_s: float, folder: Path):
    sc = load_scenario(_scenario_file(folder, K, seed, duration_s))
    rec = run_inprocess(sc, keep=("/relative",))
    rel = rec.rows["/relative"]
    t = rel[:, 0]
    settled = rel[t >= settle_s]
    sq = settled[:, 1] ** 2 + settled[:, 2] ** 2
    return float(np.sum(sq)), len(sq), rec.end_time_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--hold-s", type=float, default=300.0, help="settled seconds per run")
    ap.add_argument("--designs", nargs="+", default=["default", "designed"],
                    choices=("default", "designed"))  # fmt: skip
    args = ap.parse_args()
    sc = load_scenario(_SCENARIO)
    tau = sc.delay_s
    model = WanderModel.from_scenario(sc)
    designs = {}
    if "default" in args.designs:
        designs["default"] = lqr_design().gain
    if "designed" in args.designs:
        from tandem.analysis.delay_design import delay_aware_design

        t0 = time.perf_counter()
        res = delay_aware_design(tau, wander_model=model)
        print(f"delay-aware design at τ = {tau:g} s: {time.perf_counter() - t0:.2f} s, "
              f"margin {res.margin_s:.4g} s")  # fmt: skip
        designs["designed"] = res.K
    e0 = math.hypot(*(np.array(sc.quad_position_m[:2]) - np.array(sc.ugv_position_m)))
    table = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, K in designs.items():
            pred = joint_wander(K, tau, model)
            A0, A1 = rfde_matrices(K)
            alpha = rightmost_roots(A0, A1, tau, count=1)[0].root.real
            settle = max(20.0, math.log(100.0 * e0 / pred.rms_m) / -alpha)
            settle = math.ceil(settle)
            duration = settle + args.hold_s
            print(f"{name}: K = {np.array2string(K, precision=5)}")
            print(f"  rightmost root {alpha:.4f} /s, settled from {settle:g} s, "
                  f"runs of {duration:g} s; predicted RMS {pred.rms_m:.4f} m "
                  f"(± {pred.abs_error_m:.1e} quadrature; x {pred.rms_x_m:.4f}, "
                  f"y {pred.rms_y_m:.4f})")  # fmt: skip
            shares = ", ".join(
                f"{k} {v / pred.rms_m**2:.1%}" for k, v in pred.contributions_m2.items()
            )
            print(f"  variance shares: {shares}")
            sum_sq, count = 0.0, 0
            for seed in args.seeds:
                t0 = time.perf_counter()
                s, n, end = _observed(K, seed, settle, duration, Path(tmp))
                sum_sq += s
                count += n
                rms = math.sqrt(s / n)
                wall = time.perf_counter() - t0
                print(f"  seed {seed}: observed RMS {rms:.4f} m ({rms / pred.rms_m - 1:+.1%}), "
                      f"{n} samples to t = {end:g} s, {wall:.0f} s wall")  # fmt: skip
                sys.stdout.flush()
            pooled = math.sqrt(sum_sq / count)
            table.append((name, pred.rms_m, pooled, pooled / pred.rms_m - 1.0))
    print()
    print(f"{'design':<10} {'predicted (m)':>14} {'observed (m)':>13} {'difference':>11}  within")
    for name, p, o, d in table:
        ok = "yes" if abs(d) <= _TOLERANCE else "NO"
        print(f"{name:<10} {p:14.4f} {o:13.4f} {d:+11.1%}  {ok}")


if __name__ == "__main__":
    main()
