"""Scheduling: a real-time run's processes claim SCHED_FIFO where permitted and say so in
one line where not (tandem.sitl.procs.priority); the test session ranks only its own
processes (tests/conftest.py; .ci/run checks that /proc/sys is as the session found it)."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tandem.sitl.procs import priority

_CLAIM = r"""
import json, os, threading
from tandem.sitl.procs.priority import claim_realtime, release_realtime
before = threading.Thread(target=threading.Event().wait, daemon=True)  # a thread from before
before.start()
why = claim_realtime(int(os.environ["P"]))
after = threading.Thread(target=threading.Event().wait, daemon=True)  # ... and one after
after.start()
def policies():
    return sorted({os.sched_getscheduler(int(t)) & 0xff for t in os.listdir("/proc/self/task")})
held = policies()
release_realtime()
print(json.dumps({"why": why, "held": held, "released": policies()}))
"""


def _claim(priority: int, **popen) -> dict:
    out = subprocess.run([sys.executable, "-c", _CLAIM], capture_output=True, text=True,
                         check=True, env=dict(os.environ, P=str(priority)), **popen)  # fmt: skip
    return json.loads(out.stdout)


def _fifo_permitted() -> bool:
    return priority.fifo_refusal(priority.DEFAULT_RT_PRIORITY) is None


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here")
def test_every_thread_of_a_process_is_put_under_sched_fifo_and_back():
    got = _claim(priority.DEFAULT_RT_PRIORITY)
    assert got == {"why": None, "held": [os.SCHED_FIFO], "released": [os.SCHED_OTHER]}


def test_priority_zero_keeps_normal_scheduling():
    assert _claim(0) == {"why": None, "held": [os.SCHED_OTHER], "released": [os.SCHED_OTHER]}


def _without_sys_nice() -> list[str]:
    """A command prefix that drops CAP_SYS_NICE (RLIMIT_RTPRIO stays 0: FIFO refused)."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"] if setpriv else []


@pytest.mark.skipif(not _fifo_permitted() or not _without_sys_nice(),
                    reason="needs SCHED_FIFO permitted and setpriv to take it away")  # fmt: skip
def test_without_the_privilege_it_is_one_line_and_normal_scheduling():
    out = subprocess.run([*_without_sys_nice(), sys.executable, "-c", _CLAIM], check=True,
                         capture_output=True, text=True, env=dict(os.environ, P="10"))  # fmt: skip
    got = json.loads(out.stdout)
    assert got["held"] == [os.SCHED_OTHER]
    assert "\n" not in got["why"] and "SCHED_FIFO 10 not permitted" in got["why"]
    assert "ulimit -r" in got["why"]


@pytest.mark.parametrize("text", ["x", "-1", "100", "1.5"])
def test_a_bad_priority_variable_is_named(monkeypatch, text):
    monkeypatch.setenv(priority.RT_PRIORITY_ENV, text)
    with pytest.raises(ValueError, match=priority.RT_PRIORITY_ENV):
        priority.rt_priority()


def test_a_bad_priority_variable_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--realtime",
         "--duration", "1", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, env=dict(os.environ, TANDEM_RT_PRIORITY="high"),
        timeout=60, check=False,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "TANDEM_RT_PRIORITY='high'" in r.stderr


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


@pytest.mark.timeout(120)
@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here")
def test_a_realtime_run_runs_its_processes_under_sched_fifo(tmp_path):
    """Read off /proc while the run goes: every thread of the six processes is SCHED_FIFO
    (the recorder one priority below the others), the launcher itself is not."""
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--realtime",
           "--duration", "6", "--out", str(tmp_path / "run")]  # fmt: skip
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)  # fmt: skip
    seen: dict[str, set[tuple[int, int]]] = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(seen) < 6 and launcher.poll() is None:
            for pid in _children(launcher.pid):
                try:
                    name = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[3].decode()
                    tids = os.listdir(f"/proc/{pid}/task")
                    got = {(os.sched_getscheduler(int(t)) & 0xFF, os.sched_getparam(int(t))
                            .sched_priority) for t in tids}  # fmt: skip
                except (OSError, IndexError):
                    continue
                if (Path(f"/proc/{pid}/task") / str(pid)).exists() and len(tids) > 3:
                    seen[name] = got  # (a started process: zenoh's threads are up)
            time.sleep(0.5)
        assert launcher.wait(timeout=60) == 0, launcher.stderr.read()
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    p = priority.DEFAULT_RT_PRIORITY
    assert set(seen) == {"radio", "recorder", "quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl"}
    for name, policies in seen.items():
        assert policies == {(os.SCHED_FIFO, p - 1 if name == "recorder" else p)}, name
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # nothing leaked into this process


@pytest.mark.skipif(os.geteuid() != 0, reason="niceness is only set as root")
def test_a_test_that_is_not_real_time_runs_at_niceness_10():
    assert os.getpriority(os.PRIO_PROCESS, 0) == 10
