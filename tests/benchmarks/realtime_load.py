"""A real-time run beside busy loops: does real time hold on a loaded host?

    python tests/benchmarks/realtime_load.py [--loops 8 16] [--duration 60]
        [--engine run|compose] [--compose-project NAME] [--out DIR]

For each count of loops: start that many busy loops (`python -c 'while True: pass'`),
each in a session of its own at niceness 0 (with the kernel's autogroups on, each is a
scheduling group as heavy as a whole run), then run seed-delay-1s in real time for
--duration s of sim time, either as `tandem run --realtime` (engine run) or as the docker
compose deployment (engine compose: `docker-compose up -d`, wait for the recorder, `down`;
the image tandem:latest and docker/secrets must exist, see README.md), stop the loops,
and run `tandem check` on the log. Prints one line per run: late radio samples, real-time
factor (sim time / wall time of the stepping), touchdown time, the check's verdict, and
the machine's load average. Nothing is asserted: run by hand, quote the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "docker-compose.yml"
SCENARIO = "seed-delay-1s"


def _tandem() -> list[str]:
    exe = shutil.which("tandem")
    return [exe] if exe else [sys.executable, "-m", "tandem.sitl.cli"]


def start_loops(n: int) -> list[subprocess.Popen]:
    """n busy loops, each in a session of its own, at this process's niceness (run the
    script at niceness 0)."""
    loop = [sys.executable, "-c", "while True: pass"]
    return [subprocess.Popen(loop, start_new_session=True) for _ in range(n)]


def stop_loops(loops: list[subprocess.Popen]) -> None:
    for p in loops:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    for p in loops:
        p.wait()


def run_tandem(out: Path, duration_s: float) -> int:
    cmd = [*_tandem(), "run", SCENARIO, "--realtime", "--duration", repr(duration_s),
           "--out", str(out), "--force"]  # fmt: skip
    return subprocess.run(cmd, stdout=subprocess.DEVNULL, check=False).returncode


def run_compose(out: Path, duration_s: float, project: str) -> int:
    """The compose deployment, its log in runs/<out.name> of the checkout; returns the
    recorder's exit status (the deployment's)."""
    env = dict(os.environ, TANDEM_RUN=out.name, TANDEM_DURATION=repr(duration_s),
               TANDEM_UID=str(os.getuid()), TANDEM_GID=str(os.getgid()))  # fmt: skip
    dc = ["docker-compose", "-p", project, "-f", str(COMPOSE)]
    subprocess.run([*dc, "up", "-d"], env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        cid = subprocess.run([*dc, "ps", "-aq", "recorder"], env=env, check=True,
                             capture_output=True, text=True).stdout.strip()  # fmt: skip
        code = subprocess.run(["docker", "wait", cid], check=True, capture_output=True,
                              text=True).stdout.strip()  # fmt: skip
    finally:
        subprocess.run([*dc, "down"], env=env, check=False, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)  # fmt: skip
    return int(code)


def check(log: Path) -> str:
    r = subprocess.run([*_tandem(), "check", str(log), "--json"], capture_output=True,
                       text=True, check=False)  # fmt: skip
    try:
        return json.loads(r.stdout).get("verdict", "?")
    except ValueError:
        return f"exit {r.returncode}: {r.stderr.strip()[:80]}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--loops", type=int, nargs="+", default=[8, 16])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--engine", choices=("run", "compose"), default="run")
    p.add_argument("--compose-project", default="tandem-bench")
    p.add_argument("--out", type=Path, default=Path("/tmp/tandem-realtime-load"))
    a = p.parse_args()
    for n in a.loops:
        name = f"load{n}-{a.engine}"
        out = a.out / name if a.engine == "run" else ROOT / "runs" / name
        shutil.rmtree(out, ignore_errors=True)
        loops = start_loops(n)
        t0 = time.perf_counter()
        try:
            if a.engine == "run":
                code = run_tandem(out, a.duration)
            else:
                code = run_compose(out, a.duration, a.compose_project)
        finally:
            load = os.getloadavg()[0]
            stop_loops(loops)
        wall = time.perf_counter() - t0
        try:
            s = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            print(f"{n:3d} loops, {a.engine}: exit {code}, no summary ({exc})")
            continue
        late = (s.get("radio_counts") or {}).get("late")
        rtf = s["end_time_s"] / s["loop_wall_s"] if s.get("loop_wall_s") else float("nan")
        td = s.get("touchdown_time_s")
        print(f"{n:3d} loops, {a.engine}: exit {code}, ended_by {s.get('ended_by')}, "
              f"late {late}, {rtf:.3f}x real time (stepping), touchdown "
              f"{'none' if td is None else f'{td:.3f} s'}, check {check(out / 'run.mcap')}, "
              f"load {load:.1f}, {wall:.1f} s in all", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
