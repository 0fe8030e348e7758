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

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent / "fuzz"))
import run_fuzz
import targets

from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat import reader
from tandem.comms.mavframe import MSG_ATTITUDE, Framer

CI_INPUTS = 2000  # per target, seed CI_SEED: about 25 s for all 13 on a quiet 2-core machine
CI_SEED = 20250611


@pytest.fixture(scope="module", autouse=True)
def _close_targets():
    yield
    targets.close_all()


@pytest.mark.parametrize("name", list(targets.TARGETS))
def test_bounded_fuzz_run(name):
    """Seeds + mutants, CI_INPUTS in all: no exception, no hang, no failed property."""
    stats = run_fuzz.mutation_run(name, CI_INPUTS, seed=CI_SEED, limit_s=5.0)
    assert stats["inputs"] == CI_INPUTS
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
