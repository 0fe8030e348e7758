"""The tandem MAVLink dialect: the XML, the generated pymavlink module, and the lean
batch framing of its two state messages in `tandem.comms.mavframe`, both ways against
pymavlink and against garbage."""

from __future__ import annotations

import importlib.util
import math
import re
import struct
import xml.etree.ElementTree as ET
from importlib.metadata import version

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.generator.mavcrc import x25crc

from tandem.comms.dialect import generate as gen
from tandem.comms.dialect import tandem_mavlink as tmav
from tandem.comms.mavframe import (
    MSG_TANDEM_QUAD_STATE,
    MSG_TANDEM_RADIO_SLOT,
    MSG_TANDEM_UGV_STATE,
    QUAD_STATE_FIELDS,
    STATE_MESSAGES,
    UGV_STATE_FIELDS,
    Framer,
    StateStats,
    pack_states,
    parse_states,
)

QUAD, UGV, SLOT = MSG_TANDEM_QUAD_STATE, MSG_TANDEM_UGV_STATE, MSG_TANDEM_RADIO_SLOT
CLASSES = {
    QUAD: tmav.MAVLink_tandem_quad_state_message,
    UGV: tmav.MAVLink_tandem_ugv_state_message,
    SLOT: tmav.MAVLink_tandem_radio_slot_message,
}
TYPE_SIZE = {"uint64_t": 8, "double": 8, "uint32_t": 4, "uint8_t": 1}


# --- the dialect and the generated module ------------------------------------------------


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    """mavgen run afresh on tandem.xml into a temporary folder."""
    return gen.generate(tmp_path_factory.mktemp("mavgen"))


def test_checked_in_module_is_what_mavgen_generates(regenerated):
    installed = version("pymavlink")
    if installed != gen.PYMAVLINK_VERSION:
        pytest.skip(
            f"pymavlink {installed} installed, module generated with {gen.PYMAVLINK_VERSION}: "
            "its common.xml and templates differ; regenerate with "
            "`python -m tandem.comms.dialect.generate` and update PYMAVLINK_VERSION"
        )
    assert regenerated.read_bytes() == gen.MODULE.read_bytes()


def test_regenerating_twice_gives_the_same_bytes(regenerated, tmp_path):
    assert gen.generate(tmp_path).read_bytes() == regenerated.read_bytes()


def test_state_messages_agree_with_a_fresh_generation_whatever_the_pymavlink(regenerated):
    spec = importlib.util.spec_from_file_location("tandem_mavlink_fresh", regenerated)
    fresh = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fresh)
    for msgid, cls in CLASSES.items():
        new = fresh.mavlink_map[msgid]
        for attr in ("msgname", "crc_extra", "fieldnames", "ordered_fieldnames", "fieldtypes"):
            assert getattr(new, attr) == getattr(cls, attr), (msgid, attr)
        assert new.unpacker.format == cls.unpacker.format


def expand(fmt: str) -> str:
    """A struct format with repeat counts written out: "<Q9dIB" -> "<QdddddddddIB"."""
    return re.sub(r"(\d+)(\D)", lambda m: m.group(2) * int(m.group(1)), fmt)


def _xml_messages():
    return {int(m.get("id")): m for m in ET.parse(gen.DIALECT_XML).getroot().iter("message")}


def test_xml_includes_common_and_every_field_has_a_description_and_units():
    root = ET.parse(gen.DIALECT_XML).getroot()
    assert [i.text for i in root.iterfind("include")] == ["common.xml"]
    for m in _xml_messages().values():
        assert m.findtext("description").strip()
        for f in m.iterfind("field"):
            assert (f.text or "").strip(), f.get("name")
            if f.get("type") == "double":
                assert f.get("units"), f.get("name")
                assert "inertial frame" in f.text, f.get("name")


def test_ids_are_mavlink2_only_16_bit_and_unused_by_every_dialect_pymavlink_ships():
    from pymavlink.dialects.v20 import all as every

    for msgid in (QUAD, UGV, SLOT):
        assert 255 < msgid < 65536
        assert msgid not in every.mavlink_map
        assert tmav.mavlink_map[msgid] is CLASSES[msgid]


def test_crc_extra_and_wire_order_follow_the_xml_by_the_serialization_rules():
    """Recomputed from tandem.xml (fields stably sorted by size; CRC over the name and
    each "type name "), independently of mavgen; and our framer's tables agree."""
    for msgid, m in _xml_messages().items():
        fields = [(f.get("type"), f.get("name")) for f in m.iterfind("field")]
        wire = sorted(fields, key=lambda f: -TYPE_SIZE[f[0]])
        crc = x25crc()
        crc.accumulate_str(m.get("name") + " ")
        for typ, name in wire:
            crc.accumulate_str(f"{typ} ")
            crc.accumulate_str(f"{name} ")
        extra = (crc.crc & 0xFF) ^ (crc.crc >> 8)
        ours, cls = STATE_MESSAGES[msgid], CLASSES[msgid]
        assert extra == ours.crc_extra == cls.crc_extra
        assert [n for _, n in fields] == list(ours.fields) == cls.fieldnames
        assert [n for _, n in wire] == cls.ordered_fieldnames
        assert expand(ours.wire.format) == expand(cls.unpacker.format)
        assert ours.wire.size == cls.unpacker.size == sum(TYPE_SIZE[t] for t, _ in fields)
        assert list(ours.to_wire(list(ours.fields))) == cls.ordered_fieldnames
        assert list(ours.from_wire(cls.ordered_fieldnames)) == list(ours.fields)
    assert tuple(CLASSES[QUAD].fieldnames) == QUAD_STATE_FIELDS
    assert tuple(CLASSES[UGV].fieldnames) == UGV_STATE_FIELDS


# --- round trips against the generated pymavlink module ---------------------------------

f64 = st.floats(allow_nan=True, allow_infinity=True, width=64)
quad_samples = st.tuples(
    st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1), *[f64] * 9, st.integers(0, 255)
)
ugv_samples = st.tuples(st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1), *[f64] * 5)
batches = st.one_of(
    st.tuples(st.just(QUAD), st.lists(quad_samples, min_size=1, max_size=30)),
    st.tuples(st.just(UGV), st.lists(ugv_samples, min_size=1, max_size=30)),
)


def bits(sample) -> tuple:
    """A sample as exact bit patterns (NaN payloads and signed zeros included)."""
    return tuple(struct.pack("<d", v) if isinstance(v, float) else v for v in sample)


def pymavlink_frames(msgid, samples, sysid, compid, seq=0, mav=None) -> bytes:
    """The same batch framed by the generated pymavlink module (pack() does not step seq)."""
    mav = mav or tmav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    out = []
    for k, s in enumerate(samples):
        mav.seq = (seq + k) % 256
        out.append(CLASSES[msgid](*s).pack(mav))
    return b"".join(out)


def pymavlink_sample(m) -> tuple:
    return tuple(getattr(m, name) for name in m.fieldnames)


@settings(max_examples=200, deadline=None)
@given(
    batch=batches, sysid=st.integers(1, 255), compid=st.integers(0, 255), seq=st.integers(0, 255)
)
def test_our_frames_are_pymavlinks_frames_byte_for_byte(batch, sysid, compid, seq):
    msgid, samples = batch
    data = pack_states(msgid, samples, sysid, compid, seq)
    assert data == pymavlink_frames(msgid, samples, sysid, compid, seq)
    msgs = tmav.MAVLink(None).parse_buffer(data)
    assert len(msgs) == len(samples)
    for k, (m, s) in enumerate(zip(msgs, samples, strict=True)):
        assert m.get_msgId() == msgid and m.get_srcSystem() == sysid
        assert m.get_srcComponent() == compid and m.get_seq() == (seq + k) % 256
        assert bits(pymavlink_sample(m)) == bits(s)


@settings(max_examples=200, deadline=None)
@given(batch=batches, sysid=st.integers(1, 255), compid=st.integers(0, 255))
def test_pymavlink_frames_parse_here_bit_identical(batch, sysid, compid):
    msgid, samples = batch
    data = pymavlink_frames(msgid, samples, sysid, compid)
    stats = StateStats()
    out = parse_states(data, stats)
    assert [(i, s, c) for i, s, c, _ in out] == [(msgid, sysid, compid)] * len(samples)
    assert [bits(v) for *_, v in out] == [bits(s) for s in samples]
    assert stats == StateStats(frames=len(samples))


def test_both_messages_and_bytearray_and_memoryview_input():
    q = [(1000, 1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 0)]
    u = [(2000, 2, 0.5, -1.5, math.pi, 1e-300, -0.0)]
    data = pack_states(QUAD, q, 2, 1, 7) + pack_states(UGV, u, 3, 1, 9)
    want = [(QUAD, 2, 1, q[0]), (UGV, 3, 1, u[0])]
    for form in (bytes, bytearray, memoryview):
        assert parse_states(form(data)) == want


def test_sequence_numbers_wrap_modulo_256():
    samples = [(j, j, *[0.0] * 5) for j in range(10)]
    msgs = tmav.MAVLink(None).parse_buffer(pack_states(UGV, samples, 1, 1, seq=250))
    assert [m.get_seq() for m in msgs] == [250, 251, 252, 253, 254, 255, 0, 1, 2, 3]


def test_payload_truncation_and_zero_fill():
    """MAVLink 2 drops trailing zero bytes: an all-zero sample is one payload byte."""
    zero = (0, 0, *[0.0] * 9, 0)
    frame = pack_states(QUAD, [zero], 1, 1)
    assert frame[1] == 1 and len(frame) == 10 + 1 + 2
    assert parse_states(frame) == [(QUAD, 1, 1, zero)]
    landed = (5, 6, *[0.0] * 9, 1)
    assert pack_states(QUAD, [landed], 1, 1)[1] == STATE_MESSAGES[QUAD].wire.size


def test_signed_frames_are_accepted_and_counted_signature_unchecked():
    mav = tmav.MAVLink(None, srcSystem=4, srcComponent=1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.link_id = 1
    mav.signing.timestamp = 1
    mav.signing.sign_outgoing = True
    s = (7, 8, 0.1, 0.2, 0.3, 0.4, 0.5)
    frame = CLASSES[UGV](*s).pack(mav)
    assert frame[2] & 0x01 and len(frame) == 10 + frame[1] + 2 + 13
    stats = StateStats()
    assert parse_states(frame + pack_states(UGV, [s], 4, 1), stats) == [(UGV, 4, 1, s)] * 2
    assert (stats.frames, stats.signed) == (2, 1)


def test_the_existing_framer_still_ignores_state_frames():
    rx = Framer(9, 9)
    assert rx.decode(pack_states(UGV, [(1, 1, *[1.0] * 5)], 1, 1)) == []
    assert rx.stats.unknown == 1


# --- malformed input --------------------------------------------------------------------

Q1 = (10_000, 10, 5.0, 0.1, -0.2, 0.3, 4.0, 0.0, 0.01, -0.02, 5.0, 0)
U1 = (10_000, 10, 0.0, 1.0, 0.7853981633974483, 0.25, -0.25)


def test_garbage_bad_crc_unknown_flags_zero_length_and_foreign_frames_are_counted_and_skipped():
    good_q = pack_states(QUAD, [Q1], 1, 1)
    good_u = pack_states(UGV, [U1], 2, 1)
    bad_crc = bytearray(good_q)
    bad_crc[20] ^= 0x40
    bad_flags = bytearray(good_u)
    bad_flags[2] = 0x02
    zero_len = b"\xfd\x00\x00\x00\x00\x01\x01\x48\xee\x00\x00\x00"
    common = tmav.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = common.heartbeat_encode(2, 3, 0, 0, 4).pack(common)  # valid, not ours
    garbage = b"\x00\x13garbage\xfd"
    data = garbage + good_q + bytes(bad_crc) + heartbeat + bytes(bad_flags) + zero_len + good_u
    stats = StateStats()
    assert parse_states(data, stats) == [(QUAD, 1, 1, Q1), (UGV, 2, 1, U1)]
    # the 0xFD ending the garbage reads as a header with incompat = good_q's length byte;
    # the heartbeat is stepped over whole; after each rejection the bytes up to the
    # next 0xFD are junk (these frames hold no other 0xFD)
    junk = len(garbage) - 1 + len(bad_crc) - 1 + len(bad_flags) - 1 + len(zero_len) - 1
    assert stats == StateStats(frames=2, bad_crc=1, bad_length=1, bad_flags=2, unknown=1, junk=junk)


def test_every_truncation_point_yields_the_complete_frames_only():
    frames = [pack_states(QUAD, [Q1], 1, 1, 0), pack_states(UGV, [U1], 1, 1, 1)]
    data = b"".join(frames)
    ends = [len(frames[0]), len(data)]
    for cut in range(len(data) + 1):
        stats = StateStats()
        out = parse_states(data[:cut], stats)
        assert len(out) == sum(cut >= e for e in ends), cut
        if cut not in (0, *ends):
            assert stats.truncated + stats.bad_crc >= 1, cut


def test_no_single_bit_flip_passes_as_a_sample():
    frame = pack_states(QUAD, [Q1], 1, 1)
    for k in range(len(frame) * 8):
        damaged = bytearray(frame)
        damaged[k // 8] ^= 1 << (k % 8)
        assert parse_states(bytes(damaged)) == [], k


def _counted(s: StateStats) -> int:
    return s.frames + s.bad_crc + s.bad_length + s.bad_flags + s.unknown + s.truncated + s.junk


# Byte strings rich in start markers and plausible headers, not only uniform noise.
chunks = st.one_of(
    st.binary(max_size=64),
    st.just(b"\xfd"),
    st.builds(lambda h: b"\xfd" + h, st.binary(min_size=1, max_size=12)),
    st.builds(
        lambda n, f, i: bytes((0xFD, n, f, 0, 0, 1, 1)) + i.to_bytes(3, "little"),
        st.integers(0, 255),
        st.integers(0, 255),
        st.sampled_from([QUAD, UGV, 0, 30, 0xFFFFFF]),
    ),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(parts=st.lists(chunks, max_size=20))
def test_random_bytes_never_raise_only_count(parts):
    data = b"".join(parts)
    stats = StateStats()
    out = parse_states(data, stats)
    assert stats.frames == len(out)
    assert (_counted(stats) > 0) == (len(data) > 0)
    for msgid, _, _, sample in out:  # whatever passed the CRC is a well-formed sample
        assert len(sample) == len(STATE_MESSAGES[msgid].fields)


@settings(max_examples=200, deadline=None)
@given(
    parts=st.lists(st.tuples(st.binary(max_size=64), st.one_of(quad_samples, ugv_samples))),
    tail=st.binary(max_size=64),
)
def test_valid_frames_between_random_bytes_are_all_recovered_in_order(parts, tail):
    """Noise around frames never hides one. (A false start in the noise would have to
    carry one of our two ids and pass the CRC to swallow a frame: about 2^-39 a try.)"""
    data, want = b"", []
    for junk, s in parts:
        msgid = QUAD if len(s) == len(QUAD_STATE_FIELDS) else UGV
        data += junk + pack_states(msgid, [s], 1, 1)
        want.append((msgid, bits(s)))
    assert [(m, bits(s)) for m, _, _, s in parse_states(data + tail)] == want
