"""The lean MAVLink 2 framer against pymavlink, both ways, and against garbage."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from tandem.comms.mavframe import (
    MSG_ATTITUDE,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_LOCAL_POSITION_NED,
    Framer,
)

f32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(t=st.integers(0, 2**32 - 1), v=st.lists(f32, min_size=6, max_size=6))
def test_our_attitude_frames_parse_in_pymavlink(t, v):
    frame = Framer(7, 1).encode(MSG_ATTITUDE, t, *v)
    msgs = mavlink.MAVLink(None).parse_buffer(frame)
    assert len(msgs) == 1 and msgs[0].get_type() == "ATTITUDE"
    m = msgs[0]
    assert m.get_srcSystem() == 7 and m.time_boot_ms == t
    assert [m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed] == v


@settings(max_examples=200, deadline=None)
@given(t=st.integers(0, 2**63), c=st.lists(f32, min_size=16, max_size=16))
def test_pymavlink_controls_decode_here(t, c):
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=191)
    frame = mav.hil_actuator_controls_encode(t, c, 0, 0).pack(mav)  # zero-truncated
    out = Framer(1, 1).decode(frame)
    assert len(out) == 1
    msgid, sysid, compid, values = out[0]
    assert (msgid, sysid, compid) == (MSG_HIL_ACTUATOR_CONTROLS, 3, 191)
    assert values[0] == t and list(values[2:18]) == c


def test_several_frames_in_one_datagram_and_garbage_between():
    f = Framer(1, 1)
    a = f.encode(MSG_ATTITUDE, 5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    b = f.encode(MSG_LOCAL_POSITION_NED, 5, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    rx = Framer(9, 9)
    out = rx.decode(b"\x00\x13garbage" + a + b"\xfd\x01" + b)
    assert [m[0] for m in out] == [MSG_ATTITUDE, MSG_LOCAL_POSITION_NED]
    assert rx.stats.bad >= 1


@pytest.mark.parametrize("cut", [1, 5, 11, 20])
def test_truncated_and_corrupted_frames_are_counted_not_raised(cut):
    f = Framer(1, 1)
    a = f.encode(MSG_ATTITUDE, 5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    rx = Framer(9, 9)
    assert rx.decode(a[:cut]) == []
    flipped = bytearray(a)
    flipped[12] ^= 0xFF
    assert rx.decode(bytes(flipped)) == []
    assert rx.stats.bad >= 2
    assert rx.decode(os.urandom(300)) is not None
