"""tandem.comms.gcs: a GcsEndpoint as a ground station sees it, over real UDP on 127.0.0.1.

No mocks: a pymavlink `udpin` client (what MAVProxy/QGroundControl do) or a raw
UDP socket with a MAVLink 2 parser on the other side. Every wait is a poll
with a deadline, never a fixed sleep.
"""

from __future__ import annotations

import math
import os
import random
import select
import socket
import time
from collections.abc import Callable, Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported (it would also auto-switch)

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from tandem.comms.gcs import CommsError, GcsEndpoint, Telemetry

pytestmark = pytest.mark.timeout(30)

WAIT_S = 5.0  # s of wall time before a wait gives up

TEL = Telemetry(
    north_m=12.5,
    east_m=-3.25,
    down_m=-5.0,
    vn_m_s=1.5,
    ve_m_s=-0.25,
    vd_m_s=0.5,
    roll_rad=0.1,
    pitch_rad=-0.2,
    yaw_rad=-1.0,
    rollspeed_rad_s=0.01,
    pitchspeed_rad_s=-0.02,
    yawspeed_rad_s=0.03,
    landed_state=mavlink2.MAV_LANDED_STATE_IN_AIR,
    armed=True,
    battery_remaining_pct=87,
)
PARAMS = {"TND_DELAY_S": 1.0, "TND_X0_M": 0.037, "TND_KPSI1": 24.0, "TND_KPSI2": 144.0}


class Sim:
    """Drives endpoints in sim time: each `step()` advances 0.05 s and polls them."""

    def __init__(self, *endpoints: GcsEndpoint, tel: Telemetry = TEL) -> None:
        self.endpoints = endpoints
        self.tel = tel
        self.t_s = 0.0

    def step(self) -> None:
        for ep in self.endpoints:
            ep.update(self.t_s, self.tel)
            ep.poll()
        self.t_s += 0.05


def pump_client(
    sim: Sim, client: mavutil.mavfile, done: Callable[[mavlink2.MAVLink_message], bool]
) -> mavlink2.MAVLink_message:
    """Step the sim and read the client until `done(msg)`; fail after WAIT_S."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        sim.step()
        select.select([client.port], [], [], 0.005)
        while (msg := client.recv_match(blocking=False)) is not None:
            if done(msg):
                return msg
    pytest.fail("timed out waiting for a message on the client")


class RawGcs:
    """A raw UDP socket with its own MAVLink 2 parser (sysid 255, compid 190)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True

    def frame(self, msg: mavlink2.MAVLink_message) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, data: bytes, to: tuple[str, int]) -> None:
        self.sock.sendto(data, to)

    def recv_all(self) -> list[mavlink2.MAVLink_message]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out.extend(self.mav.parse_buffer(data) or [])

    def pump(
        self, sim: Sim, done: Callable[[mavlink2.MAVLink_message], bool]
    ) -> mavlink2.MAVLink_message:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            sim.step()
            select.select([self.sock], [], [], 0.005)
            for msg in self.recv_all():
                if done(msg):
                    return msg
        pytest.fail("timed out waiting for a message on the raw socket")

    def close(self) -> None:
        self.sock.close()


def wait_counter(sim: Sim, ep: GcsEndpoint, key: str, at_least: int) -> None:
    deadline = time.monotonic() + WAIT_S
    while ep.counters[key] < at_least:
        if time.monotonic() > deadline:
            pytest.fail(f"counter {key} stayed at {ep.counters[key]} < {at_least}")
        sim.step()


def of_type(name: str, sysid: int | None = None) -> Callable[[mavlink2.MAVLink_message], bool]:
    return lambda m: m.get_type() == name and (sysid is None or m.get_srcSystem() == sysid)


@pytest.fixture
def client() -> Iterator[mavutil.mavfile]:
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    yield conn
    conn.close()


def client_port(conn: mavutil.mavfile) -> int:
    return conn.port.getsockname()[1]


@pytest.fixture
def quad(client) -> Iterator[GcsEndpoint]:
    with GcsEndpoint(
        1, "quadrotor", remote=("127.0.0.1", client_port(client)), params=PARAMS
    ) as ep:
        yield ep


@pytest.fixture
def raw() -> Iterator[RawGcs]:
    gcs = RawGcs()
    yield gcs
    gcs.close()


# --- what a ground station sees ------------------------------------------------


def test_heartbeat_type_and_sysid(client, quad):
    hb = pump_client(Sim(quad), client, of_type("HEARTBEAT"))
    assert hb.get_srcSystem() == 1
    assert hb.get_srcComponent() == mavlink2.MAV_COMP_ID_AUTOPILOT1
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE
    assert hb.get_header().incompat_flags == 0  # unsigned
    assert hb._msgbuf[0] == mavlink2.PROTOCOL_MARKER_V2


def test_disarmed_heartbeat_is_standby(client):
    port = client_port(client)
    with GcsEndpoint(3, "rover", remote=("127.0.0.1", port)) as ep:
        hb = pump_client(Sim(ep, tel=Telemetry(0.0, 0.0, 0.0)), client, of_type("HEARTBEAT"))
    assert hb.type == mavlink2.MAV_TYPE_GROUND_ROVER
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY


def test_local_position_ned_values(client, quad):
    m = pump_client(Sim(quad), client, of_type("LOCAL_POSITION_NED"))
    got = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
    want = (TEL.north_m, TEL.east_m, TEL.down_m, TEL.vn_m_s, TEL.ve_m_s, TEL.vd_m_s)
    assert got == pytest.approx(want, rel=1e-6)


def test_attitude_values_and_sim_time_stamp(client, quad):
    sim = Sim(quad)
    m = pump_client(sim, client, lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms > 0)
    assert m.time_boot_ms % 100 == 0  # stamped with sim ms on the 0.1 s grid
    assert m.time_boot_ms <= round(sim.t_s * 1000)
    got = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
    want = (
        TEL.roll_rad,
        TEL.pitch_rad,
        TEL.yaw_rad,
        TEL.rollspeed_rad_s,
        TEL.pitchspeed_rad_s,
        TEL.yawspeed_rad_s,
    )
    assert got == pytest.approx(want, rel=1e-6)


def test_global_position_int_values(client, quad):
    from tandem.comms.frames import ned_to_global

    m = pump_client(Sim(quad), client, of_type("GLOBAL_POSITION_INT"))
    lat, lon, _ = ned_to_global(TEL.north_m, TEL.east_m, TEL.down_m, *quad.home)
    assert m.lat == round(lat * 1e7)
    assert m.lon == round(lon * 1e7)
    assert m.alt == 335_000  # mm AMSL: home 330 m + 5 m up
    assert m.relative_alt == 5_000  # mm above home
    assert (m.vx, m.vy, m.vz) == (150, -25, 50)  # cm/s
    assert m.hdg == round((360.0 - 57.29577951308232) * 100)  # yaw −1 rad → 302.70°


def test_status_messages(client, quad):
    sim = Sim(quad)
    st_ = pump_client(sim, client, of_type("SYS_STATUS"))
    assert st_.battery_remaining == 87
    assert st_.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    assert st_.onboard_control_sensors_health == st_.onboard_control_sensors_present
    ext = pump_client(sim, client, of_type("EXTENDED_SYS_STATE"))
    assert ext.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    assert ext.vtol_state == mavlink2.MAV_VTOL_STATE_UNDEFINED


def test_two_vehicles_on_one_client_port(client):
    port = client_port(client)
    with (
        GcsEndpoint(1, "quadrotor", remote=("127.0.0.1", port)) as quad,
        GcsEndpoint(2, "rover", remote=("127.0.0.1", port)) as rover,
    ):
        sim = Sim(quad, rover)
        seen: dict[int, int] = {}

        def both(m):
            if m.get_type() == "HEARTBEAT":
                seen[m.get_srcSystem()] = m.type
            return len(seen) == 2

        pump_client(sim, client, both)
    assert seen == {1: mavlink2.MAV_TYPE_QUADROTOR, 2: mavlink2.MAV_TYPE_GROUND_ROVER}


# --- rates are in sim time -------------------------------------------------------


def test_rates_follow_sim_time_not_wall_time(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address) as ep:
        for k in range(10_001):  # 0 … 10 s at 1 kHz, as fast as the CPU goes
            ep.update(k * 0.001, TEL)
        assert ep.counters["tx.HEARTBEAT"] == 11  # t = 0, 1, …, 10 s
        for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYS_STATUS"):
            assert ep.counters["tx." + name] == 101  # t = 0, 0.1, …, 10 s
        ep.update(10.0005, TEL)  # nothing due
        assert ep.counters["tx.ATTITUDE"] == 101


def test_next_due_s_tells_when_to_build_telemetry(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address) as ep:
        assert ep.next_due_s == -math.inf
        ep.update(0.0, TEL)
        assert ep.next_due_s == pytest.approx(0.1)
        ep.update(0.1, TEL)
        assert ep.next_due_s == pytest.approx(0.2)


def test_time_jump_does_not_burst(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address) as ep:
        ep.update(0.0, TEL)
        ep.update(100.0, TEL)
        ep.update(100.05, TEL)
        assert ep.counters["tx.ATTITUDE"] == 2
        ep.update(100.1, TEL)
        assert ep.counters["tx.ATTITUDE"] == 3


# --- parameters and commands ----------------------------------------------------


def test_param_request_list_returns_all(client, quad):
    sim = Sim(quad)
    pump_client(sim, client, of_type("HEARTBEAT"))  # the client now knows where we are
    client.mav.param_request_list_send(1, 1)
    got: dict[str, mavlink2.MAVLink_message] = {}

    def all_params(m):
        if m.get_type() == "PARAM_VALUE":
            got[m.param_id] = m
        return len(got) == len(PARAMS)

    pump_client(sim, client, all_params)
    assert {k: m.param_value for k, m in got.items()} == pytest.approx(PARAMS)
    assert {m.param_count for m in got.values()} == {len(PARAMS)}
    assert sorted(m.param_index for m in got.values()) == list(range(len(PARAMS)))
    assert [got[k].param_index for k in PARAMS] == list(range(len(PARAMS)))
    assert {m.param_type for m in got.values()} == {mavlink2.MAV_PARAM_TYPE_REAL32}


def test_param_request_read_by_id_and_by_index(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address, params=PARAMS) as ep:
        sim = Sim(ep)
        raw.send(
            raw.frame(raw.mav.param_request_read_encode(1, 1, b"TND_X0_M", -1)), ep.local_address
        )
        m = raw.pump(sim, of_type("PARAM_VALUE"))
        assert (m.param_id, m.param_index) == ("TND_X0_M", 1)
        assert m.param_value == pytest.approx(0.037)
        raw.send(raw.frame(raw.mav.param_request_read_encode(1, 1, b"", 3)), ep.local_address)
        m = raw.pump(sim, of_type("PARAM_VALUE"))
        assert (m.param_id, m.param_value) == ("TND_KPSI2", 144.0)


def test_param_set_known_and_unknown(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address, params=PARAMS) as ep:
        sim = Sim(ep)
        real32 = mavlink2.MAV_PARAM_TYPE_REAL32
        raw.send(raw.frame(raw.mav.param_set_encode(1, 1, b"NOPE", 3.0, real32)), ep.local_address)
        raw.send(
            raw.frame(raw.mav.param_set_encode(1, 1, b"TND_DELAY_S", 2.5, real32)), ep.local_address
        )
        m = raw.pump(sim, of_type("PARAM_VALUE"))
        assert (m.param_id, m.param_value, m.param_index) == ("TND_DELAY_S", 2.5, 0)
        assert ep.params["TND_DELAY_S"] == 2.5
        assert ep.counters["param_set_unknown"] == 1
        assert "NOPE" not in ep.params


def test_unknown_command_long_is_unsupported(client, quad):
    sim = Sim(quad)
    pump_client(sim, client, of_type("HEARTBEAT"))
    client.mav.command_long_send(
        1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    )
    ack = pump_client(sim, client, of_type("COMMAND_ACK"))
    assert ack.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (255, 0)


def test_command_int_is_unsupported(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address) as ep:
        cmd = raw.mav.command_int_encode(
            1, 1, 0, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
        raw.send(raw.frame(cmd), ep.local_address)
        ack = raw.pump(Sim(ep), of_type("COMMAND_ACK"))
    assert (ack.command, ack.result) == (
        mavlink2.MAV_CMD_DO_REPOSITION,
        mavlink2.MAV_RESULT_UNSUPPORTED,
    )
    assert (ack.target_system, ack.target_component) == (255, 190)


@pytest.mark.parametrize(
    ("command", "param1"),
    [
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
        (mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1),
    ],
)
def test_request_autopilot_version(client, quad, command, param1):
    sim = Sim(quad)
    pump_client(sim, client, of_type("HEARTBEAT"))
    client.mav.command_long_send(1, 1, command, 0, param1, 0, 0, 0, 0, 0, 0)
    ack = pump_client(sim, client, of_type("COMMAND_ACK"))
    assert (ack.command, ack.result) == (command, mavlink2.MAV_RESULT_ACCEPTED)
    ver = pump_client(sim, client, of_type("AUTOPILOT_VERSION"))
    for cap in ("MAVLINK2", "PARAM_FLOAT", "COMMAND_INT"):
        assert ver.capabilities & getattr(mavlink2, "MAV_PROTOCOL_CAPABILITY_" + cap)
    assert ver.flight_sw_version >> 8 == 0x000100  # 0.1.0
    assert ver.uid == 1


def test_request_other_message_is_unsupported(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address) as ep:
        req = raw.mav.command_long_encode(
            1,
            1,
            mavlink2.MAV_CMD_REQUEST_MESSAGE,
            0,
            mavlink2.MAVLINK_MSG_ID_CAMERA_INFORMATION,
            0,
            0,
            0,
            0,
            0,
            0,
        )
        raw.send(raw.frame(req), ep.local_address)
        ack = raw.pump(Sim(ep), of_type("COMMAND_ACK"))
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED


# --- robustness -----------------------------------------------------------------


def test_garbage_is_counted_and_endpoint_still_answers(raw):
    with GcsEndpoint(1, "quadrotor", remote=raw.address, params=PARAMS) as ep:
        sim = Sim(ep)
        to = ep.local_address
        good = raw.frame(raw.mav.param_request_list_encode(1, 1))
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        rng = random.Random(1234)
        raw.send(bytes(rng.getrandbits(8) for _ in range(300)), to)  # random bytes
        raw.send(good[:-3], to)  # truncated frame
        raw.send(bytes(bad_crc), to)  # bad CRC
        raw.send(raw.frame(raw.mav.param_request_list_encode(99, 1)), to)  # another system
        raw.send(raw.frame(raw.mav.param_request_list_encode(1, 42)), to)  # another component
        wait_counter(sim, ep, "rx_datagrams", 5)
        assert ep.counters["rx_bad"] >= 3
        assert ep.counters["rx_ignored"] == 2
        assert ep.counters["rx_messages"] == 0
        assert "PARAM_VALUE" not in {m.get_type() for m in raw.recv_all()}
        # A truncated frame must not swallow the next datagram: the next request is answered.
        raw.send(good[:-3], to)
        raw.send(raw.frame(raw.mav.param_request_read_encode(1, 1, b"TND_KPSI1", -1)), to)
        m = raw.pump(sim, of_type("PARAM_VALUE"))
        assert (m.param_id, m.param_value) == ("TND_KPSI1", 24.0)
        assert ep.counters["rx_messages"] == 1


@pytest.fixture(scope="module")
def fuzz_pair() -> Iterator[tuple[GcsEndpoint, RawGcs]]:
    gcs = RawGcs()
    with GcsEndpoint(1, "quadrotor", remote=gcs.address, params=PARAMS) as ep:
        yield ep, gcs
    gcs.close()


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(min_size=1, max_size=600), prefix=st.sampled_from([b"", b"\xfd", b"\xfe"]))
def test_fuzzed_datagrams_never_raise(fuzz_pair, data, prefix):
    ep, gcs = fuzz_pair
    before = ep.counters["rx_datagrams"]
    gcs.send(prefix + data, ep.local_address)
    wait_counter(Sim(ep), ep, "rx_datagrams", before + 1)


def test_last_gcs_address_also_gets_telemetry(client, raw):
    with GcsEndpoint(1, "quadrotor", remote=("127.0.0.1", client_port(client))) as ep:
        sim = Sim(ep)
        raw.send(raw.frame(raw.mav.heartbeat_encode(6, 8, 0, 0, 4)), ep.local_address)  # a GCS
        raw.pump(sim, of_type("ATTITUDE"))
        assert ep.gcs_address == raw.address
        pump_client(sim, client, of_type("ATTITUDE"))  # and remote still gets it


# --- errors ---------------------------------------------------------------------


def test_port_in_use_raises_comms_error_naming_it():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    try:
        with pytest.raises(CommsError, match=rf"udp:127\.0\.0\.1:{port}\b"):
            GcsEndpoint(1, "quadrotor", bind=("127.0.0.1", port))
    finally:
        taken.close()


def test_comms_error_is_an_oserror():
    assert issubclass(CommsError, OSError)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"sysid": 0}, "sysid"),
        ({"kind": "plane"}, "kind"),
        ({"telemetry_period_s": 0.0}, "telemetry_period_s"),
        ({"params": {"A_NAME_LONGER_THAN_16": 1.0}}, "param id"),
        ({"params": {"X": float("nan")}}, "param X"),
    ],
)
def test_bad_arguments_are_named(kwargs, word):
    args = {"sysid": 1, "kind": "quadrotor"} | kwargs
    with pytest.raises(ValueError, match=word):
        GcsEndpoint(**args)


def test_closed_endpoint_refuses_to_send():
    ep = GcsEndpoint(1, "quadrotor", remote=("127.0.0.1", 9))
    ep.close()
    ep.close()  # idempotent
    with pytest.raises(CommsError, match="closed"):
        ep.update(0.0, TEL)
    with pytest.raises(CommsError, match="closed"):
        ep.poll()


def test_mission_request_list_answers_an_empty_mission(raw):
    """QGroundControl asks for the mission list on connect; we have none: count 0."""
    with GcsEndpoint(1, "quadrotor", remote=raw.address, params=PARAMS) as ep:
        sim = Sim(ep)
        raw.send(raw.frame(raw.mav.mission_request_list_encode(1, 1, 0)), ep.local_address)
        m = raw.pump(sim, of_type("MISSION_COUNT"))
        assert m.count == 0 and m.mission_type == 0
