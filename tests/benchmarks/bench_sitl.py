"""Benchmark: the 120 s seed-delay-1s SITL run in lockstep, with a per-step breakdown.

Run by hand:  python tests/benchmarks/bench_sitl.py [--duration S] [--baseline REV]
Targets on a 2-core machine: <= 12 s with control at 1 kHz, <= 10 s with control at
250 Hz (physics at 1 kHz). Runs this checkout and, beside it, the revision REV (default
641505e, before the controller interface) from a temporary git worktree, interleaved.
Prints, for each, the wall time of the whole command, of
the sims' stepping alone, the steps per second, each process's CPU time per
control step, and the bare MAVLink round trip (sim and controller links with no
work, on one CPU). Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline import Revision

SCENARIO_250 = """name = "seed-delay-1s-250hz"
[run]
delay_s = 1.0
duration_s = {duration}
control_rate_hz = 250
[environment]
noise = true
wind = true
drag = true
"""


def _run(rev: Revision, name: str, out: Path, duration: float) -> dict:
    cmd = rev.cmd("run", name, "--out", str(out), "--quiet", "--json", "--force",
                  "--duration", str(duration))  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=rev.cwd, env=rev.env, capture_output=True, text=True,
                          check=False)  # fmt: skip
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"run failed: {proc.stderr[-2000:]}")
    summary = json.loads(proc.stdout)
    summary["command_wall_s"] = wall
    return summary


def _controller(port: int, n: int) -> None:
    from tandem.comms.simlink import ControllerLink

    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    link = ControllerLink(1, ("127.0.0.1", port))
    for j in range(n):
        st = link.recv_state(first=(j == 0))
        link.send_controls(st.time_ms * 1000, (9.81, 0.0, 0.0, 0.0))
    link.close()


def mavlink_round_trip_us(n: int = 20000) -> float:
    """Median-free mean of one lockstep state → controls round trip with no work (µs)."""
    from tandem.comms.simlink import SimLink, StateMsg

    saved = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {sorted(saved)[0]})
    sim = SimLink(1, ("127.0.0.1", 0))
    child = mp.get_context("fork").Process(target=_controller, args=(sim.address[1], n))
    child.start()
    sim.wait_for_controller(10.0)
    t0 = time.perf_counter()
    for j in range(n):
        sim.send_state(StateMsg(j, *([0.0] * 12), 0))
        sim.recv_controls(j * 1000)
    dt = time.perf_counter() - t0
    child.join()
    sim.close()
    os.sched_setaffinity(0, saved)  # the runs below must not inherit one CPU
    return dt / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--baseline", default="641505e", help="revision to compare ('' for none)")
    args = ap.parse_args()
    print(f"MAVLink round trip, no work, one CPU: {mavlink_round_trip_us():.1f} us")
    revs = [Revision(None)] + ([Revision(args.baseline)] if args.baseline else [])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            toml = Path(tmp) / "seed-250.toml"
            toml.write_text(SCENARIO_250.format(duration=args.duration))
            for label, name, target in (("1 kHz control", "seed-delay-1s", 12.0),
                                        ("250 Hz control", str(toml), 10.0)):  # fmt: skip
                for k, rev in enumerate(revs):
                    s = _run(rev, name, Path(tmp) / f"{label.replace(' ', '')}{k}", args.duration)
                    _report(f"{label}, {rev.label}", s, target)
    finally:
        for rev in revs:
            rev.close()


def _report(label: str, s: dict, target: float) -> None:
    steps = round(s["end_time_s"] / s["control_dt_s"])
    print(f"{label}: command {s['command_wall_s']:.2f} s (target <= {target:g} s), "
          f"stepping {s['loop_wall_s']:.2f} s, {steps / s['loop_wall_s']:.0f} control "
          f"steps/s, {s['end_time_s'] / s['command_wall_s']:.1f}x real time")  # fmt: skip
    for proc, cpu in sorted(s["process_cpu_s"].items()):
        if cpu is not None:
            print(f"    {proc:<10} CPU {cpu:6.2f} s = {cpu / steps * 1e6:6.1f} us/step")


if __name__ == "__main__":
    main()
