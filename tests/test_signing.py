"""MAVLink 2 signing on the ground-station endpoint, against pymavlink's own signing."""

from __future__ import annotations

import hashlib
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tandem.comms.errors import CommsError
from tandem.comms.gcs import GcsEndpoint
from tandem.comms.signing import (
    EPOCH_2015_S,
    Signing,
    key_from_passphrase,
    read_key_file,
    signing_from,
    wall_timestamp,
)

PASSPHRASE = "correct horse battery staple"
KEY = key_from_passphrase(PASSPHRASE)


def _ground_station(key: bytes | None, link_id: int = 7) -> mav.MAVLink:
    """pymavlink as a ground station signs (MAVProxy's `signing setup` does the same)."""
    c = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        c.signing.secret_key = key
        c.signing.link_id = link_id
        c.signing.sign_outgoing = True
        c.signing.timestamp = wall_timestamp()
    return c


@pytest.fixture
def link():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.3)
    ep = GcsEndpoint(1, "quadrotor", remote=sock.getsockname(), signing=Signing(KEY, 1))
    yield ep, sock
    ep.close()
    sock.close()


def _request_version(gs: mav.MAVLink) -> mav.MAVLink_message:
    version = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    return gs.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, version, 0, 0, 0, 0, 0, 0)


def _exchange(ep: GcsEndpoint, sock: socket.socket, datagram: bytes) -> list[bytes]:
    """Send one datagram to the endpoint, let it poll until it has read it, collect answers."""
    before = ep.counters["rx_datagrams"]
    sock.sendto(datagram, ep.local_address)
    deadline = time.monotonic() + 2.0
    while ep.counters["rx_datagrams"] == before and time.monotonic() < deadline:
        ep.poll()
        time.sleep(0.005)
    out = []
    while True:
        try:
            out.append(sock.recvfrom(4096)[0])
        except TimeoutError:
            return out


def _types(datagrams: list[bytes], key: bytes | None) -> list[str]:
    rx = _ground_station(key)
    rx.robust_parsing = True
    return [m.get_type() for d in datagrams for m in rx.parse_buffer(d) or []]


def test_the_key_is_the_sha256_of_the_stripped_passphrase_as_mavproxy_makes_it(tmp_path):
    assert hashlib.sha256(PASSPHRASE.encode()).digest() == KEY
    f = tmp_path / "key.txt"
    f.write_text(f"\n  {PASSPHRASE}  \n")
    assert read_key_file(f) == KEY
    assert signing_from(f, 3) == Signing(KEY, 3)
    f.write_text("   \n")
    with pytest.raises(CommsError, match="holds no passphrase"):
        read_key_file(f)
    with pytest.raises(CommsError, match="cannot read it"):
        read_key_file(tmp_path / "missing.txt")


def test_timestamps_are_the_wall_clock_in_10_microsecond_units_since_2015():
    assert wall_timestamp() == pytest.approx((time.time() - EPOCH_2015_S) * 1e5, abs=1e5)


def test_a_signed_request_is_answered_signed(link):
    ep, sock = link
    gs = _ground_station(KEY)
    got = _exchange(ep, sock, _request_version(gs).pack(gs))
    assert _types(got, KEY) == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    for d in got:  # signed: incompat flag bit 0 and a 13-byte signature block
        assert d[2] & 0x01 and len(d) == 12 + d[1] + 13
    assert _types(got, key_from_passphrase("another")) == ["BAD_DATA", "BAD_DATA"]
    assert ep.counters["rx_messages"] == 1


def test_unsigned_wrongly_signed_and_replayed_requests_are_ignored_and_counted(link):
    ep, sock = link
    gs = _ground_station(KEY)
    genuine = _request_version(gs).pack(gs)
    assert _types(_exchange(ep, sock, genuine), KEY) == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert _exchange(ep, sock, genuine) == []  # the same bytes again: a replay
    plain = _ground_station(None)
    assert _exchange(ep, sock, _request_version(plain).pack(plain)) == []
    wrong = _ground_station(key_from_passphrase("not the passphrase"))
    assert _exchange(ep, sock, _request_version(wrong).pack(wrong)) == []
    old = _ground_station(KEY, link_id=9)  # a new stream two minutes behind the clock
    old.signing.timestamp = wall_timestamp() - 120 * 100_000
    assert _exchange(ep, sock, _request_version(old).pack(old)) == []
    c = ep.counters
    assert (c["rx_unsigned"], c["rx_bad_signature"], c["rx_replayed"]) == (1, 1, 2)
    assert c["rx_bad"] == 0 and c["rx_messages"] == 1
    lc = ep.link_counters
    assert (lc.rx, lc.rx_bad, lc.rx_stale) == (1, 2, 2)
    # a later genuine request on the same stream still gets its answer
    assert _types(_exchange(ep, sock, _request_version(gs).pack(gs)), KEY)[0] == "COMMAND_ACK"


def test_a_forged_future_timestamp_does_not_lock_the_stream_out(link):
    """pymavlink moves the stream's timestamp before checking the signature; we do not."""
    ep, sock = link
    forger = _ground_station(key_from_passphrase("forger"), link_id=7)
    forger.signing.timestamp = wall_timestamp() + 10**9
    assert _exchange(ep, sock, _request_version(forger).pack(forger)) == []
    gs = _ground_station(KEY, link_id=7)
    assert _types(_exchange(ep, sock, _request_version(gs).pack(gs)), KEY)[0] == "COMMAND_ACK"


def test_without_a_key_nothing_is_signed_and_unsigned_requests_are_answered():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.3)
    with GcsEndpoint(1, "quadrotor", remote=sock.getsockname()) as ep:
        gs = _ground_station(None)
        got = _exchange(ep, sock, _request_version(gs).pack(gs))
        assert _types(got, None) == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
        assert not any(d[2] & 0x01 for d in got)
    sock.close()


# --- a signed vehicle in a lockstep run at full speed --------------------------------------


def test_a_signed_vehicle_in_a_lockstep_run_answers_only_signed_new_requests(tmp_path):
    """`tandem run --signing-key FILE`: the quadrotor's GCS port, heard by pymavlink signed
    with the same passphrase, answers a signed REQUEST_MESSAGE(AUTOPILOT_VERSION) with
    COMMAND_ACK and AUTOPILOT_VERSION and ignores it unsigned, wrongly signed and replayed;
    the rejections are in /mavlink and in the summary's port table."""
    import json
    import subprocess
    import sys

    from tandem.analysis.logformat.reader import read_log
    from tandem.analysis.logformat.schema import TOPICS

    key_file = tmp_path / "passphrase.txt"
    key_file.write_text(PASSPHRASE + "\n")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration", "60",
           "--out", str(out), "--quiet", "--gcs", f"127.0.0.1:{sock.getsockname()[1]}",
           "--signing-key", str(key_file)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rx = _ground_station(KEY)
    rx.robust_parsing = True
    gs = _ground_station(KEY)
    sent: dict[str, bytes] = {}
    answers: dict[str, list[str]] = {}
    phase, phase_t = None, 0.0
    plan = ["signed", "replayed", "unsigned", "wrong"]
    quad = None
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                data, addr = sock.recvfrom(4096)
            except TimeoutError:
                data, addr = b"", None
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    raise AssertionError(f"telemetry not signed with the key: {m}")
                if m.get_srcSystem() != 1:
                    continue
                quad = addr
                if phase and m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION"):
                    answers[phase].append(m.get_type())
            if quad is None:
                continue
            if phase is None or time.monotonic() - phase_t > 1.0:  # next request
                if not plan:
                    break
                phase, phase_t = plan.pop(0), time.monotonic()
                answers[phase] = []
                if phase == "signed":
                    sent["signed"] = _request_version(gs).pack(gs)
                    datagram = sent["signed"]
                elif phase == "replayed":
                    datagram = sent["signed"]
                elif phase == "unsigned":
                    plain = _ground_station(None)
                    datagram = _request_version(plain).pack(plain)
                else:
                    wrong = _ground_station(key_from_passphrase("not it"))
                    datagram = _request_version(wrong).pack(wrong)
                sock.sendto(datagram, quad)
        _, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    assert proc.returncode == 0, stderr[-2000:]
    assert answers == {"signed": ["COMMAND_ACK", "AUTOPILOT_VERSION"], "replayed": [],
                       "unsigned": [], "wrong": []}, answers  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    detail = summary["port_drops"]["quad-sim/gcs"]
    assert detail["source"] == "done", detail  # the sim's final counts, with the reasons
    assert (detail["rx_bad"], detail["rx_stale"]) == (2, 1)
    why = {**detail.get("detail", {}), **detail.get("reasons", {})}
    assert (why["rx_unsigned"], why["rx_bad_signature"], why["rx_replayed"]) == (1, 1, 1)
    rows = read_log(out / "run.mcap").rows["/mavlink"]
    cols = TOPICS["/mavlink"].columns
    gcs = rows[rows[:, cols.index("process")] == 5]  # quad-gcs
    assert gcs[-1, cols.index("rx_bad")] >= 2 and gcs[-1, cols.index("rx_stale")] == 1
