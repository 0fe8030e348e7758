"""A UGV controller written from docs/wire-protocol.md alone takes ugv-ctrl's place.

The client (`run_client`, top half of this file) imports nothing from tandem: only
zenoh, numpy, the standard library and the pymavlink module mavgen generated from
comms/dialect/tandem.xml (loaded by path). It runs as its own process
(`python tests/test_protocol_client.py ...`), which checks at its end that no tandem
module was loaded. The test (bottom half) starts the run's other processes from the
process table, runs the client in ugv-ctrl's place, and compares the log with a
`tandem run` of the same scenario (bit-identical: the client applies the paper's UGV
law with the same operations) and with the in-process engine (float32 rounding).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import queue
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]
DIALECT_PATH = ROOT / "comms" / "dialect" / "tandem_mavlink.py"

# --- the client: only the wire protocol -----------------------------------------------------

UGV_SYSID, QUAD_SYSID, COMPID = 2, 1, 191
MSG_QUAD_STATE = 61000


def _dialect():
    spec = importlib.util.spec_from_file_location("_tandem_xml_dialect", DIALECT_PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _ask_yes(session, key: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    pause = 0.002
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None and reply.ok.payload.to_string() == "yes":
                return
        time.sleep(pause)
        pause = min(2 * pause, 0.05)
    raise OSError(f"no 'yes' on {key} in {timeout_s} s")


def _wrap_pi(a: float) -> float:
    r = math.remainder(a, math.tau)
    return r + math.tau if r <= -math.pi else r


class _Rows:
    """float64 rows on one key, `batch` rows per message."""

    def __init__(self, session, key: str, batch: int) -> None:
        self.key, self.batch, self.sent, self._rows = key, batch, 0, []
        self.pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

    def add(self, row) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.batch:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self.pub.put(np.asarray(self._rows, dtype=np.float64).tobytes())
            self.sent += len(self._rows)
            self._rows = []


def run_client(endpoint: str, sim: tuple[str, int], duration_s: float, rate_hz: int,
               delay_s: float, k: list[float], x0: float) -> dict:  # fmt: skip
    """ugv-ctrl by docs/wire-protocol.md; returns what it counted."""
    mav = _dialect()
    dtc = 1.0 / rate_hz
    N = round(delay_s * rate_hz)
    steps = round(duration_s * rate_hz)
    batch = max(1, min(100, N // 4))
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    deadline = time.monotonic() + 30.0
    while True:  # the router (the radio) may not listen yet
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    rx_q: queue.SimpleQueue = queue.SimpleQueue()
    rx = session.declare_subscriber("tandem/radio/rx/ugv", lambda s: rx_q.put(s.payload.to_bytes()))
    tx = session.declare_publisher("tandem/radio/tx/ugv",
                                   congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
    measured = _Rows(session, "tandem/log/ugv/measured", batch)
    command = _Rows(session, "tandem/log/ugv/command", batch)
    used = _Rows(session, "tandem/log_internal/radio_used/ugv", batch)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    out_mav = mav.MAVLink(None, srcSystem=UGV_SYSID, srcComponent=COMPID)  # UDP to the sim
    radio_mav = mav.MAVLink(None, srcSystem=UGV_SYSID, srcComponent=COMPID)  # radio frames
    udp_in = mav.MAVLink(None)
    radio_in = mav.MAVLink(None)
    counts = {"foreign": 0, "bad": 0, "frames_in": 0, "repeats": 0}

    def frame(m, msg) -> bytes:
        b = msg.pack(m)
        m.seq = (m.seq + 1) % 256
        return b

    def parse(m, data: bytes) -> list:
        try:
            return m.parse_buffer(data) or []
        except Exception:  # a bad frame: counted, the rest of the message is lost
            counts["bad"] += 1
            return []

    try:
        _ask_yes(session, "tandem/ctl/recorder_ready", 30.0)
        _ask_yes(session, "tandem/ctl/radio_ready/ugv", 30.0)
        hello = frame(out_mav, out_mav.heartbeat_encode(18, 8, 0, 0, 4, 3))
        quad: dict[int, object] = {}  # the quadrotor's samples by seq
        own: dict[int, tuple[float, float]] = {}
        latest = None
        stopped = False
        tx_frames: list[bytes] = []
        last_answer = b""
        k1, k2, k3, k4 = k
        for j in range(steps):
            t = j * dtc
            # 1. the sim's state of step j (hello every 50 ms until the first arrives)
            att = pos = None
            while att is None or pos is None or att.time_boot_ms != pos.time_boot_ms:
                if j == 0:
                    sock.sendto(hello, sim)
                sock.settimeout(0.05 if j == 0 else 20.0)
                try:
                    data, _ = sock.recvfrom(2048)
                except TimeoutError:
                    if j == 0:
                        continue
                    raise
                att = pos = None
                for msg in parse(udp_in, data):
                    if msg.get_srcSystem() != UGV_SYSID:
                        counts["foreign"] += 1
                    elif msg.get_type() == "ATTITUDE":
                        att = msg
                    elif msg.get_type() == "LOCAL_POSITION_NED":
                        pos = msg
                if att is not None and pos is not None and att.time_boot_ms < round(t * 1000):
                    sock.sendto(last_answer, sim)  # a repeat of the state already answered
                    counts["repeats"] += 1
                    att = pos = None
            assert att.time_boot_ms == round(t * 1000), (att.time_boot_ms, j)
            X, Y, th = pos.x, -pos.y, _wrap_pi(-att.yaw)
            own[j] = (X, Y)
            own.pop(j - 2 * N - 1, None)
            # 2. the quadrotor's sample of step j − N (none before j = N)
            if j >= N:
                while j - N not in quad:
                    data = rx_q.get(timeout=20.0)
                    for msg in parse(radio_in, data):
                        if msg.get_msgId() == MSG_QUAD_STATE and msg.get_srcSystem() == QUAD_SYSID:
                            quad[msg.seq] = msg
                            counts["frames_in"] += 1
                        else:
                            counts["foreign"] += 1
                latest = quad.pop(j - N)
                for old in [s for s in quad if s < j - N]:
                    del quad[old]
                if latest.landed:
                    stopped = True
            # 3. the paper's UGV law, then the answer to the sim
            if stopped or latest is None:
                vbx = vby = 0.0
            else:
                Xd, Yd = own[latest.seq]
                vbx = -(k1 * (latest.x - Xd) + k2 * latest.vx + k3 * latest.ax + k4 * latest.jx)
                vby = -(k1 * (latest.y - Yd) + k2 * latest.vy + k3 * latest.ay + k4 * latest.jy)
            s, c = math.sin(th), math.cos(th)
            v, w = c * vbx + s * vby, (s * vbx - c * vby) / x0
            controls = [v, w] + [0.0] * 14
            last_answer = frame(out_mav, out_mav.hil_actuator_controls_encode(
                round(t * 1e6), controls, 0, 0))  # fmt: skip
            sock.sendto(last_answer, sim)
            # 4. the own sample of step j over the radio; the log rows
            tx_frames.append(frame(radio_mav, radio_mav.tandem_ugv_state_encode(
                round(t * 1e6), j, X, Y, th, vbx, vby)))  # fmt: skip
            if len(tx_frames) >= batch:
                tx.put(b"".join(tx_frames))
                tx_frames = []
            measured.add((t, X, Y, th))
            command.add((t, v, w, vbx, vby))
            if latest is not None:
                stamp = latest.seq * dtc
                used.add((t, stamp, t - stamp))
        if tx_frames:
            tx.put(b"".join(tx_frames))
        rows = {}
        for r in (measured, command, used):
            r.flush()
            rows[r.key] = r.sent
        session.put("tandem/ctl/done/ugv-ctrl", json.dumps({"rows": rows, "client": counts}),
                    congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        _ask_yes(session, "tandem/ctl/recorder_complete", 10.0)
        return {"rows": rows, **counts}
    finally:
        rx.undeclare()
        for p in (tx, measured.pub, command.pub, used.pub):
            p.undeclare()
        session.close()
        sock.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--zenoh", required=True)
    ap.add_argument("--sim", required=True, help="HOST:PORT of the ugv-sim")
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--rate", type=int, required=True)
    ap.add_argument("--delay", type=float, required=True)
    ap.add_argument("--k", required=True, help="K[0] as JSON")
    ap.add_argument("--x0", type=float, required=True)
    a = ap.parse_args()
    host, port = a.sim.rsplit(":", 1)
    out = run_client(a.zenoh, (host, int(port)), a.duration, a.rate, a.delay, json.loads(a.k),
                     a.x0)  # fmt: skip
    loaded = sorted(m for m in sys.modules if m == "tandem" or m.startswith("tandem."))
    out["tandem_modules"] = loaded
    print(json.dumps(out), flush=True)
    return 1 if loaded else 0


# --- the test: the run's other processes, from the process table ---------------------------

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]
DURATION_S = 10.0
SCENARIO = "seed-delay-1s"  # τ = 1 s, noise, wind, drag


def _free_ports() -> tuple[int, int, int, int]:
    udp = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    for s in udp:
        s.bind(("127.0.0.1", 0))
    with socket.socket() as t:
        t.bind(("127.0.0.1", 0))
        tcp = t.getsockname()[1]
    ports = [s.getsockname()[1] for s in udp]
    for s in udp:
        s.close()
    return (tcp, *ports)


def _tandem_run(out: Path, inprocess: bool = False) -> dict:
    from tests.conftest import reap  # (the client half of this file imports nothing of ours)

    tcp, q, u, g = _free_ports()
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", SCENARIO, "--duration",
           str(DURATION_S), "--out", str(out), "--quiet", "--json", "--force"]  # fmt: skip
    if inprocess:
        cmd.append("--inprocess")
    else:
        cmd += ["--zenoh", f"tcp/127.0.0.1:{tcp}", "--ports", f"{q},{u}", "--gcs",
                f"127.0.0.1:{g}"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        reap({"run": proc})
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout)


def test_a_client_from_the_protocol_document_takes_ugv_ctrl_s_place(tmp_path):
    from tests.conftest import popen_group, reap

    pytest.importorskip("pymavlink")
    from tandem.analysis.logformat.reader import read_log
    from tandem.sitl.deploy.process_table import process_table
    from tandem.sitl.procs.options import SitlOptions
    from tandem.sitl.scenario import load_scenario, with_overrides

    sc = with_overrides(load_scenario(SCENARIO), duration_s=DURATION_S)
    ref_dir = tmp_path / "ref"
    ref = _tandem_run(ref_dir)  # every process tandem's own
    k = ref["design"]["K"][0]
    inproc = _tandem_run(tmp_path / "inproc", inprocess=True)
    assert inproc["engine"] != ref["engine"]

    tcp, q, u, g = _free_ports()
    endpoint = f"tcp/127.0.0.1:{tcp}"
    opts = SitlOptions(scenario=SCENARIO, duration_s=DURATION_S, endpoint=endpoint,
                       quad_port=q, ugv_port=u, gcs=f"127.0.0.1:{g}")  # fmt: skip
    out = tmp_path / "client"
    out.mkdir()
    table = process_table(opts, out, embedded_router=True, force=True)
    assert [s.name for s in table][-1] == "ugv-ctrl"
    procs: dict[str, subprocess.Popen] = {}
    try:
        for spec in table:
            if spec.name != "ugv-ctrl":
                procs[spec.name] = popen_group(spec.command(), out / f"{spec.name}.log")
        client_cmd = [sys.executable, str(Path(__file__).resolve()), "--zenoh", endpoint,
                      "--sim", f"127.0.0.1:{u}", "--duration", str(DURATION_S), "--rate",
                      str(sc.control_rate_hz), "--delay", repr(sc.delay_s), "--k",
                      json.dumps(k), "--x0", repr(sc.ugv.x0_m)]  # fmt: skip
        client = procs["client"] = popen_group(client_cmd, out / "client.log", subprocess.PIPE)
        stdout, _ = client.communicate(timeout=180)
        assert client.returncode == 0, (out / "client.log").read_text()[-3000:]
        report = json.loads(stdout.strip().splitlines()[-1])
        assert report["tandem_modules"] == []
        assert report["bad"] == 0 and report["foreign"] == 0
        procs["recorder"].wait(timeout=60)
        for name, p in procs.items():
            p.wait(timeout=30)
            assert p.returncode == 0, (name, (out / f"{name}.log").read_text()[-3000:])
    finally:
        reap(procs)

    steps = round(DURATION_S * sc.control_rate_hz)
    got = read_log(out / "run.mcap").rows
    want = read_log(ref_dir / "run.mcap").rows
    assert got["/ugv/command"].shape == (steps, 5)
    assert report["rows"]["tandem/log/ugv/command"] == steps
    assert len(got["/radio"]) == steps - sc.delay_steps  # both directions' samples used
    # the same law with the same operations: the run is tandem's own, bit for bit
    for topic in ("/ugv/command", "/ugv/measured", "/quad/state", "/ugv/state", "/quad/command"):
        np.testing.assert_array_equal(got[topic], want[topic], err_msg=topic)
    # and the in-process engine's within the float32 rounding of the MAVLink link
    ip = read_log(tmp_path / "inproc" / "run.mcap").rows
    a, b = got["/ugv/command"], ip["/ugv/command"]
    assert a.shape == b.shape
    np.testing.assert_array_equal(a[:, 0], b[:, 0])
    np.testing.assert_allclose(a[:, 1:], b[:, 1:], rtol=1e-3, atol=1e-4)
    qa, qb = got["/quad/state"], ip["/quad/state"]
    assert np.max(np.abs(qa[:, 1:7] - qb[:, 1:7])) < 1e-3
    assert np.all(qa[:, 5] > 0.5)  # in the air the whole 10 s, no landing yet


if __name__ == "__main__":
    sys.exit(main())
