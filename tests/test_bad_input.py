"""Bad input on the command line: one line on stderr, exit status 2, nothing started."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from tests.conftest import free_tcp_port


def _tandem(*argv: str, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tandem.sitl.cli", *argv], capture_output=True,
                          text=True, timeout=timeout, check=False, **kw)  # fmt: skip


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


def _one_line(proc: subprocess.CompletedProcess, *parts: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    for part in parts:
        assert part in proc.stderr


@pytest.mark.parametrize("engine", [(), ("--inprocess",)], ids=["sitl", "inprocess"])
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--duration", "1e12"),
         "run.duration_s: 1e+12 s is longer than the longest run, 86400 s"),
        (("--loss", "1.5"), "--loss/--jitter/--outage: radio loss probability must be in [0, 1)"),
        (("--jitter", "-1"), "radio jitter_s must be finite and non-negative"),
        (("--outage", "5:0"), "radio outage length must be finite and > 0 s"),
        (("--outage", "5"), "argument --outage: expected START_S:LENGTH_S, got '5'"),
    ],
)  # fmt: skip
def test_bad_run_settings_are_one_line_at_once(tmp_path, engine, args, message):
    t0 = time.monotonic()
    proc = _tandem("run", "seed-delay-1s", *engine, "--out", str(tmp_path / "run"), *args)
    _one_line(proc, message)
    assert time.monotonic() - t0 < 30  # at once, not after a 1e12 s run (a generous bound)
    assert not (tmp_path / "run").exists()  # nothing started, not even the folder


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--gcs", "127.0.0.1:99999"), "--gcs 127.0.0.1:99999: port 99999 is out of range"),
        (("--gcs", "127.0.0.1:0"), "port 0 is out of range"),
        (("--gcs", "14550"), "--gcs must be HOST:PORT ([HOST]:PORT for IPv6), got '14550'"),
        (("--gcs", "no-such-host.invalid:14550"), "cannot resolve no-such-host.invalid"),
        (("--zenoh", "garbage"), "--zenoh garbage: expected PROTO/ADDRESS"),
        (("--zenoh", "tcp/127.0.0.1:99999"), "port 99999 is out of range"),
        (("--zenoh", "tcp/127.0.0.1"), "--zenoh tcp/127.0.0.1: expected tcp/HOST:PORT"),
        (("--zenoh", "quic/127.0.0.1:70000"), "port 70000 is out of range"),
        (("--ports", "99999,14581"), "--ports 99999,14581 (quad-sim): port 99999 is out of range"),
        (("--ports", "14580"), "--ports must be QUAD,UGV port numbers"),
        (("--ports", "14580,14580"), "the two ports must differ"),
    ],
)
def test_bad_sitl_addresses_are_one_line_before_any_process(tmp_path, args, message):
    proc = _tandem("run", "seed-delay-1s", "--out", str(tmp_path / "run"), *args)
    _one_line(proc, message)
    assert not (tmp_path / "run").exists()  # checked before the folder and the processes


@pytest.mark.parametrize(
    ("gcs", "message"),
    [
        ("127.0.0.1:99999", "--gcs 127.0.0.1:99999: port 99999 is out of range (1..65535)"),
        ("14550", "--gcs must be HOST:PORT ([HOST]:PORT for IPv6), got '14550'"),
        ("no-such-host.invalid:14550", "--gcs no-such-host.invalid:14550: cannot resolve"),
    ],
)
@pytest.mark.parametrize("process", ["quad-sim", "ugv-sim"])
def test_a_sim_with_a_bad_gcs_ends_at_once(process, gcs, message):
    """Checked before the sim opens anything: no router at that endpoint, so were --gcs not
    checked first it would wait 30 s for one (and, with a router, hang at its exit)."""
    proc = _tandem(process, "seed-delay-1s", "--gcs", gcs,
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", timeout=20)  # fmt: skip
    _one_line(proc, f"tandem {process}: error: {message}")


# Each command that writes into a folder, with that folder (or its parent) given as DIR.
_WRITERS = {
    "run": ("run", "seed-delay-1s", "--duration", "2", "--quiet", "--out", "DIR"),
    "run --inprocess": ("run", "seed-delay-1s", "--inprocess", "--duration", "2", "--quiet",
                        "--out", "DIR"),
    "check --report": ("check", "LOG", "--report", "DIR"),
    "log export": ("log", "export", "LOG", "--csv", "DIR"),
    "chart": ("chart", "--out", "DIR"),
    "sweep": ("sweep", "ideal-delay-1s", "--delays", "1:2:1", "--duration", "2", "--quiet",
              "--out", "DIR"),
}  # fmt: skip


@pytest.fixture(scope="module")
def a_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("log")
    proc = _tandem("run", "ideal-delay-1s", "--inprocess", "--duration", "2", "--out", str(out),
                   "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out / "run.mcap"


def _writer_argv(name: str, folder, log) -> list[str]:
    return [str(folder) if a == "DIR" else str(log) if a == "LOG" else a for a in _WRITERS[name]]


@pytest.mark.parametrize("name", sorted(_WRITERS))
def test_an_output_path_under_a_regular_file_is_one_line(tmp_path, a_log, name):
    """The parent is a regular file: no folder can be made there, for root neither."""
    (tmp_path / "file").write_text("not a folder")
    folder = tmp_path / "file" / "out"
    proc = _tandem(*_writer_argv(name, folder, a_log))
    _one_line(proc, f"{folder}: cannot create the folder (Not a directory)")


@pytest.mark.parametrize("name", sorted(_WRITERS))
def test_an_output_path_that_is_a_file_is_one_line(tmp_path, a_log, name):
    (tmp_path / "file").write_text("not a folder")
    proc = _tandem(*_writer_argv(name, tmp_path / "file", a_log))
    _one_line(proc, f"{tmp_path / 'file'}: exists and is not a folder")
    assert (tmp_path / "file").read_text() == "not a folder"


def _read_only_mount(tmp_path) -> list[str]:
    """A command prefix running its command in a private mount namespace where tmp_path/ro
    is a read-only tmpfs: writing there fails with EROFS whatever the permission bits say
    (root included, which ignores them). Unprivileged users get the namespace through a
    user namespace (`unshare --map-root-user`)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("no unshare(1): cannot make a read-only mount for this test")
    prefix = [unshare, "--mount", *(() if os.geteuid() == 0 else ("--map-root-user",)),
              "sh", "-c", f'mount -t tmpfs -o ro tmpfs "{ro}" && exec "$@"', "sh"]  # fmt: skip
    probe = subprocess.run([*prefix, "touch", str(ro / "probe")], capture_output=True,
                           text=True, check=False)  # fmt: skip
    if "Read-only file system" not in probe.stderr:
        pytest.skip(f"cannot make a read-only mount here ({probe.stderr.strip()!r})")
    return prefix


@pytest.mark.parametrize("inside", [False, True], ids=["folder", "subfolder"])
@pytest.mark.parametrize("name", sorted(_WRITERS))
def test_a_read_only_output_folder_is_one_line(tmp_path, a_log, name, inside):
    """A read-only mount (EROFS: fails for root too): the folder itself, or one to make in
    it; one line naming it and the reason, before anything is written or started."""
    prefix = _read_only_mount(tmp_path)
    folder = tmp_path / "ro" / "out" if inside else tmp_path / "ro"
    cmd = [*prefix, sys.executable, "-m", "tandem.sitl.cli", *_writer_argv(name, folder, a_log)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    what = "cannot create the folder" if inside else "cannot write in the folder"
    _one_line(proc, f"{folder}: {what} (Read-only file system)")
    assert time.monotonic() - t0 < 30  # before a run or the processes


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
