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

Datagrams that do not parse, answers for another step, and messages from another
system are counted and dropped. Frames are built and checked by `tandem.comms.mavframe`
(standard MAVLink 2 bytes, several times faster than pymavlink's generic parser).
Frames are converted elsewhere (`tandem.comms.frames`); this module moves NED numbers.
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

__all__ = ["CommsError", "ControllerLink", "SimLink", "StateMsg", "mavlink"]

_HELLO_PERIOD_S = 0.05
_ONBOARD = mavlink.MAV_TYPE_ONBOARD_CONTROLLER


def bind_udp(addr: tuple[str, int]) -> socket.socket:
    """A UDP socket bound to addr; a port in use is a CommsError naming it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise CommsError(f"cannot bind UDP {addr[0]}:{addr[1]}: {exc.strerror}") from None
    return sock


@dataclass
class Counters:
    """Traffic counters of one link end."""

    tx: int = 0
    rx: int = 0
    rx_bad: int = 0
    rx_stale: int = 0
    rx_foreign: int = 0
    by_type: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "tx": self.tx,
            "rx": self.rx,
            "rx_bad": self.rx_bad,
            "rx_stale": self.rx_stale,
            "rx_foreign": self.rx_foreign,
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


class SimLink:
    """The sim's end: waits for its controller, sends states, waits for answers."""

    def __init__(self, sysid: int, bind: tuple[str, int], peer_timeout_s: float = 10.0) -> None:
        self.sysid = sysid
        self.sock = bind_udp(bind)
        self.peer_timeout_s = peer_timeout_s
        self.framer = Framer(sysid, 1)
        self.peer: tuple[str, int] | None = None
        self.counters = Counters()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def wait_for_controller(self, timeout_s: float) -> None:
        """Block until the controller's HEARTBEAT arrives (wall-clock timeout)."""
        deadline = time.monotonic() + timeout_s
        while self.peer is None:
            left = deadline - time.monotonic()
            if left <= 0:
                host, port = self.address
                raise CommsError(f"no onboard controller on UDP {host}:{port} in {timeout_s} s")
            self.sock.settimeout(left)
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            for msgid, sysid, _, v in self._parse(data):
                # only our own onboard controller: HEARTBEAT of type ONBOARD_CONTROLLER
                if msgid == MSG_HEARTBEAT and sysid == self.sysid and v[1] == _ONBOARD:
                    self.peer = addr
                elif msgid == MSG_HEARTBEAT:
                    self.counters.rx_foreign += 1

    def send_state(self, st: StateMsg) -> None:
        """Send one step's state datagram to the controller."""
        enc = self.framer.encode
        t = st.time_ms
        buf = (
            enc(MSG_ATTITUDE, t, st.roll, st.pitch, st.yaw, st.rollspeed, st.pitchspeed,
                st.yawspeed)
            + enc(MSG_LOCAL_POSITION_NED, t, st.north, st.east, st.down, st.vn, st.ve, st.vd)
            + enc(MSG_EXTENDED_SYS_STATE, 0, st.landed_state)
        )  # fmt: skip
        self.sock.sendto(buf, self.peer)
        self.counters.tx += 3

    def recv_controls(self, time_usec: int) -> tuple[float, ...]:
        """Block until HIL_ACTUATOR_CONTROLS for time_usec arrives; return its 16 controls."""
        sock = self.sock
        sock.settimeout(self.peer_timeout_s)
        while True:
            try:
                data, _ = sock.recvfrom(2048)
            except TimeoutError:
                raise CommsError(
                    f"onboard controller silent for {self.peer_timeout_s} s "
                    f"(waiting for step {time_usec} us)"
                ) from None
            for msgid, sysid, _, v in self._parse(data):
                if msgid != MSG_HIL_ACTUATOR_CONTROLS:
                    continue
                if sysid != self.sysid:
                    self.counters.rx_foreign += 1
                elif v[0] == time_usec:
                    self.counters.rx += 1
                    return v[2:18]
                else:
                    self.counters.rx_stale += 1

    def _parse(self, data: bytes) -> list:
        stats = self.framer.stats
        bad = stats.bad + stats.unknown
        out = self.framer.decode(data)
        self.counters.rx_bad += stats.bad + stats.unknown - bad
        return out

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class ControllerLink:
    """The onboard controller's end: announces itself, receives states, sends controls."""

    def __init__(
        self, sysid: int, sim: tuple[str, int], bind: tuple[str, int] = ("127.0.0.1", 0),
        peer_timeout_s: float = 10.0,
    ) -> None:  # fmt: skip
        self.sysid = sysid  # the vehicle's system id (ours is sysid, component 191)
        self.sim = sim
        self.sock = bind_udp(bind)
        self.peer_timeout_s = peer_timeout_s
        self.framer = Framer(sysid, 191)  # MAV_COMP_ID_ONBOARD_COMPUTER
        self.counters = Counters()

    def _hello(self) -> None:
        self.sock.sendto(
            self.framer.encode(MSG_HEARTBEAT, 0, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                               mavlink.MAV_AUTOPILOT_INVALID, 0, mavlink.MAV_STATE_ACTIVE, 3),
            self.sim,
        )  # fmt: skip
        self.counters.tx += 1

    def recv_state(self, first: bool = False) -> StateMsg:
        """Block until the next complete state datagram; the first call says hello."""
        sock = self.sock
        deadline = time.monotonic() + self.peer_timeout_s
        if first:
            self._hello()
        sock.settimeout(_HELLO_PERIOD_S if first else self.peer_timeout_s)
        stats = self.framer.stats
        while True:
            try:
                data, _ = sock.recvfrom(2048)
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise CommsError(
                        f"vehicle sim on UDP {self.sim[0]}:{self.sim[1]} silent for "
                        f"{self.peer_timeout_s} s"
                    ) from None
                if first:
                    self._hello()
                continue
            att = pos = ext = None
            bad = stats.bad + stats.unknown
            for msgid, sysid, _, v in self.framer.decode(data):
                if sysid != self.sysid:
                    self.counters.rx_foreign += 1
                elif msgid == MSG_ATTITUDE:
                    att = v
                elif msgid == MSG_LOCAL_POSITION_NED:
                    pos = v
                elif msgid == MSG_EXTENDED_SYS_STATE:
                    ext = v
            self.counters.rx_bad += stats.bad + stats.unknown - bad
            if att is None or pos is None or att[0] != pos[0]:
                self.counters.rx_bad += 1
                continue
            self.counters.rx += 3
            return StateMsg(att[0], att[1], att[2], att[3], att[4], att[5], att[6],
                            pos[1], pos[2], pos[3], pos[4], pos[5], pos[6],
                            ext[1] if ext is not None else 0)  # fmt: skip

    def send_controls(self, time_usec: int, controls: tuple[float, ...]) -> None:
        """Answer a state with HIL_ACTUATOR_CONTROLS for the same sim time."""
        padded = list(controls) + [0.0] * (16 - len(controls))
        self.sock.sendto(
            self.framer.encode(MSG_HIL_ACTUATOR_CONTROLS, time_usec, 0, *padded, 0), self.sim
        )
        self.counters.tx += 1

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
