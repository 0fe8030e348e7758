"""A lean MAVLink 2 framer for the lockstep link's few messages.

pymavlink's generic encode and parse cost ~7 µs and ~13 µs a message in Python;
the lockstep link moves four messages per control step each way, so that was a
third of a step. This module frames and checks the same bytes with one
`struct` call and one CRC (fastcrc's CRC-16/MCRF4XX, as pymavlink uses) per
message, reusing pymavlink's own message definitions (ids, CRC extras, wire
formats) from `common.xml`. Output is standard MAVLink 2 (unsigned, payload
zero-truncated); input may be truncated or not; signed frames are accepted
without checking the signature; anything else (bad CRC, unknown id, garbage) is
counted and skipped. Tests check both directions against pymavlink.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

try:
    from fastcrc.crc16 import mcrf4xx as _crc
except ImportError:  # pragma: no cover - pymavlink's own fallback

    def _crc(data: bytes) -> int:
        return mavlink.x25crc(data).crc


__all__ = ["MESSAGES", "FrameStats", "Framer"]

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
    by_id: dict = field(default_factory=dict)


class Framer:
    """Encodes frames as one system/component; decodes frames from anyone."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.sysid, self.compid = sysid, compid
        self.seq = 0
        self.stats = FrameStats()

    def encode(self, msgid: int, *values) -> bytes:
        """One MAVLink 2 frame of message `msgid` with field values in wire order."""
        _, packer, crc_extra, _ = MESSAGES[msgid]
        payload = packer.pack(*values).rstrip(b"\0") or b"\0"
        head = bytes((len(payload), 0, 0, self.seq, self.sysid, self.compid,
                      msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))  # fmt: skip
        self.seq = (self.seq + 1) & 0xFF
        crc = _crc(head + payload + bytes((crc_extra,)))
        return b"\xfd" + head + payload + crc.to_bytes(2, "little")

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
            if end > n:
                st.bad += 1
                break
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
            payload = data[i + 10 : body_end]
            if plen < full:
                payload = payload + b"\0" * (full - plen)
            elif plen > full:
                payload = payload[:full]
            st.frames += 1
            out.append((msgid, data[i + 5], data[i + 6], unpacker.unpack(payload)))
            i = end
        return out
