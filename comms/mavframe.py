"""A lean MAVLink 2 framer for the lockstep link's few messages.

pymavlink's generic encode and parse cost ~7 µs and ~13 µs a message in Python;
the lockstep link moves four messages per control step each way, so that was a
third of a step. This module frames and checks the same bytes with one
`struct` call and one CRC (fastcrc's CRC-16/MCRF4XX, as pymavlink uses) per
message, reusing pymavlink's own message definitions (ids, CRC extras, wire
formats) from `common.xml`. Output is standard MAVLink 2 (payload zero-truncated;
signed with a `Framer` signer, else unsigned); input may be truncated or not; with a
signer only frames signed with its key and newer than their stream's last count,
without one signed frames are accepted without checking the signature; anything else
(bad CRC, unknown id, garbage) is counted and skipped. Tests check both directions
against pymavlink.

The radio's two state messages (the tandem dialect, `comms/dialect/tandem.xml`:
TANDEM_QUAD_STATE 61000 and TANDEM_UGV_STATE 61001, all state fields float64), and
the radio's lockstep slot marker TANDEM_RADIO_SLOT 61002, are framed here too, a batch
at a time: `pack_states` writes concatenated MAVLink 2 frames, `parse_states` reads them
back, counting (`StateStats`) and skipping
whatever is malformed. Their ids, CRC extras and wire layouts are written out
below rather than imported from the generated dialect module (1.8 MB, half a second
to import); tests check them against that module and the XML.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from operator import itemgetter

from pymavlink.dialects.v20 import common as mavlink

try:
    from fastcrc.crc16 import mcrf4xx as _crc
except ImportError:  # pragma: no cover - pymavlink's own fallback

    def _crc(data: bytes) -> int:
        return mavlink.x25crc(data).crc


__all__ = [
    "MESSAGES",
    "MSG_TANDEM_QUAD_STATE",
    "MSG_TANDEM_RADIO_SLOT",
    "MSG_TANDEM_UGV_STATE",
    "QUAD_STATE_FIELDS",
    "RADIO_SLOT_FIELDS",
    "STATE_MESSAGES",
    "UGV_STATE_FIELDS",
    "FrameStats",
    "Framer",
    "StateStats",
    "pack_states",
    "parse_states",
]

_STX = 0xFD
_SIGNED = 0x01

# id → (pymavlink class, struct, crc_extra, full payload length)
MESSAGES = {
    cls.id: (cls, cls.unpacker, cls.crc_extra, cls.unpacker.size)
    for cls in (
        mavlink.MAVLink_heartbeat_message,
        mavlink.MAVLink_attitude_message,
        mavlink.MAVLink_local_position_ned_message,
        mavlink.MAVLink_extended_sys_state_message,
        mavlink.MAVLink_hil_actuator_controls_message,
    )
}
MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


@dataclass
class FrameStats:
    """What the decoder saw."""

    frames: int = 0
    bad: int = 0  # bad CRC, truncated frame, garbage bytes
    unknown: int = 0  # valid framing, a message id this link does not use
    refused: int = 0  # with a signer: valid frames refused for their signature
    by_id: dict = field(default_factory=dict)


class Framer:
    """Encodes frames as one system/component; decodes frames from anyone.

    signer (`tandem.comms.signing.FrameSigner`, optional): every frame encoded is signed,
    and a frame decoded counts only if it is signed with the same key and newer than its
    stream's last (`FrameStats.refused`, the reasons in `signer.rejected`); without one,
    nothing is signed and signed frames are accepted unchecked.
    """

    def __init__(self, sysid: int, compid: int, signer=None) -> None:
        self.sysid, self.compid = sysid, compid
        self.seq = 0
        self.stats = FrameStats()
        self.signer = signer
        self._incompat = 0 if signer is None else _SIGNED

    def encode(self, msgid: int, *values) -> bytes:
        """One MAVLink 2 frame of message `msgid` with field values in wire order."""
        _, packer, crc_extra, _ = MESSAGES[msgid]
        payload = packer.pack(*values).rstrip(b"\0") or b"\0"
        head = bytes((len(payload), self._incompat, 0, self.seq, self.sysid, self.compid,
                      msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))  # fmt: skip
        self.seq = (self.seq + 1) & 0xFF
        crc = _crc(head + payload + bytes((crc_extra,)))
        frame = b"\xfd" + head + payload + crc.to_bytes(2, "little")
        return frame if self.signer is None else self.signer.sign(frame)

    def decode(self, data: bytes) -> list[tuple[int, int, int, tuple]]:
        """Every valid known message in a datagram: (msgid, sysid, compid, values)."""
        out = []
        i, n = 0, len(data)
        st = self.stats
        while i < n:
            if data[i] != _STX:
                j = data.find(b"\xfd", i + 1)
                st.bad += 1
                if j < 0:
                    break
                i = j
                continue
            if i + 12 > n:
                st.bad += 1
                break
            plen, incompat = data[i + 1], data[i + 2]
            end = i + 10 + plen + 2 + (13 if incompat & _SIGNED else 0)
            if end > n:  # truncated, or a stray 0xFD: resynchronize (a frame may follow)
                st.bad += 1
                i += 1
                continue
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            spec = MESSAGES.get(msgid)
            body_end = i + 10 + plen
            if spec is None:  # cannot check its CRC: step on and resynchronize
                st.unknown += 1
                i += 1
                continue
            _, unpacker, crc_extra, full = spec
            crc = _crc(data[i + 1 : body_end] + bytes((crc_extra,)))
            if crc != data[body_end] | (data[body_end + 1] << 8):
                st.bad += 1
                i += 1
                continue
            if self.signer is not None and not self.signer.check(
                data[i:end], data[i + 5], data[i + 6]
            ):
                st.refused += 1  # unsigned, wrongly signed or replayed: the reason counted
                i = end
                continue
            payload = data[i + 10 : body_end]
            if plen < full:
                payload = payload + b"\0" * (full - plen)
            elif plen > full:
                payload = payload[:full]
            st.frames += 1
            out.append((msgid, data[i + 5], data[i + 6], unpacker.unpack(payload)))
            i = end
        return out


# --- The tandem dialect's radio state messages, a batch at a time --------------------------

MSG_TANDEM_QUAD_STATE = 61000
MSG_TANDEM_UGV_STATE = 61001
MSG_TANDEM_RADIO_SLOT = 61002

# A sample is a tuple in the XML's declaration order (pymavlink's *_encode arguments);
# integers for time_usec, seq and landed, floats for the rest.
QUAD_STATE_FIELDS = (
    "time_usec", "seq", "x", "vx", "ax", "jx", "y", "vy", "ay", "jy", "z", "landed",
)  # fmt: skip
UGV_STATE_FIELDS = ("time_usec", "seq", "X", "Y", "heading", "vbar_x", "vbar_y")
RADIO_SLOT_FIELDS = ("time_usec", "seq", "status")


@dataclass(frozen=True)
class _StateSpec:
    """One state message: MAVLink 2 wire layout (fields sorted by size) and its CRC extra."""

    name: str
    fields: tuple[str, ...]
    crc_extra: int
    wire: struct.Struct  # the full payload, in wire order
    to_wire: itemgetter  # sample (declaration order) → wire order
    from_wire: itemgetter  # wire order → sample


# id → spec. The wire order puts the 8-byte fields first, then seq (4), then landed (1).
STATE_MESSAGES = {
    MSG_TANDEM_QUAD_STATE: _StateSpec(
        "TANDEM_QUAD_STATE", QUAD_STATE_FIELDS, 210, struct.Struct("<Q9dIB"),
        itemgetter(0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 1, 11),
        itemgetter(0, 10, 1, 2, 3, 4, 5, 6, 7, 8, 9, 11),
    ),
    MSG_TANDEM_UGV_STATE: _StateSpec(
        "TANDEM_UGV_STATE", UGV_STATE_FIELDS, 170, struct.Struct("<Q5dI"),
        itemgetter(0, 2, 3, 4, 5, 6, 1),
        itemgetter(0, 6, 1, 2, 3, 4, 5),
    ),
    MSG_TANDEM_RADIO_SLOT: _StateSpec(
        "TANDEM_RADIO_SLOT", RADIO_SLOT_FIELDS, 105, struct.Struct("<QIB"),
        itemgetter(0, 1, 2), itemgetter(0, 1, 2),
    ),
}  # fmt: skip

# len, incompat_flags, compat_flags, seq, sysid, compid, msgid (24 bits as 16 + 8), after STX
_HEAD9 = struct.Struct("<BBBBBBHB")
_HEAD10 = struct.Struct("<BBBBBBBHB")  # the same with STX
_KNOWN_INCOMPAT = _SIGNED  # flags this parser understands; any other bit: the frame is dropped
_SIGNATURE_LEN = 13
# (unpack_from, full payload length, CRC extra as one byte, wire → sample) by id
_STATE_DECODE = {
    i: (s.wire.unpack_from, s.wire.size, bytes((s.crc_extra,)), s.from_wire)
    for i, s in STATE_MESSAGES.items()
}
_ZEROS = tuple(bytes(k) for k in range(256))  # the zero fill of a truncated payload
# CRC extras of the common.xml messages, to step over a whole valid foreign frame
_COMMON_EXTRA = {i: bytes((c.crc_extra,)) for i, c in mavlink.mavlink_map.items()}


@dataclass
class StateStats:
    """What `parse_states` saw. Rejections count start markers (0xFD) tried, not frames:
    after a rejected marker the parser resynchronizes on the next 0xFD, which may lie
    inside the rejected bytes, so one damaged frame can count more than once."""

    frames: int = 0  # valid state frames decoded
    signed: int = 0  # of those, frames carrying a signature (stepped over, not verified)
    bad_crc: int = 0  # checksum mismatch
    bad_length: int = 0  # payload length 0 (MAVLink 2 sends at least one byte)
    bad_flags: int = 0  # an incompat flag this parser does not know (spec: drop the frame)
    unknown: int = 0  # a message id other than the dialect's three
    truncated: int = 0  # header or frame runs past the end of the data
    junk: int = 0  # bytes skipped while looking for a start marker


def pack_states(
    msgid: int, samples: Iterable[Sequence], sysid: int, compid: int, seq: int = 0
) -> bytes:
    """Concatenated MAVLink 2 frames of `msgid`, one per sample (declaration order).

    Standard frames as pymavlink writes them: unsigned (incompat_flags 0; signing would
    set bit 0 and append 13 bytes), payload zero-truncated, packet sequence numbers
    `seq`, `seq + 1`, … modulo 256 (the next batch starts at `(seq + len(samples)) % 256`).
    A value that does not fit its field raises `struct.error`.
    """
    spec = STATE_MESSAGES[msgid]
    pack, to_wire, head = spec.wire.pack, spec.to_wire, _HEAD9.pack
    extra = bytes((spec.crc_extra,))
    lo, hi = msgid & 0xFFFF, msgid >> 16
    out = []
    for s in samples:
        payload = pack(*to_wire(s)).rstrip(b"\0") or b"\0"
        body = head(len(payload), 0, 0, seq & 0xFF, sysid, compid, lo, hi) + payload
        out.append(b"\xfd" + body + _crc(body + extra).to_bytes(2, "little"))
        seq += 1
    return b"".join(out)


def parse_states(
    data: bytes | bytearray | memoryview, stats: StateStats | None = None
) -> list[tuple[int, int, int, tuple]]:
    """Every valid state frame in `data`, in order: (msgid, sysid, compid, sample).

    Never raises on content. Malformed candidates (bad CRC, zero length, unknown
    incompat flags, unknown id, truncated) are counted in `stats` and skipped, and the
    parser resynchronizes on the next 0xFD. A frame of a common.xml message whose CRC
    checks is stepped over whole. Longer payloads than ours are accepted and cut (the
    MAVLink 2 rule for extension fields); shorter ones are zero-filled. Signed frames
    are accepted without checking the signature (no signing yet).
    """
    st = StateStats() if stats is None else stats
    if not isinstance(data, bytes | bytearray):
        data = bytes(data)
    out = []
    append, find, head, decode = out.append, data.find, _HEAD10.unpack_from, _STATE_DECODE
    i, n = 0, len(data)
    while i < n:
        if data[i] != _STX:
            j = find(b"\xfd", i)
            if j < 0:
                st.junk += n - i
                break
            st.junk += j - i
            i = j
        if i + 10 > n:
            st.truncated += 1
            i += 1
            continue
        _, plen, incompat, _, _, sysid, compid, lo, hi = head(data, i)
        if incompat & ~_KNOWN_INCOMPAT:
            st.bad_flags += 1
            i += 1
            continue
        body_end = i + 10 + plen
        end = body_end + 2 + (_SIGNATURE_LEN if incompat else 0)
        if end > n:
            st.truncated += 1
            i += 1
            continue
        msgid = lo | (hi << 16)
        spec = decode.get(msgid)
        crc = data[body_end] | (data[body_end + 1] << 8)
        if spec is None:
            st.unknown += 1
            extra = _COMMON_EXTRA.get(msgid)
            ok = extra is not None and plen and _crc(data[i + 1 : body_end] + extra) == crc
            i = end if ok else i + 1
            continue
        if not plen:
            st.bad_length += 1
            i += 1
            continue
        unpack_from, full, extra, from_wire = spec
        if _crc(data[i + 1 : body_end] + extra) != crc:
            st.bad_crc += 1
            i += 1
            continue
        if plen >= full:
            values = unpack_from(data, i + 10)
        else:
            values = unpack_from(data[i + 10 : body_end] + _ZEROS[full - plen])
        append((msgid, sysid, compid, from_wire(values)))
        if incompat:
            st.signed += 1
        i = end
    st.frames += len(out)
    return out
