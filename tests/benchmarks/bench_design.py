"""Benchmark of `tandem design` (a script; pytest does not collect it).

    python tests/benchmarks/bench_design.py [--runs 3]

Prints the wall time of `tandem design --delay 6.2` and `--delay 1` as whole commands
(a fresh interpreter each, imports included), the median of `--runs`, and the design's
own search time from its --json report. Acceptance (issue 12): at most 10 s each.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    for delay in ("6.2", "1"):
        walls, searches = [], []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-m", "tandem.sitl.cli", "design", "--delay", delay, "--json"],
                capture_output=True, text=True, check=True,
            )  # fmt: skip
            walls.append(time.perf_counter() - t0)
            report = json.loads(proc.stdout)
            searches.append(report["wall_time_s"])
        d = report["design"]
        print(
            f"tandem design --delay {delay}: median {statistics.median(walls):.2f} s "
            f"(runs {', '.join(f'{w:.2f}' for w in walls)}; "
            f"search {statistics.median(searches):.2f} s); "
            f"margin {d['delay_margin_s']:.4g} s, rightmost root {d['rightmost_per_s']:.4f} /s, "
            f"wander {d['wander']['rms_m']:.4f} m"
        )


if __name__ == "__main__":
    main()
