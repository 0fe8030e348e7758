"""The compose topology across real network stacks: two network namespaces as two hosts.

As the README's two-host recipe splits it (`tests/netns.py`, `TwoHosts.run_sitl`):

    ns a (10.214.0.1): radio (hosting the Zenoh router on tcp/10.214.0.1:7447),
                       recorder, quad-sim, quad-ctrl
    ns b (10.214.0.2): ugv-sim, ugv-ctrl (Zenoh clients of a's router, across the link)

each process started as `ip netns exec NS python -m tandem.sitl.cli NAME …` with the
arguments of `tandem.sitl.deploy.process_table`. The link adds latency, jitter and loss
in both directions: with `tc netem` where the kernel has sch_netem, else with a
userspace relay in a third namespace between them (a frame-level bridge: TCP sees the
real delay and loss; `tests/netns.py`). Each test prints which one ran. Skipped only
where namespaces cannot be made (not root, no `ip`, a kernel that refuses them).

- Lockstep with 50 ± 10 ms and 1 % loss each way: /quad/state and /ugv/state are bit
  for bit those of a loopback `tandem run` of the same scenario.
- Real time with 50 ± 10 ms: every control step from τ on used the peer's sample
  stamped exactly t − τ, both ways (the receiver's buffer absorbs the network).
- Real time with 150 ms one way and τ = 0.1 s: late samples are reported as late in the
  log (/radio steps, /radio/link statuses), the summary's radio counts and `tandem check`.

`python tests/benchmarks/netns_latency.py` prints the same figures.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.netns import A_IP, TwoHosts, link_counts, radio_figures, unavailable

SCENARIO = "seed-delay-1s"  # τ = 1 s, control at 1 kHz, noise, wind and drag on
ENDPOINT = f"tcp/{A_IP}:7447"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def namespaces_ok() -> None:
    reason = unavailable()
    if reason:
        pytest.skip(reason)


def _opts(**kw):
    from tandem.sitl.procs.options import SitlOptions

    return SitlOptions(scenario=SCENARIO, endpoint=ENDPOINT, **kw)


def _run(hosts: TwoHosts, out: Path, duration_s: float, radio_lead_s: float | None = None,
         **kw) -> tuple[dict, float]:  # fmt: skip
    """Run the processes across the namespaces; every one must exit 0. → (link, wall_s)."""
    out.mkdir()
    t0 = time.monotonic()
    codes = hosts.run_sitl(_opts(duration_s=duration_s, **kw), out, 3 * duration_s + 60,
                           radio_lead_s=radio_lead_s)  # fmt: skip
    wall = time.monotonic() - t0
    bad = {n: c for n, c in codes.items() if c != 0}
    logs = "\n".join(f"--- {n}\n" + (out / f"{n}.log").read_text()[-1500:] for n in bad)
    assert not bad, f"{bad}\n{logs}"
    return link_counts(hosts), wall


def _ms(values) -> str:
    v = np.asarray(values) * 1e3
    return f"min {v.min():.1f} / median {np.median(v):.1f} / max {v.max():.1f} ms"


def test_lockstep_across_namespaces_equals_the_loopback_run(namespaces_ok, tmp_path):
    from tandem.analysis.logformat.reader import read_log

    duration = 20.0
    with TwoHosts(0.050, 0.010, 0.01, log_dir=tmp_path) as hosts:
        rtt = hosts.ping(10)
        link, wall = _run(hosts, tmp_path / "netns", duration)
        where = hosts.describe()
    ref = tmp_path / "loopback"
    p = subprocess.run([sys.executable, "-m", "tandem.sitl.cli", "run", SCENARIO, "--duration",
                        repr(duration), "--out", str(ref), "--quiet"], capture_output=True,
                       text=True, timeout=300, check=False)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    a, b = read_log(tmp_path / "netns" / "run.mcap").rows, read_log(ref / "run.mcap").rows
    print(f"\nlockstep {duration:g} s across {where}; RTT {_ms(rtt)}; wall {wall:.1f} s; "
          f"link {link}")  # fmt: skip
    for topic in ("/quad/state", "/ugv/state"):
        assert a[topic].shape == b[topic].shape, topic
        assert a[topic].shape[0] == round(duration * 1000) + 1, topic  # every physics step
        assert a[topic].tobytes() == b[topic].tobytes(), topic  # bit for bit
    # the link really was impaired: packets were held and some dropped
    assert len(rtt) >= 8 and min(rtt) > 2 * 0.040 - 0.005
    if hosts.mode == "relay":
        assert sum(link["dropped"]) > 0 and link["hold_max_s"] - link["hold_min_s"] > 0.01
    else:
        assert sum(v["dropped"] for v in link.values()) > 0


def test_real_time_with_50_ms_of_network_latency_delivers_every_sample_at_tau(
    namespaces_ok, tmp_path
):
    duration = 10.0
    with TwoHosts(0.050, 0.010, log_dir=tmp_path) as hosts:
        rtt = hosts.ping(20)
        # the radio passes samples on 150 ms before they are due (the 20 ms default covers
        # loopback only): more than the 60 ms one-way latency, so the receiver has them
        link, wall = _run(hosts, tmp_path / "run", duration, radio_lead_s=0.150, realtime=True)
        where = hosts.describe()
    f = radio_figures(tmp_path / "run")
    print(f"\nreal time {duration:g} s, τ = {f['tau_s']:g} s, across {where}; measured RTT "
          f"{_ms(rtt)}; realized delay error max |used − stamp − τ| q2u {f['err_q2u_s']:.3g} s, "
          f"u2q {f['err_u2q_s']:.3g} s over {f['rows']} of {f['steps']} steps; late steps "
          f"{f['late_steps_q2u']} / {f['late_steps_u2q']}; radio counts {f['radio_counts']}; "
          f"real-time factor {f['real_time_factor']:.3f}; wall {wall:.1f} s; "
          f"link {link}")  # fmt: skip
    assert min(rtt) > 2 * 0.040 - 0.005 and np.median(rtt) < 2 * 0.060 + 0.030
    assert f["completed"], f["ended_by"]
    assert f["steps"] == round((duration - f["tau_s"]) * 1000)  # control steps at t ≥ τ
    # a process that cannot keep up with the wall clock (CPU) makes samples late too
    why = f"real-time factor {f['real_time_factor']:.3f}: {f}"
    assert f["rows"] == f["steps"], why  # every step from τ on used a sample, both ways
    assert f["err_q2u_s"] < 1e-9 and f["err_u2q_s"] < 1e-9, why  # exactly τ after its stamp
    assert f["late_steps_q2u"] == 0 and f["late_steps_u2q"] == 0, why
    assert f["link_late_q2u"] == 0 and f["link_late_u2q"] == 0, why
    assert f["radio_counts"]["late"] == 0 and f["radio_counts"]["delivered"] == f["link_carried"]


def test_real_time_with_network_latency_above_tau_reports_late_samples(namespaces_ok, tmp_path):
    duration, tau, latency = 8.0, 0.1, 0.150
    with TwoHosts(latency, 0.0, log_dir=tmp_path) as hosts:
        rtt = hosts.ping(10)
        link, wall = _run(hosts, tmp_path / "run", duration, realtime=True, delay_s=tau)
        where = hosts.describe()
    f = radio_figures(tmp_path / "run")
    check = subprocess.run([sys.executable, "-m", "tandem.sitl.cli", "check",
                            str(tmp_path / "run" / "run.mcap")], capture_output=True, text=True,
                           timeout=120, check=False)  # fmt: skip
    reasons = [ln for ln in check.stdout.splitlines() if ln.startswith("reason")]
    print(f"\nreal time {duration:g} s, τ = {tau:g} s, across {where}; measured RTT {_ms(rtt)}; "
          f"late steps q2u {f['late_steps_q2u']}, u2q {f['late_steps_u2q']} of {f['steps']} "
          f"(worst delay {f['max_delay_q2u_s']:.3g} s / {f['max_delay_u2q_s']:.3g} s); radio "
          f"got late: q2u {f['link_late_q2u']}, u2q {f['link_late_u2q']} of "
          f"{f['link_carried']}; radio counts {f['radio_counts']}; wall {wall:.1f} s; link {link}; "
          f"tandem check exit {check.returncode}:\n" + "\n".join(reasons))  # fmt: skip
    assert min(rtt) > 2 * latency - 0.005
    assert f["completed"], f["ended_by"]
    # UGV → radio takes 150 ms > τ: the radio gets every UGV sample after its due time
    half = duration / tau  # generous: the UGV sends 8 s / 1 ms = 8000 samples
    assert f["link_late_u2q"] > half and f["radio_counts"]["late"] >= f["link_late_u2q"]
    # and both controllers used older samples than t − τ (radio → UGV takes 150 ms too)
    # steps that used an older sample than t − τ: how many depends on the batching and the
    # load (3,314 to 9,817 of 7,900 UGV→quadrotor seen); every one of the UGV's reached the
    # radio late (above)
    assert f["late_steps_q2u"] > 0 and f["late_steps_u2q"] > 0
    # a sample cannot be used before it crossed the link: stamp + 150 ms at the earliest
    assert f["max_delay_q2u_s"] > latency and f["max_delay_u2q_s"] > latency
    assert check.returncode == 1, check.stdout + check.stderr
    assert any("radio delay quadrotor→UGV" in r and "late" in r for r in reasons), check.stdout
    assert any("radio delay UGV→quadrotor" in r and "late" in r for r in reasons), check.stdout
