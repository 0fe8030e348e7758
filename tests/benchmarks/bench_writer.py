"""Benchmark: the MCAP log writer on a 120 s run's rows (target: well under 0.5 s).

Run by hand:  python tests/benchmarks/bench_writer.py [--repeat N] [--rev REV] [--synthetic]
              [--e2e]
The rows are those the 120 s seed-delay-1s in-process run hands its sink (captured
from one run, in the engine's blocks and order; --synthetic: random walks of the same
shapes, no simulation). Each writer writes them, from the same calls, to a file:

- `LogWriter` of this checkout;
- the `LogWriter` of `git show REV:analysis/logformat/writer.py`, loaded as a
  temporary module (REV by default: HEAD if the writer has uncommitted changes, else
  the commit before the one that last changed it);
- `BackgroundLogWriter`: the caller's time (start-up, add_rows) and its wait in close().

It prints, per writer, the best of the repeats: wall and CPU seconds for the whole,
µs per row, and whether the file is byte-identical to this checkout's LogWriter's.
--e2e also times whole runs (simulation and log) with no sink, each writer in-process,
and the background writer. Not collected by pytest; on a busy machine the walls vary,
the CPU seconds less.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tandem.analysis.logformat import writer as current
from tandem.analysis.logformat.schema import METADATA_ENGINE, METADATA_SCENARIO, TOPICS
from tandem.sitl.scenario import load_scenario

WRITER = "analysis/logformat/writer.py"


class _Capture:
    """A sink that keeps what the engine hands it."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, np.ndarray]] = []

    def add_rows(self, topic, rows) -> None:
        self.calls.append((topic, np.array(rows)))


def captured_rows(scenario: str) -> list[tuple[str, np.ndarray]]:
    from tandem.sitl.sim.engine import run_inprocess

    sink = _Capture()
    t0 = time.perf_counter()
    run_inprocess(load_scenario(scenario), sink=sink)
    print(f"rows captured from one run of {scenario} in {time.perf_counter() - t0:.2f} s")
    return sink.calls


def synthetic_rows(duration_s: float = 120.0, block_steps: int = 10_000):
    """Random walks: every topic at 1 kHz, in blocks of block_steps, like the engine's."""
    rng = np.random.default_rng(1)
    n_steps = int(duration_s * 1000) + 1
    calls = []
    for start in range(0, n_steps, block_steps):
        t = np.arange(start, min(n_steps, start + block_steps)) * 1e-3
        for topic, spec in TOPICS.items():
            if topic in ("/landing", "/radio/link", "/mavlink"):
                continue
            walk = np.cumsum(rng.normal(scale=1e-3, size=(t.size, len(spec.columns) - 1)), 0)
            calls.append((topic, np.column_stack([t, walk])))
    return calls


def _git(*args: str) -> str:
    root = Path(__file__).resolve().parents[2]
    run = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=False)
    return run.stdout


def default_rev() -> str:
    if _git("status", "--porcelain", "--", WRITER).strip():
        return "HEAD"
    revs = _git("log", "-n", "2", "--format=%H", "--", WRITER).split()
    return revs[1] if len(revs) > 1 else "HEAD"


def writer_at(rev: str, tmp: Path):
    """The writer module as it was at rev, or None if git cannot show it."""
    text = _git("show", f"{rev}:{WRITER}")
    if not text:
        return None
    path = tmp / "writer_at_rev.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("writer_at_rev", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write(cls, path: Path, calls) -> tuple[float, float, float]:
    """(wall s, CPU s of this process, wall s spent in close) writing the calls with cls."""
    c0, t0 = time.process_time(), time.perf_counter()
    w = cls(path)
    w.metadata(METADATA_SCENARIO, {"name": "bench"})
    w.metadata(METADATA_ENGINE, {"engine": "bench"})
    for topic, rows in calls:
        w.add_rows(topic, rows)
    t1 = time.perf_counter()
    w.close()
    t2 = time.perf_counter()
    return t2 - t0, time.process_time() - c0, t2 - t1


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--rev", default=None, help="the git revision of the 'before' writer")
    ap.add_argument("--synthetic", action="store_true", help="random rows, no simulation")
    ap.add_argument("--e2e", action="store_true", help="also whole runs with each writer")
    args = ap.parse_args()
    calls = synthetic_rows() if args.synthetic else captured_rows(args.scenario)
    n_rows = sum(len(r) for _, r in calls)
    n_nums = sum(r.size for _, r in calls)
    print(f"{n_rows} rows, {n_nums} numbers, in {len(calls)} add_rows calls")
    rev = args.rev or default_rev()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        old = writer_at(rev, tmp)
        writers = [("this checkout: LogWriter", current.LogWriter)]
        if old is not None:
            short = _git("log", "-1", "--format=%h", rev).strip()
            name = short if rev.startswith(short) else f"{rev} ({short})"
            writers.append((f"{name}: LogWriter", old.LogWriter))
        else:
            print(f"(no {WRITER} at {rev})")
        writers.append(("this checkout: BackgroundLogWriter", current.BackgroundLogWriter))
        digests = {}
        print(f"{'writer':38s} {'wall s':>7s} {'cpu s':>6s} {'µs/row':>7s} {'close s':>8s}  file")
        for i, (label, cls) in enumerate(writers):
            best = None
            for _ in range(args.repeat):
                path = tmp / f"w{i}.mcap"
                path.unlink(missing_ok=True)  # not the cost of truncating the last one
                r = write(cls, path, calls)
                best = r if best is None or r[0] < best[0] else best
            digests[i] = _digest(path)
            same = "identical" if digests[i] == digests[0] else "DIFFERENT"
            wall, cpu, close = best
            print(f"{label:38s} {wall:7.3f} {cpu:6.3f} {wall / n_rows * 1e6:7.3f} {close:8.3f}"
                  f"  {same}")  # fmt: skip
        if args.e2e:
            e2e(args.scenario, args.repeat, tmp)


def e2e(scenario: str, repeat: int, tmp: Path) -> None:
    """Whole runs: simulation and log, as `tandem run --inprocess` does them."""
    from tandem.sitl.sim.engine import run_inprocess

    sc = load_scenario(scenario)
    print(f"whole runs of {scenario} (best of {repeat}):")
    for label, cls in (("no log", None), ("LogWriter", current.LogWriter),
                       ("BackgroundLogWriter", current.BackgroundLogWriter)):  # fmt: skip
        best = float("inf")
        for _ in range(repeat):
            path = tmp / "e2e.mcap"
            path.unlink(missing_ok=True)
            t0 = time.perf_counter()
            w = cls(path) if cls else None
            if w is not None:
                w.metadata(METADATA_SCENARIO, sc.to_dict())
            run_inprocess(sc, sink=w)
            if w is not None:
                w.close()
            best = min(best, time.perf_counter() - t0)
        print(f"  {label:22s} {best:6.2f} s")


if __name__ == "__main__":
    sys.exit(main())
