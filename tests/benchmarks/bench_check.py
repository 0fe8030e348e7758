"""Benchmark: `tandem check` on a 120 s, 1 kHz log (target ≤ 5 s wall).

Run by hand:  python tests/benchmarks/bench_check.py [--log run.mcap] [--repeat N]
Without --log, writes `seed-delay-1s` with `tandem run ... --inprocess` into a
temporary folder first. Prints, per repeat and as medians: reading every topic,
reading the topics the check needs, the check itself, and the whole `tandem check`
command in a fresh process (imports included). Not collected by pytest.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="an existing run.mcap (default: write one)")
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from tandem.analysis.check import CHECK_TOPICS, check_run
    from tandem.analysis.logformat.reader import read_log

    with tempfile.TemporaryDirectory() as tmp:
        log = args.log
        if log is None:
            out = Path(tmp) / "run"
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "tandem.sitl.cli.main",
                    "run",
                    args.scenario,
                    "--inprocess",
                    "--out",
                    str(out),
                    "--quiet",
                ],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            log = out / "run.mcap"
        size_mb = log.stat().st_size / 1e6
        rows = {"read all topics": [], "read check topics": [], "check": [], "tandem check": []}
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            full = read_log(log)
            rows["read all topics"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            part = read_log(log, CHECK_TOPICS)
            rows["read check topics"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            result = check_run(part)
            rows["check"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "tandem.sitl.cli", "check", str(log)],
                stdout=subprocess.DEVNULL,
                check=False,
            )
            rows["tandem check"].append(time.perf_counter() - t0)
        n = sum(tt.count for tt in full.topics.values())
        print(f"log {log}: {size_mb:.1f} MB, {n} messages, {full.max_time_s:g} s")
        print(f"verdict {result.verdict}")
        for name, times in rows.items():
            each = " ".join(f"{t:.3f}" for t in times)
            print(f"{name:<18} median {statistics.median(times):6.3f} s   ({each})")
        total = statistics.median(rows["tandem check"])
        print(f"target ≤ 5 s for `tandem check`: {'met' if total <= 5.0 else 'MISSED'}")


if __name__ == "__main__":
    main()
