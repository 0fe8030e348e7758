"""The `tandem` command: every subcommand is parsed here, in one place.

Each command module exposes `register(subparsers)`, which adds its subparsers and
sets `func` (a callable taking the parsed namespace and returning an exit status).
Expected errors (bad input) are `CliError` or one of the packages' own error types
(`EXPECTED_ERRORS`): one line on stderr and exit status 2, never a traceback. A failure of
the machine rather than of the input, an OSError of a full disk, an exhausted quota or a
file system gone read-only (`ENVIRONMENT_ERRNOS`), is one line too, "No space left on
device: PATH", and exit status 1.
"""

from __future__ import annotations

import argparse
import errno
import logging
import re
import sys
import time
from pathlib import Path

__all__ = ["ENVIRONMENT_ERRNOS", "CliError", "default_run_folder", "main", "writable_folder"]

EXIT_OK = 0
EXIT_NEGATIVE = 1
EXIT_BAD_INPUT = 2
# a SITL process still there this long after its subcommand ended (a thread of Zenoh's
# callbacks left by a session an error kept from closing) is ended with its status
PROCESS_EXIT_GRACE_S = 3.0


# OSErrors that say the machine, not the input, failed: one line, exit status 1
ENVIRONMENT_ERRNOS = frozenset(
    e for e in (errno.ENOSPC, getattr(errno, "EDQUOT", None), errno.EROFS) if e is not None
)


class CliError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


# the longest folder name a run's default folder takes from its scenario's name
_FOLDER_NAME_CHARS = 100


def default_run_folder(name: str, prefix: str = "") -> Path:
    """runs/PREFIXNAME-YYYYmmdd-HHMMSS, the default output folder of a run of the scenario
    `name`, always a folder directly under runs/: the name is the scenario file's, so it
    is made one plain file name (anything but letters, digits, '.', '_' and '-' becomes
    '_', leading and trailing dots and underscores dropped: no '..', no '/', no NUL; at
    most 100 characters; "scenario" if nothing is left)."""
    safe = re.sub(r"[^\w.-]+", "_", name).strip("._")[:_FOLDER_NAME_CHARS] or "scenario"
    return Path("runs") / f"{prefix}{safe}-{time.strftime('%Y%m%d-%H%M%S')}"


def writable_folder(folder: Path, what: str, files: tuple[str, ...] = ()) -> Path:
    """`folder`, created if missing, after a trial write in it: CliError (one line naming
    the folder or file and the reason) if it is not a folder, cannot be created or cannot
    be written. Permission bits are not consulted but tried, so that a read-only mount or
    an immutable folder fails here for root too. files: names in it that will be
    overwritten, checked too when they exist.
    """
    import os
    import tempfile

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise CliError(f"{what} {folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"{what} {folder}: cannot create the folder ({_reason(exc)})") from None
    try:
        fd, trial = tempfile.mkstemp(prefix=".tandem-write-test-", dir=folder)
    except OSError as exc:
        if exc.errno in ENVIRONMENT_ERRNOS and exc.errno != errno.EROFS:  # a full disk
            raise OSError(exc.errno, exc.strerror, str(folder)) from None
        raise CliError(f"{what} {folder}: cannot write in the folder ({_reason(exc)})") from None
    os.close(fd)
    os.unlink(trial)
    for name in files:
        path = folder / name
        if not path.exists():
            continue
        if path.is_dir():
            raise CliError(f"{what} {path}: is a folder, not a file")
        try:
            with open(path, "r+b"):  # opened for writing, not truncated
                pass
        except OSError as exc:
            raise CliError(f"{what} {path}: cannot overwrite it ({_reason(exc)})") from None
    return folder


def _reason(exc: OSError) -> str:
    return exc.strerror or exc.__class__.__name__


def _expected_errors() -> tuple[type[BaseException], ...]:
    from tandem.analysis.errors import AnalysisError
    from tandem.comms.errors import CommsError
    from tandem.sitl.scenario import ScenarioError
    from tandem.sitl.sim.control_step import ControllerError
    from tandem.vehicles.design import DesignError

    return (
        CliError,
        DesignError,
        AnalysisError,
        ScenarioError,
        ControllerError,
        CommsError,
        FileNotFoundError,
        IsADirectoryError,
        NotADirectoryError,
        PermissionError,
    )


EXPECTED_ERRORS = _expected_errors()


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every subcommand registered."""
    from tandem.sitl.cli import analysis as analysis_cli
    from tandem.sitl.cli import design as design_cli
    from tandem.sitl.cli import log as log_cli
    from tandem.sitl.cli import procs as proc_cli
    from tandem.sitl.cli import router as router_cli
    from tandem.sitl.cli import run as run_cli

    parser = _Parser(
        prog="tandem",
        description="SITL bench: a quadrotor lands on a skid-steered UGV over a delayed radio.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    run_cli.register(sub)
    analysis_cli.register(sub)
    design_cli.register(sub)
    log_cli.register(sub)
    proc_cli.register(sub)
    router_cli.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `tandem` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    status = 1  # an exception nobody expected: its traceback, exit status 1
    try:
        status = _dispatch(args)
        return status
    except SystemExit as exc:  # its own status, should the process linger after it
        status = exc.code if isinstance(exc.code, int) else 1
        raise
    finally:  # a SITL process subcommand run as the program (not main(argv) from Python)
        if argv is None and getattr(args, "process", None) is not None:
            _exit_within(PROCESS_EXIT_GRACE_S, lambda: status)


def _exit_within(grace_s: float, status) -> None:
    """End this process with status() if it is still there after grace_s: the interpreter
    waits for every non-daemon thread at exit, and Zenoh's callback threads live as long
    as their session, so a process whose error skipped a session's close would never end
    (and its run would wait for it until the launcher's timeout). It covers a hang in
    thread shutdown and atexit handlers, not one after the interpreter's finalization
    has begun (the timer then cannot run)."""
    import contextlib
    import os
    import threading

    def end() -> None:
        for f in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                f.flush()
        os._exit(status())

    timer = threading.Timer(grace_s, end)
    timer.daemon = True  # runs while the interpreter waits for the others, dies with it
    timer.start()


def _dispatch(args: argparse.Namespace) -> int:
    """Run the subcommand: its status, or the status of the error it raised (one line)."""
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # inside the try: a reader that left is a BrokenPipeError here
        return status
    except EXPECTED_ERRORS as exc:
        msg = str(exc) or exc.__class__.__name__
        if isinstance(exc, OSError) and exc.filename is not None:
            msg = f"{exc.strerror}: {exc.filename}"
        print(f"tandem {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"tandem {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `tandem log info … | head`: the reader left, nothing to say
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a full disk (and the like): the machine's failure, one line
        if exc.errno not in ENVIRONMENT_ERRNOS:
            raise
        where = f": {exc.filename}" if exc.filename is not None else ""
        print(f"tandem {args.command}: error: {exc.strerror}{where}", file=sys.stderr)
        return EXIT_NEGATIVE
