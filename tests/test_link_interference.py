"""Links that only hear their peer and recover from loss (issue 10, item 1).

Unit tests drive SimLink / ControllerLink over real loopback UDP sockets in one process
(a thread, or a raw socket playing the peer); the run tests start `tandem run` as real
processes and flood every UDP port of its vehicle processes while it runs.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tandem.comms.errors import CommsError
from tandem.comms.gcs import MAX_DATAGRAMS_PER_POLL, GcsEndpoint
from tandem.comms.mavframe import (
    MSG_ATTITUDE,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_LOCAL_POSITION_NED,
    Framer,
)
from tandem.comms.simlink import ControllerLink, SimLink, StateMsg
from tests.conftest import free_tcp_port, free_udp_ports, run_processes, udp_ports

pytestmark = pytest.mark.timeout(60)

LO = "127.0.0.1"
ONBOARD = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LO, 0))
    s.settimeout(5.0)
    return s


def _state(t_ms: int, north: float = 1.0) -> StateMsg:
    return StateMsg(t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, north, 2.0, -3.0, 0.0, 0.0, 0.0, 1)


def _state_frames(fr: Framer, t_ms: int, north: float = 1.0) -> bytes:
    """What a sim sends for one step, built by hand (any sysid/compid)."""
    return (
        fr.encode(MSG_ATTITUDE, t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)
        + fr.encode(MSG_LOCAL_POSITION_NED, t_ms, north, 2.0, -3.0, 0.0, 0.0, 0.0)
        + fr.encode(MSG_EXTENDED_SYS_STATE, 0, 1)
    )


def _answer(fr: Framer, t_us: int, u0: float) -> bytes:
    return fr.encode(MSG_HIL_ACTUATOR_CONTROLS, t_us, 0, u0, *([0.0] * 15), 0)


def _hello(fr: Framer) -> bytes:
    return fr.encode(MSG_HEARTBEAT, 0, ONBOARD, 8, 0, 4, 3)


def _decode(data: bytes) -> list:
    return Framer(0, 0).decode(data)


# --- the sim's end ---------------------------------------------------------------------------


@pytest.fixture
def sim_and_ctrl():
    """A SimLink (sysid 2) after its handshake with a raw controller socket."""
    sim = SimLink(2, (LO, 0), peer_timeout_s=5.0)
    ctrl, fr = _udp(), Framer(2, 191)
    ctrl.sendto(_hello(Framer(2, 191)), sim.address)
    sim.wait_for_controller(5.0)
    assert sim.peer == ctrl.getsockname()
    yield sim, ctrl, fr
    sim.close()
    ctrl.close()


def test_the_sim_takes_only_its_controllers_answer(sim_and_ctrl):
    sim, ctrl, fr = sim_and_ctrl
    stranger = _udp()
    try:
        sim.send_state(_state(5))
        ctrl.recvfrom(2048)
        # the right ids and step from a stranger's address; another system's and
        # component's answers from the controller's address; an old and a future step
        stranger.sendto(_answer(Framer(2, 191), 5000, 99.0), sim.address)
        ctrl.sendto(_answer(Framer(7, 191), 5000, 98.0), sim.address)
        ctrl.sendto(_answer(Framer(2, 1), 5000, 97.0), sim.address)
        ctrl.sendto(_answer(fr, 4000, 96.0), sim.address)
        ctrl.sendto(_answer(fr, 6000, 95.0), sim.address)
        ctrl.sendto(os.urandom(40), sim.address)
        ctrl.sendto(_answer(fr, 5000, 1.5), sim.address)
        u = sim.recv_controls(5000)
    finally:
        stranger.close()
    c = sim.counters
    assert u[0] == 1.5
    assert (c.rx, c.rx_foreign_addr, c.rx_foreign_id, c.rx_stale, c.rx_future) == (1, 1, 2, 1, 1)
    assert c.rx_foreign == 3 and c.rx_bad >= 1


def test_a_lost_state_is_sent_again(sim_and_ctrl):
    sim, ctrl, fr = sim_and_ctrl
    got = []

    def controller() -> None:
        first, _ = ctrl.recvfrom(2048)  # "lost": not answered
        again, _ = ctrl.recvfrom(2048)
        got.extend((first, again))
        ctrl.sendto(_answer(fr, 7000, 2.5), sim.address)

    th = threading.Thread(target=controller)
    th.start()
    sim.send_state(_state(7))
    t0 = time.monotonic()
    u = sim.recv_controls(7000)
    th.join(5)
    assert u[0] == 2.5
    assert got[0] == got[1]  # the same bytes: an idempotent re-send
    assert sim.counters.tx_resend == 1
    assert time.monotonic() - t0 < 1.0


def test_the_peer_timeout_still_ends_a_run_under_a_flood(sim_and_ctrl):
    sim, _, _ = sim_and_ctrl
    sim.peer_timeout_s = 0.5
    stop = threading.Event()

    def flood() -> None:
        s = _udp()
        fr = Framer(2, 191)
        while not stop.is_set():
            s.sendto(_answer(fr, 3000, 9.0), sim.address)
            s.sendto(os.urandom(30), sim.address)
            time.sleep(0.0005)
        s.close()

    th = threading.Thread(target=flood)
    th.start()
    t0 = time.monotonic()
    try:
        sim.send_state(_state(3))
        with pytest.raises(CommsError, match=r"silent for 0\.5 s"):
            sim.recv_controls(3000)
    finally:
        stop.set()
        th.join(5)
    assert 0.5 <= time.monotonic() - t0 < 2.0
    assert sim.counters.tx_resend >= 5 and sim.counters.rx_foreign_addr > 10


def test_a_strangers_hello_is_not_a_handshake():
    sim = SimLink(1, (LO, 0), peer_timeout_s=5.0)
    s = _udp()
    try:
        s.sendto(_hello(Framer(9, 191)), sim.address)  # another system
        s.sendto(_hello(Framer(1, 1)), sim.address)  # not the onboard computer
        s.sendto(b"\xfd" + os.urandom(50), sim.address)
        with pytest.raises(CommsError, match="no onboard controller"):
            sim.wait_for_controller(0.3)
        assert sim.peer is None and sim.counters.rx_foreign_id == 2
    finally:
        s.close()
        sim.close()


# --- the controller's end --------------------------------------------------------------------


class _Controller(threading.Thread):
    """A ControllerLink loop: answers each state with u0 = north + 10·(calls so far)."""

    def __init__(self, sim_addr, steps: int, sysid: int = 2) -> None:
        super().__init__(daemon=True)
        self.link = ControllerLink(sysid, sim_addr, peer_timeout_s=5.0)
        self.steps, self.calls, self.states, self.error = steps, 0, [], None

    def run(self) -> None:
        try:
            for j in range(self.steps):
                st = self.link.recv_state(first=(j == 0))
                self.states.append(st)
                self.calls += 1
                self.link.send_controls(st.time_ms * 1000, (st.north + 10 * self.calls,))
        except Exception as exc:  # handed to the test
            self.error = exc
        finally:
            self.link.close()  # lingers: answers a repeat of the last state


def test_the_controller_hears_only_its_sim_and_answers_repeats_from_its_cache():
    sim, fr = _udp(), Framer(2, 1)
    stranger = _udp()
    ctrl = _Controller(sim.getsockname(), 2)
    ctrl.start()
    try:
        data, caddr = sim.recvfrom(2048)  # the HEARTBEAT
        assert _decode(data)[0][0] == MSG_HEARTBEAT
        # a forged first state from a stranger (right ids) is no handshake
        stranger.sendto(_state_frames(Framer(2, 1), 0, north=-50.0), caddr)
        sim.sendto(_state_frames(fr, 0, north=1.0), caddr)
        a0, _ = sim.recvfrom(2048)
        while _decode(a0)[0][0] == MSG_HEARTBEAT:  # hellos sent before our state arrived
            a0, _ = sim.recvfrom(2048)
        # the answer was "lost": the same state again gets the same answer, no new call
        sim.sendto(_state_frames(fr, 0, north=1.0), caddr)
        a0bis, _ = sim.recvfrom(2048)
        assert a0bis == a0 and _decode(a0)[0][3][2] == 11.0
        # the one forged datagram of the issue: step 10 000 ms, sysid 2, from a stranger
        stranger.sendto(_state_frames(Framer(2, 1), 10000, north=-60.0), caddr)
        sim.sendto(_state_frames(Framer(5, 1), 1, north=-70.0), caddr)  # another system
        sim.sendto(os.urandom(33), caddr)
        sim.sendto(_state_frames(fr, 1, north=2.0), caddr)
        a1, _ = sim.recvfrom(2048)
        ctrl.join(5)
    finally:
        sim.close()
        stranger.close()
        ctrl.link.close()
    assert ctrl.error is None
    assert [s.time_ms for s in ctrl.states] == [0, 1] and ctrl.calls == 2
    assert _decode(a1)[0][3][:3] == (1000, 0, 22.0)
    c = ctrl.link.counters
    assert c.rx_foreign_addr == 2 and c.rx_foreign_id == 3 and c.rx_dup == 3
    assert c.tx_resend == 1 and c.rx_bad >= 1


def test_a_stale_state_is_dropped_and_a_future_one_is_returned():
    sim, fr = _udp(), Framer(2, 1)
    ctrl = _Controller(sim.getsockname(), 3)
    ctrl.start()
    try:
        _, caddr = sim.recvfrom(2048)
        for t in (4, 2, 9):  # 2 is older than the step answered; 9: the sim skipped (its call)
            sim.sendto(_state_frames(fr, t), caddr)
            if t != 2:
                while _decode(sim.recvfrom(2048)[0])[0][0] == MSG_HEARTBEAT:
                    pass
        sim.sendto(_state_frames(fr, 10), caddr)
        sim.recvfrom(2048)
        ctrl.join(5)
    finally:
        sim.close()
        ctrl.link.close()
    assert ctrl.error is None
    assert [s.time_ms for s in ctrl.states] == [4, 9, 10]
    assert ctrl.link.counters.rx_stale == 3


def test_lockstep_over_a_lossy_pair_of_links_with_a_forked_relay():
    """SimLink ↔ relay ↔ ControllerLink; the relay drops every 7th datagram of each side."""
    import multiprocessing as mp

    sim = SimLink(1, (LO, 0), peer_timeout_s=5.0)
    relay_port = free_udp_ports(1)[0]

    def relay() -> None:
        r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        r.bind((LO, relay_port))
        r.settimeout(3.0)
        ctrl_addr, n = None, {True: 0, False: 0}
        try:
            while True:
                data, addr = r.recvfrom(4096)
                from_sim = addr == sim.address
                n[from_sim] += 1
                if n[from_sim] % 7 == 3:
                    continue  # lost
                if from_sim:
                    r.sendto(data, ctrl_addr)
                else:
                    ctrl_addr = addr
                    r.sendto(data, sim.address)
        except TimeoutError:
            pass
        r.close()

    relay_proc = mp.get_context("fork").Process(target=relay)
    relay_proc.start()
    ctrl = _Controller((LO, relay_port), 200, sysid=1)
    ctrl.start()
    try:
        sim.wait_for_controller(5.0)
        out = []
        for j in range(200):
            sim.send_state(_state(j, north=float(j)))
            out.append(sim.recv_controls(j * 1000)[0])
        ctrl.join(5)
    finally:
        sim.close()
        ctrl.link.close()
        relay_proc.join(10)
        if relay_proc.is_alive():
            relay_proc.kill()
    assert ctrl.error is None and ctrl.calls == 200
    assert out == [j + 10.0 * (j + 1) for j in range(200)]  # each step computed once
    assert sim.counters.tx_resend > 10 and ctrl.link.counters.tx_resend > 5


# --- the GCS endpoint ------------------------------------------------------------------------


def test_a_flood_on_the_gcs_port_costs_a_bounded_poll():
    with GcsEndpoint(1, "quadrotor", remote=(LO, free_udp_ports(1)[0])) as ep:
        s = _udp()
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)  # claims to be us
        spoof = mav.param_request_list_encode(1, 1).pack(mav)
        for i in range(600):
            s.sendto(b"\xfd" + os.urandom(1400) if i % 3 else os.urandom(200), ep.local_address)
            s.sendto(spoof, ep.local_address)
        time.sleep(0.05)
        t0 = time.perf_counter()
        ep.poll()
        one = time.perf_counter() - t0
        assert ep.counters["rx_datagrams"] <= MAX_DATAGRAMS_PER_POLL
        assert one < 0.02, f"one poll took {one * 1e3:.1f} ms"
        for _ in range(200):
            ep.poll()
        s.close()
        assert (
            ep.counters["rx_bad"] > 50 and ep.counters["rx_foreign"] > 20
        )  # the kernel drops many
        assert ep.counters["rx_messages"] == 0 and ep.gcs_address is None


# --- whole runs ------------------------------------------------------------------------------

ROLES = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")


def _run_ports(root: int) -> set[int]:
    """Every UDP port bound by a vehicle process descending from pid root (the launcher)."""
    pids = [pid for pid, (_, cmd) in run_processes(root).items() if any(r in cmd for r in ROLES)]
    return set(udp_ports(pids))


def _junk(rng: random.Random) -> list[bytes]:
    """Random bytes and forged frames with the right and wrong ids, built with pymavlink."""
    out = []
    for sysid in (1, 2, 77):
        for compid in (1, 191):
            m = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            t_ms = rng.randrange(0, 10_001)
            # step 0 is the handshake: a stranger that answers it exactly, right ids and all,
            # cannot be told from the controller without signing (documented limitation)
            t_hil = rng.randrange(1, 10_001)
            att = m.attitude_encode(t_ms, *(rng.uniform(-1, 1) for _ in range(6))).pack(m)
            pos = m.local_position_ned_encode(t_ms, *(rng.uniform(-9, 9) for _ in range(6)))
            ext = m.extended_sys_state_encode(0, 1).pack(m)
            hil = m.hil_actuator_controls_encode(t_hil * 1000, [rng.uniform(-5, 5)] * 16, 0, 0)
            hb = m.heartbeat_encode(ONBOARD, 8, 0, 0, 4).pack(m)
            out += [att + pos.pack(m) + ext, hil.pack(m), hb, att[: rng.randrange(1, 20)]]
    out.append(m.param_request_list_encode(1, 1).pack(m))
    out += [os.urandom(rng.randrange(1, 600)) for _ in range(4)]
    return out


class _Flood(threading.Thread):
    """Sends junk datagrams to the run's sim ports and every port its vehicles own, in
    bursts 10 ms apart, until stopped (or `total` sent); `first_s`/`last_s`: monotonic
    times of its first and last datagram."""

    def __init__(self, fixed: list[int], total: float = float("inf")) -> None:
        super().__init__(daemon=True)
        self.fixed, self.total, self.session = fixed, total, None
        self.stop, self.sent, self.targets = threading.Event(), 0, set(fixed)
        self.first_s = self.last_s = None

    def run(self) -> None:
        rng = random.Random(7)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        last_scan = 0.0
        while not self.stop.is_set() and self.sent < self.total:
            now = time.monotonic()
            if self.session is not None and now - last_scan > 0.2:
                self.targets |= _run_ports(self.session)
                last_scan = now
            for port in sorted(self.targets):
                for data in _junk(rng):
                    try:
                        s.sendto(data, (LO, port))
                        self.sent += 1
                    except OSError:
                        pass
            self.first_s = now if self.first_s is None else self.first_s
            self.last_s = time.monotonic()
            time.sleep(0.01)
        s.close()


def _tandem_run(out: Path, flood: _Flood | None = None) -> tuple[dict, float, float]:
    """(summary, wall s, monotonic s the run ended)."""
    q, u, g = free_udp_ports(3)
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration", "10",
           "--out", str(out), "--quiet", "--json", "--force", "--ports", f"{q},{u}",
           "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", "--gcs", f"127.0.0.1:{g}"]  # fmt: skip
    if flood is not None:
        flood.targets |= {q, u}
        flood.start()
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    if flood is not None:
        flood.session = proc.pid
    try:
        stdout, stderr = proc.communicate(timeout=150)
        ended_s = time.monotonic()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
        if flood is not None:
            flood.stop.set()
            flood.join(5)
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout), ended_s - t0, ended_s


@pytest.fixture(scope="module")
def quiet_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quiet")
    summary, wall, _ = _tandem_run(out)
    return out / "run.mcap", summary, wall


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_flooded_lockstep_run_is_bit_identical_to_a_quiet_one(quiet_run, tmp_path):
    from tandem.analysis.logformat.reader import read_log

    quiet_log, _, quiet_wall = quiet_run
    flood = _Flood([])
    summary, wall, ended_s = _tandem_run(tmp_path, flood)
    # flooded from before the launch to the end of the run, however fast the run went
    assert flood.last_s is not None and flood.sent >= 3_000, flood.sent
    assert flood.last_s >= ended_s - 0.5, (flood.last_s, ended_s)
    assert len(flood.targets) >= 6, flood.targets  # 2 sim links, 2 GCS endpoints, 2 ctrls
    a, b = read_log(quiet_log).rows, read_log(tmp_path / "run.mcap").rows
    for topic in ("/quad/state", "/ugv/state"):
        assert a[topic].shape == b[topic].shape
        assert a[topic].tobytes() == b[topic].tobytes(), topic
    counters = b["/mavlink"]  # t, process, tx, rx, rx_bad, rx_stale, rx_foreign
    for code in (1, 2, 3, 4):
        rows = counters[counters[:, 1] == code]
        # strangers are dropped by address before parsing: rx_foreign, not rx_bad
        assert rows[:, 6].max() > 0, f"process {code}: no foreign datagram counted"
    print(f"quiet run {quiet_wall:.1f} s, flooded run {wall:.1f} s, {flood.sent} datagrams "
          f"to {len(flood.targets)} ports")  # fmt: skip
    print(json.dumps({k: v for k, v in summary.items() if "process" in k or "count" in k}))
