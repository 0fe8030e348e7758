"""Benchmark: the peak resident memory of `tandem run SCENARIO --inprocess --duration D`.

Run by hand:  python tests/benchmarks/bench_memory.py [--durations 120 3600] [--baseline REV]

For each duration, the whole command of this checkout and, beside it, of the revision
REV (default c8aee16, the last one that kept every row of every topic; '' for none) run
from a temporary git worktree. Prints the peak RSS (`ru_maxrss` of the command as
`os.wait4` reports it: the largest of the process and of its reaped children, e.g. the log
writer's process; what `/usr/bin/time -v` calls "Maximum resident set size") and the wall
time. A 3600 s run of REV needs several GB and minutes. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline import Revision


def peak_rss(rev: Revision, scenario: str, duration_s: float, out: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall s) of one `tandem run SCENARIO --inprocess --duration D`."""
    cmd = rev.cmd("run", scenario, "--inprocess", "--duration", repr(duration_s), "--out",
                  str(out), "--force", "--quiet")  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=rev.cwd, env=rev.env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stderr.close()
    if proc.returncode != 0:
        raise SystemExit(f"{rev.label}: run failed ({proc.returncode}): {err[-2000:]!r}")
    return usage.ru_maxrss / 1024.0, wall  # ru_maxrss is in KiB on Linux


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--durations", type=float, nargs="+", default=[120.0, 3600.0])
    ap.add_argument("--baseline", default="c8aee16", help="revision to compare ('' for none)")
    args = ap.parse_args()
    revs = [Revision(None)] + ([Revision(args.baseline)] if args.baseline else [])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for duration in args.durations:
                for k, rev in enumerate(revs):
                    mb, wall = peak_rss(rev, args.scenario, duration, Path(tmp) / f"r{k}")
                    print(f"{duration:g} s: peak RSS {mb:8.1f} MB  wall {wall:7.2f} s  "
                          f"{rev.label}", flush=True)  # fmt: skip
    finally:
        for rev in revs:
            rev.close()


if __name__ == "__main__":
    main()
