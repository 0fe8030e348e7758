"""The peer link: the controllers exchange their samples over UDP MAVLink, not the radio.

Unit tests of the receive-side delay buffer (`PeerBuffer`: exact release step, late,
duplicate, out of order) and of the UDP endpoint on loopback; the lockstep refusal; and
a real-time run of seed-delay-1s with the two controllers in two network namespaces
joined by a veth pair, the peer traffic delayed by 100 ms ± 50 ms (tc netem when the
kernel has it, else a userspace netem-like relay on the path), checked from the log:
every sample used exactly τ after its stamp.

Topology (root needed; namespaces removed whatever happens):

    ns A (10.213.0.1): radio (Zenoh router), recorder, quad-sim, quad-ctrl
    ns B (10.213.0.2): ugv-sim, ugv-ctrl           (Zenoh over the veth, unshaped)
    peer link: quad-ctrl  udp:10.213.0.1:14600 (listens)
               ugv-ctrl   udpout:<A or relay>  (sends to it)
    netem:     htb + u32 filters on both veth ends shape only the peer-link port;
    relay:     (no sch_netem) a UDP relay in ns A on 10.213.0.1:14601 holds each datagram
               100 ms ± 50 ms (uniform, independent: reorders, as netem does) before
               passing it on; ugv-ctrl sends to it across the veth.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tandem.comms.errors import CommsError
from tandem.comms.mavframe import MSG_TANDEM_QUAD_STATE, MSG_TANDEM_UGV_STATE, pack_states
from tandem.comms.peerlink import PeerBuffer, PeerLink, parse_peer_link
from tests.conftest import popen_group, reap
from tests.netns import sh as _sh
from tests.netns import unavailable

# --- the receive-side buffer ----------------------------------------------------------------


def test_a_sample_is_released_exactly_delay_steps_after_its_step():
    b = PeerBuffer(delay_steps=5)
    assert b.add(0, "s0") == "on_time"
    assert b.add(1, "s1") == "on_time"
    got = {j: b.release(j) for j in range(8)}
    assert got == {0: (), 1: (), 2: (), 3: (), 4: (), 5: ("s0",), 6: ("s1",), 7: ()}
    assert b.counts["on_time"] == 2 and b.counts["late"] == 0


def test_a_sample_arriving_early_waits_and_one_arriving_at_its_step_is_on_time():
    b = PeerBuffer(delay_steps=3)
    for j in range(3):
        assert b.release(j) == ()
    assert b.add(0, "s0") == "on_time"  # arrived before step 3 (its due step)
    assert b.release(3) == ("s0",)


def test_out_of_order_arrivals_are_released_in_step_order_each_at_its_own_step():
    b = PeerBuffer(delay_steps=4)
    for s in (3, 1, 2, 0):
        assert b.add(s, f"s{s}") == "on_time"
    assert [b.release(j) for j in range(4, 9)] == [("s0",), ("s1",), ("s2",), ("s3",), ()]


def test_a_late_sample_newer_than_any_released_is_used_at_the_next_step_and_counted():
    b = PeerBuffer(delay_steps=2)
    b.add(0, "s0")
    assert [b.release(j) for j in range(4)] == [(), (), ("s0",), ()]  # s1 missed step 3
    assert b.add(1, "s1") == "late"
    assert b.release(4) == ("s1",)  # as soon as it arrived (delay 3 steps > 2)
    assert b.counts["late"] == 1 and b.counts["late_used"] == 1


def test_a_late_sample_older_than_one_released_is_dropped_and_counted():
    b = PeerBuffer(delay_steps=2)
    b.add(0, "s0")
    b.add(2, "s2")
    assert [b.release(j) for j in range(5)] == [(), (), ("s0",), (), ("s2",)]
    assert b.add(1, "s1") == "late"  # s2 is already in use
    assert b.release(5) == ()
    assert b.counts["late"] == 1 and b.counts["late_dropped"] == 1


def test_duplicates_of_held_and_of_released_steps_are_dropped_and_counted():
    b = PeerBuffer(delay_steps=2)
    b.add(0, "s0")
    assert b.add(0, "again") == "duplicate"  # held
    assert [b.release(j) for j in range(3)] == [(), (), ("s0",)]
    assert b.add(0, "again") == "duplicate"  # released
    assert b.release(3) == ()
    assert b.counts == {"received": 3, "on_time": 1, "late": 0, "late_used": 0,
                        "late_dropped": 0, "duplicates": 2, "future": 0}  # fmt: skip


def test_samples_for_far_future_steps_are_not_held():
    """A forged frame for a step the peer cannot have reached is counted, never held: a
    stream of them leaves the buffer's memory bounded."""
    b = PeerBuffer(delay_steps=2, max_ahead=100)
    assert b.add(102, "edge") == "on_time"  # 0 + 2 + 100: still possible
    for k in range(1000):
        assert b.add(10**9 + k, "forged") == "future"
    assert b.counts["future"] == 1000 and b.holding() == "102..102"
    assert [b.release(j) for j in range(103, 105)] == [(), ("edge",)]


def test_a_long_run_of_on_time_samples_is_each_used_exactly_at_its_step():
    n, steps = 7, 3000
    rng = random.Random(1)
    b = PeerBuffer(delay_steps=n)
    pending = list(range(steps))
    for j in range(steps + n):
        # everything of steps ≤ j arrives, out of order, within n − 1 steps of its own
        ready = [s for s in pending if (s <= j and rng.random() < 0.5) or s <= j - n + 1]
        rng.shuffle(ready)
        for s in ready:
            pending.remove(s)
            assert b.add(s, s) == "on_time"
        got = b.release(j)
        assert got == ((j - n,) if 0 <= j - n < steps else ()), j
    assert b.counts["on_time"] == steps and len(b._seen) < 5 * n + 20


# --- the UDP endpoint --------------------------------------------------------------------

QUAD_FIELDS = (0, 0, *[float(i) for i in range(9)], 0)  # time_usec, seq, x..z, landed
UGV_FIELDS = (0, 0, 1.0, 2.0, 3.0, 4.0, 5.0)


def _rows(fields, seqs):
    return [(round(s * 1e3), s, *fields[2:]) for s in seqs]


def _poll_until(link: PeerLink, n: int, timeout_s: float = 2.0) -> list:
    got, deadline = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += link.poll()
        time.sleep(0.002)
    return got


def test_parse_peer_link_accepts_udp_and_udpout_and_refuses_the_rest():
    assert str(parse_peer_link("udp:0.0.0.0:14600")) == "udp:0.0.0.0:14600"
    assert parse_peer_link("udpout:radio.local:14600").host == "radio.local"
    bad_ones = ("udp:14600", "tcp:h:1", "udpout:h:0", "udp:h:x", "udpout::5", "serial:/d:57600")
    for bad in bad_ones:
        with pytest.raises(CommsError):
            parse_peer_link(bad)


def test_udp_listens_holds_until_it_hears_the_peer_then_answers_the_last_sender():
    listen = PeerLink(parse_peer_link("udp:127.0.0.1:0"), MSG_TANDEM_QUAD_STATE, 1, 191,
                      MSG_TANDEM_UGV_STATE, 2)  # fmt: skip
    port = listen.local_address[1]
    out = PeerLink(parse_peer_link(f"udpout:127.0.0.1:{port}"), MSG_TANDEM_UGV_STATE, 2, 191,
                   MSG_TANDEM_QUAD_STATE, 1)  # fmt: skip
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        listen.send(_rows(QUAD_FIELDS, [0, 1]))  # nobody heard yet: held
        assert listen.counts["tx_held"] == 1 and listen.peer is None
        # a stranger's datagram without a UGV frame teaches the listener nothing
        stranger.sendto(b"junk" + pack_states(MSG_TANDEM_QUAD_STATE, _rows(QUAD_FIELDS, [9]),
                                              1, 191), ("127.0.0.1", port))  # fmt: skip
        out.send(_rows(UGV_FIELDS, [0, 1, 2]))
        got = _poll_until(listen, 3)
        assert [s for s, _ in got] == [0, 1, 2] and got[0][1][2:] == UGV_FIELDS[2:]
        assert listen.peer == ("127.0.0.1", out.local_address[1])
        assert listen.counts["rx_strangers"] == 1 and listen.counts["rx_foreign"] == 1
        assert listen.stats.junk == 4
        back = _poll_until(out, 2)  # the held datagram went out once the peer was heard
        assert [s for s, _ in back] == [0, 1]
        listen.send(_rows(QUAD_FIELDS, [2]))
        assert [s for s, _ in _poll_until(out, 1)] == [2]
        # udpout accepts only its target
        stranger.sendto(pack_states(MSG_TANDEM_QUAD_STATE, _rows(QUAD_FIELDS, [3]), 1, 191),
                        out.local_address)  # fmt: skip
        time.sleep(0.05)
        assert out.poll() == [] and out.counts["rx_strangers"] == 1
        assert listen.as_dict()["peer"] == f"127.0.0.1:{out.local_address[1]}"
    finally:
        for c in (listen, out):
            c.close()
        stranger.close()


def test_a_peer_link_in_lockstep_is_refused_in_one_line_with_status_2():
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "quad-ctrl", "seed-delay-1s",
           "--peer-link", "udp:127.0.0.1:14600"]  # fmt: skip
    p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "needs --realtime" in p.stderr, p.stderr


# --- two controllers in two network namespaces, through a delaying link -------------------

SCENARIO = "seed-delay-1s"  # τ = 1 s
DURATION_S = 20.0
NETEM_DELAY_S, NETEM_JITTER_S = 0.100, 0.050
A_IP, B_IP, PREFIX = "10.213.0.1", "10.213.0.2", 30
PEER_PORT, RELAY_PORT, ZENOH_PORT = 14600, 14601, 17447


def _root_and_tools() -> str | None:
    reason = unavailable()  # root, `ip`, a kernel that makes namespaces and veth pairs
    if reason is None and shutil.which("tc") is None:
        reason = "needs the `tc` command (iproute2)"
    return reason


class _Namespaces:
    """Two namespaces joined by a veth pair; removed on exit whatever happened."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.a, self.b = f"tdA{tag}", f"tdB{tag}"
        self.va, self.vb = f"tdva{tag}", f"tdvb{tag}"

    def __enter__(self):
        try:
            _sh("ip", "netns", "add", self.a)
            _sh("ip", "netns", "add", self.b)
            _sh("ip", "link", "add", self.va, "type", "veth", "peer", "name", self.vb)
            _sh("ip", "link", "set", self.va, "netns", self.a)
            _sh("ip", "link", "set", self.vb, "netns", self.b)
            for ns, dev, ip in ((self.a, self.va, A_IP), (self.b, self.vb, B_IP)):
                self.ex(ns, "ip", "link", "set", "lo", "up")
                self.ex(ns, "ip", "addr", "add", f"{ip}/{PREFIX}", "dev", dev)
                self.ex(ns, "ip", "link", "set", dev, "up")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def ex(self, ns: str, *cmd: str, check: bool = True):
        return _sh("ip", "netns", "exec", ns, *cmd, check=check)

    def netem(self) -> bool:
        """Shape the peer-link port only, both ways (htb, netem leaf, u32 filters)."""
        delay = [f"{NETEM_DELAY_S * 1000:g}ms", f"{NETEM_JITTER_S * 1000:g}ms"]
        try:
            for ns, dev, match in ((self.a, self.va, "sport"), (self.b, self.vb, "dport")):
                self.ex(ns, "tc", "qdisc", "add", "dev", dev, "root", "handle", "1:", "htb",
                        "default", "10")  # fmt: skip
                for cls in ("1:10", "1:20"):
                    self.ex(ns, "tc", "class", "add", "dev", dev, "parent", "1:", "classid",
                            cls, "htb", "rate", "10gbit")  # fmt: skip
                self.ex(ns, "tc", "qdisc", "add", "dev", dev, "parent", "1:20", "handle",
                        "20:", "netem", "delay", *delay)  # fmt: skip
                self.ex(ns, "tc", "filter", "add", "dev", dev, "parent", "1:", "protocol", "ip",
                        "prio", "1", "u32", "match", "ip", "protocol", "17", "0xff", "match",
                        "ip", match, str(PEER_PORT), "0xffff", "flowid", "1:20")  # fmt: skip
            return True
        except RuntimeError:
            for ns, dev in ((self.a, self.va), (self.b, self.vb)):
                self.ex(ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)
            return False

    def __exit__(self, *exc) -> None:
        for ns in (self.a, self.b):  # deleting a namespace deletes its veth end too
            _sh("ip", "netns", "del", ns, check=False)


# The relay (no sch_netem): every datagram is held NETEM_DELAY_S ± NETEM_JITTER_S
# (uniform, independent per datagram, so later ones may overtake) and passed on; datagrams
# from the target go back to the last other sender. It prints its counts as JSON on SIGTERM.
RELAY = r"""
import heapq, json, random, select, signal, socket, sys, time
listen, target, d, j = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
h, p = listen.rsplit(":", 1); s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((h, int(p))); th, tp = target.rsplit(":", 1); target = (th, int(tp))
rng, heap, client, n, lat, reordered, top = random.Random(5), [], None, 0, [], 0, -1
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
print("READY", flush=True)
while not stop:
    wait = max(0.0, heap[0][0] - time.monotonic()) if heap else 0.2
    try:
        r, _, _ = select.select([s], [], [], min(wait, 0.2))
    except InterruptedError:
        continue
    if r:
        data, addr = s.recvfrom(65535)
        if addr == target:
            if client is None:
                continue
            dest = client
        else:
            client, dest = addr, target
        hold = d + rng.uniform(-j, j); lat.append(hold)
        heapq.heappush(heap, (time.monotonic() + hold, n, data, dest)); n += 1
    now = time.monotonic()
    while heap and heap[0][0] <= now:
        _, k, data, dest = heapq.heappop(heap)
        reordered += k < top; top = max(top, k)
        s.sendto(data, dest)
print(json.dumps({"datagrams": n, "reordered": reordered, "hold_min_s": min(lat or [0]),
                  "hold_max_s": max(lat or [0])}), flush=True)
"""


def _popen(ns: str, cmd: list[str], log_path: Path, stdout=subprocess.DEVNULL):
    return popen_group(["ip", "netns", "exec", ns, *cmd], log_path, stdout)


def _peer_report(log_path: Path, name: str) -> dict:
    m = re.search(rf"^{name}: peer link \S+: (\{{.*\}})$", log_path.read_text(), re.M)
    assert m, log_path.read_text()[-3000:]
    return json.loads(m.group(1))


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_real_time_run_over_a_udp_peer_link_between_namespaces_uses_every_sample_at_tau(
    tmp_path,
):
    reason = _root_and_tools()
    if reason:
        pytest.skip(reason)
    pytest.importorskip("pymavlink")
    from tandem.analysis.logformat.reader import read_log
    from tandem.sitl.deploy.process_table import process_table
    from tandem.sitl.procs.options import SitlOptions
    from tandem.sitl.scenario import load_scenario, with_overrides

    sc = with_overrides(load_scenario(SCENARIO), duration_s=DURATION_S)
    tau, N = sc.delay_s, sc.delay_steps
    steps = round(DURATION_S * sc.control_rate_hz)
    out = tmp_path / "run"
    out.mkdir()
    t0 = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    with _Namespaces() as ns:
        shaped = "netem" if ns.netem() else "relay"
        target = f"{A_IP}:{PEER_PORT}" if shaped == "netem" else f"{A_IP}:{RELAY_PORT}"
        base = SitlOptions(scenario=SCENARIO, duration_s=DURATION_S, realtime=True,
                           endpoint=f"tcp/{A_IP}:{ZENOH_PORT}")  # fmt: skip
        quad = process_table(SitlOptions(**{**base.__dict__,
                                            "peer_link": f"udp:{A_IP}:{PEER_PORT}"}), out,
                             force=True)  # fmt: skip
        ugv = process_table(SitlOptions(**{**base.__dict__, "peer_link": f"udpout:{target}"}),
                            out, force=True)  # fmt: skip
        specs = [s for s in quad if s.name != "ugv-ctrl"] + [s for s in ugv if s.name == "ugv-ctrl"]
        where = {"ugv-sim": ns.b, "ugv-ctrl": ns.b}
        relay_report = None
        try:
            if shaped == "relay":
                relay = procs["relay"] = _popen(ns.a, [sys.executable, "-c", RELAY,
                                                       f"{A_IP}:{RELAY_PORT}",
                                                       f"{A_IP}:{PEER_PORT}",
                                                       repr(NETEM_DELAY_S), repr(NETEM_JITTER_S)],
                                                out / "relay.log", subprocess.PIPE)  # fmt: skip
                assert relay.stdout.readline().strip() == "READY"
            for spec in specs:
                procs[spec.name] = _popen(where.get(spec.name, ns.a), spec.command(),
                                          out / f"{spec.name}.log")  # fmt: skip
            procs["recorder"].wait(timeout=DURATION_S + 120)
            for name, p in procs.items():
                if name != "relay":
                    p.wait(timeout=30)
                    assert p.returncode == 0, (name, (out / f"{name}.log").read_text()[-3000:])
            if shaped == "relay":
                relay.send_signal(signal.SIGTERM)
                relay_report = json.loads(relay.communicate(timeout=10)[0].strip())
            else:
                stats = ns.ex(ns.a, "tc", "-s", "qdisc", "show", "dev", ns.va).stdout
                m = re.search(r"qdisc netem 20:.*?Sent \d+ bytes (\d+) pkt", stats, re.S)
                assert m and int(m.group(1)) > 0, stats
        finally:
            reap(procs)
    wall = time.monotonic() - t0

    q = _peer_report(out / "quad-ctrl.log", "quad-ctrl")
    u = _peer_report(out / "ugv-ctrl.log", "ugv-ctrl")
    rows = read_log(out / "run.mcap").rows
    radio = rows["/radio"]
    cols = ("t_s", "q2u_stamp_s", "q2u_delay_s", "u2q_stamp_s", "u2q_delay_s")
    err_q2u = float(np.max(np.abs(radio[:, cols.index("q2u_delay_s")] - tau)))
    err_u2q = float(np.max(np.abs(radio[:, cols.index("u2q_delay_s")] - tau)))
    print(f"\npeer link through {shaped} ({NETEM_DELAY_S * 1e3:g} ms ± "
          f"{NETEM_JITTER_S * 1e3:g} ms), tau = {tau:g} s, {DURATION_S:g} s real time, "
          f"wall {wall:.1f} s: max |delay - tau| q2u {err_q2u:.3g} s, u2q {err_u2q:.3g} s; "
          f"late q2u {u['late']}, u2q {q['late']}; relay {relay_report}; "
          f"quad-ctrl {q}; ugv-ctrl {u}")  # fmt: skip
    # every step from j = N on used the peer's sample of step j − N, in both directions
    assert radio.shape[0] == steps - N
    dtc = sc.control_dt_s
    np.testing.assert_allclose(radio[:, 0], np.arange(N, steps) * dtc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(radio[:, 1], np.arange(0, steps - N) * dtc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(radio[:, 3], np.arange(0, steps - N) * dtc, rtol=0, atol=1e-9)
    assert err_q2u < 1e-9 and err_u2q < 1e-9
    for r in (q, u):
        assert r["late"] == 0 and r["duplicates"] == 0
        assert r["rx_foreign"] == 0 and r["malformed"] == 0 and r["rx_strangers"] == 0
        assert r["tx_errors"] == 0 and r["tx_backlog_dropped"] == 0
        assert r["received"] >= steps - N and r["on_time"] == r["received"]
    if relay_report is not None:  # the jitter was real
        assert relay_report["datagrams"] > 2 * (steps - N) / 10
        assert relay_report["hold_max_s"] - relay_report["hold_min_s"] > NETEM_JITTER_S
    assert rows["/quad/command"].shape[0] == steps
