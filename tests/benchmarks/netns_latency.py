"""Acceptance figures (issue 13 item 4): the SITL across two network namespaces.

Run by hand (root):  python tests/benchmarks/netns_latency.py [--duration S] [--cases …]

The topology of tests/test_netns.py (radio with the Zenoh router, recorder and the
quadrotor pair in namespace a; the UGV pair in b; the link impaired by tc netem, else by
the userspace relay of tests/netns.py, as the kernel allows), for each case:

- lockstep: seed-delay-1s with 50 ± 10 ms and 1 % loss each way, against a loopback
  `tandem run` of the same scenario: whether /quad/state and /ugv/state are identical;
- rt50: real time, τ = 1 s, 50 ± 10 ms each way;
- above: real time, τ = 0.1 s, 150 ms each way (latency above τ).

Prints per case: the latency asked and how it was applied, the ICMP round-trip time
measured across the namespaces (min / median / max of 20), the realized delay error
max |used − stamp − τ| per direction over the /radio rows, the late control steps per
direction (`tandem.analysis.radio_stats`), the samples the radio got after their due
time (/radio/link status 1), the summary's radio counts, the real-time factor, and
`tandem check`'s verdict. Exit 0 if every case came out as the tests require, 1 if not,
2 if namespaces cannot be made here (the reason printed). Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository: tests.*

import numpy as np

from tests.netns import A_IP, TwoHosts, link_counts, radio_figures, unavailable

SCENARIO = "seed-delay-1s"
# name: (one-way delay s, jitter s, loss, τ override s or None, realtime, the radio's
# release lead s or None for its 20 ms default)
CASES = {
    "lockstep": (0.050, 0.010, 0.01, None, False, None),
    "rt50": (0.050, 0.010, 0.0, None, True, 0.150),
    "rt50-default-lead": (0.050, 0.010, 0.0, None, True, None),  # late: the lead is too short
    "above": (0.150, 0.0, 0.0, 0.1, True, None),
}


def _ms(v: list[float]) -> str:
    a = np.asarray(v) * 1e3
    return f"{a.min():.1f} / {np.median(a):.1f} / {a.max():.1f} ms" if a.size else "no echo"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tandem.sitl.cli", *args], capture_output=True,
                          text=True, timeout=600, check=False)  # fmt: skip


def run_case(name: str, duration_s: float, root: Path) -> bool:
    from tandem.analysis.logformat.reader import read_log
    from tandem.sitl.procs.options import SitlOptions

    delay, jitter, loss, tau, realtime, lead = CASES[name]
    out = root / name
    out.mkdir()
    with TwoHosts(delay, jitter, loss, log_dir=out) as hosts:
        rtt = hosts.ping(20)
        opts = SitlOptions(scenario=SCENARIO, endpoint=f"tcp/{A_IP}:7447", realtime=realtime,
                           duration_s=duration_s, delay_s=tau)  # fmt: skip
        t0 = time.monotonic()
        codes = hosts.run_sitl(opts, out, 3 * duration_s + 60, radio_lead_s=lead)
        wall = time.monotonic() - t0
        link = link_counts(hosts)
        where = hosts.describe()
    f = radio_figures(out)
    summary = json.loads((out / "summary.json").read_text())
    check = _cli("check", str(out / "run.mcap"))
    verdict = next((ln.split()[-1] for ln in check.stdout.splitlines()
                    if ln.startswith("verdict")), "?")  # fmt: skip
    print(f"\n== {name}: {'real time' if realtime else 'lockstep'} {duration_s:g} s, "
          f"τ = {f['tau_s']:g} s; link {where}")  # fmt: skip
    print(f"   measured RTT (ICMP, b → a, 20 echoes) min / median / max: {_ms(rtt)} "
          f"(asked: 2 × {delay * 1e3:g} ms ± 2 × {jitter * 1e3:g} ms)")  # fmt: skip
    print(
        f"   exit statuses {codes}; wall {wall:.1f} s; real-time factor "
        f"{summary.get('real_time_factor', float('nan')):.3f}; ended_by {f['ended_by']}"
    )
    err = {d: f[f"err_{d}_s"] for d in ("q2u", "u2q")}
    print("   realized delay error max |used − stamp − τ|: "
          + ", ".join(f"{d} {'—' if e is None else f'{e:.3g} s'}" for d, e in err.items())
          + f" over {f['rows']} of {f['steps']} control steps")  # fmt: skip
    print(f"   late control steps q2u {f['late_steps_q2u']}, u2q {f['late_steps_u2q']} "
          f"(worst delay {f['max_delay_q2u_s']} / {f['max_delay_u2q_s']} s); the radio got "
          f"late: q2u {f['link_late_q2u']}, u2q {f['link_late_u2q']} of "
          f"{f['link_carried']} samples; summary radio_counts {f['radio_counts']}")  # fmt: skip
    print(f"   link counts {link}")
    print(f"   tandem check: {verdict} (exit {check.returncode})")
    for ln in check.stdout.splitlines():
        if ln.startswith("reason") and "radio" in ln:
            print("     " + " ".join(ln.split()))
    ok = all(c == 0 for c in codes.values()) and bool(f["completed"])
    if name == "lockstep":
        ref = root / "loopback"
        p = _cli("run", SCENARIO, "--duration", repr(duration_s), "--out", str(ref), "--quiet")
        a, b = read_log(out / "run.mcap").rows, read_log(ref / "run.mcap").rows
        same = {t: p.returncode == 0 and a[t].tobytes() == b[t].tobytes()
                for t in ("/quad/state", "/ugv/state")}  # fmt: skip
        print(f"   against a loopback tandem run: bit-identical {same}")
        ok = ok and all(same.values())
    elif name == "rt50":
        ok = ok and f["rows"] == f["steps"] and max(err.values()) < 1e-9
    elif name == "rt50-default-lead":  # on time at the radio, late at the UGV's controller
        ok = ok and f["late_steps_q2u"] > 0
    else:
        ok = ok and f["link_late_u2q"] > 0 and f["late_steps_q2u"] > 0 and verdict != "consistent"
    print(f"   as required: {'yes' if ok else 'NO'}")
    return ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=None,
                   help="seconds of each run (default: lockstep 20, real time 10)")  # fmt: skip
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    a = p.parse_args()
    reason = unavailable()
    if reason:
        print(f"netns_latency: cannot run here: {reason}", file=sys.stderr)
        return 2
    ok = True
    with tempfile.TemporaryDirectory(prefix="netns-latency-") as tmp:
        for name in a.cases:
            dur = a.duration if a.duration is not None else (20.0 if name == "lockstep" else 10.0)
            ok = run_case(name, dur, Path(tmp)) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
