"""Fuzz targets: every decoder that takes bytes from outside, as `target_NAME(data) -> None`.

Each target feeds `data` to the real entry point (a socket on loopback where the code
only reads sockets) and checks what must hold for any input; it raises `Finding` when
a property fails. The allowed outcomes are a normal return or the documented rejection
(counted where the code counts rejections); any other exception escapes and is a finding
too. The harnesses (`run_fuzz.py` with atheris or the mutation loop, `tests/test_fuzz.py`
with hypothesis and the mutation loop) add the per-input time limit and the memory
measurement; the targets hold no clocks.

`TARGETS` maps each name to a `Target`: the function, the source files whose coverage
counts, a seed corpus (real frames, datagrams, scenarios, an MCAP log), and `counters()`,
the code's own rejection counters summed over every input so far.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import json
import logging
import math
import os
import socket
import struct
import sys
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat import foxglove as foxglove_mod
from tandem.analysis.logformat import reader as logreader
from tandem.analysis.logformat.schema import TOPICS
from tandem.comms import bus, gcs, mavframe, peerlink, simlink
from tandem.comms.mavframe import (
    MSG_ATTITUDE,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_LOCAL_POSITION_NED,
    MSG_TANDEM_QUAD_STATE,
    MSG_TANDEM_RADIO_SLOT,
    MSG_TANDEM_UGV_STATE,
    STATE_MESSAGES,
    Framer,
    StateStats,
    pack_states,
    parse_states,
)
from tandem.sitl import scenario as scenario_mod
from tandem.sitl.procs import controller as ctrl_proc
from tandem.sitl.procs import radio as radio_proc
from tandem.sitl.procs import recorder as recorder_mod
from tandem.sitl.procs import rowcheck
from tandem.sitl.sim import control_step, streaming

__all__ = ["TARGETS", "Finding", "Target", "close_all"]

ROOT = Path(__file__).resolve().parents[2]
CORPUS = Path(__file__).resolve().parent / "corpus"  # checked-in seeds (the MCAP logs)
QUAD_SYSID, UGV_SYSID, CTRL_COMPID, SIM_COMPID = 1, 2, 191, 1
LOOPBACK = "127.0.0.1"


class Finding(AssertionError):  # noqa: N818 - what a fuzzer finds
    """A property every input must keep did not hold."""


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise Finding(what)


@dataclass
class Target:
    name: str
    fn: Callable[[bytes], None]
    files: tuple[str, ...]  # source files whose line/branch coverage is reported
    seeds: Callable[[], list[bytes]]
    counters: Callable[[], dict[str, int]]  # the code's own rejection counters so far
    max_len: int = 4096
    notes: str = ""
    ci_inputs: int | None = None  # tests/test_fuzz.py's count for a slow target (else its own)


def _src(*mods) -> tuple[str, ...]:
    return tuple(str(Path(m.__file__).resolve()) for m in mods)


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    s.setblocking(False)
    return s


def _drain(sock: socket.socket) -> None:
    timeout = sock.gettimeout()
    sock.setblocking(False)
    try:
        while True:
            try:
                sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
    finally:
        sock.settimeout(timeout)


_CLOSERS: list[Callable[[], None]] = []


def close_all() -> None:
    """Close every socket and endpoint the targets opened."""
    while _CLOSERS:
        with contextlib.suppress(OSError):
            _CLOSERS.pop()()


# ------------------------------------------------------------------ sample frames

_QUAD = (1_000_000, 1000, 5.0, 0.1, -0.2, 0.01, 4.0, 0.0, 0.3, -0.01, 5.0, 0)
_UGV = (1_000_000, 1000, 0.5, 1.0, 0.785, 0.2, -0.1)
_SLOT = (1_000_000, 1000, 0)


def _state_seeds() -> list[bytes]:
    q = [(1_000 * (k + 1), k + 1, *(0.1 * k + j for j in range(9)), k & 1) for k in range(3)]
    u = [(1_000 * (k + 1), k + 1, *(0.2 * k + j for j in range(5))) for k in range(3)]
    return [
        pack_states(MSG_TANDEM_QUAD_STATE, q, QUAD_SYSID, CTRL_COMPID, 7),
        pack_states(MSG_TANDEM_UGV_STATE, u, UGV_SYSID, CTRL_COMPID, 250),
        pack_states(MSG_TANDEM_QUAD_STATE, q[:1], QUAD_SYSID, CTRL_COMPID)
        + pack_states(MSG_TANDEM_RADIO_SLOT, [_SLOT], QUAD_SYSID, 68),
        pack_states(MSG_TANDEM_UGV_STATE, u[:2], UGV_SYSID, CTRL_COMPID)
        + pack_states(MSG_TANDEM_RADIO_SLOT, [(2000, 2, 2)], UGV_SYSID, 68),
        pack_states(MSG_TANDEM_RADIO_SLOT, [(0, 0, 3)], QUAD_SYSID, 68),
        b"",
        b"\xfd",
        Framer(1, 1).encode(MSG_HEARTBEAT, 0, 18, 8, 0, 4, 3),  # a common.xml frame
    ]


def _link_seeds() -> list[bytes]:
    sim, ctl = Framer(1, SIM_COMPID), Framer(1, CTRL_COMPID)
    state = (
        sim.encode(MSG_ATTITUDE, 7, 0.1, 0.2, 0.3, 0.0, 0.0, 0.1)
        + sim.encode(MSG_LOCAL_POSITION_NED, 7, 5.0, -4.0, -5.0, 0.0, 0.1, 0.0)
        + sim.encode(MSG_EXTENDED_SYS_STATE, 0, 2)
    )
    return [
        state,
        ctl.encode(MSG_HIL_ACTUATOR_CONTROLS, 7000, 0, *([9.81, 0.0, 0.0, 0.0] + [0.0] * 12), 0),
        ctl.encode(MSG_HEARTBEAT, 0, 18, 8, 0, 4, 3),
        state[:20],
        b"",
        b"\xfe\x09\x00\x01\x01\x00" + bytes(11),  # a MAVLink 1 start
    ]


# ------------------------------------------------------------------ Framer (sim link)

_FRAMER = Framer(1, 191)
_MAX_FRAME = 10 + 255 + 2 + 13  # the longest MAVLink 2 frame (signed), bytes
_GOOD_ATT = Framer(7, 1).encode(MSG_ATTITUDE, 123, 0.5, -0.25, 1.0, 0.0, 0.125, -2.0)
_GOOD_ATT_VALUES = (MSG_ATTITUDE, 7, 1, (123, 0.5, -0.25, 1.0, 0.0, 0.125, -2.0))
_ARITY = {i: len(spec[1].unpack(bytes(spec[3]))) for i, spec in mavframe.MESSAGES.items()}


def target_mavframe_framer(data: bytes) -> None:
    """Framer.decode (the sim↔controller link's decoder): never raises; every message
    is known, with its field count; a non-empty datagram that yields nothing is counted
    (bad or unknown); `frames` counts what is returned; a valid frame after any junk is
    still decoded (resynchronization)."""
    st = _FRAMER.stats
    f0, b0, u0 = st.frames, st.bad, st.unknown
    out = _FRAMER.decode(data)
    _require(st.frames - f0 == len(out), "stats.frames differs from the frames returned")
    for msgid, sysid, compid, values in out:
        _require(msgid in mavframe.MESSAGES, f"unknown message id {msgid} returned")
        _require(0 <= sysid <= 255 and 0 <= compid <= 255, "ids out of range")
        _require(len(values) == _ARITY[msgid], f"message {msgid}: wrong field count")
    if data and not out:
        _require(st.bad + st.unknown > b0 + u0, "a datagram decoded to nothing, uncounted")
    # A frame of the junk may take the bytes of valid frames after it (when its CRC
    # checks); none reaches past _MAX_FRAME bytes, so the last of enough copies must come.
    tail = _FRAMER.decode(data + _GOOD_ATT * (_MAX_FRAME // len(_GOOD_ATT) + 2))
    _require(bool(tail) and tail[-1] == _GOOD_ATT_VALUES,
             "junk before valid frames hides them (no resynchronization)")  # fmt: skip
    head = _FRAMER.decode(_GOOD_ATT + data)
    _require(bool(head) and head[0] == _GOOD_ATT_VALUES, "a leading valid frame is lost")


def _framer_counters() -> dict[str, int]:
    st = _FRAMER.stats
    return {"bad": st.bad, "unknown": st.unknown, "frames": st.frames}


# ------------------------------------------------------------ parse_states (radio frames)

_STATS = StateStats()
_REJECT_FIELDS = ("bad_crc", "bad_length", "bad_flags", "unknown", "truncated", "junk")
_GOOD_UGV = pack_states(MSG_TANDEM_UGV_STATE, [_UGV], UGV_SYSID, CTRL_COMPID, 3)
_GOOD_UGV_ITEM = (MSG_TANDEM_UGV_STATE, UGV_SYSID, CTRL_COMPID, _UGV)


def _rejected(st: StateStats) -> int:
    return sum(getattr(st, k) for k in _REJECT_FIELDS)


def _bits(sample: tuple) -> tuple:
    """A sample with floats as their bit patterns (NaN payloads compare equal)."""
    return tuple(struct.pack("<d", v) if isinstance(v, float) else v for v in sample)


def _check_states(out: list, what: str) -> None:
    for msgid, sysid, compid, s in out:
        spec = STATE_MESSAGES.get(msgid)
        _require(spec is not None, f"{what}: message id {msgid} returned")
        _require(0 <= sysid <= 255 and 0 <= compid <= 255, f"{what}: ids out of range")
        _require(len(s) == len(spec.fields), f"{what}: {spec.name} with {len(s)} fields")
        _require(isinstance(s[0], int) and isinstance(s[1], int), f"{what}: int fields")


def target_mavframe_states(data: bytes) -> None:
    """parse_states: never raises; only the dialect's three messages, with their fields;
    a non-empty input that yields nothing is counted; every returned frame re-packs
    (pack_states) and parses back bit for bit with no rejection; a valid frame after
    junk is still found, a leading one is never lost."""
    st = _STATS
    r0, f0 = _rejected(st), st.frames
    out = parse_states(data, st)
    _require(st.frames - f0 == len(out), "stats.frames differs from the frames returned")
    _check_states(out, "parse_states")
    if data and not out:
        _require(_rejected(st) > r0, "non-empty input decoded to nothing, uncounted")
    if out:
        again_stats = StateStats()
        packed = b"".join(pack_states(m, [s], sy, c, 0) for m, sy, c, s in out)
        again = parse_states(packed, again_stats)
        _require(_rejected(again_stats) == 0, "re-packed frames are rejected")
        _require([(m, sy, c, _bits(s)) for m, sy, c, s in again]
                 == [(m, sy, c, _bits(s)) for m, sy, c, s in out],
                 "re-packed frames parse to other values")  # fmt: skip
    tail = parse_states(data + _GOOD_UGV * (_MAX_FRAME // len(_GOOD_UGV) + 2), st)
    _require(bool(tail) and tail[-1] == _GOOD_UGV_ITEM,
             "junk hides the valid frames after it")  # fmt: skip
    head = parse_states(_GOOD_UGV + data, st)
    _require(bool(head) and head[0] == _GOOD_UGV_ITEM, "a leading valid frame is lost")


def _states_counters() -> dict[str, int]:
    return {k: getattr(_STATS, k) for k in ("frames", "signed", *_REJECT_FIELDS)}


_PACK_STATS = Counter()


def target_mavframe_pack(data: bytes) -> None:
    """pack_states → parse_states round trip of arbitrary samples: the bytes of `data`
    are read as wire payloads of one of the three messages (sysid, compid, seq from its
    first bytes); the samples parse back bit for bit, with no rejection."""
    if len(data) < 4:
        return
    msgid = (MSG_TANDEM_QUAD_STATE, MSG_TANDEM_UGV_STATE, MSG_TANDEM_RADIO_SLOT)[data[0] % 3]
    sysid, compid, seq = data[1], data[2], data[3]
    spec = STATE_MESSAGES[msgid]
    size = spec.wire.size
    body = data[4:]
    samples = [
        spec.from_wire(spec.wire.unpack(body[k : k + size]))
        for k in range(0, len(body) - size + 1, size)
    ]
    packed = pack_states(msgid, samples, sysid, compid, seq)
    st = StateStats()
    out = parse_states(packed, st)
    _PACK_STATS["samples"] += len(samples)
    _require(_rejected(st) == 0, f"own frames rejected: {st}")
    _require([_bits(s) for _, _, _, s in out] == [_bits(s) for s in samples],
             "a sample does not survive pack_states/parse_states")  # fmt: skip
    _require(all(m == msgid and sy == sysid and c == compid for m, sy, c, _ in out), "ids")


# -------------------------------------------------------------------------- GCS


@dataclass
class _Gcs:
    ep: gcs.GcsEndpoint
    client: socket.socket
    sink: socket.socket


_GCS: list[_Gcs] = []


_GCS_TABLE: list = []  # the GcsParam table the endpoint was built with


def _gcs_params():
    """The quadrotor's real parameter table (values of seed-delay-1s, real time: writable
    ones writable), so PARAM_SET's checks (range, integer, read-only) are fuzzed too."""
    from tandem.sitl.procs.vehicle_params import gcs_params
    from tandem.sitl.scenario import load_scenario

    return gcs_params(load_scenario("seed-delay-1s"), "quad", True, True)


# a bound on the counters' keys: the fixed ones, "rx."/"tx." per known message type
_GCS_KEYS_MAX = 2 * len(gcs.mavlink2.mavlink_map) + 16


_GCS_TOTALS: Counter = Counter()  # of endpoints closed by the key bound


def _close_gcs() -> None:
    for g in _GCS:
        g.ep.close()
        g.client.close()
        g.sink.close()
    _GCS.clear()


def _gcs() -> _Gcs:
    if not _GCS:
        sink = _udp()
        _GCS_TABLE[:] = _gcs_params()
        ep = gcs.GcsEndpoint(1, "quadrotor", remote=sink.getsockname(),
                             params=_GCS_TABLE)  # fmt: skip
        client = _udp()
        _GCS.append(_Gcs(ep, client, sink))
        if _close_gcs not in _CLOSERS:
            _CLOSERS.append(_close_gcs)
    return _GCS[0]


def _gcs_seeds() -> list[bytes]:
    mv = gcs.mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    m = gcs.mavlink2
    msgs = [
        mv.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        mv.param_request_list_encode(1, 1),
        mv.param_request_read_encode(1, 1, b"TND_DELAY_S", -1),
        mv.param_request_read_encode(1, 1, b"", 2),
        mv.param_set_encode(1, 1, b"LND_DESC_ERR", 0.5, m.MAV_PARAM_TYPE_REAL32),  # accepted
        mv.param_set_encode(1, 1, b"LND_DESC_ERR", float("nan"), m.MAV_PARAM_TYPE_REAL32),
        mv.param_set_encode(1, 1, b"LND_DESC_ERR", 50.0, m.MAV_PARAM_TYPE_REAL32),  # range
        mv.param_set_encode(1, 1, b"TND_DELAY_S", 2.0, m.MAV_PARAM_TYPE_REAL32),  # read-only
        mv.param_set_encode(1, 1, b"LND_DESC_ERR", 3.0, m.MAV_PARAM_TYPE_INT32),  # type
        mv.command_long_encode(1, 1, m.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0),
        mv.command_long_encode(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                               m.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0),
        mv.command_long_encode(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                               m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
        mv.command_long_encode(1, 0, m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1,
                               0, 0, 0, 0, 0, 0),
        mv.command_long_encode(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mv.command_int_encode(1, 1, 0, m.MAV_CMD_DO_SET_MODE, 0, 0, 1, 0, 0, 0, 0, 0, 0),
        mv.mission_request_list_encode(1, 1, 0),
        mv.param_request_list_encode(2, 1),  # another system
    ]  # fmt: skip
    out = [msg.pack(mv) for msg in msgs]
    out.append(out[0] + out[1] + out[2])
    heartbeat_v1 = b"\xfe\x09\x00\xff\xbe\x00" + bytes((0, 0, 0, 0, 6, 8, 0, 0, 3)) + b"\x00\x00"
    return [*out, heartbeat_v1, b"", b"\xfd", b"hello"]


def target_gcs_datagram(data: bytes) -> None:
    """One datagram to a GCS endpoint over loopback, then `poll()`: never raises; the
    datagram is counted (rx_datagrams) and either accepted (rx_messages) or counted as
    rejected (rx_bad, rx_ignored); parameters stay finite; the counters' keys stay
    bounded (a stranger must not grow them without bound)."""
    g = _gcs()
    c = g.ep.counters
    before = (c["rx_datagrams"], c["rx_messages"] + c["rx_bad"] + c["rx_ignored"])
    g.client.sendto(data, g.ep.local_address)
    g.ep.poll()
    _drain(g.client)
    _drain(g.sink)
    _require(c["rx_datagrams"] == before[0] + 1, "datagram not counted")
    _require(c["rx_messages"] + c["rx_bad"] + c["rx_ignored"] > before[1],
             "datagram neither accepted nor counted as rejected")  # fmt: skip
    g.ep.take_param_changes()  # as the sim does at its next control step
    _require(all(math.isfinite(v) for v in g.ep.params.values()), "a parameter is not finite")
    for q in _GCS_TABLE:  # an accepted set stays in the table's range (and whole if integer)
        v = g.ep.params[q.name]
        _require(v == q.value or (q.writable and q.lo_value <= v <= q.hi_value
                                  and (not q.integer or v == int(v))),
                 f"{q.name} = {v!r} outside what PARAM_SET may give it")  # fmt: skip
    if len(c) > _GCS_KEYS_MAX:  # start afresh, so the rest of the run still checks
        _GCS_TOTALS["counter_keys_exceeded"] += 1
        _GCS_TOTALS.update({k: v for k, v in c.items() if not k.startswith(("rx.", "tx."))})
        _close_gcs()
        raise Finding(
            f"GCS counters grew past {_GCS_KEYS_MAX} keys (one per unknown "
            f"message id: 'rx.UNKNOWN_<id>')"
        )


def _gcs_counters() -> dict[str, int]:
    c = Counter(_GCS_TOTALS)
    if _GCS:
        c.update(_GCS[0].ep.counters)
    keep = ("rx_datagrams", "rx_messages", "rx_bad", "rx_ignored", "rx_foreign",
            "param_read_unknown", "param_set_unknown", "param_set_rejected",
            "counter_keys_exceeded")  # fmt: skip
    out = {k: c[k] for k in keep}
    if _GCS:
        out["counter_keys_now"] = len(_GCS[0].ep.counters)
    return out


# ------------------------------------------------------------------------ sim link


@dataclass
class _SimSide:
    link: simlink.SimLink
    ctrl: socket.socket  # the controller's address
    stranger: socket.socket
    t_usec: int = 0


_SIM: list[_SimSide] = []
_SIM_TOTALS: Counter = Counter()
_CONTROLS = (9.5, 0.25, -0.125, 0.0625)


def _new_sim() -> _SimSide:
    if _SIM:
        _SIM_TOTALS.update(_SIM[0].link.counters.as_dict())
        _SIM[0].link.close()
        _SIM[0].ctrl.close()
        _SIM[0].stranger.close()
        _SIM.clear()
    link = simlink.SimLink(1, (LOOPBACK, 0), peer_timeout_s=2.0)
    ctrl, stranger = _udp(), _udp()
    ctrl.sendto(Framer(1, CTRL_COMPID).encode(MSG_HEARTBEAT, 0, 18, 8, 0, 4, 3), link.address)
    link.wait_for_controller(2.0)
    side = _SimSide(link, ctrl, stranger)
    _SIM.append(side)
    if not any(f == _close_sim for f in _CLOSERS):
        _CLOSERS.append(_close_sim)
    return side


def _close_sim() -> None:
    for s in _SIM:
        s.link.close()
        s.ctrl.close()
        s.stranger.close()


def _rx_total(c: simlink.Counters) -> int:
    return (c.rx + c.rx_bad + c.rx_stale + c.rx_foreign + c.rx_dup + c.rx_future
            + c.rx_other)  # fmt: skip


def target_simlink_sim(data: bytes) -> None:
    """The sim's end, `SimLink.recv_controls`, over loopback: a datagram (data[1:], from
    the controller's address if data[0] is even, else from a stranger; data[0] & 2: a
    fresh link, still confirming its peer) arrives before the real answer; recv_controls
    returns the real answer's controls (or an equal valid answer inside the datagram),
    never raises, and counts the datagram."""
    if not data:
        return
    sel, payload = data[0], data[1:]
    side = _new_sim() if (sel & 2 or not _SIM) else _SIM[0]
    link = side.link
    side.t_usec += 1000
    t = side.t_usec
    link.send_state(simlink.StateMsg(t // 1000, *(0.0,) * 12, 1))
    c = link.counters
    before = _rx_total(c)
    src = side.ctrl if sel % 2 == 0 else side.stranger
    src.sendto(payload, link.address)
    controls = (*_CONTROLS, *(0.0,) * 12)
    side.ctrl.sendto(Framer(1, CTRL_COMPID).encode(MSG_HIL_ACTUATOR_CONTROLS, t, 0,
                                                   *controls, 0), link.address)  # fmt: skip
    got = link.recv_controls(t)
    # what the datagram itself may legitimately answer with (a valid frame of the peer)
    ref = Framer(1, CTRL_COMPID).decode(payload)
    valid = [v[2:18] for m, sy, co, v in ref if m == MSG_HIL_ACTUATOR_CONTROLS
             and (sy, co) == (1, CTRL_COMPID) and v[0] == t]  # fmt: skip
    _require(tuple(got) == controls or (src is side.ctrl and tuple(got) in valid),
             "recv_controls returned other controls than the answer's")  # fmt: skip
    hello = any(m == MSG_HEARTBEAT and (sy, co) == (1, CTRL_COMPID) for m, sy, co, _ in ref)
    _require(_rx_total(c) >= before + 1 + (1 if tuple(got) == controls and not hello else 0),
             "the datagram was dropped uncounted")  # fmt: skip
    _drain(link.sock)
    link.sock.settimeout(link.resend_s)
    _drain(side.ctrl)
    _drain(side.stranger)
    if tuple(got) != controls:
        _new_sim()


def _sim_counters() -> dict[str, int]:
    out = Counter(_SIM_TOTALS)
    if _SIM:
        out.update(_SIM[0].link.counters.as_dict())
    return {k: v for k, v in out.items() if k.startswith("rx")}


@dataclass
class _CtrlSide:
    link: simlink.ControllerLink
    sim: socket.socket
    stranger: socket.socket
    t_ms: int = 0
    first: bool = True


_CTRL: list[_CtrlSide] = []
_CTRL_TOTALS: Counter = Counter()


def _new_ctrl() -> _CtrlSide:
    if _CTRL:
        _CTRL_TOTALS.update(_CTRL[0].link.counters.as_dict())
        _CTRL[0].link.close(linger_s=0)
        _CTRL[0].sim.close()
        _CTRL[0].stranger.close()
        _CTRL.clear()
    sim, stranger = _udp(), _udp()
    link = simlink.ControllerLink(1, sim.getsockname(), peer_timeout_s=2.0)
    side = _CtrlSide(link, sim, stranger)
    _CTRL.append(side)
    if not any(f == _close_ctrl for f in _CLOSERS):
        _CLOSERS.append(_close_ctrl)
    return side


def _close_ctrl() -> None:
    for s in _CTRL:
        s.link.close(linger_s=0)
        s.sim.close()
        s.stranger.close()


def _state_datagram(t_ms: int) -> bytes:
    enc = Framer(1, SIM_COMPID).encode
    return (enc(MSG_ATTITUDE, t_ms, 0.1, 0.2, 0.3, 0.0, 0.0, 0.1)
            + enc(MSG_LOCAL_POSITION_NED, t_ms, 5.0, -4.0, -5.0, 0.0, 0.1, 0.0)
            + enc(MSG_EXTENDED_SYS_STATE, 0, 2))  # fmt: skip


def target_simlink_controller(data: bytes) -> None:
    """The controller's end, `ControllerLink.recv_state`, over loopback: a datagram
    (data[1:], from the sim's address if data[0] is even, else a stranger's) arrives
    before the real state; recv_state returns the real state (or a complete, newer valid
    state inside the datagram), never raises, and counts the datagram."""
    if not data:
        return
    sel, payload = data[0], data[1:]
    side = _new_ctrl() if (sel & 2 or not _CTRL) else _CTRL[0]
    link = side.link
    side.t_ms += 1
    t = side.t_ms
    c = link.counters
    before = _rx_total(c)
    src = side.sim if sel % 2 == 0 else side.stranger
    src.sendto(payload, link.address)
    side.sim.sendto(_state_datagram(t), link.address)
    st = link.recv_state(first=side.first)
    side.first = False
    ref = Framer(1, SIM_COMPID).decode(payload)
    att = [v for m, sy, co, v in ref if m == MSG_ATTITUDE and (sy, co) == (1, SIM_COMPID)]
    pos = [v for m, sy, co, v in ref if m == MSG_LOCAL_POSITION_NED
           and (sy, co) == (1, SIM_COMPID)]  # fmt: skip
    fuzz_t = att[-1][0] if att and pos and att[-1][0] == pos[-1][0] else None
    _require(st.time_ms == t or (src is side.sim and st.time_ms == fuzz_t),
             f"recv_state returned step {st.time_ms}, not {t}")  # fmt: skip
    if st.time_ms == t:
        _require(_rx_total(c) >= before + 3 + (1 if payload else 0),
                 "the datagram was dropped uncounted")  # fmt: skip
    link.send_controls(st.time_ms * 1000, _CONTROLS)
    _drain(link.sock)
    link.sock.settimeout(simlink._HELLO_PERIOD_S)
    _drain(side.sim)
    if st.time_ms != t:
        _new_ctrl()


def _ctrl_counters() -> dict[str, int]:
    out = Counter(_CTRL_TOTALS)
    if _CTRL:
        out.update(_CTRL[0].link.counters.as_dict())
    return {k: v for k, v in out.items() if k.startswith("rx")}


# --------------------------------------------------------------- radio process frames

_RADIO = radio_proc._Frames(0.001)


def target_radio_frames(data: bytes) -> None:
    """The radio's `_Frames.parse` of a tx message (as the quadrotor's, then the UGV's):
    never raises; only the sender's message and system id come out; `clean` means nothing
    was rejected or foreign; what it forwards re-packed (`repack`) parses clean at the
    receiver with the same samples."""
    for who, direction in (("quad", 0), ("ugv", 1)):
        st = _RADIO.stats[who]
        r0, foreign0 = radio_proc._rejected(st), _RADIO.foreign[who]
        out, clean = _RADIO.parse(who, data)
        msgid, sysid = radio_proc._MSGID[who], radio_proc._SYSID[who]
        rejected = radio_proc._rejected(st) > r0 or _RADIO.foreign[who] > foreign0
        _require(clean == (bool(data) and not rejected), "clean flag disagrees with the counts")
        if data and not out:
            _require(rejected, "a non-empty message yielded nothing, uncounted")
        for stamp, compid, s in out:
            _require(len(s) == len(STATE_MESSAGES[msgid].fields), "fields")
            _require(stamp == s[1] * 0.001, "stamp is not seq·Δt")
            _require(0 <= compid <= 255, "compid")
        if out:
            packed = _RADIO.repack(direction, out)
            again, clean2 = _RADIO.parse(who, packed)
            _require(clean2, "a re-packed message is not clean")
            _require([_bits(s) for _, _, s in again] == [_bits(s) for _, _, s in out],
                     "re-packing changed a sample")  # fmt: skip
            _require(all(m == msgid and sy == sysid for m, sy, _, _ in parse_states(packed)),
                     "re-packed frames of another message")  # fmt: skip


def _radio_counters() -> dict[str, int]:
    d = _RADIO.as_dict()
    out = {}
    for who in ("quad", "ugv"):
        for k, v in d[who].items():
            out[f"{who}.{k}"] = v
    out["empty_messages"] = d["empty_messages"]
    return out


# -------------------------------------------------------------- controller's radio in

_DECODERS = {
    "ugv": ctrl_proc.RadioDecoder("ugv", ctrl_proc._ugv_sample, 0.001),  # quad-ctrl's
    "quad": ctrl_proc.RadioDecoder("quad", ctrl_proc._quad_sample, 0.001),  # ugv-ctrl's
}
_SUB_BAD = Counter()


def target_controller_radio(data: bytes) -> None:
    """The controllers' `RadioDecoder` on a payload from the radio (both peers): never
    raises; returns the peer's samples (QuadSample/UgvSample, stamp = seq·Δt) or None; a
    None or a frame it does not use is counted (BytesSubscriber.bad, foreign, the
    parse_states rejections); slot frames file their samples under their step."""
    for peer, dec in _DECODERS.items():
        cls = ctrl_proc.QuadSample if peer == "quad" else ctrl_proc.UgvSample
        r0, fo0 = _rejected(dec.stats), dec.foreign
        slots0 = dict(dec.slots)
        out = dec(data)
        if out is None:
            _SUB_BAD[peer] += 1  # what BytesSubscriber does with it
            _require(not data or _rejected(dec.stats) > r0 or dec.foreign > fo0,
                     "an unusable payload without a counted reason")  # fmt: skip
            continue
        for s in out:
            _require(isinstance(s, cls), f"{type(s).__name__} from the {peer}'s decoder")
            _require(s.t_s == s.seq * 0.001, "stamp is not seq·Δt")
        for step, samples in dec.slots.items():
            if slots0.get(step) is not samples:
                _require(all(isinstance(s, cls) for s in samples), "slot samples")
        if len(dec.slots) > 4096:  # the target's own housekeeping (RadioIn pops them)
            dec.slots.clear()


def _decoder_counters() -> dict[str, int]:
    out = {}
    for peer, dec in _DECODERS.items():
        for k, v in dec.as_dict().items():
            out[f"{peer}.{k}"] = v
        out[f"{peer}.subscriber_bad"] = _SUB_BAD[peer]
    return out


# ------------------------------------------------------------------ recorder rows

_NCOLS = sorted({len(t.columns) for t in TOPICS.values()})
_ROWSUB = bus.RowSubscriber.__new__(bus.RowSubscriber)  # no session: only its decoding
_ROWSUB.bad, _ROWSUB.decode = 0, _ROWSUB._rows
_ROWS_SEEN = Counter()


def target_bus_rows(data: bytes) -> None:
    """`decode_rows` as the subscribers use it (RowSubscriber._decode, ncols chosen by
    data[0] among the schema's column counts): whole rows of float64 come back with their
    shape and bytes; anything else is None and counted in `bad`."""
    if not data:
        return
    ncols = _NCOLS[data[0] % len(_NCOLS)]
    payload = data[1:]
    _ROWSUB.ncols = ncols
    bad0 = _ROWSUB.bad
    got = _ROWSUB._decode(("tandem/log/x", payload))
    direct = bus.decode_rows(payload, ncols)
    whole = bool(payload) and len(payload) % (8 * ncols) == 0
    _require((got is not None) == whole and (direct is not None) == whole, "whole-row rule")
    if got is None:
        _require(_ROWSUB.bad == bad0 + 1, "a rejected payload is not counted")
        _ROWS_SEEN["rejected"] += 1
        return
    arr = got[1]
    _require(arr.shape == (len(payload) // (8 * ncols), ncols), "shape")
    _require(arr.dtype == np.float64 and arr.tobytes() == payload, "bytes changed")
    _ROWS_SEEN["rows"] += len(arr)


def _rows_counters() -> dict[str, int]:
    return {"bad": _ROWSUB.bad, "rows_decoded": _ROWS_SEEN["rows"]}


# ------------------------------------------------------------------ peer link


@dataclass
class _Peer:
    link: peerlink.PeerLink
    client: socket.socket
    buf: peerlink.PeerBuffer = field(default_factory=lambda: peerlink.PeerBuffer(10))
    step: int = 0


_PEER: list[_Peer] = []


def _peer() -> _Peer:
    if not _PEER:
        spec = peerlink.PeerLinkSpec("udp", LOOPBACK, 0)
        link = peerlink.PeerLink(spec, MSG_TANDEM_UGV_STATE, UGV_SYSID, CTRL_COMPID,
                                 MSG_TANDEM_QUAD_STATE, QUAD_SYSID, backlog=4)  # fmt: skip
        _PEER.append(_Peer(link, _udp()))
        _CLOSERS.extend((link.close, _PEER[0].client.close))
    return _PEER[0]


def target_peerlink(data: bytes) -> None:
    """A datagram to a listening `PeerLink` over loopback, then `poll()` and the
    receive side's `PeerBuffer`: never raises; the datagram is counted; its valid frames
    of the peer's message and system id come out (exactly those parse_states finds),
    else it is a stranger's; the buffer never releases a sample before its step."""
    p = _peer()
    link = p.link
    n0, s0 = link.counts["rx_datagrams"], link.counts["rx_strangers"]
    p.client.sendto(data, link.local_address)
    got = link.poll()
    _drain(p.client)
    _require(link.counts["rx_datagrams"] == n0 + 1, "datagram not counted")
    want = [(s[1], s) for m, sy, _c, s in parse_states(data)
            if m == MSG_TANDEM_QUAD_STATE and sy == QUAD_SYSID]  # fmt: skip
    _require([(q, _bits(s)) for q, s in got] == [(q, _bits(s)) for q, s in want],
             "poll returned other frames than the datagram's")  # fmt: skip
    if not got:
        _require(link.counts["rx_strangers"] == s0 + 1, "a datagram with no frame uncounted")
    for seq, s in got:
        p.buf.add(seq, s)
    p.step += 1
    for s in p.buf.release(p.step):
        _require(s[1] + p.buf.delay_steps <= p.step, "released before its step")
    if len(p.buf._held) > 4096:  # forged far-future steps are held (reported, see README)
        p.buf._held.clear()
        p.buf._heap.clear()


def _peer_counters() -> dict[str, int]:
    if not _PEER:
        return {}
    d = _PEER[0].link.as_dict()
    d.pop("peer", None)
    st = _PEER[0].link.stats
    d.update({f"stats.{k}": getattr(st, k) for k in _REJECT_FIELDS})
    d.update({f"buffer.{k}": v for k, v in _PEER[0].buf.counts.items()})
    return {k: v for k, v in d.items() if not k.startswith("tx")}


# ------------------------------------------------------------------ scenario loader

_SCEN_DIR = Path(tempfile.mkdtemp(prefix="tandem-fuzz-scenario-"))
_SCEN_ERRORS = {"toml": Counter(), "struct": Counter()}


class _NoImports(importlib.abc.MetaPathFinder):
    """Refuses any module a scenario's controller reference would import (only modules
    already loaded resolve): a fuzzed `[controller]` must not import, say, antigravity."""

    def find_spec(self, name, path=None, target=None):
        f = sys._getframe(1)
        while f is not None:
            if f.f_code is control_step._import_module.__code__:
                raise ModuleNotFoundError(f"fuzzing: import of {name} refused", name=name)
            f = f.f_back


_GUARD = _NoImports()


def _scenario_seeds() -> list[bytes]:
    out = [p.read_bytes() for p in scenario_mod.builtin_scenarios().values()]
    out.append((ROOT / "examples" / "predictive-delay-1s.toml").read_bytes())
    out += [
        b"",
        b"[run]\ndelay_s = 2.0\n[radio]\nloss = 0.1\noutages = [[3.0, 1.0]]\n",
        b'[design]\nmethod = "place"\npoles = [-1, -2, -3, -4]\n',
        b'[design]\nmethod = "given"\nK = [[1, 2, 3, 4], [5, 6, 7, 8]]\n',
        b'[controller]\nquad = "tandem.vehicles.controllers:QuadController"\nquad_params = {}\n',
    ]
    return out


_REASONS = (
    "not valid TOML",
    "cannot read",
    "unknown key",
    "expected",
    "must",
    "whole number",
    "does not",
    "failed",
    "no module",
    "no such file",
    "required",
    "longer than",
)


def _reason(msg: str, path: str) -> str:
    """A ScenarioError's kind (its message names the field; the kinds are few)."""
    msg = msg.replace(path, "FILE")
    return next((r for r in _REASONS if r in msg), "other: " + msg[:40])


def _load(text: bytes, counts: Counter) -> None:
    path = _SCEN_DIR / "s.toml"
    path.write_bytes(text)
    sys.meta_path.insert(0, _GUARD)  # for this call only: other tests import controllers
    cwd = os.getcwd()
    os.chdir(_SCEN_DIR)  # relative controller files resolve in an empty folder
    try:
        sc = scenario_mod.load_scenario(path)
    except scenario_mod.ScenarioError as exc:
        counts[_reason(str(exc), str(path))] += 1
        return
    finally:
        os.chdir(cwd)
        sys.meta_path.remove(_GUARD)
    counts["<loaded>"] += 1
    _require(sc.delay_steps >= 1 and sc.physics_rate_hz % sc.control_rate_hz == 0,
             "a loaded scenario breaks the run checks")  # fmt: skip
    json.dumps(sc.to_dict(), default=str)


def target_scenario_toml(data: bytes) -> None:
    """`load_scenario` on a file holding `data`: only ScenarioError may come out; a
    scenario that loads has a whole delay of >= 1 step and rates that divide."""
    _load(data, _SCEN_ERRORS["toml"])


# structured: tables and values built from the bytes (a tiny FuzzedDataProvider)


class _Draw:
    def __init__(self, data: bytes) -> None:
        self.data, self.i = data, 0

    def byte(self) -> int:
        if self.i >= len(self.data):
            return 0
        self.i += 1
        return self.data[self.i - 1]

    def pick(self, seq):
        return seq[self.byte() % len(seq)]

    def raw(self, n: int) -> bytes:
        out = self.data[self.i : self.i + n]
        self.i += n
        return out.ljust(n, b"\0")


_FLOATS = (
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    1e-320,
    5e-324,
    1e-9,
    1e9,
    1e300,
    1e306,
    1.7e308,
    -1e308,
    math.inf,
    -math.inf,
    math.nan,
    0.001,
    1000.0,
    6.2,
    86_400.0,
    86_400.001,
)
_INTS = (0, 1, -1, 2, 3, 7, 100, 1000, 999, 1001, 2**31, 2**53 + 1, 2**63 - 1, -(2**63))
_STRINGS = (
    "",
    "lqr",
    "place",
    "given",
    "x",
    "tandem.vehicles.controllers:QuadController",
    "tandem.vehicles.controllers:UgvController",
    "predictive_quad.py:PredictiveQuadController",
    "a:b",
    ":",
    "é\u2028",
    "\x00",
    "1e3",
)


def _known_keys() -> dict[str, list[str]]:
    keys = {sec: [f.name for f in scenario_mod.fields(cls)]
            for sec, cls in scenario_mod._SECTIONS.items()}  # fmt: skip
    for sec, extra in scenario_mod._EXTRA.items():
        keys[sec] += list(extra)
    keys["run"] = list(scenario_mod._RUN_KEYS)
    keys["environment"] = list(scenario_mod._ENV_KEYS)
    keys["design"] = ["method", "q_diag", "r_diag", "poles", "K"]
    keys["radio"] = ["loss", "jitter_s", "outages"]
    keys["controller"] = ["quad", "ugv", "quad_params", "ugv_params"]
    return keys


_KEYS = _known_keys()
_TOP = [*list(_KEYS), "name", "description", "bogus"]


def _value(d: _Draw, depth: int = 0):  # noqa: PLR0911 - one return per kind
    kind = d.byte() % 9
    if kind == 0:
        return bool(d.byte() & 1)
    if kind == 1:
        return d.pick(_INTS)
    if kind == 2:
        return d.pick(_FLOATS)
    if kind == 3:
        (v,) = struct.unpack("<d", d.raw(8))
        return v
    if kind == 4:
        return d.pick(_STRINGS)
    if kind == 5 or (kind == 7 and depth >= 2):
        return [d.pick(_FLOATS) if d.byte() & 1 else d.pick(_INTS) for _ in range(d.byte() % 6)]
    if kind == 6 and depth < 2:
        return [_value(d, depth + 1) for _ in range(d.byte() % 4)]
    if kind == 7:
        return {d.pick(("a", "gain", "method")): _value(d, depth + 1) for _ in range(d.byte() % 3)}
    return int.from_bytes(d.raw(8), "little", signed=True)


def _toml_scalar(v) -> str:  # noqa: PLR0911 - one return per TOML type
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_scalar(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def scenario_text(data: bytes) -> bytes:
    """A TOML scenario built from `data`: tables from the loader's sections (and a
    stranger), keys mostly from each table's own fields, values of every TOML type and
    edge value (NaN, inf, 1e306, huge integers, wrong lengths, nested tables)."""
    d = _Draw(data)
    lines = []
    tables: dict[str, dict] = {}
    for _ in range(d.byte() % 5):
        sec = d.pick(_TOP)
        if sec in ("name", "description"):
            lines.append(f"{sec} = {_toml_scalar(_value(d))}")
            continue
        table = tables.setdefault(sec, {})
        for _ in range(d.byte() % 5):
            keys = _KEYS.get(sec, ["x"])
            key = d.pick(keys) if d.byte() % 8 else d.pick(("bogus", "mass", "delay"))
            table[key] = _value(d)
    for sec, table in tables.items():
        lines.append(f"[{sec}]")
        lines += [f"{json.dumps(k)} = {_toml_scalar(v)}" for k, v in table.items()]
    return ("\n".join(lines) + "\n").encode()


def target_scenario_struct(data: bytes) -> None:
    """`load_scenario` on a structured scenario (`scenario_text(data)`): only
    ScenarioError may come out (the same checks as `target_scenario_toml`)."""
    _load(scenario_text(data), _SCEN_ERRORS["struct"])


def _scenario_counters(kind: str) -> Callable[[], dict[str, int]]:
    return lambda: dict(_SCEN_ERRORS[kind])


# --------------------------------------------------------------------- MCAP reader

_LOG_DIR = Path(tempfile.mkdtemp(prefix="tandem-fuzz-mcap-"))
_LOG_OUTCOMES = Counter()


class _CountWarnings(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        _LOG_OUTCOMES["warn: " + ("malformed record" if "malformed record" in msg
                                  else "chunk skipped" if "skipped" in msg
                                  else msg[:30])] += 1  # fmt: skip


_HANDLER = _CountWarnings(logging.WARNING)


def _mcap_seeds() -> list[bytes]:
    return [p.read_bytes() for p in sorted(CORPUS.glob("*.mcap"))] + [logreader.MAGIC, b""]


def target_logread(data: bytes) -> None:
    """`read_log` on a file holding `data` (mutated real MCAP logs): only AnalysisError
    (the CLI's exit 2) may come out; rows have their topic's column count; skipped
    chunks and malformed records are counted (RunLog.skipped_chunks, the warnings)."""
    path = _LOG_DIR / "run.mcap"
    path.write_bytes(data)
    log, propagate = logreader.log, logreader.log.propagate
    log.addHandler(_HANDLER)  # counted here, not printed (for this call only)
    log.propagate = False
    try:
        run = logreader.read_log(path)
    except AnalysisError as exc:
        text = str(exc).split(": ", 1)[-1]
        _LOG_OUTCOMES["AnalysisError: " + " ".join(text.split()[:3])] += 1
        return
    finally:
        log.removeHandler(_HANDLER)
        log.propagate = propagate
    _LOG_OUTCOMES["read"] += 1
    _LOG_OUTCOMES["truncated"] += run.truncated
    _LOG_OUTCOMES["skipped_chunks"] += run.skipped_chunks
    for topic, rows in run.rows.items():
        _require(rows.ndim == 2 and rows.shape[1] == len(TOPICS[topic].columns),
                 f"{topic}: rows of shape {rows.shape}")  # fmt: skip
    _require(isinstance(run.outcome, dict) and isinstance(run.scenario, dict), "metadata")


def _log_counters() -> dict[str, int]:
    return dict(_LOG_OUTCOMES)


# ------------------------------------------------- Foxglove conversion of log rows

_FLOATS_ROW = (0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 3.0, 4.0, 6.0, 7.0, 30.0, 1e-9, 5e-324,
               1e9, 1e12, 1e15, 1e300, -1e300, 1.7e308, -1.7e308, math.inf, -math.inf,
               math.nan, 2.0**53, 2.0**63, 9.3e9, 1.5e10, 0.999999, 1 / 30, math.pi,
               -math.pi, 1e-300)  # fmt: skip
_TOPIC_NAMES = list(TOPICS)


def _rows_of(data: bytes, ncols: int) -> np.ndarray:
    """data[0] even: float64 rows of the bytes (the whole rows in them); odd: each byte
    one value of `_FLOATS_ROW` (or, past it, the byte / 8), t_s made non-decreasing."""
    if not data:
        return np.empty((0, ncols))
    body = data[1:]
    if data[0] % 2 == 0:
        n = len(body) // (8 * ncols)
        return np.frombuffer(body[: 8 * ncols * n], dtype=np.float64).reshape(n, ncols)
    vals = [_FLOATS_ROW[b] if b < len(_FLOATS_ROW) else b / 8.0 for b in body]
    n = len(vals) // ncols
    rows = np.array(vals[: n * ncols], dtype=np.float64).reshape(n, ncols)
    if n and data[0] % 4 == 1:
        rows[:, 0] = np.cumsum(np.abs(np.nan_to_num(rows[:, 0], posinf=1.0, neginf=1.0)))
    return rows


class _FoxState:
    deriver = None
    calls = 0


_FOX = Counter()


def _json_message(m) -> None:
    _require(isinstance(m.log_time_ns, int) and 0 <= m.log_time_ns < 2**63,
             f"{m.topic}: a log time that is not an int64 ≥ 0")  # fmt: skip
    try:
        json.loads(m.payload, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except ValueError as exc:
        raise Finding(f"{m.topic}: payload is not strict JSON") from exc


def target_foxglove_rows(data: bytes) -> None:
    """`FoxgloveDeriver.add` (one deriver across inputs, as a log's; a new one every 512
    inputs), `flat_messages` and `event` on rows of any values of the topic data[0]
    picks (`_rows_of(data[1:])`: raw float64 or values from a table of edge cases): never
    raises; every message's log time is a uint64 and its payload strict JSON (no NaN,
    no infinities); rows whose t_s cannot be a log time make no message."""
    foxglove = foxglove_mod
    if len(data) < 2:
        return
    with np.errstate(all="ignore"):  # (numpy's overflow warnings of edge values)
        _foxglove_rows(foxglove, data)


def _foxglove_rows(foxglove, data: bytes) -> None:
    if _FoxState.deriver is None or _FoxState.calls % 512 == 0:
        _FoxState.deriver = foxglove.FoxgloveDeriver()
    _FoxState.calls += 1
    topic = _TOPIC_NAMES[data[0] % len(_TOPIC_NAMES)]
    rows = _rows_of(data[1:], len(TOPICS[topic].columns))
    msgs = _FoxState.deriver.add(topic, rows)
    msgs += foxglove.flat_messages(topic, rows)
    if len(rows):
        msgs.append(_FoxState.deriver.event(float(rows[0, 0]), foxglove.LEVEL_INFO, "fuzz", "x"))
    for m in msgs:
        _json_message(m)
    good = np.isfinite(rows[:, 0]) & (rows[:, 0] >= 0) if len(rows) else rows[:, 0] > 0
    _FOX["rows"] += len(rows)
    _FOX["rows_bad_time"] += int(len(rows) - np.sum(good))
    _FOX["messages"] += len(msgs)
    held = _FoxState.deriver._held
    _require(all(len(h) <= foxglove.MAX_HELD_FRAMES for h in held.values()), "held frames")


def _fox_seeds() -> list[bytes]:
    rows = logreader.read_log(CORPUS / "seed-delay-1s-0.01s.mcap").rows
    out = []
    for i, topic in enumerate(_TOPIC_NAMES):
        r = rows.get(topic)
        if r is not None and len(r):
            out.append(bytes([i, 0]) + np.ascontiguousarray(r[:40]).tobytes())
        out.append(bytes([i, 1]) + bytes(range(len(TOPICS[topic].columns) * 3)))
        out.append(bytes([i, 3]) + bytes((k * 7 + i) % 40 for k in range(64)))
    return out


# ----------------------------------------------------------- the recorder's inbox

# the summary's series file (memory-backed where there is /dev/shm: one per input)
_SHM = "/dev/shm" if os.path.isdir("/dev/shm") else None
_REC_DIR = Path(tempfile.mkdtemp(prefix="tandem-fuzz-recorder-", dir=_SHM))
_REC = Counter()
_REC_DURATION_S = 300.0  # long enough for the summary's tail (3 windows of 20 s past 150 s)


class _CapturingWriter:
    """A real `LogWriter` (Foxglove topics on) that also keeps every block it writes."""

    def __init__(self, path: Path) -> None:
        from tandem.analysis.logformat.writer import LogWriter

        self.inner = LogWriter(path, foxglove=True)
        self.blocks: dict[str, list[np.ndarray]] = {}
        self.last_time_s = self.inner.last_time_s

    def add_rows(self, topic: str, rows) -> int:
        self.blocks.setdefault(topic, []).append(np.array(rows))
        return self.inner.add_rows(topic, rows)

    def __getattr__(self, name):
        return getattr(self.inner, name)


_REC_SCENARIO: list = []


def _rec_scenario():
    if not _REC_SCENARIO:
        from tandem.sitl.scenario import load_scenario, with_overrides

        _REC_SCENARIO.append(
            with_overrides(load_scenario("seed-delay-1s"), duration_s=_REC_DURATION_S)
        )
    return _REC_SCENARIO[0]


def _rec_keys() -> list[tuple[str, int]]:
    """Every key the recorder hears, with its rows' column count, then some it must
    refuse (their count made up)."""
    from tandem.comms import keys
    from tandem.sitl.procs.options import RADIO_USED_COLUMNS

    recorder = recorder_mod
    out = [(keys.log(t), len(c.columns)) for t, c in TOPICS.items()
           if t not in keys.SHARED_LOG_TOPICS]  # fmt: skip
    out += [(keys.log(t, p), len(TOPICS[t].columns)) for t in keys.SHARED_LOG_TOPICS
            for p in recorder.VEHICLES]  # fmt: skip
    out += [(keys.radio_used(v), len(RADIO_USED_COLUMNS)) for v in ("ugv", "quad")]
    out += [(keys.done(p), 0) for p in recorder.PRODUCERS]
    out += [(keys.stopping(p), 0) for p in recorder.PRODUCERS]
    out += [(keys.log("/mavlink", "radio"), 7), (keys.log("") + "/nope", 2),
            (keys.done("old-ctrl"), 0), (keys.stopping("stranger"), 0),
            (keys.LOG_INTERNAL_ALL[:-2] + "radio_used/x", 3)]  # fmt: skip
    return out


_REC_KEYS: list[tuple[str, int]] = []


def _rec_messages(data: bytes) -> list[tuple[str, bytes]]:
    """data as messages: [key index][mode][length][payload] repeated. Mode bit 0 clear:
    the payload as it is; set: rows of the key's columns from the payload (`_rows_of`:
    bit 1 set, values from the table of edge cases, else raw float64) and, with bit 2,
    their t_s from the key's own clock, 2^(mode >> 3) ms a row (so that each sim's rows
    and each controller's radio-use rows reach the joins at the same steps)."""
    if not _REC_KEYS:
        _REC_KEYS.extend(_rec_keys())
    out, i, clock = [], 0, {}
    while i + 3 <= len(data) and len(out) < 64:
        key, ncols = _REC_KEYS[data[i] % len(_REC_KEYS)]
        mode, n = data[i + 1], data[i + 2]
        payload = data[i + 3 : i + 3 + n]
        i += 3 + n
        if mode % 2 == 0 or not ncols:
            out.append((key, bytes(payload)))
            continue
        rows = _rows_of(bytes([mode >> 1]) + payload, ncols).copy()
        if len(rows) and mode & 4:
            step = 0.001 * 2.0 ** (mode >> 3)
            rows[:, 0] = clock.get(key, 0.0) + step * np.arange(1, len(rows) + 1)
            clock[key] = float(rows[-1, 0])
        out.append((key, rows.tobytes()))
    return out


def _old_summary(sc, blocks: dict[str, list[np.ndarray]]) -> dict:
    """What the recorder computed before it streamed: every row kept, four topics sorted
    (stable), `record_of_rows`, `summarize` (the /relative numbers of it)."""
    from tandem.sitl.sim.summary import record_of_rows, summarize

    rows = {t: np.concatenate(blocks[t]) if blocks.get(t) else np.empty((0, len(c.columns)))
            for t, c in TOPICS.items()}  # fmt: skip
    for t in ("/quad/state", "/ugv/state", "/relative", "/mavlink"):
        rows[t] = rows[t][np.argsort(rows[t][:, 0], kind="stable")]
    return summarize(record_of_rows(sc, "sitl-lockstep", rows, 1.0), "run.mcap")


_REL_KEYS = ("end_time_s", "final_xy_error_m", "max_xy_error_m", "rms_xy_error_m",
             "rms_xy_error_second_half_m", "error_envelope_rate_per_s", "trend",
             "tail_amplitude_m", "landed", "touchdown_time_s", "touchdown_offset_m",
             "descents", "aborts", "below_deck_outside_footprint")  # fmt: skip


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(map(_same, a, b))
    return a == b


def target_recorder_rows(data: bytes) -> None:
    """The recorder's `Recording` (its whole inbox handling, without Zenoh) on a sequence
    of messages (`_rec_messages`) on any of its keys: log rows, radio-use rows, done and
    stopping messages, and keys it must refuse; then the end of the run (`finish`,
    `summary`), with a real `LogWriter` and its Foxglove topics. Never raises; every
    message is taken or counted in `rejected` (exactly one of the two); what the summary
    says of the rows is what `summarize` of every row taken says (the streamed
    statistics are the whole rows' to the bit)."""
    with np.errstate(all="ignore"):  # (numpy's overflow warnings of edge values)
        _recorder_rows(recorder_mod, data)


def _recorder_rows(recorder, data: bytes) -> None:
    msgs = _rec_messages(data)
    sc = _rec_scenario()
    writer = _CapturingWriter(_REC_DIR / "run.mcap")
    rlog = recorder.log
    rlog.disabled = True  # its warnings counted in `rejected`, not printed
    block = streaming.BLOCK_ROWS
    streaming.BLOCK_ROWS = 128  # the smallest: the block-wise sums cross many blocks
    rec_state = recorder.Recording(sc, writer, spill_dir=_REC_DIR)
    try:
        for key, payload in msgs:
            rej0 = sum(r["batches"] for r in rec_state.rejected.table.values())
            got0 = sum(rec_state.received.values())
            done0 = len(rec_state.done)
            rec_state.handle(key, payload)
            rej = sum(r["batches"] for r in rec_state.rejected.table.values()) - rej0
            took = sum(rec_state.received.values()) > got0 or len(rec_state.done) > done0
            if "/ctl/stopping/" in key:
                _require(rej in (0, 1), "a stopping message counted twice")
            else:
                _require(rej + took == 1, f"{key}: taken {took}, rejected {rej} times")
            _REC["taken" if took else "rejected" if rej else "stopping"] += 1
        rec_state.flush(force_all=True)
        rec = rec_state.finish("sitl-lockstep", 1.0)
        summary = rec_state.summary(rec, "run.mcap")
        json.dumps(summary)
        _require(summary["rejected"] == rec_state.rejected.table, "rejected table")
        old = _old_summary(sc, writer.blocks)
        for k in _REL_KEYS:
            _require(_same(summary[k], old[k]), f"{k}: streamed, not the whole rows'")
        _REC["relative_rows"] += rec_state.stream.relative.n
        _REC["summaries"] += 1
        _REC["tails"] += summary["error_envelope_rate_per_s"] is not None
    finally:
        rec_state.close()
        writer.inner.close()
        streaming.BLOCK_ROWS = block
        rlog.disabled = False
    for reason in (r for t in rec_state.rejected.table.values() for r in t["reasons"]):
        _REC["reason: " + reason] += 1


def _rec_seeds() -> list[bytes]:
    """Runs in small: each sim's rows on the physics grid (t_s from its clock), radio-use
    rows, a touchdown, a landing event, a /mavlink row, done and stopping messages."""
    if not _REC_KEYS:
        _REC_KEYS.extend(_rec_keys())
    idx = {k: i for i, (k, _) in enumerate(_REC_KEYS)}
    from tandem.comms import keys

    def msg(key: str, mode: int, payload: bytes) -> bytes:
        return bytes([idx[key], mode, len(payload)]) + payload

    def table(ncols: int, n: int, k: int) -> bytes:  # finite values; codes 0 (or 1) last
        row = [0] + [2 + (k + j) % 9 for j in range(ncols - 2)] + [0]
        return bytes(row * n)

    quad, ugv = keys.log("/quad/state"), keys.log("/ugv/state")
    used_u, used_q = keys.radio_used("ugv"), keys.radio_used("quad")
    out = []
    for e in (0, 4, 10):  # clock steps of 1, 16 and 1024 ms
        mode = 1 | 2 | 4 | (e << 3)
        seq = b""
        for k in range(14 if e == 10 else 4):
            seq += msg(quad, mode, table(14, 12, k)) + msg(ugv, mode, table(4, 12, k + 1))
        seq += msg(used_u, mode, table(3, 5, 0)) + msg(used_q, mode, table(3, 5, 1))
        out.append(seq)
    contact = np.array([[2.0, 3.0, 0.1, 0.2, 0.22], [2.5, 4.0, 0.6, 0.2, 0.63]])
    landing = np.array([[1.5, 1.0, 0.3, 0.0], [1.7, 2.0, np.nan, 1.0]])
    mav = np.array([[1.0, 1.0, 5.0, 4.0, 0.0, 0.0, 0.0], [1.0, 5.0, 5.0, 0.0, 2.0, 0.0, 1.0]])
    extra = (msg(keys.log("/contact"), 0, contact.tobytes())
             + msg(keys.log("/landing"), 0, landing.tobytes())
             + msg(keys.log("/mavlink", "quad-sim"), 0, mav.tobytes()))  # fmt: skip
    out[-1] += extra
    done = json.dumps({"ended_by": "duration", "end_time_s": 1.0, "rows": {quad: 3},
                       "cpu_s": 0.5}).encode()  # fmt: skip
    out.append(out[0] + msg(keys.done("quad-sim"), 0, done))
    out.append(msg(keys.stopping("radio"), 0, b'{"signal": 15}') + extra)
    return out


def _rec_counters() -> dict[str, int]:
    return dict(_REC)


# ---------------------------------------------------------- done and stopping messages

_DONE = Counter()


class _NullWriter:
    """A log writer that writes nothing (what `Recording` calls of a `LogWriter`)."""

    def __init__(self) -> None:
        self.last_time_s: dict[str, float] = {}

    def add_rows(self, topic, rows) -> int:
        return len(rows)

    def add_event(self, *a) -> None:
        pass

    def flush(self) -> None:
        pass

    def metadata(self, name, value) -> None:
        json.dumps(value)


def target_recorder_done(data: bytes) -> None:
    """A done (data[0] even) or stopping message (odd) of the process data[0] // 2 picks
    (among the run's and a stranger), payload data[1:], to a new `Recording`, then the
    run's end and its summary: never raises; a done message is taken (and its row counts
    expected) or counted "bad_done" / "unknown_key"; the summary is strict JSON (no NaN
    or infinity from a done message) and its port_drops counts whole numbers."""
    from tandem.comms import keys

    recorder = recorder_mod
    if not data:
        return
    names = [*recorder.PRODUCERS, "stranger"]
    name = names[(data[0] // 2) % len(names)]
    key = keys.done(name) if data[0] % 2 == 0 else keys.stopping(name)
    rlog = recorder.log
    rlog.disabled = True
    rec_state = recorder.Recording(_rec_scenario(), _NullWriter(), spill_dir=_REC_DIR)
    try:
        rec_state.handle(key, data[1:])
        rej = rec_state.rejected.table
        if data[0] % 2 == 0:
            _require((name in rec_state.done) != bool(rej), "done: taken or counted")
        for t in rej.values():
            for r in t["reasons"]:
                _DONE[r] += 1
        _DONE["taken" if name in rec_state.done else "not taken"] += 1
        rec = rec_state.finish("sitl-lockstep", 1.0)
        summary = rec_state.summary(rec, "run.mcap")
        try:
            json.dumps(summary, allow_nan=False)
        except ValueError as exc:
            raise Finding(f"summary is not strict JSON: {exc}") from None
        for port in summary["port_drops"].values():
            _require(all(type(port[k]) is int and port[k] >= 0 for k in
                         ("tx", "rx", "rx_bad", "rx_stale", "rx_foreign", "dropped")),
                     "port counts")  # fmt: skip
        for k, n in rec_state.expected.items():
            _require(type(n) is int and 0 <= n <= rec_state.max_rows, f"expected {k}: {n!r}")
    finally:
        rec_state.close()
        rlog.disabled = False


def _done_seeds() -> list[bytes]:
    from tandem.comms import keys

    link = {"tx": 30, "rx": 10, "rx_bad": 0, "rx_stale": 1, "rx_foreign": 0, "rx_dup": 0,
            "tx_resend": 1}  # fmt: skip
    sim = {"ended_by": "duration", "end_time_s": 10.0,
           "ports": {"quad-sim/ctrl": {"address": "127.0.0.1:5760", **link},
                     "quad-sim/gcs": {"address": "127.0.0.1:14550", "tx": 5, "rx": 0,
                                      "rx_bad": 1, "rx_stale": 0, "rx_foreign": 2,
                                      "detail": {"rx_datagrams": 3}}},
           "counters": link, "gcs": {"rx.HEARTBEAT": 1}, "loop_wall_s": 1.5,
           "ugv_truth_rejected": 0, "cpu_s": 2.0,
           "rows": {keys.log("/quad/state"): 10001,
                    keys.log("/mavlink", "quad-sim"): 22}}  # fmt: skip
    ctrl = {"counters": link, "radio_duplicates": 0, "radio_future": 0,
            "radio_rx": {"bad_messages": 0}, "radio_tx_frames": 100, "cpu_s": 1.0,
            "rows": {keys.log("/quad/command"): 1001, keys.radio_used("quad"): 900}}  # fmt: skip
    radio = {"counts": {"delivered": 2000, "late": 0}, "frames": {}, "cpu_s": 0.3,
             "rows": {keys.log("/radio/link"): 2000}}  # fmt: skip
    silent = {"ended_by": "peer_silent:quad-ctrl", "ended_detail": "no answer",
              "end_time_s": 3.5, "rows": {}}  # fmt: skip
    # (data[0]: 0 quad-sim's done, 2 ugv-sim's, 4 quad-ctrl's, 8 the radio's, 10 a stranger's;
    # 1 and 9: quad-sim's and the radio's stopping messages)
    return [bytes([0]) + json.dumps(sim).encode(), bytes([2]) + json.dumps(silent).encode(),
            bytes([4]) + json.dumps(ctrl).encode(), bytes([8]) + json.dumps(radio).encode(),
            bytes([1]) + b'{"signal": 15}', bytes([9]) + b'{"signal": 2}',
            bytes([10]) + b"{}"]  # fmt: skip


def _done_counters() -> dict[str, int]:
    return dict(_DONE)


# ------------------------------------------------------------------------ registry

_MAVFRAME = _src(mavframe)
TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target("mavframe_framer", target_mavframe_framer, _MAVFRAME,
               lambda: _link_seeds() + _state_seeds(), _framer_counters, 2048),
        Target("mavframe_states", target_mavframe_states, _MAVFRAME, _state_seeds,
               _states_counters, 4096),
        Target("mavframe_pack", target_mavframe_pack, _MAVFRAME,
               lambda: [bytes([k, 1, 191, 250]) + bytes(range(200)) for k in range(3)],
               lambda: dict(_PACK_STATS), 1024),
        Target("gcs_datagram", target_gcs_datagram, _src(gcs), _gcs_seeds, _gcs_counters, 2200),
        Target("simlink_sim", target_simlink_sim, _src(simlink, mavframe),
               lambda: [bytes([k]) + s for k in (0, 1, 2) for s in _link_seeds()],
               _sim_counters, 2100),
        Target("simlink_controller", target_simlink_controller, _src(simlink, mavframe),
               lambda: [bytes([k]) + s for k in (0, 1, 2) for s in _link_seeds()],
               _ctrl_counters, 2100),
        Target("radio_frames", target_radio_frames, _src(radio_proc, mavframe), _state_seeds,
               _radio_counters, 4096),
        Target("controller_radio", target_controller_radio, _src(ctrl_proc, mavframe),
               _state_seeds, _decoder_counters, 4096),
        Target("bus_rows", target_bus_rows, _src(bus),
               lambda: [bytes([k]) + np.arange(3.0 * n).tobytes()
                        for k, n in enumerate(_NCOLS)] + [b"\x00\x01"],
               _rows_counters, 2048),
        Target("peerlink", target_peerlink, _src(peerlink, mavframe), _state_seeds,
               _peer_counters, 4096),
        Target("scenario_toml", target_scenario_toml, _src(scenario_mod), _scenario_seeds,
               _scenario_counters("toml"), 4096),
        Target("scenario_struct", target_scenario_struct, _src(scenario_mod),
               lambda: [bytes((k + 7 * j) % 256 for j in range(64)) for k in range(0, 256, 16)],
               _scenario_counters("struct"), 512),
        Target("logread", target_logread, _src(logreader), _mcap_seeds, _log_counters,
               64 * 1024),
        Target("foxglove_rows", target_foxglove_rows, _src(foxglove_mod), _fox_seeds,
               lambda: dict(_FOX), 4096),
        Target("recorder_rows", target_recorder_rows, _src(recorder_mod, rowcheck, streaming),
               _rec_seeds, _rec_counters, 4096, ci_inputs=600),  # ~7 ms an input
        Target("recorder_done", target_recorder_done, _src(recorder_mod), _done_seeds,
               _done_counters, 4096),
    )
}  # fmt: skip
