"""`tandem run` for the SITL: start the process table on loopback, supervise, stop.

Each process runs in its own process group with its stdout read by a thread
(READY and PROGRESS lines) and its stderr kept in DIR/logs/NAME.log. All are
started at once; each waits for what it depends on by itself. A progress callback
gets the quad-sim's sim time. A process that dies is named with its exit status or
the signal that killed it, and the last lines of its log (or that its log is empty).

Lifetime: no process outlives its run.
- At the end, on a failure, or on SIGINT, SIGTERM or SIGHUP to the launcher, every
  process gets SIGINT (each flushes and closes what it writes, so run.mcap keeps its
  footer), is waited for up to GRACE_S, then SIGKILLed, and reaped. A signal is
  `LaunchStopped` (a KeyboardInterrupt) to the caller; a second signal during the stop
  cuts the grace period short.
- If the launcher dies without stopping them (SIGKILL, a crash), each process ends by
  itself within 2 s (`tandem.sitl.procs.common.bind_to_launcher`): on Linux the kernel
  sends it SIGTERM (PR_SET_PDEATHSIG, set by the process itself at its start from
  $TANDEM_LAUNCHER_PID, rather than in a `preexec_fn`, which is unsafe with the
  launcher's reader threads running), and everywhere it watches the read end of a
  "lifeline" pipe ($TANDEM_LIFELINE_FD) whose write end only the launcher holds: the
  launcher's death closes it, the process reads EOF and stops, with a 1.5 s deadline.

How the run ended: before it stops anything, the launcher tells the recorder why, one
JSON line on the recorder's outcome pipe ($TANDEM_OUTCOME_FD,
`tandem.sitl.procs.common.watch_launcher_word`): {"ended_by": "process_died:NAME",
"detail": "NAME was killed by SIGKILL"} for a process it saw die (any exit status but 0),
{"ended_by": "interrupted", "detail": "tandem run got SIGTERM"} for a signal,
"not_ready:NAME" for a process that was not ready within READY_TIMEOUT_S. The same
facts are on the exception (`LaunchError.ended_by`, `LaunchStopped`). The stop then goes
in stages, so that the recorder gets every row the others flush when they stop: first
the vehicle processes (SIGINT, GRACE_S, SIGKILL), then the recorder, which ends by itself
once it has seen them go (it is given GRACE_S for that, then SIGINT, GRACE_S, SIGKILL),
then the radio, which hosts the Zenoh endpoint everyone talks through (SIGINT, GRACE_S,
SIGKILL). A second signal skips the waits.

The Zenoh bus is authenticated by default: unless the options name an auth file
(`--zenoh-auth`) or a Zenoh configuration that sets its own (`--zenoh-config`: the
router's dictionary file and the processes' user and password), `launch`
writes a per-run secret (`RunSecret`: a random user and password, `secrets`) to a file
of mode 0600 in a fresh directory of mode 0700 under $XDG_RUNTIME_DIR (else the
temporary directory), hands it to every process
(`SitlOptions.zenoh_auth`, i.e. `--zenoh-auth FILE`: the radio's router admits only that
user, every other process logs in with it) and removes the directory when the run ends,
however it ends (the same `finally` that stops the processes; only a SIGKILL of the
launcher leaves it, readable by its user alone, for a run whose processes end by
themselves: the next `tandem run` of that user deletes it, once no launcher holds its
lock, `RunSecret`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import re
import secrets
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tandem.comms.errors import CommsError
from tandem.comms.simlink import INHERITED_UDP_ENV, bind_udp, inherited_udp_spec
from tandem.sitl.deploy.process_table import ProcessSpec, process_table
from tandem.sitl.procs.common import (
    EXIT_CUT_SHORT,
    EXIT_OVERLOADED,
    EXIT_PEER_SILENT,
    LAUNCHER_PID_ENV,
    LIFELINE_FD_ENV,
    LINK_KEY_ENV,
    OUTCOME_FD_ENV,
)
from tandem.sitl.procs.options import SitlOptions
from tandem.sitl.procs.priority import fifo_refusal, rt_priority

__all__ = ["LaunchError", "LaunchStopped", "RunSecret", "launch"]

READY_TIMEOUT_S = 60.0
GRACE_S = 5.0
# A process stopped (SIGSTOP, a debugger: state T) this long ends the run, named as hung;
# under the processes' own waits for each other (--peer-timeout, 20 s), so the stopped
# process is blamed, not the first one that gave up waiting for it.
STOPPED_LIMIT_S = 10.0
# Once the vehicle processes have ended, the recorder has this long to finish (draining,
# the summary, the footer), plus RECORDER_FINISH_PER_S for each second of sim time.
RECORDER_FINISH_S = 60.0
RECORDER_FINISH_PER_S = 0.01


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class LaunchError(RuntimeError):
    """A SITL process failed; the message names it, its status and its last lines.

    ended_by: "process_died:NAME", or "not_ready:NAME" (NAME was not ready within
    READY_TIMEOUT_S); detail: "NAME was killed by SIGKILL".
    """

    def __init__(self, message: str, ended_by: str | None = None, detail: str | None = None):
        super().__init__(message)
        self.ended_by = ended_by
        self.detail = detail


class LaunchStopped(KeyboardInterrupt):
    """The launcher got SIGINT, SIGTERM or SIGHUP; every process was stopped and reaped."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum
        self.ended_by = "interrupted"
        self.detail = f"tandem run got {signal_name(signum)}"


def signal_name(signum: int) -> str:
    """SIGTERM for 15, and so on."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_status(code: int) -> str:
    """How a process ended, from its Popen returncode: "exited with status 1",
    "was killed by SIGKILL"."""
    if code < 0:
        return f"was killed by {signal_name(-code)}"
    return f"exited with status {code}"


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    log_path: Path
    ready: threading.Event = field(default_factory=threading.Event)
    sim_time_s: float = 0.0

    def read_stdout(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("READY"):
                self.ready.set()
            elif line.startswith("PROGRESS"):
                with contextlib.suppress(IndexError, ValueError):
                    self.sim_time_s = float(line.split()[1])

    def last_lines(self, n: int = 8) -> str:
        """The end of the process's log, introduced; or that the log is empty."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError as exc:
            return f"its log {self.log_path} cannot be read ({exc.strerror})"
        while lines and not lines[-1].strip():
            lines.pop()
        if not lines:
            return f"its log {self.log_path} is empty"
        tail = "\n".join("    " + ln for ln in lines[-n:])
        return f"last lines of {self.log_path}:\n{tail}"


def _start(
    spec: ProcessSpec, log_dir: Path, lifeline: int, outcome: int,
    link_key: Path | None = None, link_sock: socket.socket | None = None,
) -> _Child:  # fmt: skip
    log_path = log_dir / f"{spec.name}.log"
    err = open(log_path, "w")  # noqa: SIM115 (the child owns it; closed at reap)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(LINK_KEY_ENV, None)
    env.pop(INHERITED_UDP_ENV, None)
    if link_key is not None and spec.name in VEHICLES:  # the handshake of their links
        env[LINK_KEY_ENV] = str(link_key)
    env[LAUNCHER_PID_ENV] = str(os.getpid())
    env[LIFELINE_FD_ENV] = str(lifeline)
    fds: tuple[int, ...] = (lifeline,)
    if spec.name == "recorder":  # only the recorder hears how the run ended
        env[OUTCOME_FD_ENV] = str(outcome)
        fds = (lifeline, outcome)
    if link_sock is not None:  # a sim: its link port, bound here (`_bind_link_ports`)
        env[INHERITED_UDP_ENV] = inherited_udp_spec(link_sock)
        fds = (*fds, link_sock.fileno())
    proc = subprocess.Popen(
        spec.command(), stdout=subprocess.PIPE, stderr=err, text=True, env=env,
        start_new_session=True, pass_fds=fds,
    )  # fmt: skip
    err.close()
    _pin(spec.name, proc.pid)
    child = _Child(spec, proc, log_path)
    threading.Thread(target=child.read_stdout, daemon=True).start()
    return child


def _pin(name: str, pid: int) -> None:
    """Keep each sim with its controller on one CPU (the quadrotor pair on the first,
    the UGV pair on the second), radio and recorder free.

    A lockstep pair takes turns, so sharing a CPU costs it nothing, while waking a
    peer on another CPU costs an inter-processor interrupt: on this 2-core VM that
    made each UDP send cost ~90 µs instead of a few.
    """
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        return
    pair = {"quad-sim": 0, "quad-ctrl": 0, "ugv-sim": 1, "ugv-ctrl": 1}.get(name)
    if pair is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(pid, {cpus[pair]})


def _stopped(child: _Child) -> bool:
    """Whether the child is stopped (SIGSTOP, SIGTSTP, a tracer: /proc state T or t)."""
    try:
        stat = Path(f"/proc/{child.proc.pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[:1] in (["T"], ["t"])


class _Watch:
    """The launcher's deadlines on its children: one stopped for STOPPED_LIMIT_S, a recorder
    that does not finish after the vehicles' end. `check` raises the LaunchError naming the
    process; a child that failed while another is stopped is blamed on the stopped one."""

    def __init__(self, children: dict[str, _Child], duration_s: float) -> None:
        self.children = children
        self.since: dict[str, float] = {}  # name -> when it was first seen stopped
        self.vehicles_done_at: float | None = None
        self.finish_s = RECORDER_FINISH_S + RECORDER_FINISH_PER_S * duration_s

    def check(self, vehicles: list[_Child] | None = None) -> None:
        """Raise for a deadline missed; vehicles: the vehicle processes, once all are ready
        (None: still starting, no recorder deadline yet)."""
        now = time.monotonic()
        for c in self.children.values():
            if c.proc.poll() is None and _stopped(c):
                self.since.setdefault(c.spec.name, now)
            else:
                self.since.pop(c.spec.name, None)
        for name, since in self.since.items():
            if now - since >= STOPPED_LIMIT_S:
                raise _hung(self.children[name], f"was stopped (state T) for "
                            f"{STOPPED_LIMIT_S:g} s")  # fmt: skip
        for c in self.children.values():
            if _failed(c):
                if self.since:  # the stopped one is the cause: the others gave up on it
                    name = next(iter(self.since))
                    raise _hung(self.children[name], f"was stopped (state T); {c.spec.name} "
                                f"then {exit_status(c.proc.returncode)}")  # fmt: skip
                raise _died(c)
        if vehicles is None:
            return
        if self.vehicles_done_at is None and all(c.proc.poll() is not None for c in vehicles):
            self.vehicles_done_at = now
        recorder = self.children["recorder"]
        if (self.vehicles_done_at is not None and recorder.proc.poll() is None
                and now - self.vehicles_done_at > self.finish_s):  # fmt: skip
            raise _hung(recorder, f"did not finish within {self.finish_s:g} s of the "
                        "vehicle processes' end")  # fmt: skip


def _hung(child: _Child, how: str) -> LaunchError:
    name = child.spec.name
    return LaunchError(f"{name} {how}; {child.last_lines()}",
                       ended_by=f"process_hung:{name}", detail=f"{name} {how}")  # fmt: skip


def _failed(child: _Child) -> bool:
    """Whether the child has ended with a failure: any status but 0, except the recorder's
    EXIT_CUT_SHORT (it wrote the log of a run cut short: its summary says how)."""
    code = child.proc.poll()
    if code is None or code == 0:
        return False
    return not (child.spec.name == "recorder" and code == EXIT_CUT_SHORT)


def _died(child: _Child) -> LaunchError:
    name, code = child.spec.name, child.proc.returncode
    how = exit_status(code)
    if code == EXIT_PEER_SILENT and name in ("quad-sim", "ugv-sim"):
        how = f"ended the run: a peer went silent ({how})"
    elif code == EXIT_OVERLOADED and name in ("quad-sim", "ugv-sim"):
        how = f"ended the run: it could not keep up with the wall clock ({how})"
    return LaunchError(f"{name} {how}; {child.last_lines()}",
                       ended_by=f"process_died:{name}", detail=f"{name} {how}")  # fmt: skip


def _tell(fd: int, exc: LaunchError | LaunchStopped) -> None:
    """Tell the recorder how the run ended (one JSON line on its outcome pipe)."""
    if fd < 0 or exc.ended_by is None:
        return
    line = json.dumps({"ended_by": exc.ended_by, "detail": exc.detail}) + "\n"
    with contextlib.suppress(OSError):  # the recorder is gone: nobody to tell
        os.write(fd, line.encode())


class _Signals:
    """SIGINT, SIGTERM and SIGHUP while the run goes: the first raises LaunchStopped (the
    `finally` then stops the run); one during the stop sets `hurry` (no grace left)."""

    def __init__(self) -> None:
        self.hurry = threading.Event()
        self.stopping = False
        self.saved: dict[int, object] = {}

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self.saved[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)

    def _handler(self, signum, frame) -> None:
        if self.stopping:
            self.hurry.set()
            return
        self.stopping = True
        raise LaunchStopped(signum)


class RunSecret:
    """A run's Zenoh user/password, in `DIR/zenoh-auth` (DIR of mode 0700, the file 0600).

    `create()` writes it; `remove()` deletes DIR (idempotent, and safe to call when
    `create` was cut short: DIR's name is chosen, and kept, before DIR exists). DIR's name
    carries the launcher's pid (`tandem-zenoh-PID-RANDOM`) and the launcher holds an
    exclusive `flock` on DIR from just after it made DIR until it removes it (the kernel
    drops it when the launcher dies, and no child inherits it). `create` first deletes
    this user's directories that only a SIGKILL of a launcher leaves: of this user (owner,
    not a symbolic link), whose pid no longer runs here and whose lock nobody holds (a
    launcher in another pid namespace sharing the directory holds its lock). A directory
    swept in the instant between a launcher's `mkdir` and its `flock` makes that launcher
    fail to write its file: a one-line LaunchError, never a run without its secret.
    """

    FILE = "zenoh-auth"
    LINK_KEY_FILE = "link-key"  # the sims' and controllers' handshake key (simlink)
    PREFIX = "tandem-zenoh-"
    _NAME = re.compile(r"tandem-zenoh-(\d{1,9})-[0-9a-f]{16}")

    def __init__(self) -> None:
        self.dir: Path | None = None
        self._lock_fd = -1

    @staticmethod
    def base_dir() -> Path:
        """$XDG_RUNTIME_DIR (a per-user tmpfs) if it is a directory of this user that no
        one else may write (as the XDG spec requires), else the temp dir."""
        runtime = os.environ.get("XDG_RUNTIME_DIR", "")
        if runtime:
            with contextlib.suppress(OSError):
                st = os.stat(runtime)
                if (stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid()
                        and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)):  # fmt: skip
                    return Path(runtime)
        return Path(tempfile.gettempdir())

    def ensure_dir(self) -> Path:
        """The run's directory (mode 0700), made and locked at the first call."""
        if self.dir is None:
            base = self.base_dir()
            self.sweep(base)
            self.dir = base / f"{self.PREFIX}{os.getpid()}-{secrets.token_hex(8)}"
            os.mkdir(self.dir, 0o700)  # fails if it exists: never someone else's directory
            self._lock_fd = os.open(self.dir, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return self.dir

    def _write(self, name: str, text: str) -> Path:
        path = self.ensure_dir() / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return path

    def create(self) -> Path:
        """Write a fresh secret (one `user:password` line); return the file's path.
        OSError if the directory or the file cannot be made."""
        user, password = f"tandem-{secrets.token_hex(4)}", secrets.token_urlsafe(24)
        return self._write(self.FILE, f"{user}:{password}\n")

    def create_link_key(self) -> Path:
        """Write a fresh passphrase for the sim<->controller handshake (LINK_KEY_FILE)."""
        return self._write(self.LINK_KEY_FILE, secrets.token_urlsafe(32) + "\n")

    def remove(self) -> None:
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    @classmethod
    def sweep(cls, base: Path) -> list[str]:
        """Delete this user's secret directories under base that no launcher holds (the
        class docstring); return the names deleted."""
        gone: list[str] = []
        try:
            entries = list(os.scandir(base))
        except OSError:
            return gone
        for entry in entries:
            m = cls._NAME.fullmatch(entry.name)
            if m is None or _pid_runs(int(m[1])):
                continue
            try:  # O_NOFOLLOW: a symbolic link of that name is not followed, nor deleted
                fd = os.open(entry.path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
            except OSError:
                continue
            try:
                if os.fstat(fd).st_uid != os.getuid():
                    continue
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    continue  # its launcher holds it
                shutil.rmtree(entry.path, ignore_errors=True)  # (never follows a link)
                gone.append(entry.name)
            finally:
                os.close(fd)
        return gone


def _pid_runs(pid: int) -> bool:
    """Whether a process with this pid runs (in this pid namespace); a pid we may not
    signal runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return pid > 0


def _with_secret(opts: SitlOptions, secret: RunSecret) -> SitlOptions:
    """opts with a per-run auth file, unless they name one (`--zenoh-auth`) or their Zenoh
    configuration (`--zenoh-config`) sets the whole of its own user/password
    authentication (the router's dictionary file and the user and password every process
    logs in with; a part of it is overridden by the per-run secret, `tandem run` refuses
    it). LaunchError if the secret cannot be written."""
    if opts.zenoh_auth is not None or _config_has_usrpwd(opts.zenoh_config):
        return opts
    try:
        return dataclasses.replace(opts, zenoh_auth=str(secret.create()))
    except OSError as exc:
        raise LaunchError(f"cannot write the run's Zenoh secret under {secret.base_dir()}: "
                          f"{exc.strerror or exc}") from None  # fmt: skip


def _own_endpoint(secret: RunSecret) -> str:
    """The embedded Zenoh endpoint of a run: a Unix socket in the run's secret directory,
    which no other user can reach, nor take before the radio listens on it."""
    try:
        return f"unixsock-stream/{secret.ensure_dir() / 'zenoh.sock'}"
    except OSError as exc:
        raise LaunchError(f"cannot make the run's directory under {secret.base_dir()}: "
                          f"{exc.strerror or exc}") from None  # fmt: skip


def _bind_link_ports(opts: SitlOptions, own: bool) -> tuple[SitlOptions, dict[str, socket.socket]]:
    """The sims' link ports, bound here and handed down to each sim (`bind_udp` takes
    them): the kernel's free ports when `own`, else the options' (a taken one is a
    CommsError now, before anything starts); opts with the ports bound."""
    socks: dict[str, socket.socket] = {}
    try:
        for sim, port in (("quad-sim", opts.quad_port), ("ugv-sim", opts.ugv_port)):
            socks[sim] = bind_udp((opts.host, 0 if own else port))
    except BaseException:
        for sock in socks.values():
            sock.close()
        raise
    ports = {s: sock.getsockname()[1] for s, sock in socks.items()}
    return dataclasses.replace(opts, quad_port=ports["quad-sim"], ugv_port=ports["ugv-sim"]), socks


def _link_key(opts: SitlOptions, secret: RunSecret) -> Path | None:
    """The run's own key for the sim<->controller handshakes (every run, so that no other
    local user can take a vehicle's link; `--signing-key` signs every frame instead)."""
    if opts.signing_key is not None:
        return None
    try:
        return secret.create_link_key()
    except OSError as exc:
        raise LaunchError(f"cannot write the run's link key under {secret.base_dir()}: "
                          f"{exc.strerror or exc}") from None  # fmt: skip


def _config_has_usrpwd(path: str | None) -> bool:
    if path is None:
        return False
    from tandem.comms.bus import read_zenoh_config, usrpwd_settings

    # checked by tandem run already (no error here)
    return set(usrpwd_settings(read_zenoh_config(path))) == {"user", "password", "dictionary_file"}


VEHICLES = ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")


def _stop_all(children: list[_Child], signals: _Signals) -> None:
    """Stop what still runs, in stages (the module docstring): the vehicle processes, then
    the recorder (given GRACE_S to end by itself first), then the radio; each stage SIGINT,
    GRACE_S, SIGKILL (no waits after a second signal); then reap them all."""
    signals.stopping = True
    for c in children:  # a stopped process could not take its SIGINT
        if c.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.proc.pid, signal.SIGCONT)
    by_stage: list[list[_Child]] = [[], [], []]
    for c in children:
        by_stage[{"recorder": 1, "radio": 2}.get(c.spec.name, 0)].append(c)
    for stage, group in enumerate(by_stage):
        if stage == 1:
            _wait_exit(group, signals, GRACE_S)
        for c in group:
            if c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGINT)
        _wait_exit(group, signals, GRACE_S)
        for c in group:
            if c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
            c.proc.wait()


def _wait_exit(group: list[_Child], signals: _Signals, timeout_s: float) -> None:
    """Until every process of group has exited, timeout_s passed, or a second signal came."""
    deadline = time.monotonic() + timeout_s
    while any(c.proc.poll() is None for c in group):
        if signals.hurry.is_set() or time.monotonic() > deadline:
            return
        time.sleep(0.02)


def launch(
    opts: SitlOptions,
    out_dir: Path,
    force: bool = False,
    progress=None,
    foxglove: str | None = None,
    own_bus: bool = False,
    own_ports: bool = False,
) -> float:
    """Run the SITL; return the wall time (s). Raises LaunchError if a process fails,
    LaunchStopped on SIGINT, SIGTERM or SIGHUP (after stopping every process).

    progress: called as progress(sim_time_s) while the run goes (e.g. a status line).
    foxglove: HOST:PORT where the recorder serves the live view (`tandem run --foxglove`).
    own_bus: the Zenoh endpoint is the run's own Unix socket (opts.endpoint is not used);
    own_ports: the sims' link ports are the kernel's free ones (opts' are not used).
    Either way the launcher binds the link ports itself and hands them to the sims.
    """
    out_dir = Path(out_dir)
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    if opts.realtime:  # each process claims SCHED_FIFO itself; say once if it cannot
        try:
            why = fifo_refusal(rt_priority())
        except ValueError as exc:  # (a bad TANDEM_RT_PRIORITY: one line, exit status 2)
            raise CommsError(str(exc)) from None
        if why:
            print(f"tandem run: {why}", file=sys.stderr, flush=True)
    children: dict[str, _Child] = {}
    secret = RunSecret()
    t0 = time.perf_counter()
    # The lifeline: each process holds the read end, only we hold the write end (os.pipe
    # gives non-inheritable descriptors; pass_fds hands over the read end alone).
    lifeline_r, lifeline_w = os.pipe()
    outcome_r, outcome_w = os.pipe()  # how the run ended, to the recorder
    link_socks: dict[str, socket.socket] = {}
    with _Signals() as signals:
        try:
            opts = _with_secret(opts, secret)
            link_key = _link_key(opts, secret)
            if own_bus:  # a socket file in the run's own directory (mode 0700)
                opts = dataclasses.replace(opts, endpoint=_own_endpoint(secret))
            opts, link_socks = _bind_link_ports(opts, own_ports)
            table = process_table(opts, out_dir, embedded_router=True, force=force,
                                  foxglove=foxglove)  # fmt: skip
            # All at once: each process waits for what it needs itself (the Zenoh client
            # retries until the router listens, the readiness queries, the controllers'
            # re-sent HEARTBEAT), so imports overlap and start-up takes one process's time.
            for spec in table:
                children[spec.name] = _start(spec, log_dir, lifeline_r, outcome_r, link_key,
                                             link_socks.get(spec.name))  # fmt: skip
            for sock in link_socks.values():  # (each sim holds its own now)
                sock.close()
            os.close(lifeline_r)
            os.close(outcome_r)
            lifeline_r = outcome_r = -1
            watch = _Watch(children, opts.resolve().duration_s)
            for c in children.values():
                _wait_ready(c, children, watch)
            marks = {"ready": time.perf_counter() - t0}
            vehicle = [children[n] for n in ("quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")]
            while True:
                watch.check(vehicle)
                if "vehicles_done" not in marks and all(c.proc.poll() is not None for c in vehicle):
                    marks["vehicles_done"] = time.perf_counter() - t0
                if all(c.proc.poll() is not None for c in [*vehicle, children["recorder"]]):
                    marks["recorder_done"] = time.perf_counter() - t0
                    break
                if progress is not None:
                    progress(children["quad-sim"].sim_time_s)
                time.sleep(0.05)
            radio = children["radio"]
            with contextlib.suppress(subprocess.TimeoutExpired):
                radio.proc.wait(timeout=GRACE_S)
            marks["radio_done"] = time.perf_counter() - t0
            if os.environ.get("TANDEM_LAUNCH_TIMES"):
                print(f"launch times (s): {marks}", file=sys.stderr)
            return time.perf_counter() - t0
        except (LaunchError, LaunchStopped) as exc:
            _tell(outcome_w, exc)
            raise
        finally:
            try:
                _stop_all(list(children.values()), signals)
            finally:  # the secret goes even if stopping failed
                secret.remove()
                for sock in link_socks.values():
                    sock.close()
                for fd in (lifeline_r, lifeline_w, outcome_r, outcome_w):
                    if fd >= 0:
                        os.close(fd)


def _wait_ready(child: _Child, children: dict[str, _Child], watch: _Watch) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not child.ready.wait(0.05):
        watch.check()
        for c in children.values():
            if c.proc.poll() is not None and (not c.ready.is_set() or _failed(c)):
                raise _died(c)
        if time.monotonic() > deadline:
            what = f"{child.spec.name} not ready after {READY_TIMEOUT_S:g} s"
            raise LaunchError(f"{what}; {child.last_lines()}",
                              ended_by=f"not_ready:{child.spec.name}", detail=what)  # fmt: skip
