"""What every SITL process does alike: Zenoh session, log streams, readiness, signals.

Liveliness: `say_ready(name)` also declares the process's Zenoh liveliness token
(`keys.alive(name)`) on the session `open_bus` opened, so the recorder learns that a process
is gone even when it cannot say so (SIGKILL, a crash): the token disappears with its
session, and a token gone before its process's done message means the process died.
`tandem run` also tells the recorder itself how a run ended (`watch_launcher_word`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time

import zenoh

from tandem.analysis.logformat.schema import TOPICS
from tandem.comms import keys
from tandem.comms.bus import BusConfig, RowPublisher, open_session
from tandem.comms.errors import CommsError
from tandem.comms.signing import read_key_file

__all__ = [
    "EXIT_CUT_SHORT",
    "EXIT_OVERLOADED",
    "EXIT_PEER_SILENT",
    "OUTCOME_FD_ENV",
    "LogStreams",
    "Stop",
    "ask_yes",
    "bind_to_launcher",
    "link_hello_key",
    "say_ready",
    "set_bus_auth",
    "wait_for",
    "wait_recorder",
    "watch_launcher_word",
]

log = logging.getLogger(__name__)


# Set by the launcher (tandem.sitl.deploy.launcher) for each process it starts.
LAUNCHER_PID_ENV = "TANDEM_LAUNCHER_PID"
LIFELINE_FD_ENV = "TANDEM_LIFELINE_FD"  # read end of a pipe only the launcher writes to
# recorder only: read end of a pipe on which the launcher writes how the run ended
OUTCOME_FD_ENV = "TANDEM_OUTCOME_FD"
# a sim whose peer (its controller, or the other sim's true pose) stayed silent for
# --peer-timeout: it logged one line naming the peer and ended the run
EXIT_PEER_SILENT = 3
# a real-time sim that stayed behind the wall clock for --overload-limit: it logged one
# line and ended the run ("overloaded")
EXIT_OVERLOADED = 4
# the recorder wrote the log of a run that was cut short (or had no data): summary.json
# says how (completed false); under docker compose this is the deployment's exit status
EXIT_CUT_SHORT = 1
STOP_DEADLINE_S = 10.0  # after a stop signal, SIGALRM ends a process that still runs
ORPHAN_DEADLINE_S = 1.5  # ... this soon when the launcher is gone
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

# tandem run's per-run key file of the sim<->controller handshake (sims and controllers)
LINK_KEY_ENV = "TANDEM_LINK_KEY_FILE"
_link_key: dict[str, bytes | None] = {}

_bound: dict[str, int] = {}  # "launcher": the pid of the launcher this process belongs to
_bus: dict[str, object] = {}  # "session": the session open_bus opened; "token": our liveliness


class Stop:
    """SIGINT, SIGTERM and SIGHUP end the process cleanly, at any stage.

    The first signal sets `requested`, arms a deadline and raises KeyboardInterrupt in
    the main thread (so a wait in a queue, a socket or time.sleep ends at once, and the
    process's `finally` closes its streams and session). Python runs the handler between
    bytecodes only, so every blocking call is bounded (Zenoh connects in 0.25 s attempts,
    `tandem.comms.bus.open_session`). Later signals are ignored: the cleanup is not cut
    short. The deadline is a kernel timer (SIGALRM, whose default action ends the
    process; nothing else here uses it): if the cleanup hangs (a Zenoh session can hang
    at exit), the process still ends, STOP_DEADLINE_S after the signal, or
    ORPHAN_DEADLINE_S after it when the launcher has died.

    Started by `tandem run`, the process is bound to its launcher (`bind_to_launcher`).
    """

    def __init__(self) -> None:
        self.requested = False
        bind_to_launcher()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._handler)
        if _orphaned():
            self._handler(signal.SIGTERM, None)  # the launcher died before we got here

    def _handler(self, signum, frame) -> None:
        if self.requested:
            return
        self.requested = True
        _arm_deadline(ORPHAN_DEADLINE_S if _orphaned() else STOP_DEADLINE_S)
        _say_stopping(signum)
        if _deferred["depth"]:  # a batch is being published: raise once it is out
            _deferred["pending"] = True
            return
        raise KeyboardInterrupt


_deferred = {"depth": 0, "pending": False}


@contextlib.contextmanager
def _no_interrupt():
    """A stop signal inside this block raises KeyboardInterrupt at its end, not inside it
    (so a batch published is also marked sent, and never published twice)."""
    _deferred["depth"] += 1
    try:
        yield
    finally:
        _deferred["depth"] -= 1
        if _deferred["pending"] and not _deferred["depth"]:
            _deferred["pending"] = False
            raise KeyboardInterrupt


class _LogPublisher(RowPublisher):
    """A RowPublisher whose flush a stop signal does not cut between the put and the
    bookkeeping (a cut there made the flush after the signal publish the batch again: every
    row of it twice in the log)."""

    def flush(self) -> None:
        with _no_interrupt():
            super().flush()


def _say_stopping(signum: int) -> None:
    """A producer stopped by a signal tells the recorder at once (keys.stopping): the run is
    then recorded as interrupted, not as a death (docker compose's `down` sends SIGTERM to
    one service after another, and a token gone without a done message reads as a death)."""
    session, name = _bus.get("session"), _bus.get("name")
    if session is None or name is None or name == "recorder" or _bus.get("done"):
        return
    with contextlib.suppress(Exception):  # (in a signal handler: never raise from here)
        session.put(keys.stopping(str(name)), json.dumps({"signal": int(signum)}))  # type: ignore[attr-defined]


def _end_on_run_cut(session: zenoh.Session, name: str) -> None:
    """End this process (SIGTERM to itself, handled by `Stop`) when the recorder says the
    run was cut short (keys.ABORT), or when the recorder's liveliness token vanishes before
    this process published its done message: without a launcher (docker compose) a dead
    service must not leave the others running."""

    def end(why: str) -> None:
        if _bus.get("done"):
            return
        log.warning("%s: %s: ending", name, why)
        os.kill(os.getpid(), signal.SIGTERM)

    def on_abort(sample: zenoh.Sample) -> None:
        try:
            word = json.loads(sample.payload.to_bytes())
            why = f"run cut short ({word['ended_by']})"
        except (ValueError, TypeError, KeyError):
            why = "run cut short"
        end(why)

    def on_recorder(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            _bus["recorder_gone"] = True  # (publish_done: nobody left to confirm)
            end("the recorder left the Zenoh network")

    try:
        _bus["abort_sub"] = session.declare_subscriber(keys.ABORT, on_abort)
        _bus["recorder_sub"] = session.liveliness().declare_subscriber(
            keys.alive("recorder"), on_recorder
        )
    except zenoh.ZError as exc:  # not fatal: tandem run's launcher still ends the run
        log.warning("%s: cannot watch the run's end: %s", name, exc)


def _orphaned() -> bool:
    """Whether the launcher that started this process is gone (we have another parent)."""
    pid = _bound.get("launcher")
    return pid is not None and os.getppid() != pid


def _arm_deadline(seconds: float) -> None:
    """SIGALRM (default action: end the process) in `seconds`, unless due sooner already."""
    left = signal.getitimer(signal.ITIMER_REAL)[0]
    if left == 0.0 or left > seconds:
        signal.setitimer(signal.ITIMER_REAL, seconds)


def link_hello_key() -> bytes | None:
    """The key the sim<->controller handshake is signed with (`tandem.comms.simlink`,
    hello_key): from the file $TANDEM_LINK_KEY_FILE names, which `tandem run` writes per
    run beside its Zenoh secret (mode 0600); None without it (the variable is taken out of
    the environment at the first call, so no grandchild inherits it)."""
    if "key" not in _link_key:
        path = os.environ.pop(LINK_KEY_ENV, None)
        _link_key["key"] = read_key_file(path) if path else None
    return _link_key["key"]


def bind_to_launcher() -> None:
    """End this process when the `tandem run` that started it dies, even by SIGKILL.

    Two mechanisms, from the environment the launcher sets (then removed, so that no
    grandchild inherits them):
    - Linux: prctl(PR_SET_PDEATHSIG, SIGTERM): the kernel sends SIGTERM when the
      launcher (the thread that started us) ends;
    - everywhere: a thread blocks reading the launcher's lifeline pipe, whose write end
      only the launcher holds; at EOF (the launcher's death closed it) it arms the
      ORPHAN_DEADLINE_S timer and sends this process SIGTERM.
    A `Stop` handler that sees the launcher gone (our parent changed) gives the cleanup
    ORPHAN_DEADLINE_S. Nothing happens without the launcher's environment (docker
    compose, a process started by hand). Idempotent.
    """
    pid = os.environ.pop(LAUNCHER_PID_ENV, None)
    fd = os.environ.pop(LIFELINE_FD_ENV, None)
    if pid is None or not pid.isdigit():
        return
    _bound["launcher"] = int(pid)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError) as exc:
            log.debug("PR_SET_PDEATHSIG unavailable: %s", exc)
    if fd is not None and fd.isdigit():
        threading.Thread(target=_watch_lifeline, args=(int(fd),), name="lifeline",
                         daemon=True).start()  # fmt: skip


def _watch_lifeline(fd: int) -> None:
    try:
        while os.read(fd, 64):
            pass
    except OSError:
        pass
    _arm_deadline(ORPHAN_DEADLINE_S)  # even if the SIGTERM is never handled
    os.kill(os.getpid(), signal.SIGTERM)


class LogStreams:
    """Publishers of log rows, one per topic, batched; `writer`: this process's name, the
    last chunk of the key of a topic several processes write (keys.SHARED_LOG_TOPICS)."""

    def __init__(self, session: zenoh.Session, topics: list[str], batch: int,
                 writer: str) -> None:  # fmt: skip
        self.pubs = {
            t: _LogPublisher(session, keys.log_by(t, writer), len(TOPICS[t].columns), batch)
            for t in topics
        }

    def add(self, topic: str, row) -> None:
        self.pubs[topic].add(row)

    def flush(self) -> None:
        for p in self.pubs.values():
            p.flush()

    def close(self) -> None:
        for p in self.pubs.values():
            p.close()


def wait_for(what: str, cond, timeout_s: float) -> None:
    """Poll cond() until true; OSError naming `what` after timeout_s (wall)."""
    deadline = time.monotonic() + timeout_s
    pause = 0.002
    while not cond():
        if time.monotonic() > deadline:
            raise CommsError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(pause)
        pause = min(2 * pause, 0.05)


def ask_yes(session: zenoh.Session, key: str) -> bool:
    """Whether a query on key gets the reply "yes" (a readiness handshake)."""
    for reply in session.get(key, timeout=1.0):
        if reply.ok is not None and reply.ok.payload.to_string() == "yes":
            return True
    return False


def wait_recorder(session: zenoh.Session, timeout_s: float) -> None:
    """Wait until the recorder answers: its subscriptions are then known to the router
    (declared before its queryable, on the same link), so no log row is lost."""
    wait_for("the recorder", lambda: ask_yes(session, keys.RECORDER_READY), timeout_s)


def say_ready(name: str) -> None:
    """Tell the launcher this process is ready: one line on stdout, and the file named by
    TANDEM_READY_FILE if set (docker compose health checks test for it); and declare this
    process's liveliness token `keys.alive(name)` on the session `open_bus` opened (it
    lives as long as the session: the recorder sees it go when the process ends)."""
    session = _bus.get("session")
    if session is not None and "token" not in _bus:
        _bus["name"] = name
        try:
            _bus["token"] = session.liveliness().declare_token(keys.alive(name))
        except zenoh.ZError as exc:  # not fatal: the recorder then cannot tell a death
            log.warning("%s: no liveliness token: %s", name, exc)
        if name != "recorder":
            _end_on_run_cut(session, name)  # type: ignore[arg-type]
    print(f"READY {name}", flush=True)
    ready_file = os.environ.get("TANDEM_READY_FILE")
    if ready_file:
        with open(ready_file, "w") as f:
            f.write(f"{name}\n")


def publish_done(
    session: zenoh.Session, name: str, info: dict, publishers=(), timeout_s: float = 10.0
) -> bool:
    """Announce the end of this process's streams, with how many rows each carried, and
    wait until the recorder has them all (so closing the session loses nothing).

    publishers: the RowPublishers (or LogStreams) whose rows the recorder keeps.
    Returns False if the recorder did not confirm within timeout_s (wall).
    """
    rows: dict[str, int] = {}
    for p in publishers:
        for pub in getattr(p, "pubs", {"": p}).values():
            pub.flush()
            rows[pub.key] = rows.get(pub.key, 0) + pub.sent_rows
    payload = {**info, "cpu_s": time.process_time(), "rows": rows}
    _bus["done"] = True  # from here on, the recorder's end is not a cut of this process's run
    session.put(keys.done(name), json.dumps(payload),
                congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
    if not rows:
        return True
    # The recorder may end between two queries once it has everything (it then closes at
    # once: a 5 s real-time run's end took it 13 ms): its token gone after our done
    # message means it has all it will get of ours, so stop asking.
    try:
        wait_for("the recorder to confirm",
                 lambda: _bus.get("recorder_gone") or ask_yes(session, keys.RECORDER_COMPLETE),
                 timeout_s)  # fmt: skip
    except OSError as exc:
        log.warning("%s: %s", name, exc)
        return False
    return True


_AUTH: dict[str, str | None] = {"file": None, "config": None}


def set_bus_auth(path: str | None, config: str | None = None) -> None:
    """The Zenoh auth file (`--zenoh-auth`) and Zenoh configuration file (`--zenoh-config`)
    every `open_bus` of this process uses; set once at the process's start
    (`options_from_args`), like the run id."""
    _AUTH["file"] = path
    _AUTH["config"] = config


def open_bus(endpoint: str, router: bool = False) -> zenoh.Session:
    """The process's Zenoh session (`say_ready` declares the liveliness token on it), with
    the process's auth file and Zenoh configuration (`set_bus_auth`) if any."""
    cfg = BusConfig(endpoint=endpoint, router=router, auth_file=_AUTH["file"],
                    config_file=_AUTH["config"])  # fmt: skip
    session = open_session(cfg)
    _bus["session"] = session
    return session


def watch_launcher_word(put) -> bool:
    """Recorder: call put(word) for each word `tandem run` writes on the outcome pipe.

    A word is one JSON line {"ended_by": ..., "detail": ...}: the launcher saw a process
    die ("process_died:NAME", detail "NAME was killed by SIGKILL") or was stopped by a
    signal ("interrupted"), and says so before it stops the processes. The pipe's read end
    is $TANDEM_OUTCOME_FD (removed from the environment); returns False without it (docker
    compose, a recorder started by hand: liveliness tokens alone tell a death there).
    put runs on a reader thread (hand the word to a queue).
    """
    fd = os.environ.pop(OUTCOME_FD_ENV, None)
    if fd is None or not fd.isdigit():
        return False

    def read() -> None:
        with contextlib.suppress(OSError), os.fdopen(int(fd), "rb", buffering=0) as f:
            buf = b""
            while chunk := f.read(4096):
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    try:
                        word = json.loads(line)
                    except ValueError:
                        log.warning("recorder: unreadable word from the launcher: %r", line)
                        continue
                    if isinstance(word, dict) and isinstance(word.get("ended_by"), str):
                        put(word)

    threading.Thread(target=read, name="launcher-word", daemon=True).start()
    return True
