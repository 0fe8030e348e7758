"""The sim↔controller link signed with `--signing-key` (MAVLink 2 signing, as on the
ground-station links): over real loopback UDP sockets, then a whole lockstep run.

- A stranger that answers the handshake exactly (right system and component ids, the
  controller's HEARTBEAT and the awaited step's HIL_ACTUATOR_CONTROLS, unsigned or signed
  with another key) is refused and counted; the real controller is taken.
- A lost answer is recovered: the sim's re-sent state and the controller's re-sent
  answer are signed anew (the same signed bytes twice would be a replay, refused).
- A controller with another key never gets past the handshake, and the sim's error says
  why.
- A signed lockstep `tandem run` writes the same trajectory as an unsigned one, with no
  frame refused.
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tandem.comms.errors import CommsError
from tandem.comms.mavframe import MSG_HEARTBEAT, MSG_HIL_ACTUATOR_CONTROLS, Framer
from tandem.comms.signing import FrameSigner, Signing, key_from_passphrase
from tandem.comms.simlink import ControllerLink, SimLink, StateMsg
from tests.conftest import free_tcp_port, free_udp_ports

pytestmark = pytest.mark.timeout(120)

LO = "127.0.0.1"
KEY = key_from_passphrase("the run's passphrase")
OTHER = key_from_passphrase("another passphrase")


def _state(t_ms: int) -> StateMsg:
    return StateMsg(t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0, 1)


def _stranger_frames(framer: Framer, t_us: int) -> list[bytes]:
    hello = framer.encode(MSG_HEARTBEAT, 0, 18, 8, 0, 4, 3)
    answer = framer.encode(MSG_HIL_ACTUATOR_CONTROLS, t_us, 0, 99.0, *([0.0] * 15), 0)
    return [hello, answer]


def test_a_stranger_answering_the_handshake_exactly_is_refused():
    sim = SimLink(2, (LO, 0), peer_timeout_s=5.0, signing_key=KEY)
    ctrl = ControllerLink(2, sim.address, peer_timeout_s=5.0, signing_key=KEY)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind((LO, 0))
    try:
        for framer in (Framer(2, 191), Framer(2, 191, FrameSigner(Signing(OTHER, 202)))):
            for frame in _stranger_frames(framer, 0):
                stranger.sendto(frame, sim.address)
        got: dict = {}

        def controller() -> None:
            st = ctrl.recv_state(first=True)
            ctrl.send_controls(st.time_ms * 1000, (9.81, 0.0, 0.0, 0.0))
            got["state"] = st

        t = threading.Thread(target=controller)
        t.start()
        sim.wait_for_controller(5.0)
        sim.send_state(_state(0))
        for frame in _stranger_frames(Framer(2, 191), 0):  # and during the step
            stranger.sendto(frame, sim.address)
        controls = sim.recv_controls(0)
        t.join(5)
        assert controls[0] == pytest.approx(9.81, abs=1e-6)  # the controller's, not 99
        assert sim.peer == ctrl.address
        c = sim.counters
        assert c.rx_unsigned >= 2 and c.rx_bad_signature == 2 and c.rx_replayed == 0
        assert c.rx_bad >= c.rx_unsigned + c.rx_bad_signature
        assert ctrl.counters.rx_unsigned == ctrl.counters.rx_bad_signature == 0
    finally:
        stranger.close()
        ctrl.close(linger_s=0)
        sim.close()


class _LossyRelay(threading.Thread):
    """UDP relay between a controller and its sim that drops the controller's first
    HIL_ACTUATOR_CONTROLS datagram (a lost answer)."""

    def __init__(self, sim: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.sim = sim
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LO, 0))
        self.sock.settimeout(0.05)
        self.ctrl: tuple[str, int] | None = None
        self.dropped = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            if addr == self.sim:
                if self.ctrl is not None:
                    self.sock.sendto(data, self.ctrl)
                continue
            self.ctrl = addr
            if not self.dropped and Framer(0, 0).decode(data)[0][0] == MSG_HIL_ACTUATOR_CONTROLS:
                self.dropped += 1
                continue
            self.sock.sendto(data, self.sim)


def test_a_lost_answer_is_recovered_with_frames_signed_anew():
    sim = SimLink(2, (LO, 0), peer_timeout_s=5.0, signing_key=KEY)
    relay = _LossyRelay(sim.address)
    relay.start()
    ctrl = ControllerLink(2, relay.sock.getsockname(), peer_timeout_s=5.0, signing_key=KEY)
    try:

        def controller() -> None:
            for k in range(3):
                st = ctrl.recv_state(first=k == 0)
                ctrl.send_controls(st.time_ms * 1000, (float(k), 0.0, 0.0, 0.0))

        t = threading.Thread(target=controller)
        t.start()
        sim.wait_for_controller(5.0)
        for k in range(3):
            sim.send_state(_state(k))
            assert sim.recv_controls(k * 1000)[0] == float(k)
        t.join(5)
        assert relay.dropped == 1
        assert sim.counters.tx_resend >= 1 and ctrl.counters.rx_dup >= 3  # re-sent both ways
        for c in (sim.counters, ctrl.counters):
            assert c.rx_replayed == c.rx_unsigned == c.rx_bad_signature == 0, c
    finally:
        relay.stop.set()
        ctrl.close(linger_s=0)
        sim.close()
        relay.join(2)
        relay.sock.close()


def test_a_controller_with_another_key_is_named_in_the_sims_error():
    sim = SimLink(2, (LO, 0), peer_timeout_s=5.0, signing_key=KEY)
    ctrl = ControllerLink(2, sim.address, peer_timeout_s=2.0, signing_key=OTHER)
    said: list[str] = []

    def controller() -> None:  # says hello, signed with the other key, until it gives up
        try:
            ctrl.recv_state(first=True)
        except CommsError as exc:
            said.append(str(exc))

    t = threading.Thread(target=controller)
    t.start()
    try:
        with pytest.raises(CommsError, match=r"refused for their signature: 0 unsigned, \d+ "
                           r"wrongly signed.*same --signing-key"):  # fmt: skip
            sim.wait_for_controller(1.5)
    finally:
        t.join(5)
        ctrl.close(linger_s=0)
        sim.close()
    assert said and "silent for 2.0 s" in said[0]


def _run(out, *extra: str) -> dict:
    q, u, g = free_udp_ports(3)
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration", "5",
           "--out", str(out), "--quiet", "--json", "--ports", f"{q},{u}", "--gcs",
           f"127.0.0.1:{g}", "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", *extra]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=100, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)


@pytest.mark.slow
def test_a_signed_lockstep_run_is_the_unsigned_run(tmp_path):
    from tandem.analysis.logformat.reader import read_log

    key = tmp_path / "passphrase"
    key.write_text("the run's passphrase\n")
    key.chmod(0o600)
    plain = _run(tmp_path / "plain")
    signed = _run(tmp_path / "signed", "--signing-key", str(key))
    a = read_log(tmp_path / "plain" / "run.mcap").rows
    b = read_log(tmp_path / "signed" / "run.mcap").rows
    for topic in ("/quad/state", "/ugv/state", "/quad/command", "/ugv/command"):
        assert a[topic].tobytes() == b[topic].tobytes(), topic
    for summary in (plain, signed):
        for port, drops in summary["port_drops"].items():
            if "ctrl" in port or "sim" in port.split("/")[-1]:
                r = drops["reasons"]
                assert r["rx_unsigned"] == r["rx_bad_signature"] == r["rx_replayed"] == 0, port
                assert drops["rx"] > 0, port


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 200), st.integers(0, 255))
def test_a_signed_decoder_takes_only_frames_signed_with_its_key(junk, at, flip):
    """Whatever bytes arrive (junk around a genuine signed frame, one byte of it changed),
    decoding never raises, and a frame is taken only as the genuine one was sent."""
    sender = Framer(2, 191, FrameSigner(Signing(KEY, 202)))
    genuine = sender.encode(MSG_HIL_ACTUATOR_CONTROLS, 5000, 0, 1.5, *([0.0] * 15), 0)
    damaged = bytearray(genuine)
    damaged[at % len(damaged)] ^= flip
    rx = Framer(2, 1, FrameSigner(Signing(KEY, 102)))
    out = rx.decode(junk + bytes(damaged) + junk)
    ref = Framer(2, 1).decode(genuine)[0]
    if flip:  # any byte changed breaks the framing, the checksum or the signature
        assert out == []
    elif b"\xfd" not in junk:  # (junk with a start marker may swallow the frame)
        assert out == [ref]


# --- the handshake alone signed with the run's key (every tandem run) ------------------


def test_a_stranger_who_answers_first_cannot_take_a_link_whose_handshake_is_signed():
    """hello_key: the stranger's hello (unsigned, or signed with another key) makes it no
    candidate, so its answer for the awaited step, sent before the controller's, is
    dropped; the states and answers themselves travel unsigned."""
    sim = SimLink(1, (LO, 0), peer_timeout_s=5.0, hello_key=KEY)
    ctrl = ControllerLink(1, sim.address, peer_timeout_s=5.0, hello_key=KEY)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind((LO, 0))
    try:
        for framer in (Framer(1, 191), Framer(1, 191, FrameSigner(Signing(OTHER, 201)))):
            for frame in _stranger_frames(framer, 0):
                stranger.sendto(frame, sim.address)
        got: dict = {}
        started = threading.Event()

        def controller() -> None:
            started.wait(5)
            st = ctrl.recv_state(first=True)
            ctrl.send_controls(st.time_ms * 1000, (9.81, 0.0, 0.0, 0.0))
            got["state"] = st

        t = threading.Thread(target=controller)
        t.start()
        started.set()
        sim.wait_for_controller(5.0)
        sim.send_state(_state(0))
        for framer in (Framer(1, 191), Framer(1, 191, FrameSigner(Signing(OTHER, 201)))):
            for frame in _stranger_frames(framer, 0):  # hello and answer, before the real one
                stranger.sendto(frame, sim.address)
        controls = sim.recv_controls(0)
        t.join(5)
        assert controls[0] == pytest.approx(9.81, abs=1e-6)  # the controller's, not 99
        assert sim.peer == ctrl.address
        c = sim.counters
        assert c.rx_unsigned >= 2 and c.rx_bad_signature >= 2  # the stranger's hellos
        assert got["state"].north == pytest.approx(1.0)
        # after the handshake nothing is signed: the state datagram is 3 unsigned frames
        assert all(b[2] & 0x01 == 0 for b in _frames(sim._last))
    finally:
        stranger.close()
        ctrl.close(linger_s=0)
        sim.close()


def _frames(datagram: bytes) -> list[bytes]:
    """The MAVLink 2 frames of a datagram, unsigned ones (STX, len, flags ...)."""
    out, i = [], 0
    while i < len(datagram):
        n = 12 + datagram[i + 1] + (13 if datagram[i + 2] & 0x01 else 0)
        out.append(datagram[i : i + n])
        i += n
    return out


def test_a_controller_without_the_run_key_gets_no_handshake():
    sim = SimLink(2, (LO, 0), peer_timeout_s=2.0, hello_key=KEY)
    ctrl = ControllerLink(2, sim.address, peer_timeout_s=2.0)  # unsigned hellos

    def hello() -> None:
        with contextlib.suppress(CommsError, OSError):  # (ends when the socket closes)
            ctrl.recv_state(first=True)

    t = threading.Thread(target=hello, daemon=True)
    try:
        t.start()
        with pytest.raises(CommsError, match=r"no onboard controller.*unsigned"):
            sim.wait_for_controller(1.0)
        assert sim.peer is None and sim.counters.rx_unsigned > 0
    finally:
        ctrl.close(linger_s=0)
        sim.close()
        t.join(5)
