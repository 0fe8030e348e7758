"""`tandem router`: a Zenoh router started from a Zenoh JSON5 configuration file.

Docker compose's `zenoh-router` service can run the tandem image itself with
`tandem router -c /etc/zenoh/zenoh-router.json5` (docker/zenoh-router.json5: TLS with
client certificates, user/password logins, the access-control list) instead of a separate
Zenoh image. The file is checked as every `--zenoh-config` is
(`tandem.comms.bus.read_zenoh_config`: readable JSON5 that Zenoh accepts, every
certificate, key and dictionary file it names readable, secrets private) and must say
`"mode": "router"`; `--listen ENDPOINT` (repeatable) replaces its listen/endpoints. A bad
file or endpoint is a `CommsError` (one line naming it, exit status 2).

Once the session is open the router prints `READY zenoh-router` (and writes
$TANDEM_READY_FILE if set: `say_ready`; no liveliness token, it is no process of a run)
and serves until SIGINT, SIGTERM or SIGHUP, then closes its session and returns 0. A
signal at any stage ends it (`Stop`): before the session is open nothing is left to close;
a close that hangs is cut by `Stop`'s SIGALRM deadline.
"""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from tandem.comms.address import (
    AddressError,
    NotHostPortError,
    PortOutOfRangeError,
    locator_address,
    split_host_port,
)
from tandem.comms.bus import read_zenoh_config
from tandem.comms.errors import CommsError
from tandem.sitl.procs.common import Stop, say_ready

__all__ = ["READY_NAME", "RouterSettings", "load_router_config", "router_main", "router_settings"]

log = logging.getLogger(__name__)

READY_NAME = "zenoh-router"  # the READY line's name (compose's service name)
WAIT_POLL_S = 1.0  # the serving loop's sleep: a signal ends it at once (KeyboardInterrupt)
# Zenoh locators whose address is HOST:PORT (others, e.g. unixsock-stream/PATH, as they are)
_HOST_PORT_PROTOS = ("tcp", "udp", "tls", "quic", "ws")
_TLS_PROTOS = ("tls", "quic")


@dataclass(frozen=True)
class RouterSettings:
    """What the router's start-up log line says of its configuration."""

    listen: tuple[str, ...]  # the endpoints it listens on
    tls: bool  # every endpoint TLS (tls/ or quic/)
    mtls: bool  # ... with client certificates (transport/link/tls/enable_mtls)
    usrpwd: bool  # user/password logins (transport/auth/usrpwd/dictionary_file)
    access_control: bool  # access_control/enabled
    default_permission: str  # access_control/default_permission

    def describe(self) -> str:
        """One line: the endpoints and whether TLS, logins and the access list are on."""
        tls = ("on, client certificates " + ("required" if self.mtls else "not required")
               if self.tls else "off")  # fmt: skip
        acl = f"on, default {self.default_permission}" if self.access_control else "off"
        usrpwd = "on" if self.usrpwd else "off"
        listen = ", ".join(self.listen) or "(none)"
        return f"listening on {listen}; TLS {tls}; user/password {usrpwd}; access control {acl}"


def _get(conf: zenoh.Config, key: str):
    """A key's value as Zenoh has it (its default when the file lacks it)."""
    return json.loads(conf.get_json(key))


def _zenoh_reason(exc: zenoh.ZError) -> str:
    """Zenoh's error on one line, without its Rust source location."""
    text = str(exc)
    inner = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if inner:
        text = inner[1]
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).rstrip(".")


def _check_endpoint(endpoint: str) -> None:
    """A PROTO/ADDRESS endpoint, HOST:PORT for the protocols that take one."""
    what = f"--listen {endpoint}"
    try:
        proto, address = locator_address(endpoint)
    except AddressError:
        raise CommsError(f"{what}: expected PROTO/ADDRESS, e.g. tls/0.0.0.0:7447") from None
    if proto not in _HOST_PORT_PROTOS:
        return
    try:
        split_host_port(address, what)
    except NotHostPortError:
        raise CommsError(f"{what}: expected {proto}/HOST:PORT") from None
    except PortOutOfRangeError as exc:
        raise CommsError(f"{what}: port {exc.port} is out of range (1..65535)") from None


def _check_mode(conf: zenoh.Config, path: Path) -> None:
    mode = _get(conf, "mode")
    if mode != "router":
        said = "no mode" if mode is None else f"mode {json.dumps(mode)}"
        raise CommsError(f'Zenoh config {path}: {said}, expected "mode": "router" '
                         "(tandem router runs a Zenoh router)")  # fmt: skip


def _set_listen(conf: zenoh.Config, listen: list[str]) -> None:
    for endpoint in listen:
        _check_endpoint(endpoint)
    try:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    except zenoh.ZError as exc:
        raise CommsError(f"--listen {' '.join(listen)}: {_zenoh_reason(exc)}") from None


def load_router_config(path: Path, listen: list[str] | None = None) -> zenoh.Config:
    """The router's configuration: the file, checked (`read_zenoh_config`) and in router
    mode, with listen/endpoints replaced by `listen` when given. CommsError (one line
    naming the file or the endpoint) if not."""
    conf = read_zenoh_config(str(path))
    _check_mode(conf, path)
    if listen:
        _set_listen(conf, listen)
    return conf


def router_settings(conf: zenoh.Config) -> RouterSettings:
    """What `conf` says of the router's endpoints, TLS, logins and access control."""
    listen = _get(conf, "listen/endpoints")
    if isinstance(listen, dict):  # Zenoh's per-mode form: {"router": [...], "peer": [...]}
        listen = listen.get("router", [])
    listen = tuple(str(e) for e in listen or [])
    return RouterSettings(
        listen=listen,
        tls=bool(listen) and all(e.split("/", 1)[0] in _TLS_PROTOS for e in listen),
        mtls=bool(_get(conf, "transport/link/tls/enable_mtls")),
        usrpwd=_get(conf, "transport/auth/usrpwd/dictionary_file") is not None,
        access_control=bool(_get(conf, "access_control/enabled")),
        default_permission=str(_get(conf, "access_control/default_permission")),
    )


def _open_router(conf: zenoh.Config, settings: RouterSettings, path: Path) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(settings.listen) or "its endpoints"
        raise CommsError(f"Zenoh router of {path}: cannot listen on {where}: "
                         f"{_zenoh_reason(exc)}") from None  # fmt: skip


def _serve(stop: Stop) -> None:
    """Sleep until a stop signal (its handler raises KeyboardInterrupt here)."""
    while not stop.requested:
        time.sleep(WAIT_POLL_S)


def router_main(config_path: Path, listen: list[str] | None = None) -> int:
    """Run a Zenoh router from config_path until SIGINT, SIGTERM or SIGHUP; returns 0.

    listen: endpoints replacing the file's listen/endpoints (None or []: the file's).
    CommsError (one line) for a bad file or endpoint, or one the router cannot listen on.
    """
    stop = Stop()
    session: zenoh.Session | None = None
    try:
        conf = load_router_config(Path(config_path), listen)
        settings = router_settings(conf)
        log.info("zenoh-router (%s): %s", config_path, settings.describe())
        session = _open_router(conf, settings, Path(config_path))
        say_ready(READY_NAME)
        _serve(stop)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if session is not None:
            session.close()  # bounded: Stop armed its SIGALRM deadline at the signal
