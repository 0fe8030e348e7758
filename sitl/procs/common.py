"""What every SITL process does alike: Zenoh session, log streams, readiness, signals."""

from __future__ import annotations

import json
import logging
import signal
import time

import zenoh

from tandem.analysis.logformat.schema import TOPICS
from tandem.comms import keys
from tandem.comms.bus import BusConfig, RowPublisher, open_session

__all__ = [
    "LogStreams",
    "Stop",
    "ask_yes",
    "say_ready",
    "wait_for",
    "wait_recorder",
]

log = logging.getLogger(__name__)


class Stop:
    """SIGINT/SIGTERM set a flag; loops check it and end cleanly."""

    def __init__(self) -> None:
        self.requested = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        self.requested = True
        raise KeyboardInterrupt


class LogStreams:
    """Publishers of log rows, one per topic, batched."""

    def __init__(self, session: zenoh.Session, topics: list[str], batch: int) -> None:
        self.pubs = {
            t: RowPublisher(session, keys.log(t), len(TOPICS[t].columns), batch) for t in topics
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
            raise OSError(f"timed out after {timeout_s:g} s waiting for {what}")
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
    TANDEM_READY_FILE if set (docker compose health checks test for it)."""
    import os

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
    session.put(keys.done(name), json.dumps(payload),
                congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
    if not rows:
        return True
    try:
        wait_for("the recorder to confirm", lambda: ask_yes(session, keys.RECORDER_COMPLETE),
                 timeout_s)  # fmt: skip
    except OSError as exc:
        log.warning("%s: %s", name, exc)
        return False
    return True


def open_bus(endpoint: str, router: bool = False) -> zenoh.Session:
    """The process's Zenoh session."""
    return open_session(BusConfig(endpoint=endpoint, router=router))
