"""The ground-station parameter protocol, HOME_POSITION and the wall-clock heartbeat.

Layers: `GcsEndpoint` units against a raw UDP ground station; the parameter table
(`tandem.sitl.procs.vehicle_params`) against the scenario, the built-in controllers'
`retune` and the README; real `tandem run`s (lockstep and real time) driven over real
UDP by a raw pymavlink ground station. No mocks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import logging
import math
import os
import re
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.comms import keys
from tandem.comms.bus import BusConfig, open_session
from tandem.comms.errors import CommsError
from tandem.comms.frames import DEFAULT_HOME
from tandem.comms.gcs import GcsEndpoint, GcsParam, Telemetry
from tandem.comms.signing import Signing, wall_timestamp
from tandem.sitl.procs.controller import ParamsIn
from tandem.sitl.procs.vehicle_params import (
    LOCKSTEP_REFUSAL,
    PARAMS,
    UNSIGNED_REFUSAL,
    VEHICLE_CODE,
    gcs_params,
    param_by_name,
    param_range,
    readme_table,
)
from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.control_step import build_controllers
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.landing import DeckParams
from tests.conftest import free_tcp_port
from tests.gcs_helpers import RawGroundStation, TandemRun, mavlink2, reading_in_background
from tests.slow_controller import GATE_ENV

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
TEL = Telemetry(1.0, 2.0, -3.0, armed=True)
QUAD, UGV = 1, 2
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
# s: the real-time PARAM_SET run; its six sets take >= 3 s of wall time (each waits 0.5 s
# for a STATUSTEXT), after the processes start: room for a loaded machine
RT_DURATION_S = 10
SPECS = [
    GcsParam("RO_GAIN", 2.5, why_read_only="fixed for the run"),
    GcsParam("W_ERR_M", 0.15, writable=True, lo_value=0.001, hi_value=10.0),
    GcsParam("W_COUNT", 3.0, writable=True, lo_value=0.0, hi_value=100.0, integer=True),
]


def _is(name: str, sysid: int | None = None):
    return lambda m: m.get_type() == name and (sysid is None or m.get_srcSystem() == sysid)


@pytest.fixture
def gs():
    station = RawGroundStation()
    yield station
    station.close()


@pytest.fixture
def endpoint(gs):
    """A quadrotor endpoint on the wall clock (its own thread polls and heartbeats)."""
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), params=SPECS) as ep:
        ep.update(0.0, TEL)
        ep.start_wall_clock()
        gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
        yield ep


# --- GcsEndpoint units ---------------------------------------------------------------------


def test_wall_clock_heartbeats_without_any_sim_time(gs):
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port),
                     heartbeat_period_s=0.5) as ep:  # fmt: skip
        ep.start_wall_clock()  # no update() at all: a sim blocked before its first step
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.6:
            gs.read(0.05)
    beats = [t for t, m in gs.received if m.get_type() == "HEARTBEAT"]
    assert len(beats) >= 5  # t = 0, 0.5, ..., 2.5 s of wall time
    assert max(np.diff(beats)) < 1.0  # >= 1 Hz of wall time, with room for a loaded machine
    hb = next(m for _, m in gs.received if m.get_type() == "HEARTBEAT")
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY  # no telemetry yet: not armed
    kinds = {m.get_type() for _, m in gs.received}
    assert {"HOME_POSITION", "GPS_GLOBAL_ORIGIN"} <= kinds  # sent at start


def test_sim_time_update_sends_no_heartbeat_on_the_wall_clock(gs):
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port),
                     heartbeat_period_s=100.0) as ep:  # fmt: skip
        ep.start_wall_clock()
        for k in range(400):  # 40 s of sim time in a moment of wall time
            ep.update(k * 0.1, TEL)
        gs.wait_for(_is("HEARTBEAT", QUAD), 10.0)  # the thread's first (however late it runs)
        assert ep.counters["tx.HEARTBEAT"] == 1  # the wall clock's first, not 40 sim seconds'
        assert ep.counters["tx.ATTITUDE"] == 400


def test_list_and_read_answered_by_the_wall_clock_thread(gs, endpoint):
    got = gs.all_params(QUAD, 5.0)
    assert {k: m.param_value for k, m in got.items()} == pytest.approx(
        {s.name: s.value for s in SPECS}
    )
    assert [got[s.name].param_index for s in SPECS] == [0, 1, 2]
    assert {m.param_count for m in got.values()} == {3}
    assert {m.param_type for m in got.values()} == {mavlink2.MAV_PARAM_TYPE_REAL32}
    gs.send(QUAD, gs.mav.param_request_read_encode(QUAD, 1, b"", 2))
    m = gs.wait_for(_is("PARAM_VALUE", QUAD), 5.0)
    assert (m.param_id, m.param_index, m.param_value) == ("W_COUNT", 2, 3.0)


def test_accepted_set_answers_the_new_value_and_is_queued(gs, endpoint):
    answer, texts = gs.param_set(QUAD, "W_ERR_M", 0.3)
    assert answer.param_value == pytest.approx(0.3)
    assert texts == []
    changes = endpoint.take_param_changes()
    assert [(c.name, c.index, c.old) for c in changes] == [("W_ERR_M", 1, 0.15)]
    assert changes[0].new == 0.3  # the decimal the user typed, not 0.30000001192...
    assert endpoint.params["W_ERR_M"] == 0.3
    assert endpoint.take_param_changes() == []


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("RO_GAIN", 3.0, "RO_GAIN is read-only: fixed for the run"),
        ("W_ERR_M", 50.0, "W_ERR_M not set: 50 is outside [0.001, 10]"),
        ("W_ERR_M", float("nan"), "W_ERR_M not set: nan is not a finite number"),
        ("W_ERR_M", math.inf, "W_ERR_M not set: inf is not a finite number"),
        ("W_ERR_M", -math.inf, "W_ERR_M not set: -inf is not a finite number"),
        ("W_ERR_M", 10.5, "W_ERR_M not set: 10.5 is outside [0.001, 10]"),
        ("W_ERR_M", 0.0005, "W_ERR_M not set: 0.0005 is outside [0.001, 10]"),
        ("W_COUNT", 2.5, "W_COUNT not set: 2.5 is not an integer"),
        ("W_COUNT", 100.5, "W_COUNT not set: 100.5 is outside [0, 100]"),
    ],
)
def test_refused_set_answers_the_unchanged_value_and_the_reason(gs, endpoint, name, value,
                                                                 reason):  # fmt: skip
    before = endpoint.params[name]
    answer, texts = gs.param_set(QUAD, name, value)
    assert answer.param_value == pytest.approx(before)
    assert texts == [reason]
    assert endpoint.params[name] == before
    assert endpoint.take_param_changes() == []


def test_a_set_of_another_param_type_is_refused(gs, endpoint):
    """An INT32 3 sent bytewise (as MAVProxy and MAVSDK encode integers) is 4e-45 read as a
    REAL32: in W_ERR_M's range, so only the type tells it is not what the user meant."""
    bytewise_3 = struct.unpack("<f", struct.pack("<i", 3))[0]
    answer, texts = gs.param_set(QUAD, "W_ERR_M", bytewise_3,
                                 param_type=mavlink2.MAV_PARAM_TYPE_INT32)  # fmt: skip
    assert answer.param_value == pytest.approx(0.15)  # unchanged
    assert texts == ["W_ERR_M not set: param_type 6 is not REAL32 (9)"]
    assert endpoint.take_param_changes() == []
    assert endpoint.counters["param_set_rejected"] == 1


def test_a_set_of_an_unknown_name_gets_the_reason_only(gs, endpoint):
    start = len(gs.received)
    gs.send(QUAD, gs.mav.param_set_encode(QUAD, 1, b"NO_SUCH", 1.0, REAL32))
    texts = gs.statustexts_within(QUAD, start, 5.0)
    assert texts == ["NO_SUCH not set: no such parameter"]
    assert not any(m.get_type() == "PARAM_VALUE" for _, m in gs.received[start:])
    assert endpoint.counters["param_set_unknown"] == 1
    assert "NO_SUCH" not in endpoint.params


def test_sixteen_character_names_and_read_by_index_or_name(gs):
    """param_id is char[16]: a 16-character name has no NUL on the wire. PARAM_REQUEST_READ
    uses param_index when it is >= 0 (the name is ignored then), the name for -1."""
    name = "ABCDEFGHIJKLMNOP"
    specs = [*SPECS, GcsParam(name, 1.0, writable=True, lo_value=0.0, hi_value=10.0)]
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), params=specs) as ep:
        ep.start_wall_clock()
        gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
        answer, texts = gs.param_set(QUAD, name, 2.0)
        assert (answer.param_id, answer.param_index, answer.param_value, texts) == (
            name,
            3,
            2.0,
            [],
        )
        assert [c.name for c in ep.take_param_changes()] == [name]
        gs.send(QUAD, gs.mav.param_request_read_encode(QUAD, 1, name.encode(), -1))
        m = gs.wait_for(_is("PARAM_VALUE", QUAD), 5.0)
        assert (m.param_id, m.param_value) == (name, 2.0)
        gs.send(QUAD, gs.mav.param_request_read_encode(QUAD, 1, b"RO_GAIN", 1))
        m = gs.wait_for(_is("PARAM_VALUE", QUAD), 5.0)
        assert m.param_id == "W_ERR_M"  # the index wins
        for pid, index in ((b"NOPE", -1), (b"", 4), (b"", 2**15 - 1)):
            gs.send(QUAD, gs.mav.param_request_read_encode(QUAD, 1, pid, index))
        gs.send(QUAD, gs.mav.param_request_read_encode(QUAD, 1, b"RO_GAIN", -1))
        m = gs.wait_for(_is("PARAM_VALUE", QUAD), 5.0)
        assert m.param_id == "RO_GAIN"  # sent last: the three before it got no answer
        assert ep.counters["param_read_unknown"] == 3  # fmt: skip


def test_poll_is_refused_while_the_wall_clock_thread_polls(gs, endpoint):
    with pytest.raises(CommsError, match="the wall-clock thread polls"):
        endpoint.poll()


def test_both_threads_send_with_one_sequence_and_one_signing_clock(gs):
    """The sim thread bursts telemetry while the wall-clock thread answers a flood of
    PARAM_REQUEST_LISTs, both on one socket: every datagram's sequence number is the
    previous one + 1 and every signature's timestamp is newer (none lost: all counted)."""
    try:  # root may pass net.core.rmem_max: room for every datagram of the test
        gs.sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 64 << 20)
    except OSError:
        gs.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)
    many = [GcsParam(f"P{i:02d}", float(i)) for i in range(60)]
    raw: list[bytes] = []
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set() or select.select([gs.sock], [], [], 0.2)[0]:
            select.select([gs.sock], [], [], 0.05)
            with contextlib.suppress(BlockingIOError):
                while True:
                    raw.append(gs.sock.recvfrom(65535)[0])

    reader = threading.Thread(target=drain)
    reader.start()
    signing = Signing(bytes(range(32)), QUAD)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch between almost any two bytecodes
    try:
        with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), params=many,
                         signing=signing, heartbeat_period_s=0.05) as ep:  # fmt: skip
            ep.start_wall_clock()
            mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            mav.signing.secret_key, mav.signing.link_id = signing.key, 7
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = wall_timestamp()
            for k in range(1500):  # 150 s of sim time, 6 messages per 0.1 s
                ep.update(k * 0.1, TEL)
                if k % 100 == 0:  # from the socket that receives: one destination
                    gs.sock.sendto(mav.param_request_list_encode(QUAD, 1).pack(mav),
                                   ep.local_address)  # fmt: skip
                    mav.seq = (mav.seq + 1) % 256
            deadline = time.monotonic() + 20.0
            while ep.counters["tx.PARAM_VALUE"] < 15 * len(many):
                assert time.monotonic() < deadline, dict(ep.counters)
                time.sleep(0.05)
            time.sleep(0.3)
        counts = dict(ep.counters)
    finally:
        sys.setswitchinterval(interval)
        stop.set()
        reader.join(10)
    assert counts["rx.PARAM_REQUEST_LIST"] == 15 and counts["tx_errors"] == 0
    assert len(raw) == counts["tx_messages"]  # nothing lost on loopback: the order is sent
    seqs = [d[4] for d in raw]  # MAVLink 2 header: STX, len, incompat, compat, seq
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))
    assert all(d[2] & mavlink2.MAVLINK_IFLAG_SIGNED for d in raw)
    stamps = [int.from_bytes(d[-12:-6], "little") for d in raw]
    assert all(b > a for a, b in itertools.pairwise(stamps))


def test_close_stops_and_joins_the_thread(gs):
    ep = GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), heartbeat_period_s=0.05)
    ep.start_wall_clock()
    gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
    thread = ep._wall
    ep.close()
    assert thread is not None and not thread.is_alive()
    gs.read(0.2)
    n = len(gs.received)
    gs.read(0.3)
    assert len(gs.received) == n  # silent once closed
    ep.close()  # idempotent
    with pytest.raises(CommsError, match="closed"):
        ep.start_wall_clock()


def test_an_endpoint_never_closed_ends_its_thread_at_exit(gs):
    """A process that exits without closing its endpoint (a path the sims do not have
    since every exit closes it, but a user script may): the atexit hook stops the thread
    before the interpreter finalizes, so its logging cannot hit a torn-down stderr."""
    code = f"""
import atexit, logging, sys, threading, time
logging.basicConfig(level=logging.DEBUG, stream=sys.stderr)
from tandem.comms.gcs import GcsEndpoint
def check():  # registered first: runs after the endpoint's hook
    alive = [t.name for t in threading.enumerate() if t.name.startswith("gcs-")]
    print("ALIVE", alive, flush=True)
atexit.register(check)
ep = GcsEndpoint(1, "quadrotor", remote=("127.0.0.1", {gs.port}), heartbeat_period_s=0.01)
ep.start_wall_clock()
time.sleep(0.3)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ALIVE []" in proc.stdout, proc.stdout
    assert "Traceback" not in proc.stderr and "Fatal" not in proc.stderr, proc.stderr[-2000:]
    gs.read(0.2)
    assert any(m.get_type() == "HEARTBEAT" for _, m in gs.received)


def test_a_sim_that_cannot_reach_its_router_stops_its_gcs_thread_and_says_why(gs):
    """quad-sim's GCS thread is running (it heartbeats) when the Zenoh session fails to
    open: the sim closes it on the way out, one line, exit 2, no traceback."""
    env = dict(os.environ, TANDEM_ZENOH_CONNECT_TIMEOUT_S="2")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tandem.sitl.cli", "quad-sim", "seed-delay-1s", "--zenoh",
         f"tcp/127.0.0.1:{free_tcp_port()}", "--gcs", f"127.0.0.1:{gs.port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        gs.wait_for(_is("HEARTBEAT", QUAD), 30.0)  # the thread runs while the session waits
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the Zenoh router" in lines[0], err


def test_refuse_param_set_refuses_even_writable_ones_with_a_long_reason_in_chunks(gs):
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), params=SPECS,
                     refuse_param_set=LOCKSTEP_REFUSAL) as ep:  # fmt: skip
        ep.start_wall_clock()
        gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
        answer, texts = gs.param_set(QUAD, "W_ERR_M", 0.3)
        assert answer.param_value == pytest.approx(0.15)
        assert texts == [f"W_ERR_M not set: {LOCKSTEP_REFUSAL}"]
        assert len(texts[0]) > 50  # more than one STATUSTEXT chunk, joined by id
        assert ep.take_param_changes() == []


@pytest.mark.parametrize(
    ("command", "param1", "wanted"),
    [
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION"),
        (mavlink2.MAV_CMD_GET_HOME_POSITION, 0.0, "HOME_POSITION"),
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
         "GPS_GLOBAL_ORIGIN"),
    ],
)  # fmt: skip
def test_home_and_origin_on_request(gs, command, param1, wanted):
    # no wall clock here: the only HOME_POSITION / GPS_GLOBAL_ORIGIN is the answer
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port)) as ep:
        ep.update(0.0, TEL)
        gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
        gs.send(QUAD, gs.mav.command_long_encode(QUAD, 1, command, 0, param1, 0, 0, 0, 0, 0, 0))
        deadline = time.monotonic() + 5.0
        kinds: list[str] = []
        while "COMMAND_ACK" not in kinds or wanted not in kinds:
            assert time.monotonic() < deadline, f"got only {kinds}"
            ep.poll()
            kinds += [m.get_type() for m in gs.read(0.01)]
    msgs = [m for _, m in gs.received]
    ack = next(m for m in msgs if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result) == (command, mavlink2.MAV_RESULT_ACCEPTED)
    assert kinds.index("COMMAND_ACK") < kinds.index(wanted)
    m = next(m for m in msgs if m.get_type() == wanted)
    lat, lon, alt = DEFAULT_HOME
    assert (m.latitude, m.longitude, m.altitude) == (round(lat * 1e7), round(lon * 1e7),
                                                     round(alt * 1000))  # fmt: skip
    if wanted == "HOME_POSITION":
        assert (m.x, m.y, m.z) == (0.0, 0.0, 0.0)  # home is the NED origin


def test_telemetry_has_a_3d_gps_fix_and_a_healthy_gps(gs):
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port)) as ep:
        ep.update(0.0, TEL)
        gs.wait_for(_is("EXTENDED_SYS_STATE"), 5.0)  # the burst's last message
    msgs = {m.get_type(): m for _, m in gs.received}
    gps, status = msgs["GPS_RAW_INT"], msgs["SYS_STATUS"]
    assert gps.fix_type == mavlink2.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 8
    bit = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    assert status.onboard_control_sensors_present & status.onboard_control_sensors_health & bit


# --- the parameter table -------------------------------------------------------------------


@pytest.mark.parametrize("vehicle", ["quad", "ugv"])
def test_table_names_fit_mavlink_and_values_come_from_the_scenario(vehicle):
    names = [p.name for p in PARAMS[vehicle]]
    assert len(set(names)) == len(names)
    assert all(re.fullmatch(r"[A-Z0-9_]{1,16}", n) for n in names)
    sc = load_scenario("seed-delay-1s")
    specs = gcs_params(sc, vehicle, realtime=True, retunable=True)
    values = {s.name: s.value for s in specs}
    assert values["TND_DELAY_S"] == sc.delay_s
    assert values["TND_K21"] == sc.design.K[1][0]
    assert values["SNS_POS_SD"] == sc.noise.position_m
    assert values["FS_GRACE_S"] == sc.failsafe.grace_s
    for p, s in zip(PARAMS[vehicle], specs, strict=True):
        assert s.writable == (p.side != "fixed")
        assert not p.integer or float(s.value).is_integer()
        if s.writable:
            assert p.lo_value <= s.lo_value <= s.value <= s.hi_value <= p.hi_value, p.name
    for name in ("ideal-delay-1s", "ideal-delay-6.2s", "seed-delay-6.2s"):  # the built-ins
        other = load_scenario(name)
        for p in PARAMS[vehicle]:
            lo, hi = param_range(other, p)
            assert p.side == "fixed" or lo <= p.value(other) <= hi, (name, p.name)


def test_noise_off_or_a_controller_without_retune_makes_them_read_only():
    sc = load_scenario("ideal-delay-1s")  # noise off
    assert not sc.noise_on
    specs = {s.name: s for s in gcs_params(sc, "quad", realtime=True, retunable=False)}
    assert not specs["SNS_POS_SD"].writable
    assert specs["SNS_POS_SD"].why_read_only == "noise is off in this scenario"
    assert not specs["LND_DESC_ERR"].writable


def test_ranges_follow_the_scenario_and_the_endpoint_refuses_outside_them(gs):
    """A 2 m high, 0.6 x 0.4 m deck and 50 Hz control: the approach stays above the deck,
    the abort margin within half its smaller side, the press above the ground, the
    attitude filter's gain L·Δt at most 1; never wider than the table's range."""
    base = load_scenario("seed-delay-1s")
    sc = dataclasses.replace(
        base, deck=DeckParams(top_m=2.0, length_m=0.6, width_m=0.4), control_rate_hz=50,
        landing=dataclasses.replace(base.landing, approach_altitude_m=1.5),
    )  # fmt: skip
    ranges = {p.name: param_range(sc, p) for p in PARAMS["quad"]}
    assert ranges["LND_APPR_ALT"] == (2.0, 100.0)  # the deck top (the scenario's 1.5 m aside)
    assert ranges["LND_ABORT_MRG"] == (0.0, pytest.approx(0.2))
    assert ranges["LND_PRESS_M"] == (0.0, 1.0)  # the table's 1 m is below the 2 m deck top
    assert ranges["EST_ATT_L"] == (0.0, 50.0)
    assert ranges["LND_DESC_ERR"] == (0.001, 10.0)  # no scenario limit
    assert param_range(base, param_by_name("quad", "LND_PRESS_M")[1]) == (0.0, 1.0)
    specs = gcs_params(sc, "quad", realtime=True, retunable=True)
    with GcsEndpoint(QUAD, "quadrotor", remote=("127.0.0.1", gs.port), params=specs) as ep:
        ep.start_wall_clock()
        gs.wait_for(_is("HEARTBEAT", QUAD), 5.0)
        _, texts = gs.param_set(QUAD, "LND_ABORT_MRG", 0.3)
        assert texts == ["LND_ABORT_MRG not set: 0.3 is outside [0, 0.2]"]
        _, texts = gs.param_set(QUAD, "EST_ATT_L", 60.0)
        assert texts == ["EST_ATT_L not set: 60 is outside [0, 50]"]
        answer, texts = gs.param_set(QUAD, "EST_ATT_L", 50.0)
        assert (answer.param_value, texts) == (50.0, [])


def _retuned_value(ctrl, section: str, field: str) -> float:
    holder = {"landing": lambda: ctrl.supervisor.params, "failsafe": lambda: ctrl.failsafe.params,
              "estimator": lambda: ctrl.estimator}[section]()  # fmt: skip
    return getattr(holder, field)


@pytest.mark.parametrize("vehicle", ["quad", "ugv"])
def test_every_controller_side_parameter_is_retunable_by_the_builtin_controller(vehicle):
    sc = load_scenario("seed-delay-1s")
    quad, ugv = build_controllers(sc)
    ctrl = quad if vehicle == "quad" else ugv
    controller_side = [p for p in PARAMS[vehicle] if p.side == "controller"]
    assert controller_side
    for p in controller_side:
        new = min(p.hi_value, max(p.lo_value, p.value(sc) * 1.5 + 0.01))
        ctrl.retune(p.section, p.field, new)
        assert _retuned_value(ctrl, p.section, p.field) == new, p.name
    for p in PARAMS[vehicle]:
        if p.side == "fixed" and p.section is not None:
            with pytest.raises(ValueError, match="cannot be changed at run time"):
                ctrl.retune(p.section, p.field, p.value(sc))


def test_retune_changes_what_the_controller_computes():
    sc = load_scenario("seed-delay-1s")
    quad, _ = build_controllers(sc)
    quad.retune("failsafe", "grace_s", 2.0)
    assert quad.failsafe.after_s == pytest.approx(sc.delay_s + 2.0)
    quad.retune("failsafe", "hold_pole_radps", 1.0)
    assert quad.hold_gains == (1.0, 4.0, 6.0, 4.0)
    quad.retune("estimator", "attitude_crossover_radps", 2.0)
    assert quad.att_gain == pytest.approx(2.0 * sc.control_dt_s)
    with pytest.raises(ValueError):
        quad.retune("landing", "descend_error_m", -1.0)  # LandingParams refuses it
    assert quad.supervisor.params.descend_error_m == sc.landing.descend_error_m


def test_retune_refuses_values_that_are_not_finite():
    sc = load_scenario("seed-delay-1s")
    quad, ugv = build_controllers(sc)
    for section, field in (
        ("landing", "settle_s"),
        ("landing", "press_m"),
        ("estimator", "attitude_crossover_radps"),
        ("failsafe", "grace_s"),
    ):
        for bad in (math.nan, math.inf):
            with pytest.raises(ValueError, match="finite"):
                quad.retune(section, field, bad)
    with pytest.raises(ValueError, match="finite"):
        ugv.retune("failsafe", "blend_s", math.nan)
    assert quad.supervisor.params == sc.landing and quad.estimator == sc.estimator


class _Rows:
    """Where ParamsIn logs (a LogStreams' `add`): the rows, kept."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, tuple]] = []

    def add(self, topic: str, row: tuple) -> None:
        self.rows.append((topic, row))


def test_params_in_applies_a_forwarded_change_and_refuses_anything_else(caplog):
    """Over a real Zenoh session: a well-formed change is applied with retune and logged;
    what else anyone may put on the key is one warning each and changes nothing."""
    sc = load_scenario("seed-delay-1s")
    quad, _ = build_controllers(sc)
    rows = _Rows()
    session = open_session(BusConfig(endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", router=True))
    params_in = ParamsIn(session, "quad", quad, rows)
    try:
        index, _ = param_by_name("quad", "LND_DESC_ERR")
        good = {"name": "LND_DESC_ERR", "index": index, "old": 0.15, "new": 0.3}
        bad = [
            b"not json", b"[1, 2]", json.dumps({**good, "old": None}).encode(),
            json.dumps({"name": "LND_DESC_ERR", "new": 0.3}).encode(),  # no old value
            b'{"name": "LND_DESC_ERR", "old": 0.15, "new": NaN}',
            b'{"name": "LND_DESC_ERR", "old": 0.15, "new": 1e999}',
            json.dumps({**good, "new": 10**400}).encode(),
            json.dumps({**good, "new": 50.0}).encode(),  # outside [0.001, 10]
            json.dumps({**good, "name": "TND_DELAY_S"}).encode(),  # read-only
            json.dumps({**good, "name": "SNS_POS_SD"}).encode(),  # the sim's
            json.dumps({**good, "name": "NOPE"}).encode(),
        ]  # fmt: skip
        for payload in bad:
            session.put(keys.params("quad"), payload)
        session.put(keys.params("quad"), json.dumps(good))
        deadline = time.monotonic() + 10.0
        while len(params_in.pending) < len(bad) + 1:
            assert time.monotonic() < deadline, f"{len(params_in.pending)} arrived"
            time.sleep(0.01)
        with caplog.at_level(logging.WARNING):
            params_in.apply(2.0, 2000)
        assert quad.supervisor.params.descend_error_m == 0.3
        assert rows.rows == [("/params", (2.0, 2000, VEHICLE_CODE["quad"], index, 0.15, 0.3))]
        warnings = [r for r in caplog.records if "not applied" in r.getMessage()]
        assert len(warnings) == len(bad)
        for _ in range(ParamsIn.MAX_PENDING + 5):  # a flood between two steps is bounded
            session.put(keys.params("quad"), json.dumps(good))
        deadline = time.monotonic() + 10.0
        while len(params_in.pending) + params_in.dropped < ParamsIn.MAX_PENDING + 5:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert (len(params_in.pending), params_in.dropped) == (ParamsIn.MAX_PENDING, 5)
    finally:
        params_in.close()
        session.close()


@pytest.mark.parametrize("vehicle", ["quad", "ugv"])
def test_readme_lists_every_parameter_with_its_unit(vehicle):
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    # the README's table is the parameter table's own rendering, row for row (name, unit,
    # who sets it, range, meaning): regenerate it with readme_table(vehicle) when it changes
    rows = readme_table(vehicle).strip("\n").splitlines()
    missing = [r for r in rows if r not in readme.splitlines()]
    assert not missing, f"README.md lacks or differs in the {vehicle} parameter rows: {missing[:3]}"
    table = readme_table(vehicle).strip("\n")
    assert table in readme, f"the {vehicle} table's rows are out of order in README.md"


def test_params_topic_has_numeric_columns_in_the_schema():
    topic = TOPICS["/params"]
    assert topic.columns == ("t_s", "step", "vehicle", "param_index", "old_value", "new_value")


# --- real runs -----------------------------------------------------------------------------


def _wait_both(gs: RawGroundStation, timeout_s: float = 30.0) -> None:
    seen: set[int] = set()

    def both(m) -> bool:
        if m.get_type() == "HEARTBEAT":
            seen.add(m.get_srcSystem())
        return seen >= {QUAD, UGV}

    gs.wait_for(both, timeout_s)


def _rows(out: Path, topic: str) -> np.ndarray:
    return read_log(out / "run.mcap").rows.get(topic, np.zeros((0, len(TOPICS[topic].columns))))


def test_lockstep_run_lists_refuses_answers_home_and_stays_bit_identical(tmp_path):
    """A busy ground station on one lockstep run, nobody on a twin run: same states.

    Both runs' quadrotor controller is held at a slow pace until the test opens a gate
    file (tests/slow_controller.py): the busy run is still stepping, however loaded the
    machine, while the ground station talks to it, and finishes quickly once it is done."""
    sc = load_scenario("seed-delay-1s")
    gs, quiet_gs = RawGroundStation(), RawGroundStation()
    gate = tmp_path / "gate"
    args = ("--duration", "20", "--quad-controller", "tests/slow_controller.py:GatedQuadController")
    env = {GATE_ENV: str(gate)}
    with (
        TandemRun(tmp_path / "busy", "seed-delay-1s", *args, gcs_port=gs.port, cwd=ROOT,
                  env=env) as busy,
        TandemRun(tmp_path / "quiet", "seed-delay-1s", *args, gcs_port=quiet_gs.port, cwd=ROOT,
                  env=env) as quiet,
        contextlib.closing(quiet_gs),
        reading_in_background(quiet_gs, 0.1),  # the quiet run's ground station only listens
    ):  # fmt: skip
        try:
            _wait_both(gs)
            first = gs.wait_for(_is("GLOBAL_POSITION_INT", QUAD), 30.0).time_boot_ms
            for sysid, vehicle in ((QUAD, "quad"), (UGV, "ugv")):
                got = gs.all_params(sysid)
                table = PARAMS[vehicle]
                assert sorted(got) == sorted(p.name for p in table)
                for i, p in enumerate(table):
                    m = got[p.name]
                    assert (m.param_index, m.param_count) == (i, len(table))
                    assert m.param_value == pytest.approx(p.value(sc), rel=1e-6, abs=1e-9)
                answer, texts = gs.param_set(sysid, "FS_GRACE_S", 0.5)  # writable in real time
                assert answer.param_value == pytest.approx(sc.failsafe.grace_s)
                assert texts == [f"FS_GRACE_S not set: {LOCKSTEP_REFUSAL}"]
                answer, texts = gs.param_set(sysid, "TND_DELAY_S", 2.0)
                assert answer.param_value == pytest.approx(sc.delay_s)
                assert texts == ["TND_DELAY_S is read-only: fixed for the run"]
                ack = gs.command(sysid, mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                 mavlink2.MAVLINK_MSG_ID_HOME_POSITION)  # fmt: skip
                assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
                home = gs.wait_for(_is("HOME_POSITION", sysid))
                assert home.latitude == round(DEFAULT_HOME[0] * 1e7)
            last = gs.wait_for(_is("GLOBAL_POSITION_INT", QUAD)).time_boot_ms
            assert last > first, "the sim did not step while the ground station talked"
            assert busy.proc.poll() is None, "the run ended before the ground station was done"
            gate.touch()
            busy.finish()
            quiet.finish()
        finally:
            gate.touch()
            gs.close()
    assert _rows(tmp_path / "busy", "/params").shape[0] == 0
    for topic in ("/quad/state", "/ugv/state", "/quad/command"):
        a, b = _rows(tmp_path / "busy", topic), _rows(tmp_path / "quiet", topic)
        assert a.shape == b.shape and a.shape[0] > 0
        assert np.array_equal(a, b, equal_nan=True), topic


def test_realtime_set_is_applied_at_the_next_step_logged_and_used(tmp_path):
    sc = load_scenario("seed-delay-1s")
    gs = RawGroundStation()
    out = tmp_path / "rt"
    sets = {  # the safe trigger fires as soon as a UGV sample arrives; measurement noise up
        QUAD: [("LND_DESC_ERR", 10.0), ("LND_DESC_SPD", 10.0), ("LND_SETTLE_S", 0.0),
               ("SNS_POS_SD", 1.5)],
        UGV: [("FS_GRACE_S", 0.5)],
    }  # fmt: skip
    try:
        with TandemRun(out, "seed-delay-1s", "--realtime", "--duration", str(RT_DURATION_S),
                       "--gcs-control", gcs_port=gs.port) as run:  # fmt: skip
            _wait_both(gs)
            for sysid, items in sets.items():
                for name, value in items:
                    answer, texts = gs.param_set(sysid, name, value)
                    assert answer.param_value == pytest.approx(value) and texts == [], name
            answer, texts = gs.param_set(QUAD, "LND_DESC_ERR", 50.0)
            assert answer.param_value == pytest.approx(10.0)
            assert texts == ["LND_DESC_ERR not set: 50 is outside [0.001, 10]"]
            assert run.proc.poll() is None, "the run ended before the ground station was done"
            run.finish()
    finally:
        gs.close()
    rows = _rows(out, "/params")
    col = {c: i for i, c in enumerate(TOPICS["/params"].columns)}
    logged = {(int(r[col["vehicle"]]), int(r[col["param_index"]])): r for r in rows}
    assert len(rows) == 5
    for sysid, items in sets.items():
        vehicle = "quad" if sysid == QUAD else "ugv"
        for name, value in items:
            index, p = param_by_name(vehicle, name)
            r = logged[(VEHICLE_CODE[vehicle], index)]
            assert r[col["old_value"]] == pytest.approx(p.value(sc))
            assert r[col["new_value"]] == pytest.approx(value)
            assert r[col["step"]] == round(r[col["t_s"]] * sc.control_rate_hz)
    # used: the descent starts at the first control step with a UGV sample (t = τ), or at
    # the step the thresholds changed if that is later ...
    t_applied = max(logged[(VEHICLE_CODE["quad"], param_by_name("quad", n)[0])][0]
                    for n in ("LND_DESC_ERR", "LND_DESC_SPD", "LND_SETTLE_S"))  # fmt: skip
    landing = _rows(out, "/landing")
    descents = landing[landing[:, 1] == 1]
    assert descents.shape[0] >= 1
    assert descents[0, 0] == pytest.approx(max(sc.delay_s, t_applied), abs=0.05)
    # ... and the quadrotor's position noise is the new σ from its /params step on
    t_set = logged[(VEHICLE_CODE["quad"], param_by_name("quad", "SNS_POS_SD")[0])][0]
    state, meas = _rows(out, "/quad/state"), _rows(out, "/quad/measured")
    true_x = dict(zip(np.round(state[:, 0] * 1000).astype(int), state[:, 1], strict=True))
    after = meas[meas[:, 0] > t_set]
    err = after[:, 1] - np.array([true_x[k] for k in np.round(after[:, 0] * 1000).astype(int)])
    assert 1.3 < float(np.std(err)) < 1.7  # the scenario's σ is 0.1 m
    assert math.isclose(sc.noise.position_m, 0.1)


def test_without_the_changes_no_descent_starts_in_the_real_time_run():
    """The oracle of the test above: the same scenario, unchanged, in the engine."""
    sc = load_scenario("seed-delay-1s")
    rec = run_inprocess(dataclasses.replace(sc, duration_s=float(RT_DURATION_S)))
    landing = np.asarray(rec.rows["/landing"]).reshape(-1, len(TOPICS["/landing"].columns))
    assert not np.any(landing[:, 1] == 1)


def test_a_default_realtime_run_refuses_an_unsigned_ground_stations_sets(tmp_path):
    """No --gcs-control, no signing: another local user reaching the GCS port gets the
    telemetry and every parameter, but a PARAM_SET is answered with the unchanged value and
    the reason, and nothing is logged on /params."""
    gs = RawGroundStation()
    out = tmp_path / "rt"
    try:
        with TandemRun(out, "seed-delay-1s", "--realtime", "--duration", "8",
                       gcs_port=gs.port) as run:  # fmt: skip
            _wait_both(gs)
            for sysid, name, value in ((QUAD, "SNS_POS_SD", 10.0), (UGV, "FS_GRACE_S", 0.5)):
                answer, texts = gs.param_set(sysid, name, value)
                assert answer.param_value != pytest.approx(value), name
                assert texts == [f"{name} not set: {UNSIGNED_REFUSAL}"], texts
            run.finish()
    finally:
        gs.close()
    assert len(_rows(out, "/params")) == 0
