"""What a ground station sees of one simulated vehicle: MAVLink 2 over UDP.

`GcsEndpoint` is the GCS port of a sim process (DESIGN, Processes). Like PX4
SITL it sends to UDP 14550 on loopback, where QGroundControl, MAVProxy or
``mavutil.mavlink_connection('udpin:127.0.0.1:14550')`` listen, from its own
socket, so the ground station can answer to the datagrams' source address.

Everything here is in the MAVLink frame: NED positions and velocities, FRD
Euler angles and body rates. Convert from the paper's frame with
`tandem.comms.frames` before building a `Telemetry`.

Time: the sim calls `update(t_s, tel)` at every physics step with the sim
time; the telemetry burst is due in **sim time** (every `telemetry_period_s`), so a
faster-than-real-time sim sends it faster in wall time, and a paused lockstep sim sends
none. HEARTBEAT: in sim time too (every `heartbeat_period_s`) unless `start_wall_clock()`
was called: then a thread of the endpoint sends it every `heartbeat_period_s` of **wall
time** whatever the sim does (a lockstep sim blocked on a slow controller still has a
live link), answers requests (it polls the socket; the sim no longer calls `poll`), and
sends HOME_POSITION and GPS_GLOBAL_ORIGIN when a new ground station appears and every
`HOME_PERIOD_S` of wall time (ArduPilot streams them at a low rate too). The thread
touches only the socket, the parser, the parameter table and the counters, never the
simulation: lockstep results do not depend on it. Thread safety: sends from both threads
take one lock (the MAVLink object's sequence numbers and signing timestamp, the socket,
the tx counters) that is never held across anything that can wait (the socket is
non-blocking); only the thread parses, answers and counts what arrives (`poll` refuses
once it runs); accepted PARAM_SETs reach the sim through a deque (`take_param_changes`).
`close` stops and joins the thread; so does an atexit hook for an endpoint never closed.

Parameters (`GcsParam`): sent as MAV_PARAM_TYPE_REAL32 (integers as exact floats: with
MAV_AUTOPILOT_GENERIC there is no agreed integer encoding, MAVSDK reads int32 bytewise
and MAVProxy casts). PARAM_SET of a writable parameter in range is applied to the table,
answered with PARAM_VALUE of the new value (to every ground station) and queued for the
sim (`take_param_changes`); a refused one (read-only, every set while
`refuse_param_set` holds a reason, e.g. lockstep, a param_type other than REAL32, not
finite, out of range, not an integer) is answered with PARAM_VALUE of the unchanged value
and a STATUSTEXT (severity WARNING) giving the reason; a PARAM_SET of a name the vehicle
does not have gets the STATUSTEXT only (``param_set_unknown``). PARAM_REQUEST_READ takes
param_index when it is >= 0, else param_id; an unknown one is counted
(``param_read_unknown``) and not answered.

Home: HOME_POSITION and GPS_GLOBAL_ORIGIN carry `home` (the NED origin); they are sent
on request too (MAV_CMD_REQUEST_MESSAGE with param1 = the message id, or
MAV_CMD_GET_HOME_POSITION, as COMMAND_LONG or COMMAND_INT), after a COMMAND_ACK ACCEPTED.
GPS_RAW_INT (3D fix) is part of the telemetry burst, and SYS_STATUS reports the GPS
present, enabled and healthy: what MAVSDK's `telemetry.health()` reads for
is_global_position_ok / is_local_position_ok; HOME_POSITION sets is_home_position_ok.

Signing (optional, `signing=`; `tandem.comms.signing`): with a key every frame sent is
signed (wall-clock timestamps, a link id of its own) and only frames signed with the same
key and newer than their stream's last are accepted; unsigned, wrongly signed and
replayed frames are counted (``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``)
and dropped. Without a key nothing is signed and everything well-formed is accepted.

Wire: MAVLink 2 framing from ``pymavlink.dialects.v20.common`` on a plain
non-blocking UDP socket (no mavutil), standard ``common.xml`` messages only,
component id MAV_COMP_ID_AUTOPILOT1. Every datagram is parsed on its own
(a truncated frame never joins the next datagram).

Strangers: anyone may be a ground station, but what cannot be one is counted and
dropped, never raising: datagrams that do not start with a MAVLink start marker (as
every MAVLink UDP sender writes them) or are longer than any GCS datagram
(`MAX_DATAGRAM_BYTES`), bad or truncated frames (``rx_bad``); messages for another
system or component, or claiming our own system id (``rx_foreign``, within
``rx_ignored``). A flood cannot slow the sim loop: `poll` reads at most
`MAX_DATAGRAMS_PER_POLL` datagrams and parses at most about `MAX_BYTES_PER_POLL` bytes;
the rest waits in the socket for the next poll (or is dropped by the kernel).
"""

from __future__ import annotations

import atexit
import errno
import importlib.metadata
import logging
import math
import re
import socket
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

from tandem.comms.errors import CommsError
from tandem.comms.frames import DEFAULT_HOME, ned_to_global
from tandem.comms.signing import SignedLink, Signing

__all__ = [
    "DEFAULT_HOME",
    "DEFAULT_REMOTE",
    "CommsError",
    "GcsEndpoint",
    "GcsLinkCounters",
    "GcsParam",
    "ParamChange",
    "Telemetry",
    "VehicleKind",
]

logger = logging.getLogger(__name__)

VehicleKind = Literal["quadrotor", "rover"]

DEFAULT_REMOTE: tuple[str, int] = ("127.0.0.1", 14550)  # QGroundControl's UDP listen port

COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
PARAM_ID_MAX_CHARS = 16  # PARAM_VALUE.param_id is char[16]
STATUSTEXT_CHUNK_CHARS = 50  # STATUSTEXT.text is char[50]; longer texts go in chunks
HOME_PERIOD_S = 5.0  # s of wall time between HOME_POSITION/GPS_GLOBAL_ORIGIN (wall clock)
WALL_POLL_S = 0.02  # s: the wall-clock thread polls the socket this often
WALL_JOIN_S = 2.0  # s: close() waits at most this long for the thread (it polls every 20 ms)
FLOAT32_EXACT_INT = 2**24  # integers up to this are exact in a REAL32 parameter
# A flood cannot starve the sim loop: bounded work per poll (~0.5 ms at worst), the rest
# waits for the next poll. pymavlink's parser costs ~0.1 µs a byte of junk, ~10 µs a frame.
MAX_DATAGRAMS_PER_POLL = 32
MAX_BYTES_PER_POLL = 4096  # parsed per poll (the datagram that crosses it is still parsed)
MAX_DATAGRAM_BYTES = 2048  # larger ones are dropped unparsed (a MAVLink 2 frame is <= 280)
_STX_BYTES = (0xFD, 0xFE)  # MAVLink 2, MAVLink 1
_SCHEDULE_EPS_S = 1e-9  # s, so that t = k·period computed in floats is on time, not one step late
_UDP_MAX_BYTES = 65535
_SIG_REJECTED = "Invalid signature"  # pymavlink's BAD_DATA reason for a refused frame

_MAV_TYPE = {"quadrotor": mavlink2.MAV_TYPE_QUADROTOR, "rover": mavlink2.MAV_TYPE_GROUND_ROVER}

_S = mavlink2
_SENSORS_COMMON = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY
)
_SENSORS = {
    "quadrotor": _SENSORS_COMMON
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL,
    "rover": _SENSORS_COMMON,
}

_CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
_GPS_SATELLITES = 12  # a simulated GPS with a good fix (MAVSDK wants >= 8 without SYS_STATUS)
_ID_HOME = mavlink2.MAVLINK_MSG_ID_HOME_POSITION
_ID_ORIGIN = mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
_ID_VERSION = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION


@dataclass(frozen=True, slots=True)
class GcsParam:
    """One parameter offered over the parameter protocol (sent as REAL32).

    name: 1..16 ASCII characters; value: its value (finite); writable: whether PARAM_SET
    may change it; lo_value, hi_value: the accepted range (inclusive); integer: the
    value must be a whole number (|v| < 2**24, exact in a REAL32); why_read_only: the
    reason a PARAM_SET is refused (a STATUSTEXT), when not writable.
    """

    name: str
    value: float
    writable: bool = False
    lo_value: float = -math.inf
    hi_value: float = math.inf
    integer: bool = False
    why_read_only: str = "read-only"


class ParamChange(NamedTuple):
    """An accepted PARAM_SET: parameter name, its index, old and new value."""

    name: str
    index: int
    old: float
    new: float


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One sample of a vehicle's state, in MAVLink's frames (NED, FRD body).

    Build it from the paper's frame with `tandem.comms.frames` (north = x, east = −y,
    down = −z, roll = φ, pitch = −θ, yaw = −ψ).
    """

    north_m: float  # m, NED position relative to home
    east_m: float  # m
    down_m: float  # m (negative above home)
    vn_m_s: float = 0.0  # m/s, NED velocity
    ve_m_s: float = 0.0  # m/s
    vd_m_s: float = 0.0  # m/s
    roll_rad: float = 0.0  # rad, ZYX Euler angles of the FRD body in NED
    pitch_rad: float = 0.0  # rad
    yaw_rad: float = 0.0  # rad, from north towards east
    rollspeed_rad_s: float = 0.0  # rad/s, p
    pitchspeed_rad_s: float = 0.0  # rad/s, q
    yawspeed_rad_s: float = 0.0  # rad/s, r
    landed_state: int = mavlink2.MAV_LANDED_STATE_UNDEFINED  # MAV_LANDED_STATE value
    armed: bool = False
    battery_remaining_pct: int = -1  # %, 0..100, −1 = not reported


def _int_clamped(value: float, lo: int, hi: int, nan_value: int) -> int:
    """round(value) clamped to [lo, hi]; NaN gives nan_value (wire fields cannot hold NaN)."""
    if math.isnan(value):
        return nan_value
    if value >= hi:
        return hi
    if value <= lo:
        return lo
    return round(value)


def _shortest_float32(value: float) -> float:
    """The shortest decimal that a REAL32 `value` is the rounding of (0.2, not
    0.20000000298...): what the ground station's user typed."""
    if not math.isfinite(value):
        return value
    packed = struct.pack("<f", value)
    for digits in range(1, 10):
        candidate = float(f"{value:.{digits}g}")
        if struct.pack("<f", candidate) == packed:
            return candidate
    return value


def _num(value: float) -> str:
    """A number as a refusal shows it: up to 9 significant digits (all a REAL32 has)."""
    return f"{value:.9g}"


def _flight_sw_version() -> int:
    """AUTOPILOT_VERSION.flight_sw_version: (major<<24)|(minor<<16)|(patch<<8)|type."""
    try:
        text = importlib.metadata.version("tandem")
    except importlib.metadata.PackageNotFoundError:
        text = "0.1.0"
    m = re.match(r"(\d+)\.(\d+)\.(\d+)(.*)", text)
    if m is None:
        return 0
    major, minor, patch = (int(g) & 0xFF for g in m.groups()[:3])
    fw_type = (
        mavlink2.FIRMWARE_VERSION_TYPE_OFFICIAL
        if not m.group(4)
        else mavlink2.FIRMWARE_VERSION_TYPE_DEV
    )
    return (major << 24) | (minor << 16) | (patch << 8) | fw_type


def _resolve(addr: tuple[str, int], what: str) -> tuple[str, int]:
    """An IPv4 (host, port) resolved once, so that sendto never does a name lookup."""
    host, port = addr
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"{what} port must be an int in 0..65535, got {port!r}")
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise CommsError(f"cannot resolve {what} address udp:{host}:{port}: {exc}") from exc
    return info[0][4][0], info[0][4][1]


class GcsLinkCounters(NamedTuple):
    """A GCS port's counters as a vehicle link's: tx messages sent, rx messages accepted,
    rx_bad datagrams or frames that are not MAVLink or do not parse (with signing: also
    unsigned or wrongly signed frames), rx_stale replayed signed frames (0 without
    signing: a ground station has no steps), rx_foreign messages ignored (for another
    system or component, claiming our own system id, or of a message id we do not know)."""

    tx: int
    rx: int
    rx_bad: int
    rx_stale: int
    rx_foreign: int


class GcsEndpoint:
    """The MAVLink face of one simulated vehicle towards ground stations.

    Sends to `remote` (and to the last ground station that sent us a valid
    message, if different) from a UDP socket bound to `bind`. Drive it from the
    sim loop: `update(t_s, tel)` each physics step, and either `poll()` whenever
    convenient (e.g. each control step) to answer requests, or `start_wall_clock()`
    once: then its own thread polls and sends the heartbeat on the wall clock.
    `counters` may change under a reader while that thread runs: take `dict(counters)`
    (one atomic copy) to read several.

    Args:
        sysid: MAVLink system id of the vehicle, 1..255.
        kind: "quadrotor" (MAV_TYPE_QUADROTOR) or "rover" (MAV_TYPE_GROUND_ROVER).
        remote: where telemetry goes (QGroundControl listens on UDP 14550).
        bind: local address of our socket; port 0 picks a free port.
        home: (lat_deg, lon_deg, alt_m AMSL) of the NED origin.
        params: parameters offered over the parameter protocol (REAL32), in this
            order: `GcsParam`s, or a mapping name → value (all writable, any value).
        heartbeat_period_s, telemetry_period_s: periods (s, > 0): sim time, and wall
            time for the heartbeat once `start_wall_clock()` was called.
        refuse_param_set: when a reason is given, every PARAM_SET is refused with it
            (a lockstep sim: a set would make the run depend on wall-clock arrival).

    Raises:
        CommsError: the bind address is in use or cannot be bound.
        ValueError: an argument is out of range (the message names it).
    """

    def __init__(
        self,
        sysid: int,
        kind: VehicleKind,
        remote: tuple[str, int] = DEFAULT_REMOTE,
        bind: tuple[str, int] = ("127.0.0.1", 0),
        home: tuple[float, float, float] = DEFAULT_HOME,
        params: Mapping[str, float] | Sequence[GcsParam] = MappingProxyType({}),
        heartbeat_period_s: float = 1.0,
        telemetry_period_s: float = 0.1,
        signing: Signing | None = None,
        refuse_param_set: str | None = None,
    ) -> None:
        if not isinstance(sysid, int) or not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be an int in 1..255, got {sysid!r}")
        if kind not in _MAV_TYPE:
            raise ValueError(f"kind must be 'quadrotor' or 'rover', got {kind!r}")
        for name, period in (
            ("heartbeat_period_s", heartbeat_period_s),
            ("telemetry_period_s", telemetry_period_s),
        ):
            if not (math.isfinite(period) and period > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {period!r}")
        lat0, lon0, alt0 = (float(v) for v in home)
        if not (-90.0 < lat0 < 90.0 and -180.0 <= lon0 <= 180.0 and math.isfinite(alt0)):
            raise ValueError(
                f"home must be (lat in (-90, 90), lon in [-180, 180], finite alt), got {home}"
            )
        specs = (
            [GcsParam(k, v, writable=True) for k, v in params.items()]
            if isinstance(params, Mapping)
            else list(params)
        )
        self._params: dict[str, float] = {}
        self._specs: dict[str, GcsParam] = {}
        for spec in specs:
            pid, value = spec.name, spec.value
            if not (isinstance(pid, str) and pid.isascii() and 0 < len(pid) <= PARAM_ID_MAX_CHARS):
                raise ValueError(f"param id must be 1..16 ASCII characters, got {pid!r}")
            if pid in self._specs:
                raise ValueError(f"param {pid} is given twice")
            if not math.isfinite(float(value)):
                raise ValueError(f"param {pid} must be finite, got {value!r}")
            self._params[pid] = float(value)
            self._specs[pid] = spec
        self._param_index = {pid: i for i, pid in enumerate(self._params)}
        self._param_names = list(self._params)
        self.refuse_param_set = refuse_param_set
        self._changes: deque[ParamChange] = deque()  # accepted sets, for the sim
        self._statustext_id = 0

        self.sysid = sysid
        self.kind: VehicleKind = kind
        self.home = (lat0, lon0, alt0)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.telemetry_period_s = float(telemetry_period_s)
        self.counters: Counter[str] = Counter(
            rx_datagrams=0, rx_messages=0, rx_bad=0, rx_ignored=0, rx_foreign=0, tx_messages=0,
            tx_errors=0,
        )  # fmt: skip
        self.gcs_address: tuple[str, int] | None = None  # last GCS that sent a valid message
        self._closed = False

        self._remote = _resolve(remote, "remote")
        bind_addr = _resolve(bind, "bind")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(bind_addr)
        except OSError as exc:
            sock.close()
            reason = "address already in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            where = f"udp:{bind_addr[0]}:{bind_addr[1]}"
            raise CommsError(exc.errno, f"cannot bind GCS endpoint to {where}: {reason}") from exc
        sock.setblocking(False)
        self._sock = sock
        self.local_address: tuple[str, int] = sock.getsockname()
        self._destinations: tuple[tuple[str, int], ...] = (self._remote,)

        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self._rx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self._rx.robust_parsing = True
        self._signed = None if signing is None else SignedLink(signing, self._tx, self._rx,
                                                                 self.counters)  # fmt: skip

        self._mav_type = _MAV_TYPE[kind]
        self._sensors = _SENSORS[kind]
        self._flight_sw_version = _flight_sw_version()
        self._send_lock = threading.Lock()  # the wall-clock thread sends too
        self._wall: threading.Thread | None = None
        self._wall_stop = threading.Event()
        self._last_tel: Telemetry | None = None  # for the wall-clock heartbeat
        self._home_due = False  # a new ground station: send the home at the next service
        # Sim-time schedule: thresholds already include the epsilon.
        self._next_hb_s = -math.inf
        self._next_tel_s = -math.inf
        self._next_due_s = -math.inf
        logger.info(
            "GCS endpoint sysid %d (%s) on udp:%s:%d -> udp:%s:%d",
            sysid,
            kind,
            *self.local_address,
            *self._remote,
        )

    # --- public API ---------------------------------------------------------

    @property
    def params(self) -> Mapping[str, float]:
        """The current parameter values (read-only view; PARAM_SET changes them)."""
        return MappingProxyType(self._params)

    @property
    def next_due_s(self) -> float:
        """Sim time (s) from which the next `update` sends something (−inf before the first).

        Lets a sim skip building a `Telemetry` when nothing is due (building one
        costs ~25 idle `update` calls): ``if t_s >= ep.next_due_s: ep.update(t_s, tel())``.
        """
        return self._next_due_s

    @property
    def link_counters(self) -> GcsLinkCounters:
        """The counters in the shape of a vehicle link's (the /mavlink row's columns)."""
        c = self.counters
        return GcsLinkCounters(c["tx_messages"], c["rx_messages"],
                               c["rx_bad"] + c["rx_unsigned"] + c["rx_bad_signature"],
                               c["rx_replayed"], c["rx_ignored"])  # fmt: skip

    def take_param_changes(self) -> list[ParamChange]:
        """The PARAM_SETs accepted since the last call, oldest first (thread-safe)."""
        out = []
        changes = self._changes
        while changes:
            out.append(changes.popleft())
        return out

    def start_wall_clock(self) -> None:
        """Heartbeats every `heartbeat_period_s` of wall time, requests answered and the
        home sent, from a thread of this endpoint (see the module docstring); `update`
        then sends no heartbeat, and `poll` may no longer be called (CommsError). Stopped
        and joined by `close`, and at interpreter exit if nobody closed the endpoint."""
        if self._closed:
            raise CommsError(f"GCS endpoint sysid {self.sysid} is closed")
        if self._wall is not None:
            return
        self._next_hb_s = math.inf  # update() no longer sends heartbeats
        self._next_due_s = self._next_tel_s
        self._home_due = True
        self._wall = threading.Thread(
            target=self._wall_loop, name=f"gcs-{self.sysid}-wall", daemon=True
        )
        # an endpoint left open must not have its thread run (and log) while the
        # interpreter finalizes: atexit runs before that, after the main thread ended
        atexit.register(self._stop_wall)
        self._wall.start()

    def _stop_wall(self) -> bool:
        """Stop the wall-clock thread and wait for it; whether it has ended."""
        wall = self._wall
        if wall is None or wall is threading.current_thread():
            return True
        self._wall_stop.set()
        wall.join(timeout=WALL_JOIN_S)
        return not wall.is_alive()

    def _wall_loop(self) -> None:
        next_hb = next_home = time.monotonic()
        stop = self._wall_stop
        while not stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_hb:
                    self._send_heartbeat(self._last_tel)
                    next_hb = max(next_hb + self.heartbeat_period_s, now)
                if self._home_due or now >= next_home:
                    self._home_due = False
                    self._send_home(self._destinations)
                    next_home = now + HOME_PERIOD_S
                self._poll()
            except CommsError:
                return  # closed under us
            except Exception:  # the thread must never die silently and leave a dead link
                if self._closed or stop.is_set():
                    return
                self.counters["wall_errors"] += 1
                n = self.counters["wall_errors"]
                if n & (n - 1) == 0:  # the 1st, 2nd, 4th, ...: a repeating fault cannot flood
                    logger.exception("sysid %d: wall-clock GCS service (error %d)", self.sysid, n)
            stop.wait(WALL_POLL_S)

    def update(self, t_s: float, tel: Telemetry) -> None:
        """Send whatever is due at sim time `t_s` (s, non-decreasing).

        One comparison when nothing is due. The first call sends a HEARTBEAT
        and a telemetry burst; after that, each is sent at the first call with
        t_s ≥ k·period (no catch-up bursts after a jump in time).
        """
        if t_s < self._next_due_s:
            return
        self._last_tel = tel
        self._send_due(t_s, tel)

    def poll(self) -> None:
        """Read and answer pending datagrams (non-blocking, never raises on bad input).

        Bounded work: at most `MAX_DATAGRAMS_PER_POLL` datagrams and about
        `MAX_BYTES_PER_POLL` parsed bytes; what is left is read by the next poll.

        Raises:
            CommsError: the endpoint is closed, or its wall-clock thread polls (the
                parser and the parameter table have one reader).
        """
        if self._wall is not None:
            raise CommsError(f"GCS endpoint sysid {self.sysid}: the wall-clock thread polls")
        self._poll()

    def _poll(self) -> None:
        if self._closed:
            raise CommsError(f"GCS endpoint sysid {self.sysid} is closed")
        recvfrom = self._sock.recvfrom
        counters = self.counters
        budget = MAX_BYTES_PER_POLL
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = recvfrom(_UDP_MAX_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except (ConnectionRefusedError, ConnectionResetError):
                continue  # ICMP port unreachable from an earlier send (Windows, or connected)
            counters["rx_datagrams"] += 1
            if not data or data[0] not in _STX_BYTES or len(data) > MAX_DATAGRAM_BYTES:
                counters["rx_bad"] += 1  # not a MAVLink datagram: not worth parsing
                continue
            for msg in self._parse_datagram(data):
                self._handle(msg, addr)
            budget -= len(data)
            if budget <= 0:
                return

    def close(self) -> None:
        """Stop and join the wall-clock thread, close the socket (idempotent)."""
        if self._closed:
            return
        if not self._stop_wall():
            logger.warning("sysid %d: the wall-clock thread did not end within %g s",
                           self.sysid, WALL_JOIN_S)  # fmt: skip
        atexit.unregister(self._stop_wall)  # only now: a signal may interrupt the join
        # a sender holds the lock only to pack and send (never blocking); after a signal
        # interrupted one, do not wait for ever
        locked = self._send_lock.acquire(timeout=WALL_JOIN_S)
        try:
            self._closed = True
            self._sock.close()
        finally:
            if locked:
                self._send_lock.release()
        logger.info("GCS endpoint sysid %d closed; %s", self.sysid, dict(self.counters))

    def __enter__(self) -> GcsEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"GcsEndpoint(sysid={self.sysid}, kind={self.kind!r}, "
            f"local=udp:{self.local_address[0]}:{self.local_address[1]}, "
            f"remote=udp:{self._remote[0]}:{self._remote[1]})"
        )

    # --- sending ------------------------------------------------------------

    def _send_due(self, t_s: float, tel: Telemetry) -> None:
        if self._closed:
            raise CommsError(f"GCS endpoint sysid {self.sysid} is closed")
        if t_s >= self._next_hb_s:
            self._send_heartbeat(tel)
            self._next_hb_s = self._next_threshold(t_s, self.heartbeat_period_s)
        if t_s >= self._next_tel_s:
            self._send_telemetry(t_s, tel)
            self._next_tel_s = self._next_threshold(t_s, self.telemetry_period_s)
        self._next_due_s = min(self._next_hb_s, self._next_tel_s)

    @staticmethod
    def _next_threshold(t_s: float, period_s: float) -> float:
        """The first grid time k·period after t_s, minus the scheduling epsilon."""
        k = math.floor((t_s + _SCHEDULE_EPS_S) / period_s) + 1
        return k * period_s - _SCHEDULE_EPS_S

    def _send(self, msg: mavlink2.MAVLink_message, to: tuple[tuple[str, int], ...]) -> None:
        """Pack (sequence number, signature) and send to each of `to`, counted.

        Both threads send: the lock covers the MAVLink object's sequence number and
        signing timestamp, the socket and the tx counters, and nothing that can wait: the
        socket is non-blocking (a full buffer or an unreachable address is an error
        counted at once), and a failure is logged after the lock is released."""
        failed = None
        with self._send_lock:
            if self._closed:
                raise CommsError(f"GCS endpoint sysid {self.sysid} is closed")
            tx = self._tx
            if self._signed is not None:
                self._signed.before_send()
            buf = msg.pack(tx)
            tx.seq = (tx.seq + 1) & 0xFF
            sendto = self._sock.sendto
            counters = self.counters
            for addr in to:
                try:
                    sendto(buf, addr)
                except OSError as exc:  # nobody listening (ICMP), buffer full, no route ...
                    counters["tx_errors"] += 1
                    failed = (addr, exc)
                else:
                    counters["tx_messages"] += 1
                    counters["tx." + msg.msgname] += 1
        if failed is not None:
            logger.debug("sysid %d: send %s to %s: %s", self.sysid, msg.msgname, *failed)

    def _send_heartbeat(self, tel: Telemetry | None) -> None:
        armed = tel is not None and tel.armed
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY
        msg = self._tx.heartbeat_encode(
            self._mav_type, mavlink2.MAV_AUTOPILOT_GENERIC, base_mode, 0, status
        )
        self._send(msg, self._destinations)

    def _send_telemetry(self, t_s: float, tel: Telemetry) -> None:
        tx = self._tx
        to = self._destinations
        boot_ms = _int_clamped(t_s * 1000.0, 0, 0xFFFFFFFF, 0)
        self._send(
            tx.attitude_encode(
                boot_ms,
                tel.roll_rad,
                tel.pitch_rad,
                tel.yaw_rad,
                tel.rollspeed_rad_s,
                tel.pitchspeed_rad_s,
                tel.yawspeed_rad_s,
            ),
            to,
        )
        self._send(
            tx.local_position_ned_encode(
                boot_ms, tel.north_m, tel.east_m, tel.down_m, tel.vn_m_s, tel.ve_m_s, tel.vd_m_s
            ),
            to,
        )
        lat0, lon0, alt0 = self.home
        lat_deg, lon_deg, alt_m = ned_to_global(
            tel.north_m, tel.east_m, tel.down_m, lat0, lon0, alt0
        )
        i32 = 2**31 - 1
        hdg_cdeg = (
            0xFFFF
            if not math.isfinite(tel.yaw_rad)
            else round(math.degrees(tel.yaw_rad) % 360.0 * 100.0) % 36000
        )
        self._send(
            tx.global_position_int_encode(
                boot_ms,
                _int_clamped(lat_deg * 1e7, -i32, i32, 0),
                _int_clamped(lon_deg * 1e7, -i32, i32, 0),
                _int_clamped(alt_m * 1000.0, -i32, i32, 0),
                _int_clamped(-tel.down_m * 1000.0, -i32, i32, 0),
                _int_clamped(tel.vn_m_s * 100.0, -32767, 32767, 0),
                _int_clamped(tel.ve_m_s * 100.0, -32767, 32767, 0),
                _int_clamped(tel.vd_m_s * 100.0, -32767, 32767, 0),
                hdg_cdeg,
            ),
            to,
        )
        ground_speed_cm_s = math.hypot(tel.vn_m_s, tel.ve_m_s) * 100.0
        cog_cdeg = (
            round(math.degrees(math.atan2(tel.ve_m_s, tel.vn_m_s)) % 360.0 * 100.0) % 36000
            if ground_speed_cm_s >= 1.0
            else 0xFFFF
        )
        self._send(
            tx.gps_raw_int_encode(
                boot_ms * 1000,
                mavlink2.GPS_FIX_TYPE_3D_FIX,
                _int_clamped(lat_deg * 1e7, -i32, i32, 0),
                _int_clamped(lon_deg * 1e7, -i32, i32, 0),
                _int_clamped(alt_m * 1000.0, -i32, i32, 0),
                100,  # eph: HDOP 1.0 (simulated GPS)
                100,  # epv: VDOP 1.0
                _int_clamped(ground_speed_cm_s, 0, 0xFFFE, 0xFFFF),
                cog_cdeg,
                _GPS_SATELLITES,
            ),
            to,
        )
        sensors = self._sensors
        self._send(
            tx.sys_status_encode(
                sensors,
                sensors,
                sensors,
                0,  # load, d%
                0xFFFF,  # voltage_battery: not sent
                -1,  # current_battery: not sent
                _int_clamped(tel.battery_remaining_pct, -1, 100, -1),
                0,
                0,
                0,
                0,
                0,
                0,
            ),
            to,
        )
        self._send(
            tx.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, tel.landed_state), to
        )

    # --- receiving ----------------------------------------------------------

    def _parse_datagram(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """The valid messages of one datagram; bad and truncated frames are counted."""
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # the parser must never take the sim down
            self.counters["rx_bad"] += 1
            logger.debug("sysid %d: unparsable datagram (%s)", self.sysid, exc)
            msgs = []
        if rx.buf_len() > 0:  # a frame cut short by the end of the datagram
            self.counters["rx_bad"] += 1
            logger.debug("sysid %d: truncated frame (%d bytes)", self.sysid, rx.buf_len())
        rx.buf = bytearray()
        rx.buf_index = 0
        good = []
        for msg in msgs:
            name = msg.get_type()
            if name == "BAD_DATA":
                if self._signed is not None and getattr(msg, "reason", "") == _SIG_REJECTED:
                    continue  # counted by reason (rx_unsigned, ...) by the signing
                self.counters["rx_bad"] += 1
                logger.debug("sysid %d: bad data: %s", self.sysid, getattr(msg, "reason", ""))
            elif name.startswith("UNKNOWN_"):  # one key: ids are 24 bits (bounded memory)
                self.counters["rx_ignored"] += 1
                self.counters["rx.UNKNOWN"] += 1
            else:
                good.append(msg)
        return good

    def _handle(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        name = msg.get_type()
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        if (
            target_system not in (0, self.sysid)
            or target_component not in (0, COMPONENT_ID)
            or msg.get_srcSystem() == self.sysid  # not a ground station: us, or a spoof of us
        ):
            self.counters["rx_ignored"] += 1
            self.counters["rx_foreign"] += 1
            return
        self.counters["rx_messages"] += 1
        self.counters["rx." + name] += 1
        if addr not in (self.gcs_address, self.local_address):
            self.gcs_address = addr
            self._destinations = (self._remote,) if addr == self._remote else (self._remote, addr)
            self._home_due = True  # a new ground station: send it the home (wall clock)
        handler = self._HANDLERS.get(name)
        if handler is not None:
            handler(self, msg, addr)

    def _param_value(self, pid: str) -> mavlink2.MAVLink_message:
        return self._tx.param_value_encode(
            pid.encode("ascii"),
            self._params[pid],
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(self._params),
            self._param_index[pid],
        )

    def _on_param_request_list(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        for pid in self._param_names:
            self._send(self._param_value(pid), (addr,))

    def _on_param_request_read(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if msg.param_index >= 0:
            pid = (
                self._param_names[msg.param_index]
                if msg.param_index < len(self._param_names)
                else None
            )
        else:
            pid = msg.param_id if msg.param_id in self._params else None
        if pid is None:
            self.counters["param_read_unknown"] += 1
            return
        self._send(self._param_value(pid), (addr,))

    def _refusal(self, spec: GcsParam, value: float, param_type: int) -> str | None:
        """Why a PARAM_SET of `value` sent as `param_type` is refused (None: accepted)."""
        if not spec.writable:
            return f"{spec.name} is read-only: {spec.why_read_only}"
        if self.refuse_param_set is not None:
            return f"{spec.name} not set: {self.refuse_param_set}"
        if param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            # every parameter is REAL32 (module docstring): another type's bytes, read as
            # a float, would be some other number (an INT32 3 bytewise is 4e-45)
            return f"{spec.name} not set: param_type {param_type} is not REAL32 (9)"
        return self._value_refusal(spec, value)

    @staticmethod
    def _value_refusal(spec: GcsParam, value: float) -> str | None:
        """Why `value` is not one `spec` may take (None: it is)."""
        if not math.isfinite(value):
            return f"{spec.name} not set: {value!r} is not a finite number"
        if not spec.lo_value <= value <= spec.hi_value:
            return (f"{spec.name} not set: {_num(value)} is outside [{_num(spec.lo_value)}, "
                    f"{_num(spec.hi_value)}]")  # fmt: skip
        if spec.integer and (value != round(value) or abs(value) >= FLOAT32_EXACT_INT):
            return f"{spec.name} not set: {_num(value)} is not an integer"
        return None

    def _on_param_set(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        pid = msg.param_id  # up to 16 characters (no NUL when 16), as pymavlink decodes it
        to = self._destinations if addr in self._destinations else (*self._destinations, addr)
        if pid not in self._params:  # no value to answer with: the reason only
            self.counters["param_set_unknown"] += 1
            logger.debug("sysid %d: PARAM_SET of unknown %r refused", self.sysid, pid)
            shown = pid.encode("ascii", "replace").decode("ascii")
            self._send_statustext(f"{shown} not set: no such parameter",
                                  mavlink2.MAV_SEVERITY_WARNING, (addr,))  # fmt: skip
            return
        value = _shortest_float32(float(msg.param_value))
        reason = self._refusal(self._specs[pid], value, msg.param_type)
        if reason is None:
            old = self._params[pid]
            self._params[pid] = value
            self._changes.append(ParamChange(pid, self._param_index[pid], old, value))
            self.counters["param_set_accepted"] += 1
            logger.info("sysid %d: PARAM_SET %s %g -> %g", self.sysid, pid, old, value)
        else:
            self.counters["param_set_rejected"] += 1  # reply with the unchanged value
            logger.info("sysid %d: PARAM_SET refused: %s", self.sysid, reason)
        self._send(self._param_value(pid), to)
        if reason is not None:
            self._send_statustext(reason, mavlink2.MAV_SEVERITY_WARNING, to)

    def _send_statustext(self, text: str, severity: int, to: tuple[tuple[str, int], ...]) -> None:
        """STATUSTEXT, in 50-character chunks sharing one id when longer (MAVLink 2)."""
        data = text.encode("ascii", "replace")
        n = STATUSTEXT_CHUNK_CHARS
        chunks = [data[i : i + n] for i in range(0, len(data), n)] or [b""]
        if len(chunks) == 1:
            self._send(self._tx.statustext_encode(severity, chunks[0], 0, 0), to)
            return
        if len(chunks[-1]) == n:
            chunks.append(b"")  # a message ends with a chunk shorter than 50 characters
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for seq, chunk in enumerate(chunks):
            self._send(self._tx.statustext_encode(severity, chunk, self._statustext_id, seq), to)

    def _send_home(self, to: tuple[tuple[str, int], ...]) -> None:
        """HOME_POSITION and GPS_GLOBAL_ORIGIN: the NED origin, `home`."""
        self._send(self._home_position(), to)
        self._send(self._gps_global_origin(), to)

    def _ack(self, msg: mavlink2.MAVLink_message, result: int, addr: tuple[str, int]) -> None:
        ack = self._tx.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self._send(ack, (addr,))

    def _on_command(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        """COMMAND_LONG or COMMAND_INT: the requests a ground station makes on connect."""
        cmd = msg.command
        wanted = None
        if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            wanted = int(msg.param1) if math.isfinite(msg.param1) else None
        elif cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            wanted = _ID_VERSION
        elif cmd == mavlink2.MAV_CMD_GET_HOME_POSITION:
            wanted = _ID_HOME
        if wanted not in (_ID_VERSION, _ID_HOME, _ID_ORIGIN):
            self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED, addr)
            return
        self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED, addr)
        if wanted == _ID_HOME:
            self._send(self._home_position(), (addr,))
        elif wanted == _ID_ORIGIN:
            self._send(self._gps_global_origin(), (addr,))
        else:
            self._send(self._autopilot_version(), (addr,))

    def _home_position(self) -> mavlink2.MAVLink_message:
        lat0, lon0, alt0 = self.home
        return self._tx.home_position_encode(
            round(lat0 * 1e7), round(lon0 * 1e7), round(alt0 * 1000.0),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        )  # fmt: skip

    def _gps_global_origin(self) -> mavlink2.MAVLink_message:
        lat0, lon0, alt0 = self.home
        return self._tx.gps_global_origin_encode(
            round(lat0 * 1e7), round(lon0 * 1e7), round(alt0 * 1000.0)
        )

    def _autopilot_version(self) -> mavlink2.MAVLink_message:
        return self._tx.autopilot_version_encode(
            _CAPABILITIES,
            self._flight_sw_version,
            0,  # middleware_sw_version
            0,  # os_sw_version
            0,  # board_version
            [0] * 8,  # flight_custom_version
            [0] * 8,  # middleware_custom_version
            [0] * 8,  # os_custom_version
            0,  # vendor_id
            0,  # product_id
            self.sysid,  # uid
        )

    def _on_mission_request_list(
        self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]
    ) -> None:
        # no missions: answer that there are none, so ground stations stop asking
        self._send(
            self._tx.mission_count_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), 0,
                getattr(msg, "mission_type", 0) or 0,
            ),
            (addr,),
        )  # fmt: skip

    _HANDLERS = MappingProxyType(
        {
            "MISSION_REQUEST_LIST": _on_mission_request_list,
            "PARAM_REQUEST_LIST": _on_param_request_list,
            "PARAM_REQUEST_READ": _on_param_request_read,
            "PARAM_SET": _on_param_set,
            "COMMAND_LONG": _on_command,
            "COMMAND_INT": _on_command,
        }
    )
