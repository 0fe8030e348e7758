"""Hostile input, fuzzed (issue 11 item 3): the bounded CI run and the regression tests.

The targets (tests/fuzz/targets.py) are every decoder that takes bytes from outside; each
checks its own properties and raises on a violation. CI runs each target on its seed
corpus plus mutants of it: CI_INPUTS inputs per target, with a fixed seed, under the
per-input time limit (tests/fuzz/run_fuzz.py's mutation loop), and a few hypothesis
properties; `python tests/fuzz/run_fuzz.py` is the long, coverage-guided run (atheris,
10^5 inputs per target). Every input a fuzzer found that broke a target is a named test
below, with its exact bytes.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent / "fuzz"))
import run_fuzz
import targets

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat import reader
from tandem.comms.mavframe import MSG_ATTITUDE, Framer

CI_INPUTS = 2000  # per target (a slow one: its `ci_inputs`), seed CI_SEED: ~33 s for all 16
CI_SEED = 20250611


@pytest.fixture(scope="module", autouse=True)
def _close_targets():
    yield
    targets.close_all()


@pytest.mark.parametrize("name", list(targets.TARGETS))
def test_bounded_fuzz_run(name):
    """Seeds + mutants, CI_INPUTS in all: no exception, no hang, no failed property."""
    inputs = targets.TARGETS[name].ci_inputs or CI_INPUTS
    stats = run_fuzz.mutation_run(name, inputs, seed=CI_SEED, limit_s=5.0)
    assert stats["inputs"] == inputs
    assert stats["findings"] == {}, "\n".join(
        f"{k}: {v['count']}x, first input {v['input_hex']}\n{v['traceback']}"
        for k, v in stats["findings"].items()
    )
    assert any(stats["rejections"].values()), "no rejection counted: the run tested nothing"


# --- hypothesis: the same targets, driven by its generator -----------------------------

_FAST = ("mavframe_framer", "mavframe_states", "mavframe_pack", "radio_frames",
         "controller_radio", "bus_rows")  # fmt: skip


@st.composite
def _mutant(draw, name: str) -> bytes:
    """A seed of `name` with a few overwrites, inserts and cuts drawn by hypothesis."""
    t = targets.TARGETS[name]
    data = bytearray(draw(st.sampled_from(t.seeds())))
    for op, pos, chunk in draw(
        st.lists(
            st.tuples(st.integers(0, 2), st.integers(0, 4096), st.binary(max_size=9)), max_size=4
        )
    ):
        i = pos % (len(data) + 1)
        if op == 0:
            data[i : i + len(chunk)] = chunk
        elif op == 1:
            data[i:i] = chunk
        else:
            del data[i:]
    return bytes(data[: t.max_len])


@pytest.mark.parametrize("name", _FAST)
@settings(max_examples=300, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(data=st.data())
def test_hypothesis_targets(name, data):
    targets.TARGETS[name].fn(data.draw(st.one_of(st.binary(max_size=300), _mutant(name))))


@settings(max_examples=150, derandomize=True, deadline=None)
@given(st.binary(max_size=120))
def test_hypothesis_structured_scenario(data):
    targets.target_scenario_struct(data)


# --- regressions: inputs the fuzzers found -----------------------------------------------


def test_framer_resynchronizes_after_a_stray_start_marker():
    """Found by the mutation loop (input fd): a 0xFD whose length byte ran past the end of
    the datagram ended the decode, and the valid frame behind it was lost. Fixed in
    comms/mavframe.py (Framer.decode steps on one byte, as parse_states does)."""
    targets.target_mavframe_framer(bytes.fromhex("fd"))
    frame = Framer(7, 1).encode(MSG_ATTITUDE, 123, 0.5, -0.25, 1.0, 0.0, 0.125, -2.0)
    rx = Framer(1, 191)
    assert [m[0] for m in rx.decode(b"\xfd\xff" + frame)] == [MSG_ATTITUDE]
    assert rx.stats.bad == 2  # the stray marker, then the byte after it (junk)


def test_simlink_counts_an_empty_datagram():
    """Found by the mutation loop (input 00: an empty datagram from the controller's
    address): dropped without a count. Fixed in comms/simlink.py (rx_bad)."""
    targets.target_simlink_sim(bytes.fromhex("00"))
    targets.target_simlink_controller(bytes.fromhex("00"))


def _first_chunk(src: bytes) -> tuple[int, int]:
    pos = len(reader.MAGIC)
    while True:
        op = src[pos]
        (length,) = struct.unpack_from("<Q", src, pos + 1)
        if op == 0x06:  # CHUNK
            return pos, length
        pos += 9 + length


def _zstd_bomb(src: bytes, claim: int) -> bytes:
    """The log with its first chunk's zstd frame header (and the chunk header) claiming
    `claim` bytes: the frame's content-size field rewritten to 8 bytes."""
    pos, length = _first_chunk(src)
    body = pos + 9
    (clen,) = struct.unpack_from("<I", src, body + 28)
    roff = body + 32 + clen
    (rlen,) = struct.unpack_from("<Q", src, roff)
    z = src[roff + 8 : roff + 8 + rlen]
    assert z[4] == 0x60  # single segment, 2-byte content size
    nz = z[:4] + bytes([0xE0]) + struct.pack("<Q", claim) + z[7:]
    out = bytearray(src[:pos] + bytes([0x06]) + struct.pack("<Q", length + len(nz) - len(z))
                    + src[body:roff] + struct.pack("<Q", len(nz)) + nz
                    + src[roff + 8 + rlen :])  # fmt: skip
    struct.pack_into("<Q", out, body + 16, claim)
    return bytes(out)


@pytest.mark.parametrize("claim", [1 << 60, 1 << 34])
def test_logread_never_allocates_a_claimed_chunk_size(claim):
    """A zstd chunk whose headers claim 2^60 bytes: zstandard allocated the claim and
    raised MemoryError (2^34: 16 GiB of address space). Fixed in
    analysis/logformat/reader.py: a claim over MAX_CHUNK_BYTES is a skipped chunk."""
    src = (targets.CORPUS / "seed-delay-1s-0.01s.mcap").read_bytes()
    targets.target_logread(_zstd_bomb(src, claim))
    path = targets._LOG_DIR / "bomb.mcap"
    path.write_bytes(_zstd_bomb(src, claim))
    assert reader.read_log(path).skipped_chunks == 1


def _log_with(payloads: list[bytes], metadata_json: str | None = None) -> bytes:
    import io

    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    out = io.BytesIO()
    with open(targets.CORPUS / "seed-delay-1s-0.01s-uncompressed.mcap", "rb") as f:
        w = Writer(out, compression=CompressionType.NONE)
        w.start()
        for m in make_reader(f).iter_metadata():
            meta = (
                m.metadata
                if metadata_json is None or m.name != "engine"
                else {"json": metadata_json}
            )
            w.add_metadata(m.name, meta)
        cid = w.register_channel("/quad/state", "json", 0)
        for i, p in enumerate(payloads):
            w.add_message(cid, i, p, i)
        w.finish()
    return out.getvalue()


def test_logread_json_nesting_and_huge_integers():
    """A message nested 10^5 deep raised RecursionError; an integer of 400 digits
    OverflowError (float()). Fixed in reader._json_row: not a row (NaN), and ±inf."""
    data = _log_with([b"[" * 100_000, b'{"t_s": 1' + b"0" * 400 + b', "x_m": -1' + b"0" * 400
                      + b"}"])  # fmt: skip
    targets.target_logread(data)
    path = targets._LOG_DIR / "json.mcap"
    path.write_bytes(data)
    rows = reader.read_log(path, topics=["/quad/state"]).column("/quad/state", "x_m")
    assert rows[-1] == float("-inf")


def test_logread_deep_metadata_is_the_documented_error():
    """A metadata record nested 10^5 deep raised RecursionError; now AnalysisError."""
    path = targets._LOG_DIR / "meta.mcap"
    path.write_bytes(_log_with([], metadata_json="[" * 100_000))
    with pytest.raises(AnalysisError, match="holds no JSON"):
        reader.read_log(path)


# --- found in sitl/scenario.py and comms/gcs.py -------------------------------------------


def test_scenario_huge_delay_is_a_scenario_error():
    """validate(): delay_s * control_rate_hz overflowed to inf for delay_s = 1e306 and
    round(inf) raised OverflowError; now delay_s is at most a day (ScenarioError)."""
    targets.target_scenario_toml(b"[run]\ndelay_s = 1e306\n")


def test_scenario_structured_input_found_by_atheris():
    """The same overflow, as atheris found it (scenario_struct): [failsafe], [ugv] x0_m =
    4.6e-214, [run] delay_s = 1.7e308."""
    targets.target_scenario_struct(
        bytes.fromhex("8087ff6d9c8e95ffffffffffffffa3132e1a21322f353d444b52c7cec2c9d5d0")
    )


def test_scenario_target_leaves_imports_and_logging_alone():
    """The targets' guards (no controller imports, reader warnings counted) hold only
    during a call: tests sharing the process import controllers and capture logs."""
    targets.target_scenario_toml(b'[controller]\nquad = "no_such_mod:X"\n')
    targets.target_logread(b"junk")
    assert targets._GUARD not in sys.meta_path
    assert reader.log.propagate and targets._HANDLER not in reader.log.handlers


def test_gcs_counters_stay_bounded_under_unknown_ids():
    """_parse_datagram counted counters['rx.' + name] for UNKNOWN_<msgid>: one Counter key
    per distinct unknown message id (2^24 possible), a stranger grew the endpoint's memory
    with one 12-byte datagram per key; now one rx.UNKNOWN key."""
    for msgid in range(100_000, 100_000 + targets._GCS_KEYS_MAX + 1):
        head = bytes((1, 0, 0, 0, 255, 190, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
        targets.target_gcs_datagram(b"\xfd" + head + b"\x00\x00\x00")


# --- found in analysis/logformat/foxglove.py and sitl/procs/recorder.py --------------------


@pytest.mark.parametrize("hex_input", [
    # ValueError (int(NaN)) at the rx_bad/rx_foreign counts: a /mavlink row with a NaN
    "0b030b12192027060d141b2201080f161d24030a11181f26050c131a2100070e151c23020910171e2504"
    "0b12192027060d141b2201080f161d24030a11181f26050c",
    # OverflowError (int(inf)) there
    "0b01000102030405060708090a0b0c0d0e0f1011121314",
    # ValueError, OverflowError at the process code
    "0b030b12192027060da5dd141b2201080f161d24030a11181f26050c131a2300070e151c2302091017"
    "1e25040b12192027060d142201080f16b4a51d24030a11181f26050c",
    "0b030b060d141b2201080f161d24030a11181f26050c131a2100070e151c23020910171e25040b1219"
    "2027060d141b2201080f161d24030a11181f26050c",
])  # fmt: skip
def test_foxglove_a_mavlink_row_with_a_nan_or_infinite_count_makes_no_event(hex_input):
    """Found by the mutation loop (foxglove_rows): `FoxgloveDeriver._mavlink` took int()
    of the row's counts and code, and a NaN or infinite one raised (the SITL recorder
    died on one such row from the bus). Fixed in analysis/logformat/foxglove.py: a row
    whose code or counts are not finite makes no event; the next good row still does."""
    from tandem.analysis.logformat.foxglove import FoxgloveDeriver

    targets.target_foxglove_rows(bytes.fromhex(hex_input))
    d = FoxgloveDeriver()
    nan_row = np.array([[1.0, 1.0, 5.0, 4.0, np.nan, 0.0, 0.0]])
    assert d.add("/mavlink", nan_row) == []
    (msg,) = d.add("/mavlink", np.array([[2.0, 1.0, 6.0, 5.0, 3.0, 0.0, 0.0]]))
    assert b"3 datagrams dropped" in msg.payload


@pytest.mark.parametrize("hex_input", [
    # a log time past int64 (t_s = 1e15 s: 1e24 ns) on a flat topic's messages
    "040123020910171e25040b12192027060d",
    # OverflowError (round(inf)) and ValueError (round(NaN)) in flat_messages
    "000300070e151c23020910171e25040b12192027060d141b2201080f161d24030a11181f26050c131a21"
    "00070e151c23020910171e25040b12192027060d141b2201",
    "0703070e151c23020910171e25040b12192027060d141b2201080f161d24030a11181f26050c131a2100"
    "070e151c23020910171e25040b12192027060d141b220108",
    # OverflowError and ValueError in event(): a /failsafe, a /landing row at t_s inf, NaN
    "0c030c131a2100070e151c23020910171e25040b12192027060d141b2201080f161d24030a11181f2605"
    "0c131a2100070e151c23020910171e25040b12192027060d",
    "fd0302091017fe25040b12192027060d141b2201080f161d24030a11181f26050c131a2100070e151c23"
    "020910171e25040b12192027060d141b2201080f161d2403",
])  # fmt: skip
def test_foxglove_a_row_whose_time_is_no_log_time_makes_no_message(hex_input):
    """Found by the mutation loop (foxglove_rows): a row's t_s of NaN or ±inf raised in
    round(t_s · 1e9), and t_s ≥ 9.3e9 s made a log time past int64. Fixed in
    analysis/logformat/foxglove.py: such rows make no message (`add`, `flat_messages`),
    and `event` clamps its time to [0, MAX_TIME_S]."""
    targets.target_foxglove_rows(bytes.fromhex(hex_input))
    from tandem.analysis.logformat.foxglove import (
        MAX_TIME_S,
        FoxgloveDeriver,
        flat_messages,
    )

    rows = np.zeros((4, 4))
    rows[:, 0] = (np.nan, np.inf, 1e15, 2.0)
    (msg,) = flat_messages("/ugv/state", rows)
    assert msg.log_time_ns == 2_000_000_000
    d = FoxgloveDeriver()
    assert d.event(np.inf, 2, "x", "y").log_time_ns == round(MAX_TIME_S * 1e9)
    assert d.event(np.nan, 2, "x", "y").log_time_ns == 0
    landing = np.array([[np.inf, 1.0, 0.5, 0.0], [np.nan, 3.0, 0.5, 0.0]])
    assert d.add("/landing", landing) == []


@pytest.mark.parametrize("hex_input", [
    # ValueError, OverflowError: a /landing event code NaN, inf
    "0d010003052027060d141b2201080f161d24030a11181f26050c131a2100070e151c23020910171e2504"
    "0b12192027060d141b2201080f161d24030a",
    "0d030d141b2201080f161d24030a11181f26050c131a2100070e151c23020910171e25040b1219202706"
    "0d141b2201080f161d24030a11181f26050c131a2100070e",
    # a /contact event code NaN, inf
    "0f030f161d24030a11181f26050c131a2100070e151c23020910171e25040b12192027060d141b220108"
    "0f161d24030a11181f26050c131a2100070e151c23020910",
    "0f030f3008161d24030a11181f26050c131a2100070e151c23020910171e25040b12192027060d141b22"
    "01141b2201",
    # a /failsafe vehicle code NaN, inf
    "0c0100010203044ec4d10a1651251e72422b33852977489c2d3ed82cd704c4895e96047d47dc350506"
    "0708090a0b08090a0b",
    "0c131a2100070e151c23020910171e25040b12192027060d",
])  # fmt: skip
def test_foxglove_an_event_code_that_is_not_finite_makes_no_event(hex_input):
    """Found by the mutation loop (foxglove_rows): /landing, /contact and /failsafe
    rows with a NaN or infinite code raised in int(). Fixed: no event for them."""
    from tandem.analysis.logformat.foxglove import FoxgloveDeriver

    targets.target_foxglove_rows(bytes.fromhex(hex_input))
    d = FoxgloveDeriver()
    assert d.add("/contact", np.array([[1.0, np.nan, 0.1, 0.2, 0.3]])) == []
    assert d.add("/failsafe", np.array([[1.0, 1.0, np.inf, 0.5]])) == []
    (touch,) = d.add("/contact", np.array([[2.0, 3.0, 0.1, 0.2, 0.3]]))
    assert b"touchdown on the deck" in touch.payload


def test_foxglove_frames_of_infinite_angles_and_huge_positions_are_drawn():
    """Found in review beside the fuzz findings (the mutation loop needs a quadrotor and a
    UGV row of the same frame to reach `_frame`): an infinite Euler angle or heading
    raised in math.sin/cos (ValueError: math domain error), and positions of ±1e308
    raised OverflowError in math.fsum (the finiteness check). Fixed: such a frame is
    drawn with 0 for what is not a number, as NaN already was."""
    import json

    from tandem.analysis.logformat.foxglove import FoxgloveDeriver

    d = FoxgloveDeriver()
    q = np.zeros((2, 14))
    q[:, 0] = (0.0, 1.0)
    q[0, 7], q[1, 1], q[1, 3] = np.inf, 1e308, -1e308  # phi; x, y
    u = np.zeros((2, 4))
    u[:, 0] = (0.0, 1.0)
    u[0, 3] = -np.inf  # heading
    assert d.add("/quad/state", q) == []
    msgs = d.add("/ugv/state", u)
    assert len(msgs) == 8  # two frames, four messages each
    for m in msgs:
        json.loads(m.payload)  # strict JSON: no NaN, no Infinity


def test_recorder_done_ended_by_of_another_type_is_a_bad_done():
    """Found by the mutation loop (recorder_done) in the recorder's first done-message
    check: an `ended_by` that is a JSON object raised TypeError (unhashable) where it was
    looked up among the known endings. Fixed in sitl/procs/recorder.py (_done_info: a
    string, then a known ending)."""
    from tandem.sitl.procs.recorder import _done_info

    data = bytes.fromhex(
        "027b22656e6465645f6279223a207b2274616e64656d2f6c6f672f726164696f2f6c696e6b223a"
        "20323030307d7d"
    )
    targets.target_recorder_done(data)
    assert _done_info(data[1:], 100) is None
    assert _done_info(b'{"ended_by": "peer_silent:ugv-sim", "rows": {}}', 100) is not None
