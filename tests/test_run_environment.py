"""`tandem run` when the machine, not the input, fails or stops it: a full disk (one line
"No space left on device: PATH", exit status 1, nothing recorded lost, never a 0-byte
summary.json), and a signal to its whole process group (what `timeout` and Ctrl-C send:
the in-process run's log writer child keeps writing, the log gets its footer, summary.json
says "interrupted", one line, exit status 128 + N). Real processes, a real full tmpfs."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]


@contextlib.contextmanager
def small_tmpfs(folder, size: str = "1M"):
    """A tmpfs of `size` mounted on folder (root only: skip otherwise), unmounted after."""
    folder.mkdir(exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                           capture_output=True, text=True, check=False)  # fmt: skip
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def _no_empty_summary(folder) -> None:
    summary = folder / "summary.json"
    assert not summary.exists() or summary.stat().st_size > 0  # whole or none
    if summary.exists():
        json.loads(summary.read_text())


@pytest.mark.timeout(180)
def test_a_full_disk_in_process_is_one_line_and_exit_1(tmp_path):
    with small_tmpfs(tmp_path / "disk", "2M") as disk:
        out = disk / "run"
        proc = subprocess.run([*TANDEM, "run", "seed-delay-1s", "--inprocess", "--duration",
                               "600", "--out", str(out)], capture_output=True, text=True,
                              timeout=150, check=False)  # fmt: skip
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr == (f"tandem run: error: No space left on device: "
                               f"{out / 'run.mcap'}\n")  # fmt: skip
        assert (out / "run.mcap").stat().st_size > 1_000_000  # what was written is kept
        _no_empty_summary(out)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_full_disk_in_lockstep_is_one_line_and_exit_1(tmp_path):
    """The recorder's own log (DIR/logs/recorder.log) is on the full disk too, so it
    cannot say why it failed: `tandem run` finds the disk full and says so."""
    with small_tmpfs(tmp_path / "disk", "2M") as disk:
        out = disk / "run"
        proc = subprocess.run([*TANDEM, "run", "seed-delay-1s", "--duration", "600",
                               "--out", str(out), "--quiet"], capture_output=True, text=True,
                              timeout=280, check=False)  # fmt: skip
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr.count("\n") == 1, proc.stderr
        assert proc.stderr.startswith(f"tandem run: error: No space left on device: {out} ")
        assert (out / "run.mcap").stat().st_size > 1_000_000
        _no_empty_summary(out)


def _log_size(path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: s.name)  # fmt: skip
def test_a_signal_to_the_process_group_keeps_the_log_and_the_summary(tmp_path, sig):
    """`timeout` and a terminal's Ctrl-C signal the whole process group, the in-process
    run's log writer child too: the child does not see it (started with the signals
    blocked), the run ends as interrupted with its log finished."""
    from tandem.analysis.logformat.reader import read_log

    out = tmp_path / "run"
    proc = subprocess.Popen([*TANDEM, "run", "seed-delay-1s", "--inprocess", "--duration",
                             "3600", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while _log_size(out / "run.mcap") < 8_000_000:  # past its first flush (10 s, 6.5 MB)
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the log did not grow"
            time.sleep(0.05)
        os.killpg(proc.pid, sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + sig, stderr
    assert stderr.count("\n") == 1, stderr
    assert stderr.startswith("tandem run: interrupted at t = ")
    assert f"(tandem run got {sig.name}); what was recorded is in {out / 'run.mcap'}" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended_by"] == "interrupted" and summary["completed"] is False
    assert summary["ended_detail"] == f"tandem run got {sig.name}"
    log = read_log(out / "run.mcap", ("/relative",))
    assert not log.truncated, log.cut  # its footer written: the writer child ran to the end
    assert log.outcome["ended_by"] == "interrupted"
    assert summary["end_time_s"] >= 9.999  # the rows of a flush at least
    assert log.rows["/relative"][-1, 0] == pytest.approx(summary["end_time_s"])
    info = subprocess.run([*TANDEM, "log", "info", str(out / "run.mcap")], capture_output=True,
                          text=True, timeout=60, check=False)  # fmt: skip
    assert info.returncode == 0, info.stderr
    assert "state     complete" in info.stdout
