"""`tandem router`: a Zenoh router from a Zenoh JSON5 configuration file (what docker
compose's `zenoh-router` service can run; `tandem.sitl.procs.router`)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]

_HELP = "a Zenoh router from a Zenoh JSON5 configuration file (docker compose's router)"
_DESCRIPTION = (
    'Run a Zenoh router from a Zenoh JSON5 configuration file whose mode is "router" '
    "(docker/zenoh-router.json5: TLS with client certificates, user/password logins, the "
    "access-control list). Prints 'READY zenoh-router' once it listens (and writes "
    "$TANDEM_READY_FILE if set), then serves until SIGINT, SIGTERM or SIGHUP."
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `router` subcommand."""
    p = sub.add_parser("router", help=_HELP, description=_DESCRIPTION)
    p.add_argument("-c", "--config", type=Path, required=True, metavar="FILE",
                   help="the Zenoh JSON5 configuration (mode \"router\")")  # fmt: skip
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="listen here instead of the file's listen/endpoints (repeatable), "
                   "e.g. tls/127.0.0.1:7447")  # fmt: skip
    # process: a Zenoh process, ended PROCESS_EXIT_GRACE_S after it returns should a
    # Zenoh thread keep it (tandem.sitl.cli.main)
    p.set_defaults(func=_main, process="zenoh-router")


def _main(args: argparse.Namespace) -> int:
    from tandem.sitl.procs.router import router_main

    return router_main(args.config, args.listen)
