"""The lockstep MAVLink link between a simulated vehicle and its onboard controller.

The PX4 SITL pattern over UDP on loopback, with standard `common.xml` messages:

- the controller announces itself with HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER),
  re-sent until the sim answers (a datagram sent before the peer binds is lost);
- at each control step the sim sends one datagram with the vehicle's measured
  state: ATTITUDE and LOCAL_POSITION_NED (time_boot_ms = sim time, ms) and
  EXTENDED_SYS_STATE (the landed state);
- the controller answers with HIL_ACTUATOR_CONTROLS (time_usec = the same sim
  time, µs; controls[0:4] the plant inputs), the message PX4 uses to drive its
  simulator's actuators; the sim steps only once that answer is in (lockstep).

Each end accepts only its peer (DESIGN, Lifetime): the sim learns the controller's
address from its HEARTBEAT, the controller takes the sim's first state from the sim's
address; system and component ids are fixed by the protocol (the vehicle's sysid;
component 1 for the sim, 191 for the controller). Everything else (datagrams from
another address, frames of another system or component, frames that do not parse,
answers for an older step, repeated states) is counted in `Counters` and dropped;
nothing a stranger sends raises.

Loss: steps are numbered by their sim time, so re-sending is idempotent. A sim whose
answer has not come within `resend_s` (30 ms wall) re-sends the state of the step it
waits for; a controller that receives again the state of the step it already answered
re-sends its last answer (the control step is not run again). `peer_timeout_s` still
ends a run whose peer is really gone: it counts from the start of the wait, and traffic
from strangers does not extend it.

Frames are built and checked by `tandem.comms.mavframe` (standard MAVLink 2 bytes,
several times faster than pymavlink's generic parser). Frames are converted elsewhere
(`tandem.comms.frames`); this module moves NED numbers.

Signing (`signing_key`, the 32-byte key of `--signing-key`, as on the ground-station
links; `tandem.comms.signing`): both ends sign every frame (link id `SIM_LINK_ID` +
sysid, `CTRL_LINK_ID` + sysid; wall-clock timestamps) and accept only frames signed with
the same key and newer than their stream's last: a stranger that answers the handshake
exactly, right ids and all, is refused. Refusals are counted (`rx_unsigned`,
`rx_bad_signature`, `rx_replayed`; also in `rx_bad` and `rx_stale`) and named in the
silent-peer error. Without a key nothing is signed, as before.

The handshake alone (`hello_key`: a run's own key, `tandem run` makes one per run): the
controller signs its HEARTBEAT with it and the sim takes a HEARTBEAT as a hello only if it
is so signed, so no one without the key becomes a candidate; after the handshake the sim
hears only its controller's address and the controller only its sim's (addresses a
stranger cannot send from: another user cannot bind a port that is bound), and states and
answers travel unsigned: no cost per step. Unsigned or wrongly signed hellos are counted as
with full signing. `signing_key` (every frame) takes precedence.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from tandem.comms.errors import CommsError
from tandem.comms.mavframe import (
    MSG_ATTITUDE,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_LOCAL_POSITION_NED,
    Framer,
)
from tandem.comms.signing import FrameSigner, Signing

__all__ = [
    "INHERITED_UDP_ENV",
    "CommsError",
    "ControllerLink",
    "Counters",
    "SimLink",
    "StateMsg",
    "bind_udp",
    "inherited_udp_spec",
    "mavlink",
]

_HELLO_PERIOD_S = 0.05
RESEND_S = 0.03  # wall seconds without an answer before the sim re-sends its state
LINGER_S = 0.1  # a closing controller still answers repeats of its last step this long
_ONBOARD = mavlink.MAV_TYPE_ONBOARD_CONTROLLER
SIM_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1: the sim speaks as the vehicle's autopilot
CTRL_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
# signing link ids (with a key): the sim's end 100 + sysid, the controller's 200 + sysid
# (a sim's ground-station link has its sysid)
SIM_LINK_ID, CTRL_LINK_ID = 100, 200
_RX_BYTES = 2048  # a state datagram is 3 frames, < 150 bytes; longer ones are cut (bad)
_NOT_READY = (TimeoutError, BlockingIOError, InterruptedError, ConnectionError)


def _signer(key: bytes | None, link_id: int) -> FrameSigner | None:
    return None if key is None else FrameSigner(Signing(key, link_id))


def _refused_hint(c: Counters) -> str:
    """What to add to a silent-peer error when frames were refused for their signature."""
    n = c.rx_unsigned + c.rx_bad_signature + c.rx_replayed
    if not n:
        return ""
    return (f" ({n} frames refused for their signature: {c.rx_unsigned} unsigned, "
            f"{c.rx_bad_signature} wrongly signed, {c.rx_replayed} replayed; do both ends "
            "have the same --signing-key?)")  # fmt: skip


# HOST:PORT=FD,...: UDP sockets a launcher bound and handed down (`tandem run` binds the
# sims' link ports itself, so no port is ever free between its choice and its use)
INHERITED_UDP_ENV = "TANDEM_INHERITED_UDP"
_inherited: dict[tuple[str, int], int] = {}


def _take_inherited() -> None:
    """Read INHERITED_UDP_ENV once (taken out of the environment: no grandchild gets it)."""
    text = os.environ.pop(INHERITED_UDP_ENV, "")
    for item in filter(None, text.split(",")):
        where, _, fd = item.rpartition("=")
        host, _, port = where.rpartition(":")
        if fd.isdigit() and port.isdigit():
            _inherited[(host, int(port))] = int(fd)


def inherited_udp_spec(sock: socket.socket) -> str:
    """The INHERITED_UDP_ENV item of a bound socket (HOST:PORT=FD)."""
    host, port = sock.getsockname()[:2]
    return f"{host}:{port}={sock.fileno()}"


def bind_udp(addr: tuple[str, int]) -> socket.socket:
    """A UDP socket bound to addr (the one a launcher handed down for addr, if any); a port
    in use is a CommsError naming it."""
    _take_inherited()
    fd = _inherited.pop((addr[0], addr[1]), None)
    if fd is not None:
        try:
            sock = socket.socket(fileno=fd)
        except OSError:
            pass  # not a socket after all: bind as usual
        else:
            if sock.type == socket.SOCK_DGRAM and sock.getsockname()[:2] == addr:
                return sock
            sock.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise CommsError(f"cannot bind UDP {addr[0]}:{addr[1]}: {exc.strerror}") from None
    return sock


@dataclass
class Counters:
    """Traffic counters of one link end (frames unless said otherwise).

    The /mavlink log rows carry tx, rx, rx_bad, rx_stale and rx_foreign; `as_dict`
    (the process summaries) has every reason.
    """

    tx: int = 0  # frames sent, re-sends included
    rx: int = 0  # frames accepted (3 per state, 1 per answer)
    rx_bad: int = 0  # frames or datagrams that do not parse, incomplete states
    rx_stale: int = 0  # from the peer, for a step older than the one awaited
    rx_foreign: int = 0  # rx_foreign_addr + rx_foreign_id
    rx_foreign_addr: int = 0  # datagrams from another address than the peer's
    rx_foreign_id: int = 0  # frames of another system/component (or before the handshake)
    rx_dup: int = 0  # controller: states of the step already answered (answered again)
    rx_future: int = 0  # sim: answers for a step it has not sent yet
    rx_other: int = 0  # the peer's frames of a message this direction does not carry
    tx_resend: int = 0  # datagrams sent again (sim: states; controller: answers)
    # with signing (also in rx_bad: unsigned and wrongly signed; in rx_stale: replayed)
    rx_unsigned: int = 0
    rx_bad_signature: int = 0
    rx_replayed: int = 0
    by_type: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "tx": self.tx,
            "rx": self.rx,
            "rx_bad": self.rx_bad,
            "rx_stale": self.rx_stale,
            "rx_foreign": self.rx_foreign,
            "rx_foreign_addr": self.rx_foreign_addr,
            "rx_foreign_id": self.rx_foreign_id,
            "rx_dup": self.rx_dup,
            "rx_future": self.rx_future,
            "rx_other": self.rx_other,
            "tx_resend": self.tx_resend,
            "rx_unsigned": self.rx_unsigned,
            "rx_bad_signature": self.rx_bad_signature,
            "rx_replayed": self.rx_replayed,
        }


@dataclass(frozen=True)
class StateMsg:
    """One step's measured state as the controller receives it (NED, float32 values)."""

    time_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    north: float
    east: float
    down: float
    vn: float
    ve: float
    vd: float
    landed_state: int


def _decode(framer: Framer, c: Counters, data: bytes) -> list:
    """framer.decode(data), never raising; malformed frames counted in c.rx_bad."""
    if not data:  # an empty datagram holds no frame: counted, not silently dropped
        c.rx_bad += 1
        return []
    stats = framer.stats
    bad, refused = stats.bad + stats.unknown, stats.refused
    try:
        out = framer.decode(data)
    except Exception:  # pragma: no cover - the decoder checks lengths; belt and braces
        c.rx_bad += 1
        return []
    c.rx_bad += stats.bad + stats.unknown - bad
    if stats.refused != refused:  # by the signer, which counts why
        r = framer.signer.rejected
        c.rx_bad += r["unsigned"] - c.rx_unsigned + r["bad_signature"] - c.rx_bad_signature
        c.rx_stale += r["replayed"] - c.rx_replayed
        c.rx_unsigned, c.rx_bad_signature, c.rx_replayed = (
            r["unsigned"],
            r["bad_signature"],
            r["replayed"],
        )
    return out


class SimLink:
    """The sim's end: waits for its controller, sends states, waits for answers."""

    def __init__(
        self, sysid: int, bind: tuple[str, int], peer_timeout_s: float = 10.0,
        resend_s: float = RESEND_S, signing_key: bytes | None = None,
        hello_key: bytes | None = None,
    ) -> None:  # fmt: skip
        self.sysid = sysid
        self.sock = bind_udp(bind)
        self.peer_timeout_s = peer_timeout_s
        self.resend_s = resend_s
        self.sock.settimeout(resend_s)
        self.framer = Framer(sysid, SIM_COMPID, _signer(signing_key, SIM_LINK_ID + sysid))
        # hellos are checked with the run's key (signing_key: every frame already is)
        self.hello_framer = None
        if signing_key is None and hello_key is not None:
            self.hello_framer = Framer(sysid, SIM_COMPID, _signer(hello_key, SIM_LINK_ID + sysid))
        self.peer: tuple[str, int] | None = None  # the controller's address (its HEARTBEAT)
        self.counters = Counters()
        self._last = b""  # the last state datagram, re-sent until it is answered
        self._last_state: StateMsg | None = None  # its state (signed anew for a re-send)
        # Until the first answer, every address that sent a valid HEARTBEAT is a candidate
        # (a stranger's hello must not capture the link); the first to answer is the peer.
        self._candidates: list[tuple[str, int]] = []

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def wait_for_controller(self, timeout_s: float) -> None:
        """Block until our controller's HEARTBEAT arrives (wall-clock timeout); learn its address.

        Only a HEARTBEAT of our system id, component 191, type ONBOARD_CONTROLLER counts;
        anything else before it is counted and dropped.
        """
        c = self.counters
        deadline = time.monotonic() + timeout_s
        try:
            while self.peer is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    host, port = self.address
                    raise CommsError(f"no onboard controller on UDP {host}:{port} in "
                                     f"{timeout_s} s{_refused_hint(c)}")  # fmt: skip
                self.sock.settimeout(min(left, self.resend_s))
                try:
                    data, addr = self.sock.recvfrom(_RX_BYTES)
                except _NOT_READY:
                    continue
                for msgid, sysid, compid, v in _decode(self.hello_framer or self.framer, c, data):
                    if self._is_hello(msgid, sysid, compid, v):
                        self.peer = addr
                        self._candidates = [addr]
                        break
                    c.rx_foreign_id += 1
                    c.rx_foreign += 1
        finally:
            self.sock.settimeout(self.resend_s)

    def _state_datagram(self, st: StateMsg) -> bytes:
        enc = self.framer.encode
        t = st.time_ms
        return (
            enc(MSG_ATTITUDE, t, st.roll, st.pitch, st.yaw, st.rollspeed, st.pitchspeed,
                st.yawspeed)
            + enc(MSG_LOCAL_POSITION_NED, t, st.north, st.east, st.down, st.vn, st.ve, st.vd)
            + enc(MSG_EXTENDED_SYS_STATE, 0, st.landed_state)
        )  # fmt: skip

    def _again(self) -> bytes:
        """The last state datagram to send again: the same bytes, or signed anew (a signed
        frame sent twice is a replay its receiver refuses)."""
        if self.framer.signer is not None and self._last_state is not None:
            self._last = self._state_datagram(self._last_state)
        return self._last

    def send_state(self, st: StateMsg) -> None:
        """Send one step's state datagram to the controller (kept for re-sends)."""
        buf = self._state_datagram(st)
        self._last, self._last_state = buf, st
        if self._candidates:
            self._send_candidates()
        else:
            self.sock.sendto(buf, self.peer)
        self.counters.tx += 3

    def _is_hello(self, msgid: int, sysid: int, compid: int, v: tuple) -> bool:
        return (msgid == MSG_HEARTBEAT and sysid == self.sysid and compid == CTRL_COMPID
                and v[1] == _ONBOARD)  # fmt: skip

    def _signed_hello(self, data: bytes) -> bool:
        """Whether data holds a hello the run's key signed (True without a hello key)."""
        if self.hello_framer is None:
            return True
        return any(self._is_hello(*m) for m in _decode(self.hello_framer, self.counters, data))

    def _send_candidates(self, again: bool = False) -> None:
        for addr in self._candidates:
            self.sock.sendto(self._again() if again else self._last, addr)

    def _unconfirmed(self, data: bytes, addr: tuple[str, int], time_usec: int):
        """Before the first answer: a datagram from another address than the first hello's.

        A valid HEARTBEAT makes its sender a candidate (up to 64, sent the state too); a
        candidate's answer for the awaited step makes it the peer (its controls returned).
        """
        c, cands = self.counters, self._candidates
        known = addr in cands
        hello = False
        for msgid, sid, compid, v in _decode(self.framer, c, data):
            if self._is_hello(msgid, sid, compid, v):
                if not self._signed_hello(data):
                    continue  # (counted by the hello framer: unsigned, wrongly signed)
                hello = True
                if addr not in cands and len(cands) < 64:
                    cands.append(addr)
                    self.sock.sendto(self._again(), addr)
            elif (
                known
                and msgid == MSG_HIL_ACTUATOR_CONTROLS
                and sid == self.sysid
                and (compid == CTRL_COMPID and v[0] == time_usec)
            ):
                self.peer = addr
                self._candidates = []
                c.rx += 1
                return v[2:18]
            elif known:
                c.rx_foreign_id += 1
                c.rx_foreign += 1
        if not known and not hello:
            c.rx_foreign_addr += 1
            c.rx_foreign += 1
        return None

    def recv_controls(self, time_usec: int) -> tuple[float, ...]:
        """Block until the controller's HIL_ACTUATOR_CONTROLS for time_usec; its 16 controls.

        Re-sends the last state every `resend_s` of wall time without the answer; a
        CommsError after `peer_timeout_s` without it.
        """
        recvfrom, peer, c, framer = self.sock.recvfrom, self.peer, self.counters, self.framer
        sysid = self.sysid
        now = time.monotonic()
        resend_at = now + self.resend_s
        deadline = now + self.peer_timeout_s
        while True:
            try:
                data, addr = recvfrom(_RX_BYTES)
            except _NOT_READY:
                pass
            else:
                if addr == peer:
                    for msgid, sid, compid, v in _decode(framer, c, data):
                        if sid != sysid or compid != CTRL_COMPID:
                            c.rx_foreign_id += 1
                            c.rx_foreign += 1
                        elif msgid != MSG_HIL_ACTUATOR_CONTROLS:
                            c.rx_other += 1
                        elif v[0] == time_usec:
                            c.rx += 1
                            if self._candidates:
                                self._candidates = []  # confirmed
                            return v[2:18]
                        elif v[0] < time_usec:
                            c.rx_stale += 1
                        else:
                            c.rx_future += 1
                elif self._candidates:
                    u = self._unconfirmed(data, addr, time_usec)
                    if u is not None:
                        return u
                else:
                    c.rx_foreign_addr += 1
                    c.rx_foreign += 1
            now = time.monotonic()
            if now >= resend_at:
                if now >= deadline:
                    raise CommsError(
                        f"onboard controller silent for {self.peer_timeout_s} s "
                        f"(waiting for step {time_usec} us){_refused_hint(c)}"
                    )
                if self._candidates:
                    self._send_candidates(again=True)
                else:
                    self.sock.sendto(self._again(), peer)
                c.tx += 3
                c.tx_resend += 1
                resend_at = now + self.resend_s

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class ControllerLink:
    """The onboard controller's end: announces itself, receives states, sends controls."""

    def __init__(
        self, sysid: int, sim: tuple[str, int], bind: tuple[str, int] = ("127.0.0.1", 0),
        peer_timeout_s: float = 10.0, signing_key: bytes | None = None,
        hello_key: bytes | None = None,
    ) -> None:  # fmt: skip
        self.sysid = sysid  # the vehicle's system id (ours is sysid, component 191)
        self.sim = sim
        self.sock = bind_udp(bind)
        self.sock.settimeout(_HELLO_PERIOD_S)
        self.peer_timeout_s = peer_timeout_s
        self.framer = Framer(sysid, CTRL_COMPID, _signer(signing_key, CTRL_LINK_ID + sysid))
        # the HEARTBEAT signed with the run's key (signing_key: every frame already is)
        self.hello_framer = self.framer
        if signing_key is None and hello_key is not None:
            signer = _signer(hello_key, CTRL_LINK_ID + sysid)
            self.hello_framer = Framer(sysid, CTRL_COMPID, signer)
        self.counters = Counters()
        self.peer: tuple[str, int] | None = None  # the sim's address (its first state)
        self._returned_ms = -1  # the step of the last state returned (not yet answered)
        self._answered_ms = -1  # the step of the last answer sent, and that answer
        self._answer = b""
        self._answer_values: tuple | None = None  # (time_usec, controls) of that answer

    def _answer_again(self) -> bytes:
        """The last answer to send again: the same bytes, or signed anew (a signed frame
        sent twice is a replay the sim refuses)."""
        if self.framer.signer is not None and self._answer_values is not None:
            t, padded = self._answer_values
            self._answer = self.framer.encode(MSG_HIL_ACTUATOR_CONTROLS, t, 0, *padded, 0)
        return self._answer

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def _hello(self) -> None:
        self.sock.sendto(
            self.hello_framer.encode(MSG_HEARTBEAT, 0, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                               mavlink.MAV_AUTOPILOT_INVALID, 0, mavlink.MAV_STATE_ACTIVE, 3),
            self.sim,
        )  # fmt: skip
        self.counters.tx += 1

    def _is_sim(self, addr: tuple[str, int]) -> bool:
        """Before the handshake: may addr be our sim (the address we send to)?"""
        host, port = self.sim
        return addr == self.sim or (host == "0.0.0.0" and addr[1] == port)

    def recv_state(self, first: bool = False) -> StateMsg:
        """Block until the state of a step after the one last answered; the first call says hello.

        The HEARTBEAT is repeated every 50 ms until the sim's first state arrives. A
        repeated state of the step already answered gets that answer again; older states
        are stale. CommsError after `peer_timeout_s` without a new state.
        """
        recvfrom, c, framer, sysid = self.sock.recvfrom, self.counters, self.framer, self.sysid
        now = time.monotonic()
        deadline = now + self.peer_timeout_s
        hello_at = now
        if first or self.peer is None:
            self._hello()
            hello_at = now + _HELLO_PERIOD_S
        while True:
            try:
                data, addr = recvfrom(_RX_BYTES)
            except _NOT_READY:
                pass
            else:
                peer = self.peer
                if addr == peer or (peer is None and self._is_sim(addr)):
                    att = pos = ext = None
                    for msgid, sid, compid, v in _decode(framer, c, data):
                        if sid != sysid or compid != SIM_COMPID:
                            c.rx_foreign_id += 1
                            c.rx_foreign += 1
                        elif msgid == MSG_ATTITUDE:
                            att = v
                        elif msgid == MSG_LOCAL_POSITION_NED:
                            pos = v
                        elif msgid == MSG_EXTENDED_SYS_STATE:
                            ext = v
                        else:
                            c.rx_other += 1
                    if att is not None and pos is not None and att[0] == pos[0]:
                        t = att[0]
                        if t > self._answered_ms:
                            if peer is None:
                                self.peer = addr
                            c.rx += 3
                            self._returned_ms = t
                            return StateMsg(t, att[1], att[2], att[3], att[4], att[5], att[6],
                                            pos[1], pos[2], pos[3], pos[4], pos[5], pos[6],
                                            ext[1] if ext is not None else 0)  # fmt: skip
                        if t == self._answered_ms:
                            c.rx_dup += 3
                            self.sock.sendto(self._answer_again(), addr)
                            c.tx += 1
                            c.tx_resend += 1
                        else:
                            c.rx_stale += 3
                    elif att is not None or pos is not None:
                        c.rx_bad += 1  # half a state, or two steps' halves
                else:
                    c.rx_foreign_addr += 1
                    c.rx_foreign += 1
            now = time.monotonic()
            if now >= deadline:
                raise CommsError(
                    f"vehicle sim on UDP {self.sim[0]}:{self.sim[1]} silent for "
                    f"{self.peer_timeout_s} s{_refused_hint(c)}"
                )
            if self.peer is None and now >= hello_at:
                self._hello()
                hello_at = now + _HELLO_PERIOD_S

    def send_controls(self, time_usec: int, controls: tuple[float, ...]) -> None:
        """Answer the state last returned with HIL_ACTUATOR_CONTROLS for the same sim time.

        The answer is kept: a repeated state of this step gets it again.
        """
        padded = list(controls) + [0.0] * (16 - len(controls))
        buf = self.framer.encode(MSG_HIL_ACTUATOR_CONTROLS, time_usec, 0, *padded, 0)
        self._answer, self._answer_values = buf, (time_usec, padded)
        self._answered_ms = self._returned_ms if self._returned_ms >= 0 else time_usec // 1000
        self.sock.sendto(buf, self.peer or self.sim)
        self.counters.tx += 1

    def close(self, linger_s: float = LINGER_S) -> None:
        """Answer repeats of the last step for linger_s (its answer may be lost), then close.

        Idempotent. Without it a lost last answer would leave the sim waiting for
        `peer_timeout_s` at the very end of a run.
        """
        sock = self.sock
        if sock.fileno() < 0:
            return
        if self.peer is not None and self._answer and linger_s > 0:
            end = time.monotonic() + linger_s
            c, last = self.counters, self._answered_ms
            while (left := end - time.monotonic()) > 0:
                sock.settimeout(left)
                try:
                    data, addr = sock.recvfrom(_RX_BYTES)
                except _NOT_READY:
                    continue
                except OSError:
                    break
                if addr != self.peer:
                    c.rx_foreign_addr += 1
                    c.rx_foreign += 1
                    continue
                for msgid, sid, compid, v in _decode(self.framer, c, data):
                    if (
                        msgid == MSG_ATTITUDE
                        and (sid, compid) == (self.sysid, SIM_COMPID)
                        and (v[0] == last)
                    ):
                        c.rx_dup += 3
                        sock.sendto(self._answer_again(), addr)
                        c.tx += 1
                        c.tx_resend += 1
        sock.close()
