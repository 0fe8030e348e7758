"""The radio's MAVLink payload without transport: encode/decode, foreign and garbage frames."""

from __future__ import annotations

import math

from tandem.comms.mavframe import MSG_TANDEM_QUAD_STATE, MSG_TANDEM_UGV_STATE, pack_states
from tandem.sitl.procs import controller
from tandem.sitl.procs.radio import _Frames
from tandem.vehicles.controller_api import QuadSample, UgvSample

DT = 0.001


def _quad(j: int, landed: bool = False) -> QuadSample:
    return QuadSample(j, j * DT, 1.0 + j, 0.1, -0.2, 0.3, math.pi, 1e-300, -0.0, 5e300, 4.5,
                      landed)  # fmt: skip


def _ugv(j: int) -> UgvSample:
    return UgvSample(j, j * DT, 0.5, -1.5, 0.7853981633974483, 0.01, -0.02)


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, data: bytes) -> None:
        self.sent.append(data)

    def close(self) -> None:
        pass


def _radio_out(me: str, batch: int) -> controller.RadioOut:
    out = controller.RadioOut.__new__(controller.RadioOut)
    out.pub = _Pub()
    out.msgid, out.sysid = controller.RADIO_MSGID[me], controller.RADIO_SYSID[me]
    out.encode = controller._ENCODE[me]
    out.batch, out.mav_seq, out.sent_frames, out._rows = batch, 0, 0, []
    return out


def test_samples_cross_the_radio_bit_exactly_with_stamps_seq_times_dt():
    tx = _radio_out("quad", batch=4)
    sent = [_quad(j, landed=(j == 9)) for j in range(10)]
    for s in sent:
        tx.add(s)
    tx.flush()
    assert len(tx.pub.sent) == 3 and tx.sent_frames == 10 and tx.mav_seq == 10
    dec = controller.RadioDecoder("quad", controller._quad_sample, DT)
    got = [s for data in tx.pub.sent for s in dec(data)]
    assert got == sent  # every field, the stamp seq·Δt and the landed flag
    assert all(type(g.seq) is int and type(g.landed) is bool for g in got)
    ugv_tx = _radio_out("ugv", batch=100)
    ugv_tx.add(_ugv(7))
    ugv_tx.flush()
    assert controller.RadioDecoder("ugv", controller._ugv_sample, DT)(ugv_tx.pub.sent[0]) == [
        _ugv(7)
    ]


def test_the_packet_sequence_runs_on_across_messages():
    tx = _radio_out("ugv", batch=100)
    for j in range(300):
        tx.add(_ugv(j))
    tx.flush()
    seqs = [data[4] for data in tx.pub.sent]  # the first frame's packet seq of each message
    assert seqs == [0, 100, 200]


def test_the_receiver_drops_and_counts_foreign_and_malformed_frames():
    good = pack_states(MSG_TANDEM_UGV_STATE, [controller._ugv_fields(_ugv(1))], 2, 191)
    wrong_sys = pack_states(MSG_TANDEM_UGV_STATE, [controller._ugv_fields(_ugv(2))], 9, 191)
    wrong_id = pack_states(MSG_TANDEM_QUAD_STATE, [controller._quad_fields(_quad(3))], 2, 191)
    broken = bytearray(good)
    broken[20] ^= 0xFF
    dec = controller.RadioDecoder("ugv", controller._ugv_sample, DT)
    got = dec(b"junk" + wrong_sys + bytes(broken) + wrong_id + good)
    assert [s.seq for s in got] == [1]
    d = dec.as_dict()
    assert d["foreign"] == 2 and d["malformed"] >= 1 and d["junk_bytes"] >= 4
    assert dec(b"\xfd\x00garbage") is None  # nothing valid: the subscriber counts it bad


def test_the_radio_forwards_clean_messages_unchanged_and_repacks_the_rest():
    frames = _Frames(DT)
    tx = _radio_out("quad", batch=100)
    for j in range(5):
        tx.add(_quad(j))
    tx.flush()
    data = tx.pub.sent[0]
    items, clean = frames.parse("quad", data)
    assert clean and [it[0] for it in items] == [j * DT for j in range(5)]
    foreign = pack_states(MSG_TANDEM_QUAD_STATE, [controller._quad_fields(_quad(9))], 2, 191)
    items, clean = frames.parse("quad", data + foreign + b"\x00\x01")
    assert not clean and len(items) == 5
    again = frames.repack(0, items)
    dec = controller.RadioDecoder("quad", controller._quad_sample, DT)
    assert dec(again) == [_quad(j) for j in range(5)]
    assert frames.parse("quad", b"") == ([], False)
    assert frames.parse("ugv", b"\xfd" * 40) == ([], False)  # garbage: counted, no crash
    d = frames.as_dict()
    assert d["quad"]["foreign"] == 1 and d["quad"]["junk_bytes"] == 2
    assert d["ugv"]["malformed"] > 0 and d["empty_messages"] == 1
    assert d["repacked_messages"] == 1
