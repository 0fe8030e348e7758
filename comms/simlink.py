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
system are counted and dropped. Frames are converted elsewhere (`comms.frames`);
this module moves NED numbers.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from comms.errors import CommsError

__all__ = ["CommsError", "ControllerLink", "SimLink", "StateMsg", "mavlink"]

_HELLO_PERIOD_S = 0.05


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
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True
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
            for msg in self._parse(data):
                if msg.get_type() == "HEARTBEAT":
                    self.peer = addr

    def send_state(self, st: StateMsg) -> None:
        """Send one step's state datagram to the controller."""
        m = self.mav
        buf = (
            m.attitude_encode(st.time_ms, st.roll, st.pitch, st.yaw,
                              st.rollspeed, st.pitchspeed, st.yawspeed).pack(m)
            + m.local_position_ned_encode(st.time_ms, st.north, st.east, st.down,
                                          st.vn, st.ve, st.vd).pack(m)
            + m.extended_sys_state_encode(0, st.landed_state).pack(m)
        )  # fmt: skip
        self.sock.sendto(buf, self.peer)
        self.counters.tx += 3

    def recv_controls(self, time_usec: int) -> list[float]:
        """Block until HIL_ACTUATOR_CONTROLS for time_usec arrives; return its controls."""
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
            for msg in self._parse(data):
                if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                    continue
                if msg.time_usec == time_usec:
                    self.counters.rx += 1
                    return msg.controls
                self.counters.rx_stale += 1

    def _parse(self, data: bytes) -> list:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except mavlink.MAVError:
            self.counters.rx_bad += 1
            return []
        out = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.counters.rx_bad += 1
            else:
                out.append(msg)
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
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.parser = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.parser.robust_parsing = True
        self.counters = Counters()
        self._pending: list = []

    def _hello(self) -> None:
        m = self.mav
        self.sock.sendto(
            m.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                               0, 0, mavlink.MAV_STATE_ACTIVE).pack(m),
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
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink.MAVError:
                self.counters.rx_bad += 1
                continue
            for msg in msgs:
                t = msg.get_type()
                if t == "BAD_DATA":
                    self.counters.rx_bad += 1
                elif msg.get_srcSystem() != self.sysid:
                    self.counters.rx_foreign += 1
                elif t == "ATTITUDE":
                    att = msg
                elif t == "LOCAL_POSITION_NED":
                    pos = msg
                elif t == "EXTENDED_SYS_STATE":
                    ext = msg
            if att is None or pos is None or att.time_boot_ms != pos.time_boot_ms:
                self.counters.rx_bad += 1
                continue
            self.counters.rx += 3
            return StateMsg(
                att.time_boot_ms, att.roll, att.pitch, att.yaw,
                att.rollspeed, att.pitchspeed, att.yawspeed,
                pos.x, pos.y, pos.z, pos.vx, pos.vy, pos.vz,
                ext.landed_state if ext is not None else 0,
            )  # fmt: skip

    def send_controls(self, time_usec: int, controls: tuple[float, ...]) -> None:
        """Answer a state with HIL_ACTUATOR_CONTROLS for the same sim time."""
        m = self.mav
        padded = list(controls) + [0.0] * (16 - len(controls))
        self.sock.sendto(m.hil_actuator_controls_encode(time_usec, padded, 0, 0).pack(m), self.sim)
        self.counters.tx += 1

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
