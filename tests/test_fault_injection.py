"""Fault injection (issue 10): each reproduction of the issue, against real processes.

Every test starts real `tandem run` processes (lockstep seed-delay-1s, 10 s of sim time
unless said), injects one fault with real UDP sockets, real Zenoh puts or real signals,
and asserts the documented outcome; where a log is written, that it is complete up to
the fault (/quad/state t_s contiguous at the physics step from 0 to its last row). A
test waits for sim time it sees on the run's own Zenoh log key (readiness, no sleeps)
and looks only at its own run's processes (descendants of its launcher, found in
/proc), so the file runs under `pytest -n 2` beside anything.

Reproductions, and where else they are tested:
- one forged datagram to a controller's port: here; the link-level unit tests in
  tests/test_link_interference.py;
- a flood of random and forged datagrams on every UDP port of a run: here (bounded,
  ~12k datagrams; tests/benchmarks/flood.py sends the 100k acceptance figure);
  tests/test_link_interference.py floods a run against a quiet one too;
- SIGTERM, SIGHUP, SIGKILL of `tandem run`: here in lockstep; tests/test_lifetime.py
  in real time, with SIGINT too, and SIGTERM to a process still starting;
- two runs started together with default options: here (different seeds, each against
  its run alone); tests/test_side_by_side.py (same seed, against each other);
- junk on the run's radio tx key: here;
- SIGKILL of one process: here (a log with lines); tests/test_lifetime.py (an empty log);
- bad input (`--delay nan|inf`, `--duration inf` in the SITL, a recorder over a real
  run.mcap, `tandem log info … | head -n 0` through a shell): here; the same through
  --inprocess, and `tandem radio S --loss 0.5` in lockstep, in tests/test_bad_input.py
  (not here: radio impairments in lockstep are being added, and that case may change);
- not here, by their authors: `completed`/`ended_by` in summary.json
  (tests/test_run_outcome.py); read-only output folders and `--gcs 127.0.0.1:99999`
  (tests/test_bad_input.py).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import random
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.comms.bus import BusConfig, decode_rows, open_session
from tandem.comms.mavframe import (
    MSG_TANDEM_QUAD_STATE,
    MSG_TANDEM_UGV_STATE,
    Framer,
    pack_states,
    parse_states,
)
from tandem.sitl.scenario import load_scenario
from tests.conftest import free_tcp_port, free_udp_ports, process_alive, run_processes, udp_ports
from tests.test_link_interference import _Flood, _state_frames

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]
SCENARIO = "seed-delay-1s"
DURATION_S = 10.0
DT_S = load_scenario(SCENARIO).dt_s  # the physics step
STEPS = round(DURATION_S / load_scenario(SCENARIO).control_dt_s)  # control steps of a run
LO = "127.0.0.1"
VEHICLES = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")  # the processes with UDP links
ROLES = ("radio", "recorder", *VEHICLES)
TRAJECTORY = ("/quad/state", "/ugv/state", "/quad/command", "/ugv/command", "/relative")
FLOOD_DATAGRAMS = 12_000  # in CI; tests/benchmarks/flood.py sends 100k
GONE_WITHIN_S = 3.0  # no process of a run is left this long after its launcher's end


# --- helpers ---------------------------------------------------------------------------------


_AUTH_DIR = tempfile.mkdtemp(prefix="tandem-fi-auth-")  # mode 0700; gone at exit
atexit.register(shutil.rmtree, _AUTH_DIR, True)


def _auth_file(run_id: str) -> str:
    """A Zenoh auth file (mode 0600) for a run: its router admits only this user, and the
    test's own client (`Watch`) logs in with it."""
    path = os.path.join(_AUTH_DIR, run_id)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{run_id}:{secrets.token_urlsafe(16)}\n")
    return path


@dataclass(frozen=True)
class Net:
    """Explicit endpoint, ports, run id and Zenoh auth file of a run: a test can reach its
    Zenoh keys, find its processes by their command line, and start the next run on the
    same ports."""

    zport: int
    quad: int
    ugv: int
    gcs: int
    run_id: str
    auth: str  # --zenoh-auth FILE

    @classmethod
    def free(cls) -> Net:
        run_id = f"fi{secrets.token_hex(4)}"
        return cls(free_tcp_port(), *free_udp_ports(3), run_id, _auth_file(run_id))

    @property
    def endpoint(self) -> str:
        return f"tcp/{LO}:{self.zport}"

    def args(self) -> list[str]:
        return ["--zenoh", self.endpoint, "--ports", f"{self.quad},{self.ugv}",
                "--gcs", f"{LO}:{self.gcs}", "--run-id", self.run_id,
                "--zenoh-auth", self.auth]  # fmt: skip

    def key(self, rest: str) -> str:
        return f"tandem/{self.run_id}/{rest}"  # comms/keys.py, docs/wire-protocol.md


class Run:
    """`tandem run SCENARIO` in its own session; stdout and stderr in files beside out."""

    def __init__(self, out: Path, *extra: str, duration_s: float = DURATION_S,
                 env: dict | None = None) -> None:  # fmt: skip
        self.out = out
        self.err_path = out.with_name(out.name + ".stderr")
        cmd = [*TANDEM, "run", SCENARIO, "--duration", f"{duration_s:g}", "--out", str(out),
               "--quiet", "--json", *extra]  # fmt: skip
        with open(self.err_path, "w") as err, open(out.with_name(out.name + ".json"), "w") as so:
            self.proc = subprocess.Popen(cmd, stdout=so, stderr=err, start_new_session=True,
                                         env={**os.environ, **(env or {})})  # fmt: skip
        self.t0 = time.monotonic()
        self.seen: dict[str, tuple[int, int]] = {}  # role -> (pid, start ticks)

    def finish(self, timeout_s: float = 90.0) -> int:
        """Its exit status, once it ended by itself (its group killed after timeout_s)."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.cleanup()
            pytest.fail(f"tandem run did not end within {timeout_s:g} s: {self.stderr()[-2000:]}")

    def cleanup(self) -> None:
        """SIGKILL its group and every process of the run seen and still there; reap it."""
        if self.proc.poll() is None:
            self.children()
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        for pid, start in self.seen.values():
            if process_alive(pid, start):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        self.proc.wait()

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def summary(self) -> dict:
        return json.loads(self.out.with_name(self.out.name + ".json").read_text())

    def rows(self) -> dict[str, np.ndarray]:
        return read_log(self.out / "run.mcap").rows

    def children(self) -> dict[str, tuple[int, int]]:
        """role -> (pid, start ticks) of the run's six processes (descendants of the
        launcher, whose command line is `... -m tandem.sitl.cli ROLE ...`)."""
        found = {}
        for pid, (start, cmd) in run_processes(self.proc.pid).items():
            role = cmd[cmd.index("tandem.sitl.cli") + 1] if "tandem.sitl.cli" in cmd else None
            if role in ROLES:
                found[role] = (pid, start)
        self.seen.update(found)
        return found


@contextlib.contextmanager
def started(out: Path, *extra: str, **kw):
    """A Run, ended with every process of it seen whatever happened."""
    run = Run(out, *extra, **kw)
    try:
        yield run
    finally:
        run.cleanup()


class Watch:
    """A Zenoh client of the run's router: the newest /quad/state sim time the run has
    published, the processes' done messages, and the first radio tx message of each
    vehicle (for forging). Opened after the run started (the client waits for the router)."""

    def __init__(self, net: Net) -> None:
        self.net = net
        self.t_s = -1.0
        self.done: dict[str, dict] = {}
        self.tx: dict[str, bytes] = {}
        self.lock = threading.Lock()
        self.session = open_session(BusConfig(endpoint=net.endpoint, auth_file=net.auth))
        ncols = len(TOPICS["/quad/state"].columns)
        self.subs = [
            self.session.declare_subscriber(net.key("log/quad/state"),
                                            lambda s: self._time(s, ncols)),
            self.session.declare_subscriber(net.key("ctl/done/*"), self._done),
            self.session.declare_subscriber(net.key("radio/tx/*"), self._tx),
        ]  # fmt: skip

    def _time(self, sample, ncols: int) -> None:
        rows = decode_rows(sample.payload.to_bytes(), ncols)
        if rows is not None and len(rows):
            with self.lock:
                self.t_s = max(self.t_s, float(rows[-1, 0]))

    def _done(self, sample) -> None:
        with contextlib.suppress(ValueError):
            self.done[str(sample.key_expr).rsplit("/", 1)[1]] = json.loads(
                sample.payload.to_bytes()
            )

    def _tx(self, sample) -> None:
        self.tx.setdefault(str(sample.key_expr).rsplit("/", 1)[1], sample.payload.to_bytes())

    def wait(self, cond, what: str, run: Run, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if run.proc.poll() is not None:
                pytest.fail(f"the run ended ({run.proc.returncode}) before {what}: "
                            f"{run.stderr()[-2000:]}")  # fmt: skip
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
            time.sleep(0.005)

    def wait_sim_time(self, t_s: float, run: Run) -> float:
        self.wait(lambda: self.t_s >= t_s, f"sim time {t_s:g} s", run)
        return self.t_s

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()

    def __enter__(self) -> Watch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def assert_complete(rows: dict[str, np.ndarray], at_least_s: float = 0.0) -> np.ndarray:
    """Every physics step from 0 to the last row of /quad/state is in the log."""
    t = rows["/quad/state"][:, 0]
    assert len(t) > 0 and t[-1] >= at_least_s - 1e-9, (len(t), t[-1:])
    np.testing.assert_allclose(t, np.arange(len(t)) * DT_S, rtol=0, atol=1e-9)
    return t


def assert_same_trajectory(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for topic in TRAJECTORY:
        assert a[topic].shape == b[topic].shape, topic
        assert a[topic].tobytes() == b[topic].tobytes(), topic  # bit-identical


def assert_all_gone(procs: dict[str, tuple[int, int]], net: Net, since: float) -> float:
    """Wait until no process of the run is left (its known pids, and any process with its
    run id on the command line); fail if one is still there GONE_WITHIN_S after `since`."""

    def left() -> list[str]:
        out = [f"{r} {p}" for r, (p, s) in procs.items() if process_alive(p, s)]
        for pid in filter(str.isdigit, os.listdir("/proc")):
            with contextlib.suppress(OSError):
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                if net.run_id.encode() in cmd and process_alive(int(pid), _start(int(pid))):
                    out.append(f"{pid} {b' '.join(cmd[:4]).decode()}")
        return sorted(set(out))

    while (still := left()) and time.monotonic() - since < GONE_WITHIN_S:
        time.sleep(0.02)
    assert not still, f"left {GONE_WITHIN_S:g} s after the launcher's end: {still}"
    return time.monotonic() - since


def _start(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])


@dataclass(frozen=True)
class Quiet:
    rows: dict[str, np.ndarray]
    log: Path


@pytest.fixture(scope="module")
def quiet(tmp_path_factory) -> Quiet:
    """The undisturbed run (default options) every disturbed run is compared with."""
    out = tmp_path_factory.mktemp("quiet") / "run"
    with started(out) as run:
        assert run.finish() == 0, run.stderr()[-3000:]
    rows = run.rows()
    assert_complete(rows, DURATION_S)
    return Quiet(rows, out / "run.mcap")


# --- the reproductions -----------------------------------------------------------------------


def test_one_forged_datagram_to_a_controller_changes_nothing(quiet, tmp_path):
    """ATTITUDE + LOCAL_POSITION_NED + EXTENDED_SYS_STATE with sysid 2, as the UGV's sim
    would send them (a step ahead), from a stranger's socket to ugv-ctrl's port."""
    net = Net.free()
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        t_sent = w.wait_sim_time(2.0, run)
        ctrl_pid, _ = run.children()["ugv-ctrl"]
        (port,) = udp_ports([ctrl_pid])  # its one link socket
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            t_ms = round(1000 * t_sent) + 500
            stranger.sendto(_state_frames(Framer(2, 1), t_ms, north=-60.0), (LO, port))
        assert run.finish() == 0, run.stderr()[-3000:]
    rows = run.rows()
    assert_complete(rows, DURATION_S)
    assert_same_trajectory(rows, quiet.rows)
    counters = rows["/mavlink"]  # t, process, tx, rx, rx_bad, rx_stale, rx_foreign
    last = {int(p): counters[counters[:, 1] == p][-1] for p in (1, 2, 3, 4)}
    assert last[4][6] == 1  # ugv-ctrl: the one datagram arrived, counted foreign, dropped
    assert all(last[p][6] == 0 for p in (1, 2, 3))


def test_a_flood_on_every_udp_port_of_a_run_changes_nothing(quiet, tmp_path):
    """Random bytes and forged frames (right and wrong ids) on the two sim links, the two
    GCS endpoints and the controllers' ephemeral ports (the run's own sockets), from the
    moment the links are up until FLOOD_DATAGRAMS are sent."""
    net = Net.free()
    flood = _Flood([], total=FLOOD_DATAGRAMS)
    try:
        with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
            w.wait_sim_time(0.5, run)  # every link is up: each socket of the run exists
            vehicles = [pid for role, (pid, _) in run.children().items() if role in VEHICLES]
            flood.targets |= set(udp_ports(vehicles))
            flood.session = run.proc.pid  # rescans its descendants' UDP sockets
            flood.start()
            code = run.finish()
            w.wait(lambda: len(w.done) >= 6, "every process's done message", run, 10)
            done = dict(w.done)
    finally:
        flood.stop.set()
        if flood.is_alive():
            flood.join(5)
    assert code == 0, run.stderr()[-3000:]
    assert flood.sent >= FLOOD_DATAGRAMS // 2, f"only {flood.sent} datagrams sent"
    assert len(flood.targets) >= 6, flood.targets  # 2 sim links, 2 GCS endpoints, 2 ctrls
    rows = run.rows()
    assert_complete(rows, DURATION_S)
    assert_same_trajectory(rows, quiet.rows)
    for name in ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl"):
        assert done[name]["counters"]["rx_foreign"] > 0, (name, done[name]["counters"])
    for name in ("quad-sim", "ugv-sim"):  # the GCS endpoints read theirs, bounded
        gcs = done[name]["gcs"]
        # a GCS may be anyone: what parses is answered, the rest counted and dropped
        assert gcs["rx_datagrams"] > 0 and gcs["rx_bad"] + gcs["rx_foreign"] > 0, (name, gcs)
    print(f"{flood.sent} datagrams to {len(flood.targets)} ports; "
          f"{json.dumps({n: d.get('counters') for n, d in done.items()})}")  # fmt: skip


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGKILL],
                         ids=["TERM", "HUP", "KILL"])  # fmt: skip
def test_a_signalled_launcher_leaves_no_process_and_the_next_run_starts_at_once(tmp_path, sig):
    net = Net.free()
    with started(tmp_path / "first", *net.args(), duration_s=60.0) as run:
        with Watch(net) as w:
            t_seen = w.wait_sim_time(2.0, run)
        procs = run.children()
        assert sorted(procs) == sorted(ROLES), procs
        t_sig = time.monotonic()
        os.kill(run.proc.pid, sig)
        code = run.proc.wait(timeout=15)
        assert_all_gone(procs, net, t_sig)
    if sig == signal.SIGKILL:
        assert code == -signal.SIGKILL
    else:
        assert code == 128 + sig, run.stderr()
        assert f"stopped by {signal.Signals(sig).name}" in run.stderr()
    assert_complete(run.rows(), t_seen)  # the recorder closed it, every step up to the end
    # the next run on the very same endpoint, ports and run id: nothing holds them
    with started(tmp_path / "next", *net.args(), duration_s=2.0) as nxt:
        assert nxt.finish(60) == 0, nxt.stderr()[-3000:]
    assert time.monotonic() - nxt.t0 < 30
    assert_complete(nxt.rows(), 2.0)


def test_two_default_runs_at_once_each_give_what_it_gives_alone(quiet, tmp_path):
    """Default options (free ports, random run ids), two seeds: crosstalk between the runs
    would mix their samples; each equals its own run alone (seed 1: `quiet`)."""
    with started(tmp_path / "a") as a, started(tmp_path / "b", "--seed", "2") as b:
        assert a.finish() == 0, a.stderr()[-3000:]
        assert b.finish() == 0, b.stderr()[-3000:]
    with started(tmp_path / "b-alone", "--seed", "2") as alone:
        assert alone.finish() == 0, alone.stderr()[-3000:]
    assert_same_trajectory(a.rows(), quiet.rows)
    assert_same_trajectory(b.rows(), alone.rows())
    assert a.rows()["/quad/state"].tobytes() != b.rows()["/quad/state"].tobytes()
    for run in (a, b):
        assert_complete(run.rows(), DURATION_S)
        # no stranger's samples (at most its own; once under load the radio's count, taken
        # when both controllers' done messages are in, missed a last batch of 100)
        assert run.summary()["radio_counts"]["delivered"] <= 2 * STEPS


def _radio_junk(real_quad: bytes, real_ugv: bytes, n: int, rng: random.Random) -> list[bytes]:
    """n messages for the quadrotor's tx key: random bytes, nothing, cut and corrupted
    real frames, a real sample under another sysid, the UGV's message, junk around a
    frame, and the first half of the run's first real message (a replay of samples
    long used: its whole frames are valid)."""
    (_, _, compid, sample), *_ = parse_states(real_quad)
    (_, _, _, ugv_sample), *_ = parse_states(real_ugv)
    frame = pack_states(MSG_TANDEM_QUAD_STATE, [sample], 1, compid)
    bad_crc = frame[:-1] + bytes([frame[-1] ^ 0xFF])
    kinds = [
        lambda: rng.randbytes(rng.randrange(1, 600)),
        lambda: b"",
        lambda: frame[: rng.randrange(1, len(frame))],
        lambda: bad_crc,
        lambda: pack_states(MSG_TANDEM_QUAD_STATE, [sample], 9, compid),
        lambda: pack_states(MSG_TANDEM_UGV_STATE, [ugv_sample], 2, compid),
        lambda: rng.randbytes(7) + bad_crc + b"\xfd" + rng.randbytes(3),
        lambda: real_quad[: len(real_quad) // 2 + 1],
    ]
    return [kinds[i % len(kinds)]() for i in range(n)]


def test_junk_on_the_radio_tx_key_is_dropped_and_the_run_completes(quiet, tmp_path):
    net = Net.free()
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        w.wait(lambda: {"quad", "ugv"} <= set(w.tx), "radio tx messages", run)
        w.wait_sim_time(2.0, run)
        junk = _radio_junk(w.tx["quad"], w.tx["ugv"], 200, random.Random(10))
        replayed = sum(1 for m in junk for msgid, sysid, _, _ in parse_states(m)
                       if (msgid, sysid) == (MSG_TANDEM_QUAD_STATE, 1))  # fmt: skip
        for data in junk:  # BLOCK: none of the 200 is dropped on our side
            w.session.put(net.key("radio/tx/quad"), data,
                          congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        assert run.finish() == 0, run.stderr()[-3000:]
        w.wait(lambda: "radio" in w.done, "the radio's done message", run, 10)
    rows = run.rows()
    assert_complete(rows, DURATION_S)
    assert_same_trajectory(rows, quiet.rows)
    frames = w.done["radio"]["frames"]["quad"]
    assert frames["foreign"] >= 50 and frames["malformed"] >= 50 and frames["junk_bytes"] > 0
    assert w.done["radio"]["frames"]["empty_messages"] == 25
    # no junk frame was passed on but the replayed ones (ugv-ctrl drops them as long used);
    # `<=`: see the two-runs test on the radio's count of a run's last batch
    assert replayed > 0
    assert 2 * STEPS < run.summary()["radio_counts"]["delivered"] <= 2 * STEPS + replayed


def test_a_killed_process_is_named_with_its_signal_and_its_last_log_lines(tmp_path):
    """PYTHONPROFILEIMPORTTIME makes every process write its imports on stderr (into its
    log): the launcher quotes the end of the killed one's."""
    net = Net.free()
    with started(tmp_path / "run", *net.args(), duration_s=60.0,
                 env={"PYTHONPROFILEIMPORTTIME": "1"}) as run:  # fmt: skip
        with Watch(net) as w:
            t_seen = w.wait_sim_time(2.0, run)
        procs = run.children()
        pid, _ = procs["ugv-ctrl"]
        os.kill(pid, signal.SIGKILL)
        code = run.proc.wait(timeout=30)
        assert_all_gone(procs, net, time.monotonic())
    assert code == 1
    err = run.stderr()
    log = run.out / "logs" / "ugv-ctrl.log"
    head = f"tandem run: ugv-ctrl was killed by SIGKILL; last lines of {log}:"
    assert head in err, err[-3000:]
    tail = err.split(head + "\n", 1)[1].splitlines()
    lines = log.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    assert lines, f"{log} is empty"
    assert tail[:8] == ["    " + ln for ln in lines[-8:]], (tail[:8], lines[-8:])
    assert "[]" not in err
    assert_complete(run.rows(), t_seen)


# --- bad input: one line, exit 2 (141 for a closed pipe), no traceback -----------------------


def _one_line_exit_2(proc: subprocess.CompletedProcess, message: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


@pytest.mark.parametrize(("args", "message"), [
    (("--delay", "nan"), "--delay: must be a finite number of seconds"),
    (("--delay", "inf"), "--delay: must be a finite number of seconds"),
    (("--duration", "inf"), "--duration: must be a finite number of seconds"),
], ids=["delay-nan", "delay-inf", "duration-inf"])  # fmt: skip
def test_a_non_finite_time_for_the_sitl_is_one_line(tmp_path, args, message):
    out = tmp_path / "run"
    proc = subprocess.run([*TANDEM, "run", SCENARIO, "--out", str(out), *args],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    _one_line_exit_2(proc, message)
    assert not out.exists()  # nothing started


def test_a_recorder_over_a_real_log_is_one_line_and_keeps_it(quiet, tmp_path):
    shutil.copy(quiet.log, tmp_path / "run.mcap")
    before = (tmp_path / "run.mcap").read_bytes()
    proc = subprocess.run([*TANDEM, "recorder", SCENARIO, "--out", str(tmp_path),
                           "--zenoh", f"tcp/{LO}:{free_tcp_port()}"],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    _one_line_exit_2(proc, "already exists (use --force to overwrite it)")
    assert (tmp_path / "run.mcap").read_bytes() == before


def test_log_info_into_a_closed_pipe_is_quiet(quiet):
    # head -n 0 exits at once: the pipe is closed before the first line is written
    info = shlex.join([*TANDEM, "log", "info", str(quiet.log)])
    script = f'{info} | head -n 0; echo "status ${{PIPESTATUS[0]}}" >&2'
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60,
                          check=False)  # fmt: skip
    assert proc.stderr == "status 141\n" and proc.stdout == ""


def test_forged_samples_for_far_steps_are_counted_not_held(quiet, tmp_path):
    """CRC-valid samples of the quadrotor for steps no peer can have reached, put straight
    on the UGV's delivery key by a client with the run's secret: ugv-ctrl counts and drops
    them (its memory stays bounded: a held one would stay for the whole run) and the run
    is the one it is alone."""
    net = Net.free()
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        w.wait(lambda: "quad" in w.tx, "a radio tx message", run)
        w.wait_sim_time(1.0, run)
        (msgid, sysid, compid, fields), *_ = parse_states(w.tx["quad"])
        far = [(fields[0], 2_000_000_000 + k, *fields[2:]) for k in range(2000)]
        for k in range(0, len(far), 100):
            w.session.put(net.key("radio/rx/ugv"), pack_states(msgid, far[k : k + 100], sysid,
                          compid), congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        assert run.finish() == 0, run.stderr()[-3000:]
        w.wait(lambda: "ugv-ctrl" in w.done, "ugv-ctrl's done message", run, 10)
    assert w.done["ugv-ctrl"]["radio_future"] == 2000
    assert_complete(run.rows(), DURATION_S)
    assert_same_trajectory(run.rows(), quiet.rows)


def test_garbage_ugv_truth_rows_are_dropped_by_the_quad_sim(quiet, tmp_path):
    """Rows on /ugv/state that cannot be the UGV's (t_s NaN, negative, a day ahead or 1e308;
    a pose that is NaN),
    put by a client with the run's secret: quad-sim (which reads the UGV's true pose for
    the deck contact) drops and counts them instead of crashing or keeping them; the
    quadrotor's trajectory is the one it is alone."""
    net = Net.free()
    ncols = len(TOPICS["/ugv/state"].columns)
    bad = np.zeros((500, ncols))
    bad[:100, 0] = np.nan
    bad[100:200, 0] = -1.0
    bad[200:300, 0] = 86_400.0 + np.arange(100)  # far ahead: never the UGV's next poses
    bad[300:400, 0] = 1e308  # (t / dt overflowed)
    bad[400:, 0] = 2.0 + 0.001 * np.arange(100)  # steps to come, with a pose that is NaN
    bad[400:, 1] = np.nan
    with started(tmp_path / "run", *net.args()) as run, Watch(net) as w:
        w.wait_sim_time(1.0, run)
        for k in range(0, len(bad), 50):
            w.session.put(net.key("log/ugv/state"), bad[k : k + 50].tobytes(),
                          congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        assert run.finish() == 0, run.stderr()[-3000:]
        w.wait(lambda: "quad-sim" in w.done, "quad-sim's done message", run, 10)
    assert w.done["quad-sim"]["ugv_truth_rejected"] == 500
    rows = run.rows()
    assert rows["/quad/state"].tobytes() == quiet.rows["/quad/state"].tobytes()
