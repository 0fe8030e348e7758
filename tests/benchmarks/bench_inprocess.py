"""Benchmark: `tandem run seed-delay-1s --inprocess` for 120 s, the whole command
(start-up, simulation, every step of every topic into the MCAP log), target ≤ 2.5 s.

Run by hand:  python tests/benchmarks/bench_inprocess.py [--repeat N] [--baseline REV]
Prints each repeat's wall time and the median, for this checkout and, beside it, for
the revision REV (default 641505e, the last commit before the controller interface)
run from a temporary git worktree. Also the simulation loop alone (no log) in this
process. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline import Revision

TARGET_S = 2.5


def whole_command_s(rev: Revision, scenario: str, out: Path) -> float:
    """Wall time of one `tandem run SCENARIO --inprocess` of that revision."""
    cmd = rev.cmd("run", scenario, "--inprocess", "--out", str(out), "--force", "--quiet")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=rev.cwd, env=rev.env, capture_output=True, text=True,
                          check=False)  # fmt: skip
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{rev.label}: run failed: {proc.stderr[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--baseline", default="641505e", help="revision to compare ('' for none)")
    args = ap.parse_args()
    revs = [Revision(None)] + ([Revision(args.baseline)] if args.baseline else [])
    medians = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(args.repeat):  # interleaved, so load changes hit both alike
                for k, rev in enumerate(revs):
                    wall = whole_command_s(rev, args.scenario, Path(tmp) / f"r{k}")
                    medians.setdefault(rev.label, []).append(wall)
                    print(f"run {i}: {rev.label}: {wall:.2f} s")
    finally:
        for rev in revs:
            rev.close()
    for label, walls in medians.items():
        print(f"median {statistics.median(walls):.2f} s  {label}")
    print(f"target <= {TARGET_S} s for this checkout")
    from tandem.sitl.scenario import load_scenario
    from tandem.sitl.sim.engine import run_inprocess

    sc = load_scenario(args.scenario)
    t0 = time.perf_counter()
    run_inprocess(sc)
    print(f"simulation loop alone (no log, this checkout): {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
