"""Bad input on the command line: one line on stderr, exit status 2, nothing started."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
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


# -- input that is well-formed but out of bounds, or files that are not files -------------


def _scenario(tmp_path, text: str, name: str = "bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


_DEEP = 3000  # levels: each of Python's TOML and JSON parsers recurses past ~1000
_NESTED_SCENARIOS = {
    "arrays": "[controller.quad_params]\nx = " + "[\n" * _DEEP + "]\n" * _DEEP,
    "inline tables": "[controller.quad_params]\nx = " + "{a = " * _DEEP + "1" + "}" * _DEEP,
    "table header": "[controller.quad_params." + ".".join(["a"] * _DEEP) + "]\nx = 1\n",
    "just too deep": "[controller.quad_params]\nx = " + "[" * 31 + "]" * 31 + "\n",
}


@pytest.mark.parametrize("kind", sorted(_NESTED_SCENARIOS))
def test_a_deeply_nested_scenario_is_one_line(tmp_path, kind):
    """At most 32 levels of tables and arrays (a scenario nests 4): deeper, one line (not a
    RecursionError from the parser, or later from whatever walks the tables)."""
    path = _scenario(tmp_path, _NESTED_SCENARIOS[kind])
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, f"{path}: tables and arrays nested deeper than 32 levels")
    assert not (tmp_path / "run").exists()


def test_nesting_is_bounded_at_32_levels(tmp_path):
    """32 levels load (the root table, [controller], quad_params, 29 arrays), 33 do not."""
    from tandem.sitl.scenario import ScenarioError, load_scenario

    path = _scenario(tmp_path, "[controller.quad_params]\nx = " + "[" * 29 + "]" * 29 + "\n")
    x = load_scenario(path).controller.quad_params["x"]
    for _ in range(28):
        assert len(x) == 1
        x = x[0]
    assert x == []
    path = _scenario(tmp_path, "[controller.quad_params]\nx = " + "[" * 30 + "]" * 30 + "\n")
    with pytest.raises(ScenarioError, match="nested deeper than 32 levels"):
        load_scenario(path)


@pytest.mark.parametrize(
    ("what", "message"),
    [
        ("/etc/passwd:X", "controller '/etc/passwd:X': /etc/passwd is not a Python file"),
        ("{fifo}:X", "file {fifo}: not a regular file (a FIFO)"),
        ("{folder}:X", "file {folder}: is a folder, not a file"),
    ],
    ids=["not-python", "fifo", "folder"],
)
def test_a_controller_reference_that_is_not_a_python_file_is_one_line(tmp_path, what, message):
    fifo, folder = tmp_path / "ctl.py", tmp_path / "pkg.py"
    os.mkfifo(fifo)
    folder.mkdir()
    ref = what.format(fifo=fifo, folder=folder)
    proc = _tandem("run", "seed-delay-1s", "--inprocess", "--quad-controller", ref,
                   "--out", str(tmp_path / "run"), timeout=30)  # fmt: skip
    _one_line(proc, message.format(fifo=fifo, folder=folder))


@pytest.mark.parametrize("engine", [(), ("--inprocess",)], ids=["sitl", "inprocess"])
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--jitter", "1e308"), "radio jitter_s must be at most 86400 s (a day), got 1e+308"),
        (("--outage", "1e308:1"), "radio outage start must be finite and in [0, 86400] s"),
        (("--outage", "0:1e308"), "radio outage length must be finite and > 0 s, at most 86400"),
    ],
)
def test_huge_radio_impairments_are_one_line(tmp_path, engine, args, message):
    proc = _tandem("run", "seed-delay-1s", *engine, "--out", str(tmp_path / "run"), *args)
    _one_line(proc, f"--loss/--jitter/--outage: {message}")
    assert not (tmp_path / "run").exists()


def _outages(n: int, duration_s: float = 30.0) -> str:
    """A scenario of n outages of 1 ms, one every 3 ms, each around one control step's
    stamp (the ms 3i + 1: its bounds half a step from any stamp)."""
    spans = ", ".join(f"[{i * 0.003 + 0.0005:.4f}, 0.001]" for i in range(n))
    return f"[run]\nduration_s = {duration_s:g}\n[radio]\noutages = [{spans}]\n"


def test_a_scenario_with_huge_radio_impairments_is_one_line(tmp_path):
    path = _scenario(tmp_path, "[radio]\njitter_s = 1e308\n")
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, "radio: radio jitter_s must be at most 86400 s (a day), got 1e+308")
    path = _scenario(tmp_path, _outages(10_001))
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, "radio: radio outages: at most 10,000, got 10,001")
    assert not (tmp_path / "run").exists()


@pytest.mark.timeout(120)
def test_ten_thousand_outages_cost_next_to_nothing(tmp_path):
    """Each sample is looked up among the merged outages by bisection: 10,000 outages (the
    most) over a 30 s run take about what none do (~1 s here; compared with every outage
    in turn, as before, 2 × 30,000 samples × 10,000 outages took minutes)."""
    path = _scenario(tmp_path, _outages(10_000))
    t0 = time.monotonic()
    proc = _tandem("run", str(path), "--inprocess", "--quiet", "--json",
                   "--out", str(tmp_path / "run"), timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert time.monotonic() - t0 < 30
    from tandem.analysis.logformat.reader import read_log
    from tandem.comms.radio import OUTAGE

    link = read_log(tmp_path / "run" / "run.mcap", ("/radio/link",)).rows["/radio/link"]
    ms = np.round(link[:, 0] * 1000)
    assert np.array_equal(link[:, 4] == OUTAGE, ms % 3 == 1)  # exactly the ones inside
    assert len(link) == 2 * 30_000  # both directions, every control step before the end


@pytest.mark.parametrize(
    ("run", "message"),
    [
        ("physics_rate_hz = 1000000\ncontrol_rate_hz = 1000000",
         "run.physics_rate_hz: at most 10000 Hz, got 1000000"),
        ("physics_rate_hz = 10000\ncontrol_rate_hz = 1000\nduration_s = 8640.1",
         "run.duration_s: 8640.1 s at run.physics_rate_hz 10000 Hz is 8.64e+07 physics "
         "steps, more than the most a run may take, 86,400,000 (a day at 1 kHz)"),
    ],
    ids=["1-MHz", "too-many-steps"],
)  # fmt: skip
def test_rates_and_steps_are_bounded_before_anything_is_allocated(tmp_path, run, message):
    path = _scenario(tmp_path, f"[run]\n{run}\n")
    t0 = time.monotonic()
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, message)
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "run").exists()


def test_physics_and_control_rates_are_bounded_at_10_khz(tmp_path):
    """10 kHz (a 0.1 ms step) runs, 10,001 Hz does not; the control rate divides the
    physics rate, so it is at most as fast."""
    path = _scenario(tmp_path, "[run]\nphysics_rate_hz = 10000\ncontrol_rate_hz = 10000\n"
                               "delay_s = 0.5\nduration_s = 1\n")  # fmt: skip
    proc = _tandem("run", str(path), "--inprocess", "--quiet", "--json",
                   "--out", str(tmp_path / "run"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["dt_s"] == 1e-4
    path = _scenario(tmp_path, "[run]\nphysics_rate_hz = 10001\ncontrol_rate_hz = 10001\n"
                               "delay_s = 0.5\nduration_s = 1\n")  # fmt: skip
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run2"))
    _one_line(proc, "run.physics_rate_hz: at most 10000 Hz, got 10001")


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("[quadrotor]\nposition_m = [1e308, 0, 5]",
         "quadrotor.position_m: each value must be within ±1e+06 m, got 1e+308"),
        ("[quadrotor]\nattitude_deg = [0, 0, 1e300]",
         "quadrotor.attitude_deg: each value must be within ±360 °, got 1e+300"),
        ("[ugv]\nposition_m = [0, -2e6]",
         "ugv.position_m: each value must be within ±1e+06 m, got -2000000"),
        ("[ugv]\nheading_deg = 1e308",
         "ugv.heading_deg: each value must be within ±360 °, got 1e+308"),
    ],
    ids=["quad-position", "quad-attitude", "ugv-position", "ugv-heading"],
)  # fmt: skip
def test_initial_states_out_of_bounds_are_one_line(tmp_path, table, message):
    path = _scenario(tmp_path, table + "\n")
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, message)


def test_initial_states_are_bounded_and_run_without_a_warning_at_their_bounds(tmp_path):
    path = _scenario(tmp_path, "[quadrotor]\nposition_m = [1e6, -1e6, 1e6]\n"
                     "attitude_deg = [360, -360, 360]\n[ugv]\nposition_m = [-1e6, 1e6]\n"
                     "heading_deg = -360\n")  # fmt: skip
    proc = _tandem("run", str(path), "--inprocess", "--quiet", "--duration", "1",
                   "--out", str(tmp_path / "run"), env={**os.environ,
                   "PYTHONWARNINGS": "error"})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    path = _scenario(tmp_path, "[quadrotor]\nposition_m = [1.000001e6, 0, 5]\n")
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run2"))
    _one_line(proc, "quadrotor.position_m: each value must be within ±1e+06 m, got 1000001")


@pytest.mark.parametrize("name", ["a\\u0000b", "two\\nlines", ""], ids=["nul", "newline", "empty"])
def test_a_scenario_name_with_control_characters_is_one_line(tmp_path, name):
    path = _scenario(tmp_path, f'name = "{name}"\n')
    proc = _tandem("run", str(path), "--inprocess", "--out", str(tmp_path / "run"))
    _one_line(proc, "name: must be printable text, no control characters")


@pytest.mark.parametrize(
    ("name", "folder"),
    [("../../x", "x"), ("/etc/cron.d/y", "etc_cron.d_y"), ("..", "scenario"),
     ("landing on a ship", "landing_on_a_ship")],
    ids=["dot-dot", "absolute", "only-dots", "spaces"],
)  # fmt: skip
def test_the_default_run_folder_stays_in_runs(tmp_path, name, folder):
    """The default folder is runs/NAME-TIMESTAMP with NAME the scenario's name made one
    plain folder name: never a path that leaves runs/ (an explicit --out is the user's)."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    path = _scenario(tmp_path, f'name = "{name}"\n[run]\nduration_s = 1\n')
    proc = _tandem("run", str(path), "--inprocess", "--quiet", cwd=work)
    assert proc.returncode == 0, proc.stderr
    made = [p for p in tmp_path.rglob("run.mcap")]
    assert len(made) == 1 and made[0].parent.parent == work / "runs", made
    assert made[0].parent.name.startswith(f"{folder}-")


def _fifo(tmp_path, name: str):
    path = tmp_path / name
    os.mkfifo(path)
    return path


def _big(tmp_path, name: str, n: int = 2 * 1024 * 1024):
    path = tmp_path / name
    path.write_bytes(b"#" * n)
    return path


# option → (the arguments before the file, how the message names it); the SITL options are
# checked before any process starts
_FILE_OPTIONS = {
    "scenario": ((), ""),
    "--gains": (("seed-delay-1s", "--inprocess", "--gains"), "--gains "),
    "--signing-key": (("seed-delay-1s", "--signing-key"), "signing key file "),
    "--zenoh-auth": (("seed-delay-1s", "--zenoh-auth"), "Zenoh auth file "),
    "--zenoh-config": (("seed-delay-1s", "--zenoh-config"), "Zenoh config "),
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["dev-zero", "fifo", "too-large", "folder"])
@pytest.mark.parametrize("option", sorted(_FILE_OPTIONS))
def test_every_file_read_is_a_bounded_regular_file(tmp_path, option, kind):
    """/dev/zero (read until memory ran out), a FIFO (the open blocked for ever), a file
    over its limit, a folder: one line naming the file and why, before anything runs."""
    before, named = _FILE_OPTIONS[option]
    path = {"dev-zero": lambda: "/dev/zero", "fifo": lambda: _fifo(tmp_path, "in.toml"),
            "too-large": lambda: _big(tmp_path, "in.toml"),
            "folder": lambda: tmp_path}[kind]()  # fmt: skip
    why = {"dev-zero": "not a regular file (a character device)",
           "fifo": "not a regular file (a FIFO)", "too-large": "too large: 2097152 bytes, at most",
           "folder": "is a folder, not a file"}[kind]  # fmt: skip
    if option == "scenario" and kind == "folder":
        why = "is a folder, not a file"
    proc = _tandem("run", *before, str(path), "--out", str(tmp_path / "run"), timeout=60)
    _one_line(proc, f"{named}{path}: {why}")
    assert not (tmp_path / "run").exists()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["dev-zero", "fifo", "too-large"])
@pytest.mark.parametrize("option", ["--gains", "--a0"])
def test_the_analysis_commands_read_bounded_regular_files_only(tmp_path, option, kind):
    path = {"dev-zero": lambda: "/dev/zero", "fifo": lambda: _fifo(tmp_path, "m.npy"),
            "too-large": lambda: _big(tmp_path, "m.npy", 17 * 1024 * 1024)}[kind]()  # fmt: skip
    why = {"dev-zero": "not a regular file (a character device)",
           "fifo": "not a regular file (a FIFO)",
           "too-large": "too large: 17825792 bytes"}[kind]  # fmt: skip
    args = ("--gains", str(path)) if option == "--gains" else ("--a0", str(path), "--a1",
                                                                str(path))  # fmt: skip
    proc = _tandem("margin", *args, timeout=60)
    _one_line(proc, f"{option} {path}: {why}")


def test_a_deeply_nested_gains_file_or_zenoh_config_is_one_line(tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_text('{"K": ' + "[" * 100_000 + "]" * 100_000 + "}")
    proc = _tandem("run", "seed-delay-1s", "--inprocess", "--gains", str(gains),
                   "--out", str(tmp_path / "run"))  # fmt: skip
    _one_line(proc, f"--gains {gains}: arrays and objects nested deeper than 32 levels")
    config = tmp_path / "zenoh.json5"  # Zenoh's own parser crashed (SIGSEGV) on this
    config.write_text("{ metadata: " + "[" * 100_000 + "]" * 100_000 + " }")
    config.chmod(0o600)
    proc = _tandem("run", "seed-delay-1s", "--zenoh-config", str(config),
                   "--out", str(tmp_path / "run"))  # fmt: skip
    _one_line(proc, f"Zenoh config {config}: nested deeper than 32 levels")
