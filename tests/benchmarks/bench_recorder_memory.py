"""Benchmark: the peak resident memory of the SITL recorder over a lockstep run.

Run by hand:  python tests/benchmarks/bench_recorder_memory.py [--durations 40 600 3600]
                  [--baseline REV]

For each duration, `tandem run SCENARIO --duration D` (lockstep) of this checkout and,
with --baseline, of the revision REV (run from a temporary git worktree, `baseline.py`).
Prints the recorder's peak RSS (VmHWM of its /proc/PID/status, read every 20 ms until it
exits: the last reading is within 20 ms of its end), the largest VmHWM of the run's other
processes, and the wall time. Not collected by pytest (tests/test_memory.py holds the
bounded check).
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

ROLES = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl", "radio", "recorder")


def _descendants(root: int) -> dict[int, str]:
    """pid → role of the live SITL processes descending from root."""
    parent, role = {}, {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        parent[int(pid)] = int(stat.rsplit(")", 1)[1].split()[1])
        args = [c.decode(errors="replace") for c in cmd]
        for mod in ("tandem.sitl.cli", "sitl.cli"):
            if mod in args and args.index(mod) + 1 < len(args):
                r = args[args.index(mod) + 1]
                if r in ROLES:
                    role[int(pid)] = r
    out = {}
    for pid, r in role.items():
        p = pid
        for _ in range(20):
            p = parent.get(p, 0)
            if p == root:
                out[pid] = r
                break
            if p <= 1:
                break
    return out


def vm_hwm_kb(pid: int) -> int | None:
    """VmHWM (peak resident set, KiB) of a live process; None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def run_peaks(cmd: list[str], cwd, env, poll_s: float = 0.02) -> tuple[dict[str, float], float]:
    """({role: peak RSS in MB}, wall s) of one `tandem run` command line."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip
    peaks: dict[str, int] = {}
    known: dict[int, str] = {}
    last_scan = 0.0
    while proc.poll() is None:
        now = time.monotonic()
        if now - last_scan > 0.5 or len(known) < len(ROLES):
            known.update(_descendants(proc.pid))
            last_scan = now
        for pid, role in list(known.items()):
            kb = vm_hwm_kb(pid)
            if kb is None:
                continue
            peaks[role] = max(peaks.get(role, 0), kb)
        time.sleep(poll_s)
    err = proc.stderr.read()
    proc.stderr.close()
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({proc.returncode}): {err[-2000:]!r}")
    return {r: kb / 1024.0 for r, kb in peaks.items()}, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="seed-delay-1s")
    ap.add_argument("--durations", type=float, nargs="+", default=[40.0, 600.0])
    ap.add_argument("--baseline", default="", help="a revision to compare ('' for none)")
    args = ap.parse_args()
    revs = [Revision(None)] + ([Revision(args.baseline)] if args.baseline else [])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for duration in args.durations:
                for k, rev in enumerate(revs):
                    cmd = rev.cmd("run", args.scenario, "--duration", repr(duration), "--out",
                                  str(Path(tmp) / f"r{k}"), "--force", "--quiet")  # fmt: skip
                    peaks, wall = run_peaks(cmd, rev.cwd, rev.env)
                    others = max((v for r, v in peaks.items() if r != "recorder"), default=0.0)
                    print(f"{duration:g} s: recorder peak RSS {peaks.get('recorder', 0):8.1f} MB"
                          f"  (others at most {others:6.1f} MB)  wall {wall:7.1f} s  "
                          f"{rev.label}", flush=True)  # fmt: skip
    finally:
        for rev in revs:
            rev.close()


if __name__ == "__main__":
    main()
