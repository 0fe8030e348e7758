"""Options shared by every SITL process, and the streams they exchange.

Every process resolves the same scenario from the same arguments, so they agree
on τ, the rates and the seed without talking. Addresses default to loopback.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from tandem.comms.bus import DEFAULT_ENDPOINT
from tandem.sitl.cli.radio_args import add_radio_arguments, radio_with
from tandem.sitl.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    read_gains,
    with_overrides,
)
from tandem.sitl.sim.control_step import add_controller_arguments
from tandem.vehicles.controller_api import QuadSample, UgvSample

__all__ = [
    "GCS_PORT",
    "LAG_S",
    "LAG_TAG",
    "OVERLOAD_LIMIT_S",
    "QUAD_SIM_PORT",
    "QUAD_SYSID",
    "UGV_SIM_PORT",
    "UGV_SYSID",
    "SitlOptions",
    "add_common_arguments",
    "add_overload_argument",
    "batch_rows",
    "check_peer_link",
    "counters_row",
    "options_from_args",
    "sim_address",
]

QUAD_SYSID, UGV_SYSID = 1, 2
QUAD_SIM_PORT, UGV_SIM_PORT = 14580, 14581  # onboard-controller links (UDP)
GCS_PORT = 14550  # where QGroundControl / MAVProxy listen (PX4 SITL sends there)
ZENOH_AUTH_ENV = "TANDEM_ZENOH_AUTH_FILE"
ZENOH_CONFIG_ENV = "TANDEM_ZENOH_CONFIG_FILE"
# Real time: a sim is "behind" when its sim time trails the wall clock (the run's epoch +
# sim time) by more than this (s; why 0.1 s: `tandem.sitl.procs.sims`)
LAG_S = 0.1
# Real time: a sim that stays behind (LAG_S) for this many wall seconds in a row ends the run
# "overloaded" (`--overload-limit`; 0: never). 10 s: far longer than the hiccups a loaded
# machine causes and recovers from (a pause of the garbage collector, another process's
# burst, a slow start of one process: a sim behind runs unpaced, at its lockstep speed of
# about 2.4x real time here, and catches up a 1 s lag in under a second), so it is only
# reached by a machine that cannot keep up; yet short enough that a run that cannot keep
# up ends within seconds instead of recording minutes of a run whose delays are no longer
# τ (a sender more than τ behind makes every radio sample late).
OVERLOAD_LIMIT_S = 10.0
# The tag of the warning lines of a real-time run that does not keep up (a sim behind the
# wall clock, the radio's late samples): `tandem run` shows each of them on the terminal
# while the run goes (it reads them from the processes' logs/NAME.log).
LAG_TAG = "real time:"

# internal streams (not log topics): name → columns
RADIO_TX = {"quad": QuadSample._fields, "ugv": UgvSample._fields}  # float64 row columns
RADIO_USED_COLUMNS = ("t_s", "stamp_s", "delay_s")  # a controller's use of a radio sample
# /mavlink `process`: the sim↔controller link ends (1–4) and the sims' GCS ports (5, 6)
PROCESS_CODE = {
    "quad-sim": 1, "ugv-sim": 2, "quad-ctrl": 3, "ugv-ctrl": 4, "quad-gcs": 5, "ugv-gcs": 6,
}  # fmt: skip


def writer_codes() -> dict[str, dict[str, tuple[int, tuple[int, ...]]]]:
    """For each log topic several processes write (keys.SHARED_LOG_TOPICS): each writer →
    (the column holding the writer's code, the codes it may write there). /mavlink: its own
    ports (a sim also its ground-station port); /params and /failsafe: its vehicle. The
    recorder drops a batch on a writer's key with any other code (reason wrong_writer)."""
    from tandem.analysis.logformat.schema import TOPICS
    from tandem.sitl.procs.vehicle_params import VEHICLE_CODE

    q, u = VEHICLE_CODE["quad"], VEHICLE_CODE["ugv"]
    p = PROCESS_CODE
    table = {
        "/mavlink": ("process", {"quad-sim": (p["quad-sim"], p["quad-gcs"]),
                                 "ugv-sim": (p["ugv-sim"], p["ugv-gcs"]),
                                 "quad-ctrl": (p["quad-ctrl"],), "ugv-ctrl": (p["ugv-ctrl"],)}),
        "/params": ("vehicle", {"quad-sim": (q,), "quad-ctrl": (q,), "ugv-sim": (u,),
                                "ugv-ctrl": (u,)}),
        "/failsafe": ("vehicle", {"quad-ctrl": (q,), "ugv-ctrl": (u,)}),
    }  # fmt: skip
    return {
        topic: {w: (TOPICS[topic].columns.index(col), codes) for w, codes in writers.items()}
        for topic, (col, writers) in table.items()
    }


def counters_row(t_s: float, process: str, c) -> tuple:
    """The /mavlink row of a port's traffic counters (anything with tx, rx, rx_bad, rx_stale
    and rx_foreign: `tandem.comms.simlink.Counters`, `GcsEndpoint.link_counters`)."""
    return (t_s, PROCESS_CODE[process], c.tx, c.rx, c.rx_bad, c.rx_stale, c.rx_foreign)


@dataclass(frozen=True)
class SitlOptions:
    """What every SITL process is started with."""

    scenario: str
    delay_s: float | None = None
    duration_s: float | None = None
    seed: int | None = None
    endpoint: str = DEFAULT_ENDPOINT
    realtime: bool = False
    host: str = "127.0.0.1"
    quad_port: int = QUAD_SIM_PORT
    ugv_port: int = UGV_SIM_PORT
    gcs: str = f"127.0.0.1:{GCS_PORT}"
    peer_timeout_s: float = 20.0
    # real time, sims: wall seconds behind the wall clock before the run ends
    # "overloaded" (`OVERLOAD_LIMIT_S`; 0: never)
    overload_limit_s: float = OVERLOAD_LIMIT_S
    sim_host: str | None = None  # controllers: where their sim is (default: host)
    quad_controller: str | None = None  # "pkg.module:Class" instead of the scenario's
    ugv_controller: str | None = None
    # controllers: exchange the samples over this MAVLink link (comms/peerlink.py:
    # udp:BIND_HOST:PORT listens, udpout:HOST:PORT sends to) instead of the Zenoh radio;
    # real time only
    peer_link: str | None = None
    # prefix every Zenoh key with tandem/<run_id>/ (comms/keys.py); None: plain tandem/
    run_id: str | None = None
    # radio impairments replacing the scenario's [radio] values, key by key (None: the
    # scenario's); every process gets them, so the radio, the controllers and the
    # recorder's metadata resolve the same scenario
    loss: float | None = None
    jitter_s: float | None = None
    outages: tuple[tuple[float, float], ...] | None = None
    # sims: sign the ground-station links with the passphrase in this file
    # (`tandem.comms.signing`; else $TANDEM_SIGNING_KEY_FILE; neither: unsigned)
    signing_key: str | None = None
    # sims, real time: take PARAM_SET from an unsigned ground station (without it, and
    # without signing, another local user could retune a run: refused)
    gcs_control: bool = False
    # a gains file ({"K": ...}, `tandem design --out`) replacing the scenario's design
    gains: str | None = None
    # Zenoh user/password authentication: a `user:password` file, mode 0600
    # (`tandem.comms.bus.read_auth_file`; else $TANDEM_ZENOH_AUTH_FILE; neither: none)
    zenoh_auth: str | None = None
    # a Zenoh JSON5 configuration under what tandem sets (mode, the one endpoint, scouting): TLS,
    # user/password, access control (`tandem.comms.bus.read_zenoh_config`; else
    # $TANDEM_ZENOH_CONFIG_FILE; neither: Zenoh's defaults)
    zenoh_config: str | None = None

    def resolve(self) -> Scenario:
        """The scenario with the overrides, validated (ScenarioError if bad)."""
        base = load_scenario(self.scenario)
        radio = radio_with(base.radio, self.loss, self.jitter_s, self.outages)
        gains = read_gains(self.gains) if self.gains is not None else None
        sc = with_overrides(base, self.delay_s, self.duration_s, self.seed, self.quad_controller,
                            self.ugv_controller, radio=radio, gains=gains)  # fmt: skip
        if sc.control_rate_hz > 1000:
            raise ScenarioError(
                "run.control_rate_hz: the SITL carries sim time in MAVLink time_boot_ms, "
                f"so it needs a control rate of at most 1000 Hz, got {sc.control_rate_hz}"
            )
        return sc

    @property
    def gcs_address(self) -> tuple[str, int]:
        from tandem.comms.address import split_host_port

        return split_host_port(self.gcs, "--gcs")

    def as_args(self) -> list[str]:
        """The command-line arguments that reproduce these options."""
        out = [self.scenario]
        if self.delay_s is not None:
            out += ["--delay", repr(self.delay_s)]
        if self.duration_s is not None:
            out += ["--duration", repr(self.duration_s)]
        if self.seed is not None:
            out += ["--seed", str(self.seed)]
        out += ["--zenoh", self.endpoint, "--host", self.host]
        out += ["--quad-port", str(self.quad_port), "--ugv-port", str(self.ugv_port)]
        out += ["--gcs", self.gcs, "--peer-timeout", repr(self.peer_timeout_s)]
        out += ["--overload-limit", repr(self.overload_limit_s)]
        if self.sim_host is not None:
            out += ["--sim-host", self.sim_host]
        if self.quad_controller is not None:
            out += ["--quad-controller", self.quad_controller]
        if self.ugv_controller is not None:
            out += ["--ugv-controller", self.ugv_controller]
        if self.peer_link is not None:
            out += ["--peer-link", self.peer_link]
        if self.run_id is not None:
            out += ["--run-id", self.run_id]
        if self.loss is not None:
            out += ["--loss", repr(self.loss)]
        if self.jitter_s is not None:
            out += ["--jitter", repr(self.jitter_s)]
        for start, length in self.outages or ():
            out += ["--outage", f"{start!r}:{length!r}"]
        if self.signing_key is not None:
            out += ["--signing-key", self.signing_key]
        out += ["--gcs-control" if self.gcs_control else "--no-gcs-control"]
        if self.gains is not None:
            out += ["--gains", self.gains]
        if self.zenoh_auth is not None:
            out += ["--zenoh-auth", self.zenoh_auth]
        if self.zenoh_config is not None:
            out += ["--zenoh-config", self.zenoh_config]
        if self.realtime:
            out.append("--realtime")
        return out


def _optional_float(text: str) -> float | None:
    """A float, or None for an empty string (docker compose cannot drop an argument)."""
    if text.strip() == "":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None


def _limit_seconds(text: str) -> float:
    """--overload-limit: seconds, finite and ≥ 0."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"expected seconds ≥ 0 (0: no limit), got {text!r}")
    return value


def add_overload_argument(p: argparse.ArgumentParser) -> None:
    """--overload-limit S (`tandem run` and the process subcommands)."""
    p.add_argument("--overload-limit", type=_limit_seconds, default=OVERLOAD_LIMIT_S,
                   metavar="S",
                   help="real time: end the run (ended_by overloaded) once a sim has been "
                   f"more than {LAG_S:g} s behind the wall clock for S wall seconds in a row; 0: "
                   f"never, only warn (default {OVERLOAD_LIMIT_S:g})")  # fmt: skip


def sim_address(opts: SitlOptions, port: int) -> tuple[str, int]:
    """A controller's sim address, resolved once (sendto would look a name up each time)."""
    import socket

    host = opts.sim_host or opts.host
    try:
        return socket.gethostbyname(host), port
    except OSError as exc:
        from tandem.comms.errors import CommsError

        raise CommsError(f"--sim-host {host}: cannot resolve it ({exc})") from None


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments every SITL process takes."""
    p.add_argument("scenario", help="built-in scenario name or .toml path")
    p.add_argument("--delay", type=_optional_float, metavar="S",
                   help="override τ (s); empty: the scenario's own")  # fmt: skip
    p.add_argument("--duration", type=_optional_float, metavar="S",
                   help="override the duration (s); empty: the scenario's own")  # fmt: skip
    p.add_argument("--seed", type=int, metavar="N", help="override the seed")
    p.add_argument("--zenoh", default=DEFAULT_ENDPOINT, help="Zenoh router endpoint")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=False,
                   help="pace to the wall clock (default: lockstep)")  # fmt: skip
    p.add_argument("--host", default="127.0.0.1", help="address the sims bind (loopback)")
    p.add_argument("--quad-port", type=int, default=QUAD_SIM_PORT, help="quad-sim UDP port")
    p.add_argument("--ugv-port", type=int, default=UGV_SIM_PORT, help="ugv-sim UDP port")
    p.add_argument("--gcs", default=f"127.0.0.1:{GCS_PORT}", help="ground station HOST:PORT")
    p.add_argument("--sim-host", default=None, metavar="HOST",
                   help="controllers: the host of their sim (default: --host)")  # fmt: skip
    p.add_argument("--peer-timeout", type=float, default=20.0, metavar="S",
                   help="wall seconds a lockstep peer may stay silent")  # fmt: skip
    add_overload_argument(p)
    p.add_argument("--peer-link", default=None, metavar="ADDR",
                   help="controllers: exchange samples with the other vehicle over MAVLink on "
                   "udp:BIND_HOST:PORT (listen, answer the last sender) or udpout:HOST:PORT "
                   "(send there) instead of the Zenoh radio; needs --realtime")  # fmt: skip
    p.add_argument("--run-id", default=None, metavar="ID",
                   help="prefix every Zenoh key with tandem/ID/ (letters, digits, _ or -; "
                   "default: none, plain tandem/)")  # fmt: skip
    add_controller_arguments(p)
    add_radio_arguments(p)  # every process: they all resolve the same [radio]
    add_signing_argument(p)
    add_gains_argument(p)
    add_zenoh_auth_argument(p)


def add_zenoh_auth_argument(p: argparse.ArgumentParser) -> None:
    """--zenoh-auth FILE and --zenoh-config FILE (`tandem run` and the process
    subcommands)."""
    p.add_argument("--zenoh-auth", default=None, metavar="FILE",
                   help="Zenoh user/password authentication: FILE holds user:password lines "
                   "(mode 0600); the router admits only them, a client logs in with the "
                   "first (default: $TANDEM_ZENOH_AUTH_FILE; neither: tandem run writes a "
                   "per-run secret, a process started alone uses none)")  # fmt: skip
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 configuration (TLS certificates for tls/HOST:PORT "
                   "endpoints, user/password, access_control) under what tandem sets: mode, "
                   "the one endpoint (its own listen/connect endpoints are not used), "
                   "scouting; private keys, dictionary files and a FILE holding a password "
                   "must be mode 0600 (default: $TANDEM_ZENOH_CONFIG_FILE)")  # fmt: skip


def zenoh_auth_file(given: str | None) -> str | None:
    """--zenoh-auth, else $TANDEM_ZENOH_AUTH_FILE, as an absolute path, checked (CommsError,
    one line, if it cannot be used); None: no authentication."""
    import os
    from pathlib import Path

    from tandem.comms.bus import read_auth_file

    path = given or os.environ.get(ZENOH_AUTH_ENV) or None
    if path is None:
        return None
    path = str(Path(path).resolve())
    read_auth_file(path)
    return path


def zenoh_config_file(given: str | None) -> str | None:
    """--zenoh-config, else $TANDEM_ZENOH_CONFIG_FILE, as an absolute path, checked
    (`tandem.comms.bus.read_zenoh_config`: CommsError, one line, if Zenoh would refuse it
    or a file it names is missing); None: none."""
    import os
    from pathlib import Path

    from tandem.comms.bus import read_zenoh_config

    path = given or os.environ.get(ZENOH_CONFIG_ENV) or None
    if path is None:
        return None
    path = str(Path(path).resolve())
    read_zenoh_config(path)
    return path


def check_auth_sources(auth: str | None, config: str | None) -> None:
    """CommsError (one line) if both the auth file and the Zenoh configuration set the
    user/password (the auth file's would silently replace the configuration's)."""
    from tandem.comms.bus import read_zenoh_config, usrpwd_settings
    from tandem.comms.errors import CommsError

    if auth is None or config is None:
        return
    if usrpwd_settings(read_zenoh_config(config)):
        raise CommsError(f"Zenoh auth file {auth} and transport/auth/usrpwd of Zenoh config "
                         f"{config} both set the user/password: give one of them")  # fmt: skip


def check_run_usrpwd(config: str | None) -> None:
    """`tandem run`: CommsError (one line) if the Zenoh configuration sets a part of the
    user/password authentication only, or a user and password its dictionary lacks. The
    run's router (the radio) and every process read the same file: with a dictionary_file
    and no user the processes cannot log in, with a user and no dictionary_file the router
    admits no one; either way the run would wait for its router and fail."""
    from tandem.comms.bus import read_zenoh_config, usrpwd_settings
    from tandem.comms.errors import CommsError
    from tandem.comms.files import read_text

    if config is None:
        return
    got = usrpwd_settings(read_zenoh_config(config))
    if not got:
        return  # a per-run secret
    missing = [k for k in ("dictionary_file", "user", "password") if k not in got]
    if missing:
        raise CommsError(f"Zenoh config {config}: transport/auth/usrpwd lacks "
                         f"{' and '.join(missing)}; tandem run's router and processes share "
                         "it: give dictionary_file, user and password, or none of them (a "
                         "per-run secret)")  # fmt: skip
    users, user = got["dictionary_file"], got["user"]
    # a regular file of at most 1 MiB (FileReadError, a CommsError: one line naming it)
    lines = read_text(users, f"Zenoh config {config}: dictionary_file").splitlines()
    if f"{user}:{got['password']}" not in (ln.strip() for ln in lines):
        raise CommsError(f"Zenoh config {config}: transport/auth/usrpwd user {user} with its "
                         f"password is not in dictionary_file {users}: the run's processes "
                         "could not log in")  # fmt: skip


def zenoh_security_extra(args: argparse.Namespace) -> dict:
    """The SitlOptions fields of `tandem run`'s Zenoh security options (--zenoh-auth,
    --zenoh-config), checked before anything runs (CommsError, one line)."""
    extra = {}
    auth = zenoh_auth_file(args.zenoh_auth)
    if auth is not None:
        extra["zenoh_auth"] = auth
    config = zenoh_config_file(getattr(args, "zenoh_config", None))
    if config is not None:
        extra["zenoh_config"] = config
    check_auth_sources(auth, config)
    if auth is None:
        check_run_usrpwd(config)
    return extra


def add_gains_argument(p: argparse.ArgumentParser) -> None:
    """--gains FILE (`tandem run` and the process subcommands)."""
    p.add_argument("--gains", default=None, metavar="FILE",
                   help='the design K from FILE ({"K": [[4], [4]]}, as tandem design --out '
                   "writes) instead of the scenario's")  # fmt: skip


def add_signing_argument(p: argparse.ArgumentParser) -> None:
    """--signing-key FILE and --gcs-control (`tandem run` and the process subcommands)."""
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="sign the ground-station links (MAVLink 2) with the passphrase in FILE, "
                   "as MAVProxy's 'signing setup PASSPHRASE' (default: "
                   "$TANDEM_SIGNING_KEY_FILE; neither: unsigned)")  # fmt: skip
    p.add_argument("--gcs-control", action=argparse.BooleanOptionalAction, default=False,
                   help="real time: apply PARAM_SET from a ground station that does not "
                   "sign (default: refused with a reason unless --signing-key is given, so "
                   "that no other local user can retune the run; telemetry is served either "
                   "way)")  # fmt: skip


def check_peer_link(opts: SitlOptions) -> None:
    """A --peer-link that parses and runs in real time (CommsError, one line, if not)."""
    from tandem.comms.errors import CommsError
    from tandem.comms.peerlink import parse_peer_link

    if opts.peer_link is None:
        return
    parse_peer_link(opts.peer_link)
    if not opts.realtime:
        raise CommsError(
            f"--peer-link {opts.peer_link} needs --realtime (a real telemetry link "
            "cannot run in lockstep)"
        )


def _check_gcs(text: str, resolve: bool) -> None:
    """--gcs HOST:PORT with a port in 1..65535 and, for the sims (resolve), a host that
    resolves (IPv4, as `tandem.comms.gcs` does): CommsError, one line, if not. Checked when
    a process starts, before it opens anything (a sim that failed later, with its Zenoh
    session open, would not exit)."""
    import socket

    from tandem.comms.address import AddressError, split_host_port
    from tandem.comms.errors import CommsError

    try:
        host, port = split_host_port(text, "--gcs")
    except AddressError as exc:
        raise CommsError(str(exc)) from None
    if resolve:
        try:
            socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise CommsError(f"--gcs {text}: cannot resolve {host} ({exc})") from None


def options_from_args(a: argparse.Namespace) -> SitlOptions:
    """SitlOptions from parsed arguments, with the Zenoh keys prefixed by its run id
    (CommsError for a --peer-link that cannot run or a bad --run-id)."""
    from tandem.comms import keys
    from tandem.comms.errors import CommsError

    opts = SitlOptions(
        scenario=a.scenario,
        delay_s=a.delay,
        duration_s=a.duration,
        seed=a.seed,
        endpoint=a.zenoh,
        realtime=a.realtime,
        host=a.host,
        quad_port=a.quad_port,
        ugv_port=a.ugv_port,
        gcs=a.gcs,
        peer_timeout_s=a.peer_timeout,
        overload_limit_s=a.overload_limit,
        sim_host=a.sim_host,
        quad_controller=a.quad_controller,
        ugv_controller=a.ugv_controller,
        peer_link=a.peer_link,
        run_id=a.run_id,
        loss=a.loss,
        jitter_s=a.jitter,
        outages=tuple(a.outage) if a.outage else None,
        signing_key=a.signing_key,
        gcs_control=a.gcs_control,
        gains=a.gains,
        zenoh_auth=zenoh_auth_file(a.zenoh_auth),
        zenoh_config=zenoh_config_file(a.zenoh_config),
    )
    from tandem.sitl.procs.common import set_bus_auth

    check_auth_sources(opts.zenoh_auth, opts.zenoh_config)
    set_bus_auth(opts.zenoh_auth, opts.zenoh_config)
    check_peer_link(opts)
    _check_gcs(opts.gcs, resolve=getattr(a, "process", None) in ("quad-sim", "ugv-sim"))
    try:  # once, at the process's start, before any key is spelled
        keys.set_run_id(opts.run_id)
    except ValueError as exc:
        raise CommsError(f"--run-id: {exc}") from None
    return opts


def batch_rows(sc: Scenario, cap: int = 100) -> int:
    """Rows per message for streams the lockstep waits on: small enough to never deadlock.

    A receiver waits for a sample stamped τ earlier, so a batch must be well under
    τ's number of steps (a quarter of it), and at least one row.
    """
    return max(1, min(cap, sc.delay_steps // 4))
