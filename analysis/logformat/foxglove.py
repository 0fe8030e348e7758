"""Foxglove well-known messages derived from a run's flat log rows (pure: no I/O).

The flat topics of `tandem.analysis.logformat.schema` plot in Foxglove, but its 3D, Map
and Log panels read Foxglove's well-known schemas. `FoxgloveDeriver` turns the rows a
writer or a live server is handed (blocks of any size, topics in any order, as the
in-process engine's sink or the SITL recorder receives them) into those messages, at
`RATE_HZ` of sim time, JSON-encoded (message encoding "json", channel schema the
published Foxglove JSON schema, encoding "jsonschema"; `schema_data`):

| topic | schema | what |
|---|---|---|
| /foxglove/tf | foxglove.FrameTransforms | world → quad, world → ugv, ugv → deck |
| /foxglove/scene | foxglove.SceneUpdate | UGV body, deck footprint, quadrotor, error arrow |
| /foxglove/quad/fix | foxglove.LocationFix | the quadrotor on the map |
| /foxglove/ugv/fix | foxglove.LocationFix | the UGV on the map |
| /foxglove/log | foxglove.Log | events (below) |

Events on /foxglove/log: /landing (descent started, aborted, touchdown seen), /contact
(touchdown on the deck, below deck height outside the footprint), /failsafe (each state
change of each controller), MAVLink datagrams dropped (a rise of /mavlink rx_bad or
rx_foreign; rx_stale is lockstep's idempotent re-sends), radio samples late, dropped or
lost in an outage (/radio/link, one message per block of rows), and what the caller adds
(`event`: the SITL recorder's warnings and the run's end).

Times: every message's log time and `timestamp` is the sim time of the rows it comes
from (t_s), as for the flat topics. The 30 Hz frames are the first /quad/state row at or
after each k/30 s (k = 0, 1, …) together with the /ugv/state row of the same t_s, so
`FrameTransforms` at t equals /quad/state and /ugv/state at t exactly.

Frames. Foxglove's 3D panel wants right-handed frames, z up by convention. The paper's
inertial frame (x, y horizontal, z up, right-handed; `tandem.comms.frames`) is used as
it is: Foxglove's frame "world" *is* the paper frame, in metres, its origin the NED
origin (the home). Since NED is north = x, east = −y, down = −z, the world frame's axes
point north (x), west (y) and up (z). Frame "quad" is the quadrotor body,
forward-left-up, rotated from world by the paper's ZYX Euler angles (ψ about z, then θ
about y, then φ about x: q = q_z(ψ)·q_y(θ)·q_x(φ)); frame "ugv" the UGV body at ground
level, rotated by its heading about z; frame "deck" the deck top, `top_m` above "ugv",
its x along the UGV's length. Quaternions are (x, y, z, w), unit. Each
`FrameTransform` gives the child frame's origin in the parent frame (`translation`) and
the child's orientation in the parent (`rotation`): the body → world rotation.

Scene (sizes in metres, every colour opaque or nearly): the UGV body a cube in "ugv"
from the ground to 5 cm below the deck top; the deck a 5 cm slab in "deck", its top at
the frame's origin, the footprint `inside_footprint` uses (centred on the UGV, length
along its x); the quadrotor two crossed arms 2·l long and a 0.3 × 0.2 × 0.1 m body in
"quad", drawn with its bottom at the frame's origin (the point the contact model puts on
the deck top at touchdown); these three `frame_locked` (they move with their frames)
with `lifetime` 0 (kept until replaced: every frame re-sends them, so a seek in a
recorded log shows them at once); and in "world" the error arrow from the deck centre to
the quadrotor's horizontal position, a line from the deck centre to the quadrotor, and a
label with |e| and the height above the deck.

Map: `LocationFix` puts each vehicle's origin at the latitude, longitude and altitude
that `tandem.vehicles.geodesy.ned_to_global` gives about the home (`DEFAULT_HOME`, the
same as the ground-station link's GLOBAL_POSITION_INT); `altitude` is above mean sea
level as GLOBAL_POSITION_INT's (the home's 330 m + z; Foxglove's schema says only
"metres", its Map panel does not use it); `heading` is the NED yaw in radians, clockwise
from north, in [0, 2π) (−ψ for the quadrotor, −heading for the UGV, as
`tandem.comms.frames` converts them); position covariance unknown (type 0, all zeros).

Schemas: the four JSON schemas in `foxglove_schemas/` are the published ones, copied
verbatim from https://github.com/foxglove/foxglove-sdk/tree/main/schemas/jsonschema
(commit ca8a1ced73b2737d03e2e3f282b57359a1a4cb72; MIT licence, © Foxglove Technologies
Inc; see foxglove_schemas/README.md).

The projection and the home come from `tandem.vehicles.geodesy`, the module the
ground-station link uses too: written once.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import ClassVar, NamedTuple

import numpy as np

from tandem.analysis.logformat.schema import TOPICS
from tandem.vehicles.geodesy import DEFAULT_HOME, ned_to_global

__all__ = [
    "LEVEL_ERROR",
    "LEVEL_INFO",
    "LEVEL_WARNING",
    "LOG_TOPIC",
    "MAX_HELD_FRAMES",
    "MAX_TIME_S",
    "QUAD_BODY_HEIGHT_M",
    "QUAD_FIX_TOPIC",
    "RATE_HZ",
    "SCENE_TOPIC",
    "TF_TOPIC",
    "UGV_FIX_TOPIC",
    "WELL_KNOWN",
    "FoxgloveDeriver",
    "FoxgloveMessage",
    "Geometry",
    "decimate",
    "euler_to_quaternion",
    "flat_messages",
    "schema_data",
]

RATE_HZ = 30.0  # viewing rate, of sim time
TF_TOPIC = "/foxglove/tf"
SCENE_TOPIC = "/foxglove/scene"
QUAD_FIX_TOPIC = "/foxglove/quad/fix"
UGV_FIX_TOPIC = "/foxglove/ugv/fix"
LOG_TOPIC = "/foxglove/log"
WELL_KNOWN: dict[str, str] = {  # topic → schema name
    TF_TOPIC: "foxglove.FrameTransforms",
    SCENE_TOPIC: "foxglove.SceneUpdate",
    QUAD_FIX_TOPIC: "foxglove.LocationFix",
    UGV_FIX_TOPIC: "foxglove.LocationFix",
    LOG_TOPIC: "foxglove.Log",
}
LEVEL_INFO, LEVEL_WARNING, LEVEL_ERROR = 2, 3, 4  # foxglove.LogLevel

_SCHEMA_DIR = Path(__file__).with_name("foxglove_schemas")
# frames of one vehicle held for the other's at most: more than one in-process block (10,000
# physics steps, 300 frames at 1 kHz) and ~11 min of 30 Hz frames; a few MB
MAX_HELD_FRAMES = 20_000
QUAD_BODY_HEIGHT_M = 0.1  # the drawn quadrotor's body: 0.3 × 0.2 × 0.1 m, arms 2l across
_GRID_TOLERANCE = 1e-6  # of a frame: t = k/30 s rounded in float64 still counts as frame k
# the latest t_s a message can have: its log time in ns fits an int64 (~292 years); a row
# whose t_s is not finite, negative or later makes no message
MAX_TIME_S = 9.2e9


class FoxgloveMessage(NamedTuple):
    """One derived message: its topic, log time (ns, = the sim time) and JSON text."""

    topic: str
    log_time_ns: int
    payload: bytes


@cache
def schema_data(schema_name: str) -> bytes:
    """The published JSON schema of `foxglove.NAME`, as vendored (bytes of the file)."""
    return (_SCHEMA_DIR / f"{schema_name.removeprefix('foxglove.')}.json").read_bytes()


@dataclass(frozen=True)
class Geometry:
    """Sizes of the drawn shapes (m): the deck (the scenario's [deck]) and the arm l."""

    deck_top_m: float = 1.0
    deck_length_m: float = 1.0
    deck_width_m: float = 0.8
    arm_m: float = 1.0

    @classmethod
    def from_scenario(cls, scenario: dict) -> Geometry:
        """From a `Scenario.to_dict()` (the log's `scenario` metadata record)."""
        deck, quad = scenario.get("deck", {}), scenario.get("quad", {})
        d = cls()
        return cls(
            float(deck.get("top_m", d.deck_top_m)),
            float(deck.get("length_m", d.deck_length_m)),
            float(deck.get("width_m", d.deck_width_m)),
            float(quad.get("arm_length_m", d.arm_m)),
        )


def euler_to_quaternion(phi_rad: float, theta_rad: float, psi_rad: float) -> tuple[float, ...]:
    """ZYX Euler angles (φ about x, θ about y, ψ about z) → unit quaternion (x, y, z, w)
    of R = R_z(ψ)·R_y(θ)·R_x(φ) (body → world)."""
    cr, sr = math.cos(phi_rad / 2), math.sin(phi_rad / 2)
    cp, sp = math.cos(theta_rad / 2), math.sin(theta_rad / 2)
    cy, sy = math.cos(psi_rad / 2), math.sin(psi_rad / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _good_time(t_s: np.ndarray) -> np.ndarray:
    """Which t_s can be a message's time (finite, 0 ≤ t_s ≤ MAX_TIME_S)."""
    return (t_s >= 0.0) & (t_s <= MAX_TIME_S)  # (NaN fails both)


def _log_ns(t_s: float) -> int:
    """A log time (ns) of t_s, clamped to [0, MAX_TIME_S] (NaN: 0)."""
    return round(min(t_s, MAX_TIME_S) * 1e9) if t_s > 0.0 else 0


def _int(v: float) -> int | None:
    """A code or count of a row as an int; None if it is not finite (or absurdly large)."""
    return int(v) if abs(v) < 2.0**63 else None  # (NaN fails)


def _frame_index(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    return np.floor(t_s * rate_hz + _GRID_TOLERANCE).astype(np.int64)


def decimate(rows: np.ndarray, last_frame: int, rate_hz: float = RATE_HZ) -> tuple[np.ndarray, int]:
    """The rows (n, m; t_s first, sorted) that open a new frame k/rate_hz, and the new
    last frame index: a row is kept when a frame boundary lies in (t of the previous row,
    its t]. Returns (kept rows, frame index of the last kept row, or last_frame)."""
    if not len(rows):
        return rows, last_frame
    k = _frame_index(rows[:, 0], rate_hz)
    prev = np.empty_like(k)
    prev[0] = last_frame
    np.maximum.accumulate(k[:-1], out=prev[1:])
    np.maximum(prev[1:], last_frame, out=prev[1:])
    keep = k > prev
    return rows[keep], int(max(last_frame, k[-1]))


def flat_messages(topic: str, rows: np.ndarray) -> list[FoxgloveMessage]:
    """Rows of a flat topic as its JSON messages (the schema's fields, `null` for what is
    not finite), log time = t_s: what the live view sends of the flat topics (a row whose
    t_s is not finite, negative or past MAX_TIME_S makes none)."""
    cols = TOPICS[topic].columns
    if len(rows) and not np.all(good := _good_time(rows[:, 0])):
        rows = rows[good]
    head = ["{"] + [f',"{c}":' for c in cols[1:]]
    head[0] = f'{{"{cols[0]}":'
    out = []
    for row in rows.tolist():
        text = "".join(
            h + (repr(v) if math.isfinite(v) else "null") for h, v in zip(head, row, strict=True)
        )
        out.append(FoxgloveMessage(topic, _log_ns(row[0]), (text + "}").encode()))
    return out


def _num(v: float) -> str:
    """A JSON number (finite; NaN and ±inf as 0: the schemas take numbers only)."""
    return repr(float(v)) if math.isfinite(v) else "0.0"


def _stamp(t_ns: int) -> str:
    return f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'


def _col(topic: str, name: str) -> int:
    return TOPICS[topic].columns.index(name)


_QI = [_col("/quad/state", n) for n in ("x_m", "y_m", "z_m", "phi_rad", "theta_rad", "psi_rad")]
_UI = [_col("/ugv/state", n) for n in ("X_m", "Y_m", "heading_rad")]
_VEHICLE = {1: ("quadrotor", "quad-ctrl"), 2: ("UGV", "ugv-ctrl")}
_MAVLINK_PORT = {
    1: "quad-sim",
    2: "ugv-sim",
    3: "quad-ctrl",
    4: "ugv-ctrl",
    5: "quad-gcs",
    6: "ugv-gcs",
}  # fmt: skip  (as in /mavlink's `process`)
_RADIO_STATUS = {1: "late", 2: "dropped (random loss)", 3: "lost in an outage"}


class FoxgloveDeriver:
    """Rows in (`add`), Foxglove messages out, incrementally.

    Stateful: it holds the 30 Hz frames of /quad/state and /ugv/state until the other
    vehicle's row of the same frame has come (the SITL sims' rows arrive separately; one
    stream may lead the other by any time), the last frame index of each, and the MAVLink
    drop counts seen. A held frame is dropped once the other stream has passed it without
    it, and beyond `MAX_HELD_FRAMES` (the other vehicle stopped sending). Each topic's rows must
    come in time order (blocks may be of any size). Costs about 40 µs per 30 Hz frame
    (four messages) in CPython; the row blocks themselves are only sliced (numpy).
    """

    def __init__(
        self, geometry: Geometry = Geometry(), home=DEFAULT_HOME, rate_hz: float = RATE_HZ
    ) -> None:
        self.geometry = geometry
        self.home = tuple(float(h) for h in home)
        self.rate_hz = float(rate_hz)
        self._last = {"/quad/state": -1, "/ugv/state": -1}
        self._held: dict[str, dict[int, np.ndarray]] = {"/quad/state": {}, "/ugv/state": {}}
        self._drops: dict[int, int] = {}  # /mavlink process → dropped so far
        self._scene = self._scene_template()

    def set_geometry(self, geometry: Geometry) -> None:
        """Draw with these sizes from now on (a log's scenario record comes first)."""
        self.geometry = geometry
        self._scene = self._scene_template()

    # ------------------------------------------------------------ rows in

    def add(self, topic: str, rows: np.ndarray) -> list[FoxgloveMessage]:
        """The messages that the rows of one topic (n, m: t_s first) complete. Rows of any
        values: one whose t_s is not finite, negative or past MAX_TIME_S is left out, a
        code that is not finite makes no event, a value that is not a number is drawn as 0."""
        if len(rows) and not np.all(good := _good_time(rows[:, 0])):
            rows = rows[good]
        if not len(rows):
            return []
        if topic in self._held:
            return self._frames(topic, rows)
        handler = self._EVENTS.get(topic)
        return handler(self, rows) if handler is not None else []

    def event(self, t_s: float, level: int, name: str, text: str) -> FoxgloveMessage:
        """A foxglove.Log message at sim time t_s (level: LEVEL_INFO, ...; name: who says it;
        a t_s outside [0, MAX_TIME_S] is clamped to it, NaN to 0)."""
        t_ns = _log_ns(float(t_s))
        payload = json.dumps(
            {
                "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                "level": int(level),
                "message": text,
                "name": name,
                "file": "",
                "line": 0,
            }
        ).encode()
        return FoxgloveMessage(LOG_TOPIC, t_ns, payload)

    def _frames(self, topic: str, rows: np.ndarray) -> list[FoxgloveMessage]:
        kept, self._last[topic] = decimate(rows, self._last[topic], self.rate_hz)
        if not len(kept):
            return []
        peer_topic = "/ugv/state" if topic == "/quad/state" else "/quad/state"
        mine, other = self._held[topic], self._held[peer_topic]
        out: list[FoxgloveMessage] = []
        for k, row in zip(_frame_index(kept[:, 0], self.rate_hz).tolist(), kept, strict=True):
            peer = other.pop(k, None)
            if peer is None:
                mine[k] = row
                continue
            q, u = (row, peer) if topic == "/quad/state" else (peer, row)
            out.extend(self._frame(q, u))
        # a held frame the other stream has passed will never pair (the frames of each
        # stream come in order, so a dict's first key is its oldest frame)
        for held, passed in ((mine, self._last[peer_topic]), (other, self._last[topic])):
            while held and next(iter(held)) <= passed:
                del held[next(iter(held))]
            while len(held) > MAX_HELD_FRAMES:  # the other stream stopped: the oldest go
                del held[next(iter(held))]
        return out

    # ------------------------------------------------------------ one frame

    def _frame(self, q: np.ndarray, u: np.ndarray) -> list[FoxgloveMessage]:
        t_ns = round(float(q[0]) * 1e9)
        ts = _stamp(t_ns)
        x, y, z, phi, theta, psi = q[_QI].tolist()
        ux, uy, heading = u[_UI].tolist()
        if not all(map(math.isfinite, (phi, theta, psi, heading))):  # (math.sin(inf) raises)
            phi, theta, psi, heading = (a if math.isfinite(a) else math.nan
                                        for a in (phi, theta, psi, heading))  # fmt: skip
        top = self.geometry.deck_top_m
        ex, ey = x - ux, y - uy
        exy = math.hypot(ex, ey)
        yaw = math.atan2(ey, ex) if exy > 0 else 0.0
        head = min(0.15, exy)
        lat_q, lon_q, alt_q = _global((x, y, z), self.home)
        lat_u, lon_u, alt_u = _global((ux, uy, 0.0), self.home)
        v = (
            *euler_to_quaternion(phi, theta, psi),
            math.sin(heading / 2),
            math.cos(heading / 2),
            math.sin(yaw / 2),
            math.cos(yaw / 2),
            exy - head,
            head,
            z - top,
            (-psi) % _TWO_PI,
            (-heading) % _TWO_PI,
        )
        vals = (x, y, z, ux, uy, lat_q, lon_q, alt_q, lat_u, lon_u, alt_u, exy, *v)
        if not all(map(math.isfinite, vals)):  # the schemas take numbers only: 0 for NaN
            vals = tuple(a if math.isfinite(a) else 0.0 for a in vals)
        (
            x,
            y,
            z,
            ux,
            uy,
            lat_q,
            lon_q,
            alt_q,
            lat_u,
            lon_u,
            alt_u,
            exy,
            qx,
            qy,
            qz,
            qw,
            hs,
            hc,
            ys,
            yc,
            shaft,
            head,
            h,
            hdg_q,
            hdg_u,
        ) = vals
        tfs = _TF % (ts, x, y, z, qx, qy, qz, qw, ts, ux, uy, hs, hc, ts, top)
        scene = self._scene.format(
            ts=ts,
            arrow=_ARROW % (ux, uy, top, ys, yc, shaft, head),
            line=_LINE % (ux, uy, top, x, y, z),
            label=_LABEL % (x, y, z + 0.4, exy, h),
        ).encode()
        return [
            FoxgloveMessage(TF_TOPIC, t_ns, tfs.encode()),
            FoxgloveMessage(SCENE_TOPIC, t_ns, scene),
            FoxgloveMessage(
                QUAD_FIX_TOPIC,
                t_ns,
                (_FIX % (ts, "quad", lat_q, lon_q, alt_q, hdg_q, _QUAD_RGB)).encode(),
            ),
            FoxgloveMessage(
                UGV_FIX_TOPIC,
                t_ns,
                (_FIX % (ts, "ugv", lat_u, lon_u, alt_u, hdg_u, _UGV_RGB)).encode(),
            ),
        ]

    def _scene_template(self) -> str:
        """The SceneUpdate's JSON with {ts}, {arrow}, {line}, {label} left to fill in."""
        g = self.geometry
        body_h = max(g.deck_top_m - 0.05, 0.05)
        arm, w = 2.0 * g.arm_m, 0.06
        lift = QUAD_BODY_HEIGHT_M / 2

        def cube(pos, size, rgba, yaw=0.0) -> str:
            rot = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            return (
                f'{{"pose":{{"position":{_vec(pos)},"orientation":{_quat(rot)}}},'
                f'"size":{_vec(size)},"color":{_rgba(rgba)}}}'
            )

        def entity(frame: str, ident: str, locked: bool, **prims: list[str]) -> str:
            parts = [
                f'"timestamp":@TS@,"frame_id":"{frame}","id":"{ident}",'
                f'"lifetime":{{"sec":0,"nsec":0}},"frame_locked":{str(locked).lower()},'
                '"metadata":[]'
            ]
            for kind in (
                "arrows",
                "cubes",
                "spheres",
                "cylinders",
                "lines",
                "triangles",
                "texts",
                "models",
            ):
                parts.append(f'"{kind}":[{",".join(prims.get(kind, []))}]')
            return "{" + ",".join(parts) + "}"

        ents = [
            entity(
                "ugv",
                "ugv",
                True,
                cubes=[
                    cube(
                        (0.0, 0.0, body_h / 2),
                        (g.deck_length_m, g.deck_width_m, body_h),
                        (0.45, 0.45, 0.5, 1.0),
                    )
                ],
            ),
            entity(
                "deck",
                "deck",
                True,
                cubes=[
                    cube(
                        (0.0, 0.0, -0.025),
                        (g.deck_length_m, g.deck_width_m, 0.05),
                        (0.1, 0.8, 0.3, 0.8),
                    )
                ],
            ),
            entity(
                "quad",
                "quad",
                True,
                cubes=[  # its bottom at the frame's origin: on the deck top at touchdown
                    cube((0.0, 0.0, lift), (arm, w, 0.03), (0.2, 0.4, 1.0, 1.0), math.pi / 4),
                    cube((0.0, 0.0, lift), (arm, w, 0.03), (0.2, 0.4, 1.0, 1.0), -math.pi / 4),
                    cube((0.0, 0.0, lift), (0.3, 0.2, 2 * lift), (1.0, 1.0, 1.0, 1.0)),
                ],
            ),
            entity(
                "world", "error", False, arrows=["@ARROW@"], lines=["@LINE@"], texts=["@LABEL@"]
            ),
        ]
        text = '{"deletions":[],"entities":[' + ",".join(ents) + "]}"
        text = text.replace("{", "{{").replace("}", "}}")
        return (
            text.replace("@TS@", "{ts}")
            .replace("@ARROW@", "{arrow}")
            .replace("@LINE@", "{line}")
            .replace("@LABEL@", "{label}")
        )

    # ------------------------------------------------------------ events

    def _landing(self, rows: np.ndarray) -> list[FoxgloveMessage]:
        ev, est, ab = (_col("/landing", n) for n in ("event", "est_error_m", "aborts"))
        out = []
        for r in rows:
            e, err = _int(r[ev]), _m(r[est])
            if e == 1:
                out.append(
                    self.event(
                        r[0], LEVEL_INFO, "quad-ctrl", f"descent started (estimated error {err})"
                    )
                )
            elif e == 2:
                out.append(
                    self.event(
                        r[0],
                        LEVEL_WARNING,
                        "quad-ctrl",
                        f"descent aborted (abort {_int(r[ab])}, estimated error {err})",
                    )
                )
            elif e == 3:
                out.append(self.event(r[0], LEVEL_INFO, "quad-ctrl", "touchdown seen"))
        return out

    def _contact(self, rows: np.ndarray) -> list[FoxgloveMessage]:
        ev, dx, dy, off = (_col("/contact", n) for n in ("event", "dx_m", "dy_m", "offset_m"))
        out = []
        for r in rows:
            where = f"offset {_m(r[off])} (dx {_m(r[dx])}, dy {_m(r[dy])})"
            e = _int(r[ev])
            if e == 3:
                out.append(
                    self.event(r[0], LEVEL_INFO, "quad-sim", f"touchdown on the deck, {where}")
                )
            elif e == 4:
                out.append(
                    self.event(
                        r[0],
                        LEVEL_ERROR,
                        "quad-sim",
                        f"below deck height outside the footprint, {where}",
                    )
                )
        return out

    def _failsafe(self, rows: np.ndarray) -> list[FoxgloveMessage]:
        veh, st, age = (_col("/failsafe", n) for n in ("vehicle", "state", "peer_age_s"))
        out = []
        for r in rows:
            v, s = _int(r[veh]), _int(r[st])
            if v is None or s is None:  # (no code: no event)
                continue
            what, name = _VEHICLE.get(v, (f"vehicle {v}", "controller"))
            a = f"{r[age]:.3f} s" if math.isfinite(r[age]) else "none yet"
            if s == 1:
                out.append(
                    self.event(
                        r[0],
                        LEVEL_WARNING,
                        name,
                        f"{what}: radio-loss hold (newest peer sample: {a})",
                    )
                )
            elif s == 2:
                out.append(
                    self.event(
                        r[0], LEVEL_INFO, name, f"{what}: peer samples back, resuming (age {a})"
                    )
                )
            else:
                out.append(self.event(r[0], LEVEL_INFO, name, f"{what}: joint law"))
        return out

    def _mavlink(self, rows: np.ndarray) -> list[FoxgloveMessage]:
        c = {n: _col("/mavlink", n) for n in ("process", "rx_bad", "rx_foreign")}
        out = []
        for r in rows:
            p, bad, foreign = (_int(r[c[k]]) for k in ("process", "rx_bad", "rx_foreign"))
            if p is None or bad is None or foreign is None:  # (not counts: no event)
                continue
            new = bad + foreign - self._drops.get(p, 0)  # (stale: lockstep's re-sends)
            if new > 0:
                out.append(
                    self.event(
                        r[0],
                        LEVEL_WARNING,
                        _MAVLINK_PORT.get(p, f"port {p}"),
                        f"MAVLink: {new} datagrams dropped since the last count "
                        f"(so far {bad} not MAVLink, {foreign} from strangers "
                        "or of unknown ids)",
                    )
                )
            self._drops[p] = max(bad + foreign, self._drops.get(p, 0))
        return out

    def _radio_link(self, rows: np.ndarray) -> list[FoxgloveMessage]:
        status = rows[:, _col("/radio/link", "status")]
        parts = [
            f"{int(np.sum(status == s))} {text}"
            for s, text in _RADIO_STATUS.items()
            if np.any(status == s)
        ]
        if not parts:
            return []
        t = rows[:, 0]
        span = f"of the samples stamped {t.min():.3f}–{t.max():.3f} s"
        return [self.event(t.max(), LEVEL_WARNING, "radio", f"{', '.join(parts)} ({span})")]

    _EVENTS: ClassVar[dict] = {
        "/landing": _landing,
        "/contact": _contact,
        "/failsafe": _failsafe,
        "/mavlink": _mavlink,
        "/radio/link": _radio_link,
    }


_UNIT_Q = '{"x":0.0,"y":0.0,"z":0.0,"w":1.0}'
_IDENTITY_POSE = '{"position":{"x":0.0,"y":0.0,"z":0.0},"orientation":' + _UNIT_Q + "}"
_TWO_PI = 2.0 * math.pi
_R3, _R4 = ("%r",) * 3, ("%r",) * 4
_XYZ = '{"x":%s,"y":%s,"z":%s}'
_XYZW = '{"x":%s,"y":%s,"z":%s,"w":%s}'
_YAW_Q = _XYZW % ("0.0", "0.0", "%r", "%r")  # a rotation about z: (sin, cos) of half the angle
_TF = (
    '{"transforms":['
    '{"timestamp":%s,"parent_frame_id":"world","child_frame_id":"quad",'
    f'"translation":{_XYZ % _R3},"rotation":{_XYZW % _R4}}},'
    '{"timestamp":%s,"parent_frame_id":"world","child_frame_id":"ugv",'
    f'"translation":{_XYZ % ("%r", "%r", "0.0")},"rotation":{_YAW_Q}}},'
    '{"timestamp":%s,"parent_frame_id":"ugv","child_frame_id":"deck",'
    f'"translation":{_XYZ % ("0.0", "0.0", "%r")},"rotation":{_UNIT_Q}}}]}}'
)
_ARROW = (
    f'{{"pose":{{"position":{_XYZ % _R3},"orientation":{_YAW_Q}}},'
    '"shaft_length":%r,"shaft_diameter":0.04,"head_length":%r,"head_diameter":0.1,'
    '"color":{"r":1.0,"g":0.3,"b":0.1,"a":1.0}}'
)
_LINE = (
    f'{{"type":0,"pose":{_IDENTITY_POSE},"thickness":0.02,"scale_invariant":false,'
    f'"points":[{_XYZ % _R3},{_XYZ % _R3}],"color":{{"r":1.0,"g":0.3,"b":0.1,"a":0.6}},'
    '"colors":[],"indices":[]}'
)
_LABEL = (
    f'{{"pose":{{"position":{_XYZ % _R3},"orientation":{_UNIT_Q}}},"billboard":true,'
    '"font_size":14.0,"scale_invariant":true,"color":{"r":1.0,"g":1.0,"b":1.0,"a":1.0},'
    '"text":"|e| = %.3f m, h = %.3f m"}'
)
_FIX = (
    '{"timestamp":%s,"frame_id":"%s","latitude":%r,"longitude":%r,"altitude":%r,'
    '"position_covariance":[0,0,0,0,0,0,0,0,0],"position_covariance_type":0,'
    '"heading":%r,"color":%s}'
)
_QUAD_RGB = '{"r":0.2,"g":0.4,"b":1.0,"a":1.0}'
_UGV_RGB = '{"r":0.2,"g":0.8,"b":0.2,"a":1.0}'


def _vec(p) -> str:
    return f'{{"x":{_num(p[0])},"y":{_num(p[1])},"z":{_num(p[2])}}}'


def _quat(q) -> str:
    return f'{{"x":{_num(q[0])},"y":{_num(q[1])},"z":{_num(q[2])},"w":{_num(q[3])}}}'


def _rgba(c) -> str:
    return f'{{"r":{c[0]},"g":{c[1]},"b":{c[2]},"a":{c[3]}}}'


def _m(v: float) -> str:
    return f"{v:.3f} m" if math.isfinite(v) else "n/a"


def _global(p, home) -> tuple[float, float, float]:
    """Paper-frame position (m) → (lat_deg, lon_deg, alt_m) about home (NED = x, −y, −z)."""
    if not all(math.isfinite(v) for v in p):
        return home
    return ned_to_global(p[0], -p[1], -p[2], *home)
