"""Every run says how it ended: summary.json and the MCAP `outcome` record agree on
`completed` and `ended_by`; a cut-short log is complete up to the cut, and `tandem check`
says it was cut short without blaming the radio; the MAVLink ports' drops are counted per
port, the GCS ports' too (/mavlink process 5 and 6, the summary's `port_drops`).

Real processes (`tandem run` in its own session on free ports, or the six processes by
hand as docker compose starts them), real Zenoh, real MCAP files.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.procs.common import EXIT_CUT_SHORT, EXIT_PEER_SILENT
from tandem.sitl.procs.options import PROCESS_CODE
from tandem.sitl.procs.recorder import PORTS
from tests.conftest import free_tcp_port, free_udp_ports, popen_group, reap

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
SCENARIO = "ideal-delay-1s"
DT_S = 0.001  # its physics step


def _pids(pattern: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True, check=False)
    return [int(p) for p in out.stdout.split() if int(p) != os.getpid()]


def _wait_until(cond, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while not (value := cond()):
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the launcher ended ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)
    return value


def _sim_time(log: Path) -> float:
    """The latest /quad/state time in run.mcap so far (the reader takes a log being written)."""
    try:
        rows = read_log(log, ("/quad/state",)).rows["/quad/state"]
    except Exception:  # not there yet, or nothing intact yet
        return 0.0
    return float(rows[-1, 0]) if len(rows) else 0.0


class _Run:
    """`tandem run` on its own free ports, in its own session; its processes are found by
    its unique Zenoh port (on every command line of the run)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.zport = free_tcp_port()
        self.quad, self.ugv, self.gcs = free_udp_ports(3)
        self.tag = f"127.0.0.1:{self.zport}"
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *extra: str) -> tuple[subprocess.Popen, Path]:
        out = self.tmp / name
        cmd = [*TANDEM, "run", SCENARIO, "--out", str(out), "--quiet", "--zenoh",
               f"tcp/{self.tag}", "--ports", f"{self.quad},{self.ugv}", "--gcs",
               f"127.0.0.1:{self.gcs}", *extra]  # fmt: skip
        with open(self.tmp / f"{name}.stderr", "w") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err,
                                    start_new_session=True)  # fmt: skip
        self.procs.append(proc)
        return proc, out

    def stderr(self, name: str) -> str:
        return (self.tmp / f"{name}.stderr").read_text()

    def pid_of(self, process: str) -> int:
        pids = _pids(f"tandem.sitl.cli {process} .*{self.tag}")
        assert len(pids) == 1, pids
        return pids[0]

    def cleanup(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        for pid in _pids(self.tag):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def run(tmp_path):
    r = _Run(tmp_path)
    yield r
    r.cleanup()


def _outcome(out: Path) -> tuple[dict, object]:
    """summary.json and the log, after asserting they agree on how the run ended."""
    summary = json.loads((out / "summary.json").read_text())
    log = read_log(out / "run.mcap")
    assert not log.truncated  # the recorder closed the file, whatever ended the run
    o = log.outcome
    assert o["completed"] is summary["completed"]
    assert o["ended_by"] == summary["ended_by"]
    assert o["detail"] == summary["ended_detail"]
    assert o["end_time_s"] == pytest.approx(summary["end_time_s"])
    text = log.metadata["outcome"]  # the same facts as plain strings, for MCAP tools
    assert text["completed"] == ("true" if o["completed"] else "false")
    assert text["ended_by"] == o["ended_by"]
    return summary, log


def _assert_contiguous(rows: np.ndarray, what: str) -> None:
    """Every physics step from 0 to the last one recorded, once each."""
    steps = np.rint(rows[:, 0] / DT_S).astype(np.int64)
    assert len(steps) > 1000, what
    assert steps[0] == 0 and np.array_equal(steps, np.arange(len(steps))), what


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_killed_controller_cuts_the_run_short_and_the_log_says_so(run):
    proc, out = run.start("cut", "--duration", "120")
    _wait_until(lambda: _sim_time(out / "run.mcap") >= 8.0, 90, "8 s of sim time", proc)
    os.kill(run.pid_of("quad-ctrl"), signal.SIGKILL)
    assert proc.wait(timeout=30) == 1
    assert "quad-ctrl was killed by SIGKILL" in run.stderr("cut")
    summary, log = _outcome(out)
    assert summary["completed"] is False
    assert summary["ended_by"] == "process_died:quad-ctrl"
    assert summary["ended_detail"] == "quad-ctrl was killed by SIGKILL"
    assert 8.0 <= summary["end_time_s"] < 120.0
    # the log up to the fault is complete: every physics step of both sims up to the last
    for topic in ("/quad/state", "/ugv/state", "/relative"):
        _assert_contiguous(log.rows[topic], topic)
    assert log.rows["/relative"][-1, 0] == pytest.approx(summary["end_time_s"])
    # the ports that said nothing at their end are in the table from their last /mavlink row
    assert set(summary["port_drops"]) <= set(PORTS)
    assert summary["port_drops"]["quad-sim/ctrl"]["source"] == "mavlink"

    checked = subprocess.run([*TANDEM, "check", str(out / "run.mcap"), "--json"], check=False,
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert checked.returncode == 1, checked.stderr  # never "consistent" when cut short
    result = json.loads(checked.stdout)
    assert result["completed"] is False and result["ended_by"] == "process_died:quad-ctrl"
    assert "cut_short" in result["reason_codes"]
    cut = result["reasons"][result["reason_codes"].index("cut_short")]
    assert cut.startswith("cut short: ended_by process_died:quad-ctrl at t = ")
    assert not {"delay", "dropped"} & set(result["reason_codes"])  # not the radio's fault
    assert result["observed"]["delay_s"]["dropped"] == 0
    human = subprocess.run([*TANDEM, "check", str(out / "run.mcap")], check=False,
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    assert "cut short: ended_by process_died:quad-ctrl" in human.stdout
    assert "had no delivered sample" not in human.stdout


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_terminated_run_is_interrupted(run):
    proc, out = run.start("term", "--duration", "120")
    _wait_until(lambda: _sim_time(out / "run.mcap") >= 3.0, 90, "3 s of sim time", proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    summary, log = _outcome(out)
    assert summary["completed"] is False
    assert summary["ended_by"] == "interrupted"
    assert summary["ended_detail"] == "tandem run got SIGTERM"
    _assert_contiguous(log.rows["/quad/state"], "/quad/state")


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """A normal 2 s lockstep run and the same in process."""
    tmp = tmp_path_factory.mktemp("short")
    out = {}
    for engine, extra in (("sitl", []), ("inprocess", ["--inprocess"])):
        out[engine] = tmp / engine
        done = subprocess.run([*TANDEM, "run", SCENARIO, "--duration", "2", "--out",
                               str(out[engine]), "--quiet", *extra], check=False,
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert done.returncode == 0, done.stderr
    return out


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_run_that_ran_its_course_is_completed(short_runs):
    summary, log = _outcome(short_runs["sitl"])
    assert summary["completed"] is True
    assert summary["ended_by"] == "duration"
    assert summary["ended_detail"] is None
    assert summary["end_time_s"] == 2.0
    ports = summary["port_drops"]
    assert set(ports) == set(PORTS)
    for name, p in ports.items():
        assert p["source"] == "done", name
        assert p["dropped"] == p["rx_bad"] + p["rx_stale"] + p["rx_foreign"]
    assert ports["quad-sim/ctrl"]["rx"] == 2000  # one answer per control step
    assert ports["quad-sim/gcs"]["tx"] > 0 and ports["quad-sim/gcs"]["rx_bad"] == 0
    codes = set(np.unique(log.rows["/mavlink"][:, 1]).astype(int))
    assert codes == set(PROCESS_CODE.values())


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_inprocess_run_has_the_same_keys(short_runs):
    sitl = json.loads((short_runs["sitl"] / "summary.json").read_text())
    summary, _ = _outcome(short_runs["inprocess"])
    assert summary["completed"] is True and summary["ended_by"] == "duration"
    assert summary["port_drops"] == {}  # no ports in process
    assert set(summary) <= set(sitl)


def _sysid_addresses(sock: socket.socket, timeout_s: float) -> dict[int, tuple[str, int]]:
    """The GCS port of each sim (sysid 1 and 2): where its telemetry comes from."""
    found: dict[int, tuple[str, int]] = {}
    deadline = time.monotonic() + timeout_s
    sock.settimeout(0.5)
    while len(found) < 2 and time.monotonic() < deadline:
        with contextlib.suppress(TimeoutError):
            data, addr = sock.recvfrom(2048)
            if len(data) > 5 and data[0] == 0xFD:  # MAVLink 2: the sysid is byte 5
                found[data[5]] = addr
    assert set(found) == {1, 2}, found
    return found


JUNK = 120  # datagrams to each GCS port: not MAVLink (60), MAVLink 2 with a bad CRC (60)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_junk_on_the_gcs_ports_of_a_realtime_run_is_counted_per_port(run):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", run.gcs))  # where the sims send their telemetry
    try:
        proc, out = run.start("flood", "--realtime", "--duration", "6")
        ports = _sysid_addresses(gcs, 60)
        rng = np.random.default_rng(7)
        for i in range(JUNK):
            if i % 2:  # a MAVLink 2 heartbeat frame from a GCS, its checksum broken
                junk = bytes([0xFD, 9, 0, 0, i % 256, 255, 190, 0, 0, 0]) + bytes(11)
            else:
                junk = b"\x00" + rng.bytes(40)  # no MAVLink start marker
            for addr in ports.values():
                gcs.sendto(junk, addr)
            time.sleep(0.005)  # ~400 datagrams/s: under the sims' poll budget (32 per 50 ms)
        assert proc.wait(timeout=60) == 0, run.stderr("flood")
    finally:
        gcs.close()
    summary, log = _outcome(out)
    assert summary["completed"] is True and summary["engine"] == "sitl-realtime"
    table = summary["port_drops"]
    assert set(table) == set(PORTS)
    for name, sysid in (("quad-sim/gcs", 1), ("ugv-sim/gcs", 2)):
        host, port = ports[sysid]
        assert table[name]["address"] == f"{host}:{port}"
        assert table[name]["rx_bad"] == JUNK, table[name]
        assert table[name]["dropped"] == JUNK
        assert table[name]["rx"] == 0
    mav = log.rows["/mavlink"]
    cols = TOPICS["/mavlink"].columns
    for code in (PROCESS_CODE["quad-gcs"], PROCESS_CODE["ugv-gcs"]):
        rows = mav[mav[:, 1] == code]
        assert rows[-1, cols.index("rx_bad")] == JUNK  # the sims' last rows: their totals
        assert np.all(np.diff(rows[:, cols.index("rx_bad")]) >= 0)


def _by_hand(tmp: Path, peer_timeout_s: float) -> tuple[dict[str, subprocess.Popen], Path]:
    """The six processes started one by one, as docker compose does (no launcher: nobody
    tells the recorder anything), real time."""
    zport = free_tcp_port()
    quad, ugv, gcs = free_udp_ports(3)
    common = [SCENARIO, "--realtime", "--duration", "60", "--zenoh",
              f"tcp/127.0.0.1:{zport}", "--quad-port", str(quad), "--ugv-port", str(ugv),
              "--gcs", f"127.0.0.1:{gcs}", "--peer-timeout", repr(peer_timeout_s)]  # fmt: skip
    out = tmp / "byhand"
    procs = {"radio": popen_group([*TANDEM, "radio", *common, "--listen",
                                   f"tcp/127.0.0.1:{zport}"], tmp / "radio.log")}  # fmt: skip
    procs["recorder"] = popen_group([*TANDEM, "recorder", *common, "--out", str(out)],
                                    tmp / "recorder.log")  # fmt: skip
    for name in ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl"):
        procs[name] = popen_group([*TANDEM, name, *common], tmp / f"{name}.log")
    return procs, out


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_silent_controller_in_real_time_ends_the_run_named(tmp_path):
    procs, out = _by_hand(tmp_path, peer_timeout_s=2.0)
    try:
        _wait_until(lambda: _sim_time(out / "run.mcap") >= 2.0, 90, "2 s of sim time")
        os.kill(procs["quad-ctrl"].pid, signal.SIGSTOP)  # hung: alive, silent
        assert procs["quad-sim"].wait(timeout=30) == EXIT_PEER_SILENT
        line = (tmp_path / "quad-sim.log").read_text()
        assert "quad-sim: quad-ctrl silent for 2 s at t = " in line
        # it ends by itself, with the status of a run cut short
        assert procs["recorder"].wait(timeout=30) == EXIT_CUT_SHORT
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(procs["quad-ctrl"].pid, signal.SIGCONT)
        reap(procs)
    summary, log = _outcome(out)
    assert summary["completed"] is False
    assert summary["ended_by"] == "peer_silent:quad-ctrl"
    assert summary["ended_detail"].startswith("quad-sim: quad-ctrl silent for 2 s at t = ")
    _assert_contiguous(log.rows["/quad/state"], "/quad/state")


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("victim", ["recorder", "radio", "quad-ctrl"])
def test_a_stopped_process_ends_the_run_named_with_the_log_closed(run, victim):
    """SIGSTOP of one process mid-run: within 30 s the launcher ends the run naming that
    process (not one that gave up waiting for it), and the recorder, woken for its stop,
    closes the log with its footer and writes summary.json."""
    proc, out = run.start("stopped", "--duration", "120")
    _wait_until(lambda: _sim_time(out / "run.mcap") >= 3.0, 90, "3 s of sim time", proc)
    os.kill(run.pid_of(victim), signal.SIGSTOP)
    stopped = time.monotonic()
    assert proc.wait(timeout=60) == 1
    assert time.monotonic() - stopped < 30.0
    err = run.stderr("stopped")
    assert f"{victim} was stopped (state T)" in err, err
    summary, _ = _outcome(out)
    assert summary["completed"] is False
    assert summary["ended_by"] == f"process_hung:{victim}", summary["ended_detail"]
    assert summary["ended_detail"].startswith(f"{victim} was stopped (state T)")
