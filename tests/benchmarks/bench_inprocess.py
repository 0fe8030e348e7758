"""Benchmark: the 120 s seed-delay-1s in-process run, log included (target ≤ 4 s wall).

Run by hand:  python tests/benchmarks/bench_inprocess.py [--repeat N]
Prints the wall time of the simulation loop and of the MCAP writing, separately
and together, for each repeat and their median. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from tandem.analysis.logformat.schema import METADATA_SCENARIO
from tandem.analysis.logformat.writer import LogWriter
from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.engine import run_inprocess


class _Timed:
    """A sink that writes to a LogWriter and adds up the time spent writing."""

    def __init__(self, writer: LogWriter) -> None:
        self.writer, self.spent_s = writer, 0.0

    def add_rows(self, topic, rows) -> None:
        t0 = time.perf_counter()
        self.writer.add_rows(topic, rows)
        self.spent_s += time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--control-rate-hz", type=int, default=None)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    if args.control_rate_hz:
        import dataclasses

        sc = dataclasses.replace(sc, control_rate_hz=args.control_rate_hz)
    totals = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            path = Path(tmp) / f"run{i}.mcap"
            t0 = time.perf_counter()
            w = LogWriter(path)
            w.metadata(METADATA_SCENARIO, sc.to_dict())
            sink = _Timed(w)
            rec = run_inprocess(sc, sink=sink)
            t1 = time.perf_counter()
            w.close()
            total = time.perf_counter() - t0
            totals.append(total)
            write = sink.spent_s + (time.perf_counter() - t1)
            print(
                f"run {i}: total {total:.2f} s = simulation {total - write:.2f} s + log {write:.2f}"
                f" s; {rec.end_time_s:g} s simulated ({rec.end_time_s / total:.1f}x real time);"
                f" log {path.stat().st_size / 1e6:.1f} MB"
            )
    med = statistics.median(totals)
    print(f"median total {med:.2f} s ({sc.duration_s / med:.1f}x real time; target <= 4 s)")


if __name__ == "__main__":
    main()
