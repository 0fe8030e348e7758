"""Benchmark of the delay-margin methods (a script; pytest does not collect it).

    python tests/benchmarks/bench_margin.py [--runs 2000] [--designs 1000] [--seed 7]

Prints: the median time of one exact margin for the 4-state designs (default LQR and the
paper's three pole sets); the time for the margins of 1000 random stabilizing designs
(random diagonal LQR weights, designs built beforehand and not timed); and the sweep's
time for the same designs at comparable accuracy (brentq-refined, rtol 1e-12), with its
largest deviation from the exact margins.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from tandem.analysis.margin import delay_margin
from tandem.vehicles.design import lqr_design, place_design


def _median_time_s(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _random_designs(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(count):
        q = 10.0 ** rng.uniform(-2.0, 2.0, size=4)
        r = 10.0 ** rng.uniform(-1.0, 4.0, size=2)
        out.append(lqr_design(q, r).rfde())
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2000, help="repetitions for the median")
    ap.add_argument("--designs", type=int, default=1000, help="random designs")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)

    cases = {
        "default LQR (Q=I4, R=1000·I2)": lqr_design().rfde(),
        "place {-1,-2,-3,-4}": place_design([-1, -2, -3, -4]).rfde(),
        "place {-10,...,-40}": place_design([-10, -20, -30, -40]).rfde(),
        "place {-0.1,...,-0.4}": place_design([-0.1, -0.2, -0.3, -0.4]).rfde(),
    }
    print(f"exact margin, median of {args.runs} runs (4 states, 32×32 pencil):")
    for name, (A0, A1) in cases.items():
        delay_margin(A0, A1)  # warm-up
        t = _median_time_s(lambda A0=A0, A1=A1: delay_margin(A0, A1), args.runs)
        m = delay_margin(A0, A1).delay_margin_s
        print(f"  {name:32s} {t * 1e3:7.3f} ms   τ̄ = {m:.6g} s")

    rng = np.random.default_rng(args.seed)
    designs = _random_designs(rng, args.designs)
    t0 = time.perf_counter()
    exact = [delay_margin(A0, A1).delay_margin_s for A0, A1 in designs]
    t_exact = time.perf_counter() - t0
    n_inf = sum(math.isinf(m) for m in exact)
    print(
        f"exact margin, {args.designs} random LQR designs: {t_exact:.3f} s total "
        f"({t_exact / args.designs * 1e3:.3f} ms each; {n_inf} infinite)"
    )

    for points in (2000, 200):
        t0 = time.perf_counter()
        sweep = [delay_margin(A0, A1, "sweep", points=points).delay_margin_s for A0, A1 in designs]
        t_sweep = time.perf_counter() - t0
        dev = max(
            (abs(s - e) / e for s, e in zip(sweep, exact, strict=True) if math.isfinite(e)),
            default=0.0,
        )
        mismatch = sum(math.isinf(s) != math.isinf(e) for s, e in zip(sweep, exact, strict=True))
        print(
            f"sweep ({points} log points, brentq rtol 1e-12), same designs: {t_sweep:.3f} s "
            f"total ({t_sweep / args.designs * 1e3:.3f} ms each); max relative deviation "
            f"from exact {dev:.2e}; finite/infinite disagreements {mismatch}"
        )
    A0, A1 = cases["default LQR (Q=I4, R=1000·I2)"]
    t = _median_time_s(lambda: delay_margin(A0, A1, "sweep"), max(args.runs // 20, 20))
    print(f"sweep (2000 points), default LQR, median: {t * 1e3:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
