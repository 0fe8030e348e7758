"""Integration: the SITL as real processes over loopback UDP and Zenoh, against the engine."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.sitl.scenario import load_scenario, with_overrides
from tandem.sitl.sim.engine import run_inprocess
from tests.conftest import free_tcp_port as _free_tcp_port
from tests.conftest import free_udp_ports as _free_udp_ports

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]


def _sitl(tmp_path, name: str, *extra: str, gcs_port: int | None = None) -> dict:
    """Run `tandem run NAME` (SITL) in its own process group; return its summary."""
    q, u = _free_udp_ports(2)
    gcs = gcs_port or _free_udp_ports(1)[0]
    cmd = [
        sys.executable, "-m", "tandem.sitl.cli", "run", name, "--out", str(tmp_path), "--quiet",
        "--json", "--zenoh", f"tcp/127.0.0.1:{_free_tcp_port()}", "--ports", f"{q},{u}",
        "--gcs", f"127.0.0.1:{gcs}", *extra,
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        out, err = proc.communicate(timeout=500)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out)


@pytest.fixture(scope="module")
def ideal_lockstep(tmp_path_factory):
    out = tmp_path_factory.mktemp("ideal")
    return out, _sitl(out, "ideal-delay-1s")


def test_lockstep_reproduces_the_inprocess_engine(ideal_lockstep):
    out, summary = ideal_lockstep
    assert summary["engine"] == "sitl-lockstep"
    log = read_log(out / "run.mcap")
    ref = run_inprocess(load_scenario("ideal-delay-1s"))
    a, b = log.rows["/relative"], ref.rows["/relative"]
    assert a.shape == b.shape  # every physics step logged
    np.testing.assert_allclose(a[:, 0], b[:, 0], atol=1e-9)
    assert np.max(np.abs(a[:, 1:3] - b[:, 1:3])) < 1e-4  # MAVLink fields are float32
    assert summary["landed"] == (ref.touchdown_time_s is not None)
    assert summary["touchdown_time_s"] == pytest.approx(ref.touchdown_time_s, abs=1e-9)
    # same keys as the in-process engine's summary
    for key in (
        "scenario",
        "engine",
        "delay_s",
        "dt_s",
        "duration_s",
        "wall_s",
        "final_xy_error_m",
        "max_xy_error_m",
        "landed",
        "touchdown_time_s",
        "log",
    ):
        assert key in summary  # fmt: skip
    # the radio delivered every sample at exactly its due step
    radio = log.rows["/radio"]
    assert len(radio) == 120_000 - 1000
    np.testing.assert_allclose(radio[:, [2, 4]], 1.0, atol=1e-9)


def test_two_seeded_lockstep_runs_are_identical_and_match_the_engine(tmp_path):
    a = _sitl(tmp_path / "a", "seed-delay-1s", "--duration", "30")
    b = _sitl(tmp_path / "b", "seed-delay-1s", "--duration", "30")
    ra = read_log(tmp_path / "a" / "run.mcap").rows
    rb = read_log(tmp_path / "b" / "run.mcap").rows
    for topic in ("/relative", "/quad/state", "/ugv/state", "/quad/command"):
        np.testing.assert_array_equal(ra[topic], rb[topic])
    ref = run_inprocess(with_overrides(load_scenario("seed-delay-1s"), duration_s=30.0))
    assert np.max(np.abs(ra["/relative"][:, 1:3] - ref.rows["/relative"][:, 1:3])) < 1e-3
    assert a["final_xy_error_m"] == b["final_xy_error_m"]


def test_a_ground_station_sees_both_vehicles(tmp_path):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    port = _free_udp_ports(1)[0]
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    seen: dict[int, set] = {}
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            msg = gcs.recv_match(blocking=True, timeout=0.5)
            if msg is not None and msg.get_type() != "BAD_DATA":
                seen.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        _sitl(tmp_path, "ideal-delay-1s", "--duration", "5", gcs_port=port)
        time.sleep(0.5)
    finally:
        stop.set()
        th.join(5)
        gcs.close()
    for sysid in (1, 2):
        assert {"HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"} <= seen.get(sysid, set())


def test_a_port_in_use_is_named(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    u = _free_udp_ports(1)[0]
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "tandem.sitl.cli", "run", "ideal-delay-1s", "--duration", "2",
             "--out", str(tmp_path), "--quiet", "--ports", f"{port},{u}",
             "--zenoh", f"tcp/127.0.0.1:{_free_tcp_port()}"],
            check=False, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        busy.close()
    assert proc.returncode == 2  # checked up front, before anything starts
    assert "quad-sim" in proc.stderr and str(port) in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "logs").exists()


@pytest.mark.timeout(300)
def test_real_time_holds_the_clock_and_the_delay(tmp_path):
    """60 s in real time: the sims' stepping within 1 % of real time (loop_real_time_factor;
    real_time_factor is over the whole run, start-up included), delay error p99 within 1 ms."""
    s = _sitl(tmp_path, "seed-delay-1s", "--realtime", "--duration", "60")
    assert s["engine"] == "sitl-realtime"
    assert abs(s["loop_real_time_factor"] - 1.0) < 0.01, s["loop_real_time_factor"]
    assert s["real_time_factor"] == s["end_time_s"] / s["wall_s"]
    radio = read_log(tmp_path / "run.mcap").rows["/radio"]
    assert len(radio) > 0.95 * (60_000 - 1000)
    err = np.abs(radio[:, [2, 4]] - s["delay_s"])
    assert np.percentile(err, 99) <= 1e-3 + 1e-9
    assert np.all(radio[:, [2, 4]] >= s["delay_s"] - 1e-9)  # never earlier


def test_garbage_on_the_vehicle_ports_is_counted_and_changes_nothing(tmp_path):
    """Random bytes, truncated frames and another system's frames at both sims' ports."""
    from tandem.comms.mavframe import MSG_HIL_ACTUATOR_CONTROLS, Framer

    q, u = _free_udp_ports(2)
    stop = threading.Event()
    foreign = Framer(77, 1)
    junk = [
        os.urandom(64),
        foreign.encode(MSG_HIL_ACTUATOR_CONTROLS, 0, 0, *([1.0] * 16), 0),
        foreign.encode(MSG_HIL_ACTUATOR_CONTROLS, 5, 0, *([1.0] * 16), 0)[:20],
    ]

    def blast() -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while not stop.is_set():
            for port in (q, u):
                for j in junk:
                    s.sendto(j, ("127.0.0.1", port))
            time.sleep(0.002)
        s.close()

    th = threading.Thread(target=blast, daemon=True)
    th.start()
    try:
        cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "ideal-delay-1s", "--duration", "5",
               "--out", str(tmp_path / "noisy"), "--quiet", "--json", "--ports", f"{q},{u}",
               "--zenoh", f"tcp/127.0.0.1:{_free_tcp_port()}"]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=200, check=False)
    finally:
        stop.set()
        th.join(5)
    assert proc.returncode == 0, proc.stderr[-2000:]
    log = read_log(tmp_path / "noisy" / "run.mcap")
    ref = run_inprocess(with_overrides(load_scenario("ideal-delay-1s"), duration_s=5.0))
    assert np.max(np.abs(log.rows["/relative"][:, 1:3] - ref.rows["/relative"][:, 1:3])) < 1e-4
    counters = log.rows["/mavlink"]
    assert counters[:, 4].max() > 0 or counters[:, 6].max() > 0  # rx_bad or rx_foreign


def test_a_killed_recorder_leaves_a_readable_log(tmp_path):
    q, u = _free_udp_ports(2)
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration", "60",
           "--out", str(tmp_path), "--quiet", "--ports", f"{q},{u}",
           "--zenoh", f"tcp/127.0.0.1:{_free_tcp_port()}"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        log_path = tmp_path / "run.mcap"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (
            not log_path.exists() or log_path.stat().st_size < 2_000_000
        ):
            time.sleep(0.2)
        pattern = f"tandem.sitl.cli recorder seed-delay-1s .*--quad-port {q}( |$)"
        found = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True,
                               check=False)  # fmt: skip
        out = found.stdout.split()
        assert out, "recorder process not found"
        os.kill(int(out[0]), 9)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    assert proc.returncode == 1
    assert "recorder" in err
    info = subprocess.run([sys.executable, "-m", "tandem.sitl.cli", "log", "info", str(log_path),
                           "--json"], capture_output=True, text=True, check=False)  # fmt: skip
    assert info.returncode == 0, info.stderr
    data = json.loads(info.stdout)
    assert data["truncated"] is True
    log = read_log(log_path)
    assert log.truncated and log.rows["/quad/state"][-1, 0] > 1.0
