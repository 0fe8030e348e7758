"""A real-time run that cannot keep up says so while it runs, and ends "overloaded".

Unit tests (no process): the sims' pacer (`tandem.sitl.procs.sims._Pacer`) on a fake
clock, the radio's late-sample lines at the 1st, 10th, 100th, ... late sample, the lines
`tandem run` shows from the logs while a run goes, `--overload-limit`, and the printed
real-time factor. Real runs (`tandem run --realtime` on free loopback ports): a run slowed
deterministically by a controller that sleeps 3 ms of wall time every 1 ms control step
(tests/slow_controller.py: at most 1/3 of real time, whatever the machine) warns on the
terminal before it ends and ends overloaded within its limit; a quad-sim stopped
(SIGSTOP) for less than the limit warns and the run completes; a short run that keeps
up does not warn.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tandem.sitl.cli import run as run_cli
from tandem.sitl.procs import radio, sims
from tandem.sitl.procs.options import (
    LAG_S,
    LAG_TAG,
    OVERLOAD_LIMIT_S,
    SitlOptions,
    add_common_arguments,
)
from tandem.sitl.sim.summary import ENDED_BY, NATURAL_ENDS
from tests.conftest import free_tcp_port, free_udp_ports, run_processes

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
SCENARIO = "ideal-delay-1s"
SLOW = "tests/slow_controller.py:SlowQuadController"  # 3 ms asleep per 1 ms step
REPO = Path(__file__).resolve().parents[1]
# the one line `tandem run` ends an overloaded run with
_OVERLOADED = re.compile(r"^tandem run: overloaded: quad-sim: more than 0\.1 s behind the wall "
                         r"clock for (?P<behind>[0-9.]+) s \(--overload-limit (?P<limit>[0-9.]+)"
                         r" s\), (?P<lag>[0-9.]+) s behind at t = (?P<t>[0-9.]+) s; .* what was "
                         r"recorded is in .*run\.mcap$")  # fmt: skip
_SIM_WARNING = re.compile(r"^tandem run: (quad|ugv)-sim: real time: [0-9.]+ s behind the "
                          r"wall clock at t = [0-9.]+ s, more than 0\.1 s behind for "
                          r"[0-9.]+ s")  # fmt: skip
_RADIO_WARNING = re.compile(r"^tandem run: radio: real time: (?P<n>\d+) late samples? so far "
                            r"\(radio_counts late\)")  # fmt: skip


# --- the pacer on a fake clock --------------------------------------------------------------


class _Clock:
    """time.time and time.sleep of `sims`, on a clock that moves only when told (or slept)."""

    def __init__(self, monkeypatch, start: float) -> None:
        self.now = start
        monkeypatch.setattr(sims.time, "time", lambda: self.now)
        monkeypatch.setattr(sims.time, "sleep", self.sleep)

    def sleep(self, s: float) -> None:
        self.now += s


def _steps(pacer, clock: _Clock, t0: float, t1: float, wall_per_step: float,
           dtc: float = 0.001) -> float:  # fmt: skip
    """Pace control steps t0, t0 + dtc, ... < t1, each taking wall_per_step after its pace;
    the last one's sim time."""
    k, last = 0, t0
    while (t := t0 + k * dtc) < t1 - 1e-12:
        pacer.pace(t)
        clock.now += wall_per_step
        last, k = t, k + 1
    return last


def test_the_pacer_keeps_time_then_warns_once_and_ends_overloaded_past_the_limit(
    monkeypatch, caplog
):
    clock = _Clock(monkeypatch, 1000.0)
    pacer = sims._Pacer("quad-sim", 1000.0, limit_s=2.0)
    with caplog.at_level(logging.WARNING, logger=sims.__name__):
        _steps(pacer, clock, 0.0, 1.0, 0.0002)  # faster than real time: paced, never behind
        assert clock.now == pytest.approx(1001.0, abs=0.002) and not caplog.records
        assert pacer.max_lag_s == 0.0
        clock.now = 1001.0 + 1.5  # stalled between two steps (SIGSTOP, a starved CPU)
        pacer.pace(1.0)  # behind 1.4 s: the one warning, not yet the limit
        (warning,) = caplog.records
        assert warning.levelno == logging.WARNING and LAG_TAG in warning.getMessage()
        assert "quad-sim: real time: 1.500 s behind the wall clock at t = 1.000 s" in (
            warning.getMessage())  # fmt: skip
        assert "more than 0.1 s behind for 1.4 s" in warning.getMessage()
        with pytest.raises(sims._OverloadedError) as exc:  # at 0.5x: further behind
            _steps(pacer, clock, 1.001, 5.0, 0.002)
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1
    detail = exc.value.detail
    m = re.fullmatch(r"quad-sim: more than 0\.1 s behind the wall clock for ([0-9.]+) s "
                     r"\(--overload-limit 2 s\), ([0-9.]+) s behind at t = ([0-9.]+) s",
                     detail)  # fmt: skip
    assert m, detail
    assert 2.0 <= float(m[1]) <= 2.0 + 0.003  # at the first step past the limit
    error = caplog.records[-1]
    assert error.levelno == logging.ERROR
    assert error.getMessage() == f"quad-sim: real time: overloaded: {detail[10:]}; ending the run"


def test_a_pacer_that_catches_up_starts_afresh(monkeypatch, caplog):
    """Stalls shorter than the limit, each caught up, never add up to an overload."""
    clock = _Clock(monkeypatch, 50.0)
    pacer = sims._Pacer("ugv-sim", 50.0, limit_s=0.8)
    with caplog.at_level(logging.WARNING, logger=sims.__name__):
        t = 0.0
        for _ in range(5):  # 0.4 s stalls, each caught up at 2x real time
            t = _steps(pacer, clock, t, t + 0.5, 0.0002) + 0.001
            clock.now += 0.4
            t = _steps(pacer, clock, t, t + 1.5, 0.0005) + 0.001
    # behind (lag > 0.1 s) for 0.3 s of the stall + 0.3 s catching up at most: under 0.8 s
    assert not caplog.records
    assert pacer.max_lag_s == pytest.approx(0.4, abs=0.002)
    assert pacer.t_ok == pytest.approx(t - 0.001)  # caught up: not behind at the last step


def test_an_overload_limit_of_zero_only_warns(monkeypatch, caplog):
    clock = _Clock(monkeypatch, 0.0)
    pacer = sims._Pacer("quad-sim", 0.0, limit_s=0.0)
    with caplog.at_level(logging.WARNING, logger=sims.__name__):
        _steps(pacer, clock, 0.0, 30.0, 0.002)  # 0.5x real time for 60 s of wall time
    (warning,) = caplog.records
    assert "--overload-limit 0: it goes on" in warning.getMessage()
    assert pacer.max_lag_s > 29.0


def test_a_late_start_counts_from_the_epoch(monkeypatch):
    """A sim whose first step comes long after the epoch (it asked for it late) has been
    behind since epoch + LAG_S."""
    clock = _Clock(monkeypatch, 12.0)
    pacer = sims._Pacer("ugv-sim", 0.0, limit_s=10.0)
    with pytest.raises(sims._OverloadedError, match=r"for 11\.9 s .* 12\.000 s behind at t = 0"):
        pacer.pace(0.0)
    assert clock.now == 12.0


# --- the radio's late samples, `tandem run`'s lines --------------------------------------------


def test_the_radio_says_late_samples_at_the_1st_10th_100th_1000th(caplog):
    late = radio._LateWarnings(0.2)
    with caplog.at_level(logging.WARNING, logger=radio.__name__):
        for i in range(2500):
            stamp = i * 0.001
            late.count("quad", stamp, stamp + 0.35, stamp + 0.2)
        late.count("ugv", 3.0, 3.1, 3.2)  # on time on arrival: the radio's jitter made it late
    lines = [r.getMessage() for r in caplog.records]
    counts = [int(re.search(r"real time: (\d+) late", ln)[1]) for ln in lines]
    assert counts == [1, 10, 100, 1000]
    assert lines[0].startswith("radio: real time: 1 late sample so far (radio_counts late): "
                               "the latest, quad→ugv stamped 0.000 s, reached the radio 0.350 s "
                               "after its stamp")  # fmt: skip
    assert all(ln.endswith(", past τ = 0.2 s: its sender, quad-ctrl, is behind the wall clock")
               for ln in lines)  # fmt: skip
    late.n, late.next = 9999, 10000
    with caplog.at_level(logging.WARNING, logger=radio.__name__):
        late.count("ugv", 3.0, 3.1, 3.2)
    assert caplog.records[-1].getMessage().endswith(
        "ugv→quad stamped 3.000 s, reached the radio 0.100 s after its stamp, and the radio's "
        "jitter took it past τ = 0.2 s")  # fmt: skip


def test_tandem_run_shows_each_tagged_line_of_the_logs_once(tmp_path, capsys):
    logs = tmp_path / "logs"
    logs.mkdir()
    sim = logs / "quad-sim.log"
    sim.write_text("WARNING tandem.sitl.procs.sims: quad-sim: real time: 0.2 s behind ...\n"
                   "WARNING tandem.sitl.procs.sims: quad-sim: other trouble\n"
                   "ERROR tandem.sitl.procs.sims: quad-sim: real time: overloaded: ...\n"
                   "WARNING tandem.sitl.procs.sims: quad-sim: real time: half a li")  # fmt: skip
    (logs / "recorder.log").write_text("WARNING x: recorder: real time: not shown\n")
    lines = run_cli._LagLines(logs, run_cli._Progress(False))
    lines.poll(final=True)  # not started: a log of an earlier run in the folder
    assert capsys.readouterr().err == ""
    lines.poll()
    assert capsys.readouterr().err == "tandem run: quad-sim: real time: 0.2 s behind ...\n"
    with open(sim, "a") as f:
        f.write("ne\n")
    (logs / "radio.log").write_text("WARNING tandem.sitl.procs.radio: radio: real time: 1 late\n")
    lines.poll()  # too soon (POLL_S): nothing read
    assert capsys.readouterr().err == ""
    lines.poll(final=True)
    assert capsys.readouterr().err == ("tandem run: quad-sim: real time: half a line\n"
                                       "tandem run: radio: real time: 1 late\n")  # fmt: skip
    lines.poll(final=True)
    assert capsys.readouterr().err == ""


def test_overload_limit_is_a_common_option_and_summary_knows_overloaded():
    import argparse

    p = argparse.ArgumentParser()
    add_common_arguments(p)
    opts = SitlOptions(SCENARIO, overload_limit_s=2.5)
    args = opts.as_args()
    assert args[args.index("--overload-limit") + 1] == "2.5"
    assert p.parse_args(args).overload_limit == 2.5
    assert p.parse_args([SCENARIO]).overload_limit == OVERLOAD_LIMIT_S == 10.0
    assert SitlOptions(SCENARIO).overload_limit_s == OVERLOAD_LIMIT_S
    for bad in ("-1", "nan", "inf", "soon"):
        with pytest.raises(SystemExit):
            p.parse_args([SCENARIO, "--overload-limit", bad])
    assert LAG_S == 0.1
    assert "overloaded" in ENDED_BY and "overloaded" not in NATURAL_ENDS


def test_a_bad_overload_limit_is_one_line_before_anything_runs(tmp_path):
    proc = subprocess.run([*TANDEM, "run", SCENARIO, "--overload-limit", "-2",
                           "--out", str(tmp_path / "run")], capture_output=True, text=True,
                          timeout=60, cwd=REPO, check=False)  # fmt: skip
    assert proc.returncode == 2
    assert "--overload-limit" in proc.stderr and "expected seconds ≥ 0" in proc.stderr
    assert not (tmp_path / "run").exists()


def test_the_printed_factor_is_the_sim_time_over_the_wall_time_beside_it(capsys):
    summary = {
        "scenario": SCENARIO, "engine": "sitl-realtime", "delay_s": 1.0, "end_time_s": 60.0,
        "wall_s": 66.5, "loop_wall_s": 60.01, "real_time_factor": 60.0 / 60.01,
        "final_xy_error_m": 0.1, "max_xy_error_m": 9.0, "trend": "landed",
        "error_envelope_rate_per_s": None, "landed": True, "touchdown_time_s": 51.2,
        "descents": 1, "aborts": 0, "log": "run.mcap", "completed": True,
    }  # fmt: skip
    run_cli._print_human(summary, Path("runs/x"))
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("simulated"))
    want = "60 s in 66.50 s wall (0.90x real time; stepping 60.01 s, 1.00x)"
    assert line.split(None, 1)[1] == want
    run_cli._print_human({**summary, "engine": "inprocess", "wall_s": 3.9, "loop_wall_s": None,
                          "completed": False, "ended_by": "overloaded",
                          "ended_detail": "quad-sim: more than ..."}, Path("runs/x"))  # fmt: skip
    out = capsys.readouterr().out
    assert "60 s in 3.90 s wall (15.4x real time)\n" in out
    assert "ended by         overloaded: quad-sim: more than ...\n" in out


# --- real runs ------------------------------------------------------------------------------


def _start(out: Path, *extra: str) -> subprocess.Popen:
    """`tandem run SCENARIO` on free loopback ports, in its own session, stderr piped."""
    zport = free_tcp_port()
    quad, ugv, gcs = free_udp_ports(3)
    cmd = [*TANDEM, "run", SCENARIO, "--out", str(out), "--zenoh", f"tcp/127.0.0.1:{zport}",
           "--ports", f"{quad},{ugv}", "--gcs", f"127.0.0.1:{gcs}", *extra]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=REPO)  # fmt: skip


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # (every process of the run ends with it)
    proc.wait()


def _sim_time(log: Path) -> float:
    """The latest /quad/state time in run.mcap so far (the reader takes a log being written)."""
    from tandem.analysis.logformat.reader import read_log

    try:
        rows = read_log(log, ("/quad/state",)).rows["/quad/state"]
    except Exception:  # not there yet, or nothing intact yet
        return 0.0
    return float(rows[-1, 0]) if len(rows) else 0.0


@pytest.mark.timeout(90)
def test_a_run_that_cannot_keep_up_warns_while_it_runs_then_ends_overloaded(tmp_path):
    """A quadrotor controller at most 1/3 as fast as real time, --overload-limit 2: the
    quad-sim's warning (1 s behind) is on `tandem run`'s stderr while the run still goes
    (no summary yet), and the radio's (its samples late past τ = 0.2 s); 2 s behind, the
    run ends overloaded (before t = 1 s, where the slow controller would stall), summary
    and log say so, and `tandem run` exits 1 with one line."""
    out = tmp_path / "run"
    proc = _start(out, "--realtime", "--delay", "0.2", "--duration", "10", "--overload-limit",
                  "2", "--quad-controller", SLOW)  # fmt: skip
    seen: list[tuple[str, bool]] = []  # each stderr line, and whether the run had ended then
    try:
        for line in proc.stderr:
            seen.append((line.rstrip("\n"), (out / "summary.json").exists()))
        code = proc.wait(timeout=30)
        stdout = proc.stdout.read()
    finally:
        _kill(proc)
    text = "\n".join(ln for ln, _ in seen)
    assert code == 1, text
    assert stdout == ""
    sim_warnings = [(ln, ended) for ln, ended in seen if ln.startswith("tandem run: quad-sim: ")
                    and _SIM_WARNING.match(ln)]  # fmt: skip
    assert len(sim_warnings) == 1, text  # one line, not one per step
    assert "it ends overloaded after 2 s behind (--overload-limit)" in sim_warnings[0][0]
    assert not sim_warnings[0][1], "the warning came after the run had ended"
    late = [int(m["n"]) for ln, _ in seen if (m := _RADIO_WARNING.match(ln))]
    assert late[:2] == [1, 10] and set(late) <= {1, 10, 100, 1000}, text
    last = seen[-1][0]
    m = _OVERLOADED.match(last)
    assert m, text
    assert [ln for ln, _ in seen if ln.startswith("tandem run: overloaded")] == [last]
    assert "last lines of" not in text and "Traceback" not in text, text
    assert float(m["limit"]) == 2.0
    assert 2.0 <= float(m["behind"]) <= 2.0 + 0.5, last  # detected within a step or so
    assert 0.0 < float(m["t"]) < 1.0  # at ≤ 1/3 of real time
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended_by"] == "overloaded" and summary["completed"] is False
    assert summary["ended_detail"] == last.split("tandem run: overloaded: ", 1)[1].split(
        "; ", 1)[0]  # fmt: skip
    assert summary["end_time_s"] == pytest.approx(float(m["t"]), abs=0.002)
    from tandem.analysis.logformat.reader import read_log

    log = read_log(out / "run.mcap", ("/quad/state",))
    assert not log.truncated
    assert log.outcome["ended_by"] == "overloaded" and log.outcome["completed"] is False
    quad_log = (out / "logs" / "quad-sim.log").read_text()
    assert "quad-sim: real time: overloaded: more than 0.1 s behind" in quad_log


@pytest.mark.timeout(90)
def test_a_stall_shorter_than_the_limit_warns_and_the_run_completes(tmp_path):
    """The quad-sim stopped (SIGSTOP) for 1.2 s at t ≥ 1.5 s, --overload-limit 8: behind
    1.1 s when it goes on, it warns (on the terminal), catches up and the run completes
    (behind for 1.1 s · v / (v − 1) at most, catching up at v times real time: under 8 s
    for any v above 1.16)."""
    out = tmp_path / "run"
    proc = _start(out, "--realtime", "--duration", "6", "--overload-limit", "8")
    try:
        deadline = time.monotonic() + 60
        while _sim_time(out / "run.mcap") < 1.5:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "the run did not reach t = 1.5 s"
            time.sleep(0.05)
        (pid,) = [pid for pid, (_, cmd) in run_processes(proc.pid).items()
                  if cmd[1:4] == ["-m", "tandem.sitl.cli", "quad-sim"]]  # fmt: skip
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(1.2)
        finally:
            os.kill(pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        _kill(proc)
    assert proc.returncode == 0, stderr
    warnings = [ln for ln in stderr.splitlines()
                if ln.startswith("tandem run: quad-sim: ") and _SIM_WARNING.match(ln)]  # fmt: skip
    assert len(warnings) == 1, stderr
    behind = float(re.search(r"more than 0\.1 s behind for ([0-9.]+) s", warnings[0])[1])
    assert 1.0 <= behind < 8.0, warnings[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended_by"] == "duration" and summary["completed"] is True
    assert summary["end_time_s"] == 6.0
    assert "simulated" in stdout


@pytest.mark.timeout(90)
def test_a_short_real_time_run_that_keeps_up_does_not_warn(tmp_path):
    """The default limit, a 3 s real-time run: no warning line, the run completes, and the
    factor printed is the sim time over the wall time printed beside it (summary.json's
    too)."""
    out = tmp_path / "run"
    proc = _start(out, "--realtime", "--duration", "3")
    try:
        stdout, stderr = proc.communicate(timeout=80)
    finally:
        _kill(proc)
    assert proc.returncode == 0, stderr
    assert LAG_TAG not in stderr and "overloaded" not in stderr, stderr
    for name in ("quad-sim", "ugv-sim", "radio"):
        assert LAG_TAG not in (out / "logs" / f"{name}.log").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended_by"] == "duration" and summary["radio_counts"]["late"] == 0
    line = next(ln for ln in stdout.splitlines() if ln.startswith("simulated"))
    m = re.fullmatch(r"simulated +3 s in ([0-9.]+) s wall \(([0-9.]+)x real time; stepping "
                     r"([0-9.]+) s, ([0-9.]+)x\)", line)  # fmt: skip
    assert m, line
    assert float(m[2]) == pytest.approx(3.0 / float(m[1]), abs=0.006)  # (rounding of both)
    assert float(m[4]) == pytest.approx(3.0 / float(m[3]), abs=0.006)
    assert summary["real_time_factor"] == pytest.approx(3.0 / summary["wall_s"])
    assert summary["loop_real_time_factor"] == pytest.approx(3.0 / summary["loop_wall_s"])
