"""Bad input on the command line: one line on stderr, exit status 2, nothing started."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import free_tcp_port


def _tandem(*argv: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tandem.sitl.cli", *argv], capture_output=True,
                          text=True, timeout=60, check=False, **kw)  # fmt: skip


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--delay", "nan"), "--delay: must be a finite number of seconds"),
        (("--delay", "inf"), "--delay: must be a finite number of seconds"),
        (("--duration", "inf"), "--duration: must be a finite number of seconds"),
    ],
)
def test_non_finite_times_are_refused(tmp_path, args, message):
    proc = _tandem("run", "seed-delay-1s", "--inprocess", "--out", str(tmp_path), *args)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and message in proc.stderr
    assert not (tmp_path / "run.mcap").exists()


def test_radio_impairments_in_lockstep_are_one_line():
    proc = _tandem("radio", "seed-delay-1s", "--loss", "0.5",
                   "--listen", f"tcp/127.0.0.1:{free_tcp_port()}")  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "tandem radio: error: radio impairments need --realtime (lockstep waits for every sample)"
    )


def test_recorder_over_an_existing_log_is_one_line(tmp_path):
    (tmp_path / "run.mcap").write_bytes(b"recorded")
    proc = _tandem("recorder", "seed-delay-1s", "--out", str(tmp_path),
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}")  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "already exists (use --force to overwrite it)" in proc.stderr
    assert (tmp_path / "run.mcap").read_bytes() == b"recorded"  # nothing recorded is lost


def test_a_closed_pipe_is_not_a_traceback(tmp_path):
    run = _tandem("run", "ideal-delay-1s", "--inprocess", "--duration", "2", "--out",
                  str(tmp_path), "--quiet")  # fmt: skip
    assert run.returncode == 0, run.stderr
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "log", "info", str(tmp_path / "run.mcap")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader is gone before the first line (`… | head -0`)
    err = proc.stderr.read()
    proc.stderr.close()
    assert proc.wait(timeout=60) == 141
    assert err == ""
