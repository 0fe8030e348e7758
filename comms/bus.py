"""Zenoh sessions and the batched float64 rows that travel over them.

Topology (the embedded default): one of our processes (the radio) opens its
session in router mode and listens on a fixed loopback endpoint; every other
process is a client connecting to it. Under docker compose a separate Zenoh
router plays that role and every tandem process is a client. Multicast
scouting is off, so nothing outside the machine is involved.

Log payloads are rows of float64 (C order), several rows per message
(`RowPublisher`, `RowSubscriber`): a row keeps its own sim time stamp, so batching
changes no timing. The radio's payloads are opaque bytes here (`BytesPublisher`,
`BytesSubscriber`; MAVLink 2 frames of the tandem dialect, framed by
`tandem.comms.mavframe`). The key expressions are spelled in `tandem.comms.keys`; the
whole wire protocol is docs/wire-protocol.md.
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import math
import os
import queue
import socket
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from tandem.comms.address import AddressError, locator_address, split_host_port
from tandem.comms.errors import CommsError
from tandem.comms.files import MAX_DEPTH, check_regular_file, json5_depth, read_text

__all__ = [
    "DEFAULT_ENDPOINT",
    "BusConfig",
    "BytesPublisher",
    "BytesSubscriber",
    "RowPublisher",
    "RowSubscriber",
    "decode_rows",
    "open_session",
    "read_auth_file",
    "read_zenoh_config",
    "usrpwd_settings",
]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


CONNECT_TIMEOUT_S = 30.0  # how long a client waits for the router by default
CONNECT_TIMEOUT_ENV = "TANDEM_ZENOH_CONNECT_TIMEOUT_S"  # overrides that default
CONNECT_ATTEMPT_S = 0.25  # one zenoh.open attempt: signals wait at most this long
# ... unless the router's TCP port answers: then an attempt lasts up to this, for opening a
# session takes a TCP handshake and two Zenoh round trips (300 ms at 100 ms RTT, longer than
# CONNECT_ATTEMPT_S: tests/test_netns.py), and it ends as soon as the session is open
CONNECT_ATTEMPT_REACHABLE_S = 5.0
PROBE_TIMEOUT_S = 1.0  # the TCP probe of the router's port (one round trip)


def _default_connect_timeout() -> float:
    raw = os.environ.get(CONNECT_TIMEOUT_ENV, "")
    try:
        value = float(raw)
    except ValueError:
        return CONNECT_TIMEOUT_S
    return value if math.isfinite(value) and value > 0 else CONNECT_TIMEOUT_S


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the Zenoh network.

    A client waits at most `connect_timeout_s` (wall) for the router (default 30 s, or
    $TANDEM_ZENOH_CONNECT_TIMEOUT_S), in attempts of 0.25 s (up to 5 s once the router's
    TCP port answers): `zenoh.open` holds off Python's signal handlers while it runs, so a
    process waiting for a router that never comes still ends on SIGTERM within an attempt
    (never `connect/timeout_ms = -1`).
    """

    endpoint: str = DEFAULT_ENDPOINT  # the router's endpoint
    router: bool = False  # True: this process hosts the endpoint (listens)
    connect_timeout_s: float = field(default_factory=_default_connect_timeout)
    # Zenoh user/password authentication (`read_auth_file`): the router admits only the
    # users of this file; a client logs in with its first entry. None: no authentication
    auth_file: str | None = None
    # a Zenoh JSON5 configuration (`read_zenoh_config`) under what this object sets (mode,
    # the endpoint as the one link, scouting off, the connection timing, the auth file's
    # user/password); None: Zenoh's defaults
    config_file: str | None = None

    @functools.cached_property
    def _credentials(self) -> tuple[str, str]:
        """The auth file's (user, password), read once (not at every connection attempt)."""
        return read_auth_file(self.auth_file)

    @functools.cached_property
    def _config_text(self) -> str:
        """The configuration file's text, read and checked once."""
        return _read_config_text(self.config_file)

    def zenoh_config(self, attempt_s: float = CONNECT_ATTEMPT_S) -> zenoh.Config:
        """The session's configuration; a client's connection attempt lasts attempt_s."""
        conf = zenoh.Config() if self.config_file is None else zenoh.Config.from_json5(
            self._config_text)  # fmt: skip
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        # the endpoint is the one link, whatever the configuration file says: the router
        # connects nowhere (no bridge out of the run), a client listens nowhere (Zenoh
        # clients do listen on configured endpoints, reachable past the router)
        if self.router:
            conf.insert_json5("mode", '"router"')
            conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("connect/endpoints", "[]")
        else:
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("listen/endpoints", "[]")
            # bounded: open_session retries attempt after attempt until its deadline
            conf.insert_json5("connect/timeout_ms", str(max(1, round(attempt_s * 1000))))
            # ... every 20 ms at first within an attempt (Zenoh's default waits 1 s before
            # its first retry, and every process of a run starts at once with the router)
            conf.insert_json5("connect/retry", '{"period_init_ms": 20, "period_max_ms": 500, '
                                               '"period_increase_factor": 1.5}')  # fmt: skip
        if self.auth_file is not None:
            user, password = self._credentials
            auth = "transport/auth/usrpwd"
            if self.router:
                conf.insert_json5(f"{auth}/dictionary_file", json.dumps(self.auth_file))
            conf.insert_json5(f"{auth}/user", json.dumps(user))
            conf.insert_json5(f"{auth}/password", json.dumps(password))
        return conf


def read_auth_file(path: str) -> tuple[str, str]:
    """(user, password) of a Zenoh dictionary file's first `user:password` line.

    The file must be readable by its owner only (mode 0600 or stricter): it holds the
    run's secret. CommsError (one line) if it is unreadable, readable by others, or holds
    no such line.
    """
    import stat

    text = read_text(path, "Zenoh auth file")  # a regular file of at most 1 MiB
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise CommsError(f"Zenoh auth file {path}: cannot read it: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CommsError(f"Zenoh auth file {path}: readable by others (mode "
                         f"{stat.S_IMODE(mode):o}); chmod 600 it")  # fmt: skip
    for line in text.splitlines():
        user, sep, password = line.strip().partition(":")
        if sep and user and password:
            return user, password
    raise CommsError(f"Zenoh auth file {path}: no 'user:password' line")


# transport/link/tls/* and transport/auth/usrpwd/* values that name files (checked up front:
# Zenoh would find a missing one only when the session opens, or the router listens)
_CONFIG_FILES = (
    "transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file",
)  # fmt: skip
# ... of which these hold secrets: readable by their owner only, as an auth file
_SECRET_FILES = (
    "transport/link/tls/listen_private_key", "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
)  # fmt: skip
# ... and these values are secrets themselves: the file holding one is readable by its
# owner only
_SECRET_VALUES = (
    "transport/auth/usrpwd/password", "transport/link/tls/listen_private_key_base64",
    "transport/link/tls/connect_private_key_base64",
)  # fmt: skip
_USRPWD = ("user", "password", "dictionary_file")


def _open_to_others(path) -> int | None:
    """The permission bits of path if its group or others have any, else None."""
    import stat

    mode = os.stat(path).st_mode
    return stat.S_IMODE(mode) if mode & (stat.S_IRWXG | stat.S_IRWXO) else None


def usrpwd_settings(conf: zenoh.Config) -> dict[str, str]:
    """The transport/auth/usrpwd settings a configuration has: {"user": ..., "password":
    ..., "dictionary_file": ...}, those it sets only."""
    out = {}
    for key in _USRPWD:
        value = json.loads(conf.get_json(f"transport/auth/usrpwd/{key}"))
        if value is not None:
            out[key] = value
    return out


def _read_config_text(path: str) -> str:
    """The text of a Zenoh JSON5 configuration that Zenoh accepts and whose files exist;
    CommsError (one line) if not."""
    from pathlib import Path

    text = read_text(path, "Zenoh config")  # a regular file of at most 1 MiB
    if json5_depth(text) > MAX_DEPTH:  # Zenoh's parser would overflow its stack (a crash)
        raise CommsError(f"Zenoh config {path}: nested deeper than {MAX_DEPTH} levels of "
                         "objects and arrays")  # fmt: skip
    try:
        conf = zenoh.Config.from_json5(text)
    except zenoh.ZError as exc:
        raise CommsError(f"Zenoh config {path}: {_config_error(str(exc))}") from None
    for key in _CONFIG_FILES:
        value = json.loads(conf.get_json(key))
        if value is None:
            continue
        file = Path(value)  # Zenoh takes a relative path from the working directory
        if not file.is_file() or not os.access(file, os.R_OK):
            raise CommsError(f"Zenoh config {path}: {key} {value}: no such readable file")
        # Zenoh reads it whole: a regular file (is_file) of at most 1 MiB, as ours
        check_regular_file(file, f"Zenoh config {path}: {key}")
        if key in _SECRET_FILES and (mode := _open_to_others(file)) is not None:
            raise CommsError(f"Zenoh config {path}: {key} {value}: readable by others "
                             f"(mode {mode:o}); chmod 600 it")  # fmt: skip
    held = [k for k in _SECRET_VALUES if json.loads(conf.get_json(k)) is not None]
    if held and (mode := _open_to_others(path)) is not None:
        raise CommsError(f"Zenoh config {path}: holds {held[0]} and is readable by others "
                         f"(mode {mode:o}); chmod 600 it")  # fmt: skip
    return text


def _config_error(message: str) -> str:
    """Zenoh's parse error on one line: "line 3, column 5: expected ..." for a JSON5
    syntax error (reported as a drawing over several lines), else the message."""
    import re

    where = re.search(r"-->\s*(\d+):(\d+)", message)
    what = re.search(r"^\s*=\s*(.+)$", message, re.MULTILINE)
    if where and what:
        return f"not JSON5: line {where[1]}, column {where[2]}: {what[1].strip()}"
    return " ".join(message.split())


def read_zenoh_config(path: str) -> zenoh.Config:
    """A Zenoh JSON5 configuration file as Zenoh reads it (`get_json(KEY)` gives a key's
    value, Zenoh's default for one the file lacks), checked: readable, JSON5 whose keys and
    values Zenoh accepts, and every certificate, key or dictionary file it names a readable
    file (Zenoh takes a relative path from the process's working directory). CommsError
    (one line, naming the file and the problem) if not."""
    return zenoh.Config.from_json5(_read_config_text(path))


def _tcp_reachable(endpoint: str, timeout_s: float) -> bool:
    """Whether a tcp/ or tls/ endpoint's port accepts a TCP connection within timeout_s
    (False for other protocols and on any error)."""
    try:
        proto, address = locator_address(endpoint)
        host, port = split_host_port(address, endpoint)
    except AddressError:
        return False
    if proto not in ("tcp", "tls") or timeout_s <= 0:
        return False
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a Zenoh session; a failure (endpoint in use, bad endpoint) is a CommsError.

    A client keeps trying, CONNECT_ATTEMPT_S at a time (CONNECT_ATTEMPT_REACHABLE_S once
    the router's TCP port answers: the handshake over a slow network), for
    cfg.connect_timeout_s, then
    fails with "cannot reach the Zenoh router at ENDPOINT within S s" (naming a refused
    login or certificate as the other cause when it has either). Between attempts
    Python runs its signal handlers, so SIGINT/SIGTERM (`tandem.sitl.procs.common.Stop`
    raises KeyboardInterrupt) end the wait within an attempt.
    """
    role = "listen on" if cfg.router else "connect to"
    deadline = time.monotonic() + cfg.connect_timeout_s
    for attempt in itertools.count():
        left = deadline - time.monotonic()
        try:
            attempt_s = CONNECT_ATTEMPT_S
            if not cfg.router and _tcp_reachable(cfg.endpoint, min(PROBE_TIMEOUT_S, left)):
                attempt_s = CONNECT_ATTEMPT_REACHABLE_S
            left = deadline - time.monotonic()
            return zenoh.open(cfg.zenoh_config(min(attempt_s, max(0.001, left))))
        except zenoh.ZError as exc:
            if cfg.router or "Timeout" not in str(exc):  # not worth retrying
                why = " ".join(str(exc).split())  # one line
                raise CommsError(f"cannot {role} Zenoh endpoint {cfg.endpoint}: {why}") from None
        if attempt == 0:
            log.debug("no Zenoh router at %s yet; trying for %g s", cfg.endpoint,
                      cfg.connect_timeout_s)  # fmt: skip
        if time.monotonic() >= deadline:
            # Zenoh says "Timeout" for a router that refused the login or the certificate too
            why = (" (or it refused this process's user/password or TLS certificate)"
                   if cfg.auth_file is not None or cfg.config_file is not None else "")  # fmt: skip
            raise CommsError(f"cannot reach the Zenoh router at {cfg.endpoint} within "
                             f"{cfg.connect_timeout_s:g} s{why}") from None  # fmt: skip


class RowPublisher:
    """Collects rows of `ncols` floats and publishes them `batch` at a time."""

    def __init__(self, session: zenoh.Session, key: str, ncols: int, batch: int) -> None:
        self.key = key
        self.ncols = ncols
        self.batch = max(1, int(batch))
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._rows: list[float] = []
        self.sent_rows = 0

    def add(self, row) -> None:
        """Queue one row (ncols numbers); publishes when the batch is full."""
        self._rows.extend(row)
        if len(self._rows) >= self.batch * self.ncols:
            self.flush()

    def flush(self) -> None:
        """Publish what is queued."""
        if self._rows:
            self._pub.put(np.asarray(self._rows, dtype=np.float64).tobytes())
            self.sent_rows += len(self._rows) // self.ncols
            self._rows.clear()

    def close(self) -> None:
        self.flush()
        self._pub.undeclare()


class BytesPublisher:
    """Publishes opaque payloads on one key, reliably (congestion control BLOCK)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent = 0  # messages

    def put(self, data: bytes) -> None:
        self._pub.put(data)
        self.sent += 1

    def close(self) -> None:
        self._pub.undeclare()


class BytesSubscriber:
    """Receives payloads on a key expression, in order, each decoded by `decode`.

    `decode(data) -> object | None`: None (or an exception it raises) counts the
    payload in `bad` and skips it. The Zenoh callback only queues the bytes.
    """

    def __init__(self, session: zenoh.Session, key: str, decode=bytes) -> None:
        self.key = key
        self.decode = decode
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        put = self._q.put
        self._sub = session.declare_subscriber(
            key, lambda sample: put((str(sample.key_expr), sample.payload.to_bytes()))
        )
        self.bad = 0

    def _decode(self, item) -> tuple[str, object] | None:
        key, data = item
        try:
            out = self.decode(data)
        except Exception:  # garbage must not end a run
            out = None
        if out is None:
            self.bad += 1
            return None
        return key, out

    def recv(self, timeout_s: float | None = None) -> tuple[str, object] | None:
        """The next decoded payload (key, value); None on timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._q.get(timeout=left)
            except queue.Empty:
                return None
            out = self._decode(item)
            if out is not None:
                return out

    def try_recv(self) -> tuple[str, object] | None:
        """A decoded payload if one is waiting, else None."""
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return None
            out = self._decode(item)
            if out is not None:
                return out

    def close(self) -> None:
        self._sub.undeclare()


class RowSubscriber(BytesSubscriber):
    """Receives float64 row batches (n, ncols) on a key expression, in order.

    A payload that is not whole rows of `ncols` float64 is counted in `bad`.
    """

    def __init__(self, session: zenoh.Session, key: str, ncols: int) -> None:
        self.ncols = ncols
        super().__init__(session, key, self._rows)

    def _rows(self, data: bytes) -> np.ndarray | None:
        return decode_rows(data, self.ncols)


def decode_rows(data: bytes, ncols: int) -> np.ndarray | None:
    """A payload of float64 rows (n, ncols), C order; None unless it is whole rows."""
    if not data or len(data) % (8 * ncols):
        return None
    return np.frombuffer(data, dtype=np.float64).reshape(-1, ncols)
