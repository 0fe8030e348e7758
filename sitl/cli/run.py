"""`tandem run` and `tandem scenarios`."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import secrets
import signal
import socket
import sys
import time
from pathlib import Path

from tandem.analysis.textfmt import fmt_value
from tandem.comms.files import SUMMARY_LIMIT, FileReadError, read_text, write_atomic
from tandem.comms.signing import SIGNING_KEY_ENV, read_key_file
from tandem.sitl.cli.main import ENVIRONMENT_ERRNOS, CliError, default_run_folder, writable_folder
from tandem.sitl.cli.radio_args import add_radio_arguments, radio_override
from tandem.sitl.procs.options import (
    LAG_TAG,
    add_gains_argument,
    add_overload_argument,
    add_signing_argument,
    add_zenoh_auth_argument,
    zenoh_security_extra,
)
from tandem.sitl.scenario import (
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    read_gains,
    with_overrides,
)
from tandem.sitl.sim.control_step import add_controller_arguments

__all__ = ["register", "run_main"]

_FOXGLOVE_PORT = 8765  # tandem.sitl.live_view.DEFAULT_PORT (not imported: foxglove-sdk loads late)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the run and scenarios subcommands."""
    p = sub.add_parser(
        "run",
        help="run a scenario (the in-process engine with --inprocess)",
        description="Run a landing scenario and write DIR/run.mcap and DIR/summary.json.",
    )
    p.add_argument(
        "scenario", help="built-in scenario name (see `tandem scenarios`) or a .toml path"
    )
    p.add_argument("--inprocess", action="store_true", help="the in-process reference engine")
    p.add_argument("--realtime", action="store_true", help="pace to the wall clock (SITL only)")
    p.add_argument("--out", type=Path, help="output folder (default runs/SCENARIO-TIMESTAMP)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    p.add_argument("--delay", type=float, metavar="S", help="override the radio delay τ (s)")
    p.add_argument("--duration", type=float, metavar="S", help="override the duration (s)")
    p.add_argument("--seed", type=int, metavar="N", help="override the random seed")
    add_controller_arguments(p)
    add_radio_arguments(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--plots", action="store_true", help="write the paper's figures as PNG")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--gcs",
        default=None,
        metavar="HOST:PORT",
        help="SITL: where the sims send ground-station traffic (127.0.0.1:14550)",
    )
    p.add_argument(
        "--zenoh",
        default=None,
        metavar="ENDPOINT",
        help="SITL: the Zenoh endpoint the radio hosts (default: a free loopback TCP port)",
    )
    p.add_argument(
        "--ports",
        default=None,
        metavar="QUAD,UGV",
        help="SITL: UDP ports of the sims' controller links (default: two free loopback ports)",
    )
    p.add_argument(
        "--run-id",
        default=None,
        metavar="ID",
        help="SITL: the run's Zenoh key prefix tandem/ID/ (default: a random hex id)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=_FOXGLOVE_PORT,
        type=int,
        default=None,
        metavar="PORT",
        help="serve the run live to Foxglove over WebSocket on 127.0.0.1:PORT "
        f"(default {_FOXGLOVE_PORT}; the recorder serves it in SITL)",
    )
    add_overload_argument(p)  # (SITL --realtime only)
    add_signing_argument(p)
    add_gains_argument(p)
    add_zenoh_auth_argument(p)
    p.set_defaults(func=run_main)

    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.add_argument("--json", action="store_true", help="print as JSON")
    s.set_defaults(func=scenarios_main)


def scenarios_main(args: argparse.Namespace) -> int:
    """List the built-in scenarios with their key settings."""
    items = []
    for name in builtin_scenarios():
        sc = load_scenario(name)
        items.append({
            "name": name,
            "delay_s": sc.delay_s,
            "duration_s": sc.duration_s,
            "noise": sc.noise_on,
            "wind": sc.wind_on,
            "drag": sc.drag_on,
            "design": sc.design.method,
            "description": sc.description,
        })  # fmt: skip
    if args.json:
        print(json.dumps(items, indent=2))
        return 0
    print(f"{'name':<18} {'delay_s':>7} {'duration_s':>10}  {'noise/wind/drag':<15} description")
    for it in items:
        env = "/".join("on" if it[k] else "off" for k in ("noise", "wind", "drag"))
        print(
            f"{it['name']:<18} {it['delay_s']:>7g} {it['duration_s']:>10g}  {env:<15} "
            f"{it['description']}"
        )
    return 0


class _Progress:
    """One status line on stderr (only on a terminal): sim time, wall time, speed."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def __call__(self, t_s: float, duration_s: float) -> None:
        if not self.enabled:
            return
        wall = time.perf_counter() - self.t0
        rtf = t_s / wall if wall > 0 else 0.0
        sys.stderr.write(
            f"\r  sim {t_s:8.1f} / {duration_s:g} s   wall {wall:6.1f} s   {rtf:6.1f}x real time"
        )
        sys.stderr.flush()

    def clear(self) -> None:
        """Blank the status line (before another line is printed; the next call redraws it)."""
        if self.enabled:
            sys.stderr.write("\r\x1b[K")

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


class _LagLines:
    """A real-time SITL run's warnings that it does not keep up (the lines tagged
    `LAG_TAG`: a sim behind the wall clock, the radio's late samples), shown on stderr
    while the run goes, each once, as "tandem run: MESSAGE".

    The launcher keeps each process's stderr in DIR/logs/NAME.log (its stdout carries only
    READY and PROGRESS lines): `poll`, called with each progress update (every 50 ms once
    every process is ready), reads what the sims' and the radio's logs gained since, at
    most every POLL_S, and once more at the end (`poll(final=True)`).
    """

    NAMES = ("quad-sim", "ugv-sim", "radio")
    POLL_S = 0.2

    def __init__(self, log_dir: Path, status: _Progress) -> None:
        self.log_dir, self.status = log_dir, status
        self.pos = dict.fromkeys(self.NAMES, 0)
        self.rest = dict.fromkeys(self.NAMES, b"")
        self.started = False  # the processes run (their logs are this run's)
        self.next_s = 0.0

    def poll(self, final: bool = False) -> None:
        now = time.monotonic()
        if final and not self.started:
            return
        self.started = True
        if not final and now < self.next_s:
            return
        self.next_s = now + self.POLL_S
        tag = f": {LAG_TAG} "
        for name in self.NAMES:
            try:
                with open(self.log_dir / f"{name}.log", "rb") as f:
                    f.seek(self.pos[name])
                    data = f.read()
            except OSError:
                continue
            self.pos[name] += len(data)
            *lines, self.rest[name] = (self.rest[name] + data).split(b"\n")
            for raw in lines:
                line = raw.decode(errors="replace")
                if line.startswith("WARNING ") and tag in line:  # WARNING LOGGER: MESSAGE
                    self.status.clear()
                    print(f"tandem run: {line.split(': ', 1)[1]}", file=sys.stderr, flush=True)


def _out_dir(args: argparse.Namespace, name: str) -> Path:
    """The run's folder, created and tried for writing (CliError, one line, if it cannot
    be): an existing run.mcap is kept unless --force, and then must be writable."""
    out = args.out or default_run_folder(name)  # (a name confined to one folder in runs/)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a folder")
    if (out / "run.mcap").exists() and not args.force:
        raise CliError(f"{out / 'run.mcap'} already exists (use --force to overwrite it)")
    return writable_folder(out, "--out", files=("run.mcap", "summary.json"))


# what `tandem.analysis.plots.plot_run` reads of a run (beside the summary's topics) and
# of its noise-free twin
_PLOT_TOPICS = ("/relative", "/landing", "/contact", "/quad/state", "/ugv/state")
_TWIN_TOPICS = ("/relative",)


def run_main(args: argparse.Namespace) -> int:
    """Run a scenario with the chosen engine, write the log, summary and plots."""
    try:
        base = load_scenario(args.scenario)
        radio = radio_override(args, base.radio)
        gains = read_gains(args.gains) if args.gains else None
        sc = with_overrides(base, args.delay, args.duration, args.seed, args.quad_controller,
                            args.ugv_controller, radio=radio, gains=gains)  # fmt: skip
    except ScenarioError as exc:
        raise CliError(f"scenario {args.scenario}: {exc}") from None
    if args.foxglove is not None:  # taken: one line before anything runs
        _check_free("--foxglove", socket.SOCK_STREAM, _LOOPBACK, args.foxglove)
    if not args.inprocess:
        return _run_sitl(args, sc)
    if args.realtime:  # (--gcs, --zenoh, --ports, --run-id: SITL only, and ignored here)
        raise CliError("--realtime applies to the SITL engine only, not --inprocess")
    live = _live_view(args.foxglove, sc) if args.foxglove is not None else None
    try:  # the live view is stopped on every way out, the log closed first
        return _run_inprocess(args, sc, live)
    finally:
        if live is not None:
            live.close()


def _run_inprocess(args: argparse.Namespace, sc, live) -> int:
    """The in-process run (log, summary, plots), its rows also served by `live` if any.

    SIGINT, SIGTERM and SIGHUP (`_StopSignals`), also when sent to the whole process group
    (Ctrl-C, `timeout`): the log writer's child does not see them (`_start_writer`), the
    simulation stops, the log gets its outcome and footer, summary.json says
    "interrupted", one line, exit status 128 + N. A full disk (the log writer's, or the
    summary's): OSError ENOSPC naming the file (one line, exit status 1: `main`), the log
    keeping what the writer wrote, summary.json never half written (`write_atomic`)."""
    from tandem.analysis.logformat.schema import (
        METADATA_DESIGN,
        METADATA_ENGINE,
        METADATA_OUTCOME,
        METADATA_SCENARIO,
    )
    from tandem.sitl.sim.engine import SUMMARY_TOPICS, run_inprocess
    from tandem.sitl.sim.summary import outcome, summarize

    out = _out_dir(args, sc.name)
    log_path = out / "run.mcap"
    progress = _Progress(not args.quiet)
    # watched live: the engine hands rows over every ~1 s of sim time (~0.02-0.3 s of
    # wall), the writer still gets them in blocks of _FLUSH_STEPS: the same log bytes
    flush = _FLUSH_STEPS if live is None else _live_flush_steps(sc.physics_rate_hz)
    stop = _StopSignals()
    rec, t0 = None, time.perf_counter()
    try:
        with stop:
            # writes in a child process while we simulate: the flat topics and Foxglove's
            writer, mask = _start_writer(log_path)
            sink = writer if live is None else _Tee(writer, live, _FLUSH_STEPS // flush)
            try:
                try:
                    stop.armed = True  # from here a signal interrupts the run
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # (one held lands here)
                    if stop.got is not None:  # one came before the writer was started
                        raise KeyboardInterrupt
                    writer.metadata(METADATA_SCENARIO, sc.to_dict())
                    writer.metadata(METADATA_DESIGN, sc.design.to_dict())
                    writer.metadata(METADATA_ENGINE, {"engine": "inprocess"})
                    t0 = time.perf_counter()
                    # every row goes to the log; the record keeps what the summary (and
                    # the figures) read: a 3600 s run peaks at 0.24 GB, not 4.4
                    # (bench_memory.py)
                    keep = _PLOT_TOPICS if args.plots else SUMMARY_TOPICS
                    rec = run_inprocess(sc, sink=sink, progress=progress, keep=keep,
                                        flush_steps=flush)  # fmt: skip
                    if sink is not writer:
                        sink.finish()
                    stop.armed = False
                except KeyboardInterrupt:  # Ctrl-C, SIGTERM, SIGHUP: the log keeps it all
                    stop.armed, rec = False, None
                    stop.got = stop.got or signal.SIGINT
                    if sink is not writer:
                        sink.finish()  # the rows the engine handed over, all in the log
                    writer.metadata(METADATA_OUTCOME, {
                        "completed": False, "ended_by": "interrupted",
                        "end_time_s": writer.last_time_s.get("/relative", 0.0),
                        "detail": stop.detail,
                    })  # fmt: skip
                else:
                    writer.metadata(METADATA_OUTCOME, outcome(rec))
            finally:
                stop.armed = False
                try:
                    writer.close()  # whatever happened, what was recorded stays readable
                finally:
                    progress.done()
            if rec is None:
                return _inprocess_interrupted(sc, out, time.perf_counter() - t0, stop.detail,
                                              stop.got)  # fmt: skip
            rec.wall_s = time.perf_counter() - t0  # including the log writing
            summary = summarize(rec, log_path.name)  # (relative to its folder, as the SITL's)
            write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    except RuntimeError as exc:  # the log writer's child failed: a full disk is one line
        failure = _log_write_failure(exc, log_path)
        if failure is None:
            raise
        raise failure from None
    if stop.got is not None:  # a signal while the log was closed and the summary written
        with contextlib.suppress(OSError):
            print(f"tandem run: got {stop.name} as the run ended; its log and summary are "
                  f"complete in {out}", file=sys.stderr)  # fmt: skip
        return 128 + stop.got
    if args.plots:
        from tandem.analysis.plots import plot_run

        twin = None
        if sc.noise_on or sc.wind_on or sc.drag_on:
            ideal = dataclasses.replace(sc, noise_on=False, wind_on=False, drag_on=False)
            twin = run_inprocess(ideal, keep=_TWIN_TOPICS).rows
        with _naming(out):  # a full disk: one line naming the folder
            summary["plots"] = [str(p) for p in plot_run(rec.rows, out, sc.name, twin=twin)]
        write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_human(summary, out)
    return 0


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def _naming(path: Path):
    """An OSError of a full disk (ENVIRONMENT_ERRNOS) that names no file (matplotlib's
    writes), raised naming path: `main` prints it as one line, exit status 1."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in ENVIRONMENT_ERRNOS or exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from None


def _start_writer(log_path: Path):
    """(the in-process run's BackgroundLogWriter, the signal mask to restore): its child is
    started with SIGINT, SIGTERM and SIGHUP blocked, a mask it keeps (a child inherits it,
    exec keeps it), so a signal to the whole process group (Ctrl-C, `timeout`, a closed
    terminal) reaches this process only, which then ends the child through its pipe once
    the log has its footer. The caller restores the mask (a signal that came meanwhile is
    delivered then), inside its handling of an interruption."""
    from tandem.analysis.logformat.writer import BackgroundLogWriter

    mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        return BackgroundLogWriter(log_path, foxglove=True), mask
    except BaseException:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        raise


def _log_write_failure(exc: RuntimeError, log_path: Path) -> OSError | None:
    """The OSError of a full disk (ENVIRONMENT_ERRNOS), naming the log, if that is why the
    log writer's child failed (its RuntimeError carries the child's traceback, whose
    "[Errno N]" says); None otherwise."""
    import re

    text = str(exc)
    if not text.startswith(f"{log_path}: the log writer process"):
        return None
    m = re.search(r"\[Errno (\d+)\]", text)
    if m is None or int(m[1]) not in ENVIRONMENT_ERRNOS:
        return None
    return OSError(int(m[1]), os.strerror(int(m[1])), str(log_path))


def _live_view(port: int, sc):
    """The in-process run's live view on 127.0.0.1:PORT (`tandem.sitl.live_view`); its
    address on stderr. CliError (one line) if it cannot start."""
    from tandem.analysis.logformat.foxglove import Geometry
    from tandem.sitl.live_view import LiveView, LiveViewError

    try:
        live = LiveView(_LOOPBACK, port, Geometry.from_scenario(sc.to_dict()))
    except LiveViewError as exc:
        raise CliError(str(exc)) from None
    print(f"tandem run: live view on {live.url} (Foxglove: open connection, "
          "Foxglove WebSocket)", file=sys.stderr, flush=True)  # fmt: skip
    return live


# the in-process engine's flush (physics steps): blocks of rows handed to its sink
_FLUSH_STEPS = 10_000


def _live_flush_steps(physics_rate_hz: float) -> int:
    """The engine's flush when watched live: the largest divisor of _FLUSH_STEPS that is
    at most one second of physics steps (1000 at 1 kHz), so that _FLUSH_STEPS is a whole
    number of these flushes."""
    return max(d for d in range(1, _FLUSH_STEPS + 1)
               if _FLUSH_STEPS % d == 0 and d <= max(1.0, physics_rate_hz))  # fmt: skip


class _Tee:
    """A sink that hands every block to the live view at once, and to the log writer
    regrouped as the engine would have handed them without a live view.

    The engine flushes every `_FLUSH_STEPS / group` steps here, each flush handing over
    its topics in `TOPICS` order, /quad/state first (it has a row every physics step);
    the tee holds `group` flushes' rows per topic and gives the writer their
    concatenation, in `TOPICS` order, when the next group starts (and at `finish`): the
    blocks of a flush every `_FLUSH_STEPS`, so the log's bytes are those of a run without
    --foxglove (tests/test_foxglove_live.py compares them).
    """

    def __init__(self, writer, live, group: int) -> None:
        import numpy as np

        from tandem.analysis.logformat.schema import TOPICS

        self._np = np
        self.writer, self.live, self.group = writer, live, group
        self._order = {t: i for i, t in enumerate(TOPICS)}
        self._held: dict[str, list] = {}
        self._flushes = 0  # engine flushes seen (a /quad/state block starts each)

    def add_rows(self, topic: str, rows) -> int:
        if topic == "/quad/state":
            if self._flushes and self._flushes % self.group == 0:
                self.finish()
            self._flushes += 1
        self._held.setdefault(topic, []).append(rows)  # (a fresh array from the engine)
        self.live.add_rows(topic, rows)
        return len(rows)

    def finish(self) -> None:
        """Hand every held row to the writer (the end of the run, or its interruption)."""
        held, self._held = self._held, {}
        for topic in sorted(held, key=self._order.__getitem__):
            blocks = held[topic]
            self.writer.add_rows(
                topic, blocks[0] if len(blocks) == 1 else self._np.concatenate(blocks)
            )


class _StopSignals:
    """In-process run: SIGINT, SIGTERM and SIGHUP handled while inside `with` (the previous
    handlers back after). The first one is kept (`got`); while `armed` (the simulation) it
    interrupts the run as Ctrl-C does (KeyboardInterrupt), so that the log and the summary
    say so; outside it (the log closing, the summary written) it is kept for the end, so
    what is being written is written whole. Later ones are ignored."""

    def __init__(self) -> None:
        self.got: int | None = None
        self.armed = False
        self._saved: dict = {}

    @property
    def name(self) -> str:
        return signal.Signals(self.got or signal.SIGINT).name

    @property
    def detail(self) -> str:
        return f"tandem run got {self.name}"

    def _handler(self, signum, frame) -> None:
        if self.got is None:
            self.got = signum
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt

    def __enter__(self) -> _StopSignals:
        for sig in _STOP_SIGNALS:
            with contextlib.suppress(ValueError):  # not the main thread: leave them alone
                self._saved[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, h in self._saved.items():
            signal.signal(sig, h)


def _inprocess_interrupted(sc, out: Path, wall_s: float, detail: str, signum: int) -> int:
    """The summary of an interrupted in-process run, from what its log kept; 128 + signum."""
    from tandem.analysis.logformat.reader import read_log
    from tandem.sitl.sim.engine import SUMMARY_TOPICS
    from tandem.sitl.sim.summary import record_of_rows, summarize

    log_path = out / "run.mcap"
    rec = record_of_rows(sc, "inprocess", read_log(log_path, SUMMARY_TOPICS).rows, wall_s)
    rec.ended_by = "interrupted"
    summary = summarize(rec, log_path.name, detail=detail)
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    with contextlib.suppress(OSError):
        print(f"tandem run: interrupted at t = {rec.end_time_s:g} s ({detail}); what was "
              f"recorded is in {log_path}", file=sys.stderr)  # fmt: skip
    return 128 + signum


_LOOPBACK = "127.0.0.1"


def _check_free(what: str, kind: int, host: str, port: int) -> None:
    """CliError (one line) unless host:port can be bound now: a taken explicit port fails
    before anything starts, and the run already holding it is never disturbed."""
    if not 0 < port < 65536:
        raise CliError(f"{what}: port {port} is out of range")
    try:
        infos = socket.getaddrinfo(host, port, type=kind)
    except OSError as exc:
        raise CliError(f"{what}: cannot resolve {host} ({exc})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, kind) as s:
        if kind == socket.SOCK_STREAM:  # as a server binds: TIME_WAIT leftovers do not count
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise CliError(f"{what}: {host}:{port} is taken ({exc.strerror})") from None


def _check_destination(what: str, text: str) -> None:
    """HOST:PORT that a sim can send to (IPv4, as `tandem.comms.gcs` resolves it), port
    1..65535: CliError (one line) if not."""
    from tandem.comms.address import AddressError, split_host_port

    try:
        host, port = split_host_port(text, what)
    except AddressError as exc:
        raise CliError(str(exc)) from None
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise CliError(f"{what} {text}: cannot resolve {host} ({exc})") from None


# Zenoh locators whose address is HOST:PORT (others, e.g. unixsock-stream/PATH, as they are)
_HOST_PORT_PROTOS = ("tcp", "udp", "tls", "quic", "ws")


def _check_endpoint(endpoint: str) -> None:
    """A PROTO/ADDRESS Zenoh endpoint; tcp/HOST:PORT and udp/HOST:PORT must be free to
    listen on, other HOST:PORT protocols must have a port in range."""
    from tandem.comms.address import (
        AddressError,
        NotHostPortError,
        PortOutOfRangeError,
        locator_address,
        split_host_port,
    )

    what = f"--zenoh {endpoint}"
    try:
        proto, addr = locator_address(endpoint)
    except AddressError:
        raise CliError(f"{what}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447") from None
    if proto not in _HOST_PORT_PROTOS:
        return
    try:
        host, port = split_host_port(addr, what)
    except NotHostPortError:
        raise CliError(f"{what}: expected {proto}/HOST:PORT") from None
    except PortOutOfRangeError as exc:
        raise CliError(f"{what}: port {exc.port} is out of range (1..65535)") from None
    kinds = {"tcp": socket.SOCK_STREAM, "udp": socket.SOCK_DGRAM}
    if proto in kinds:
        _check_free(what, kinds[proto], host, port)


def _run_sitl(args: argparse.Namespace, sc) -> int:
    """The multi-process SITL on loopback (lockstep, or --realtime).

    Runs side by side: unless given, the Zenoh endpoint is a Unix socket in the run's own
    directory and the sims' ports are free ports the launcher binds itself and hands down
    (no other user can reach the bus, nor take a port between its choice and its use), and
    the run id (the Zenoh key prefix) is random; explicit ones are checked by binding them
    before anything starts.
    """
    from tandem.comms.keys import check_run_id
    from tandem.sitl.deploy.launcher import LaunchError, LaunchStopped, launch
    from tandem.sitl.procs.options import SitlOptions

    extra: dict = {}
    if args.gcs:
        _check_destination("--gcs", args.gcs)
        extra["gcs"] = args.gcs
    key_file = args.signing_key or os.environ.get(SIGNING_KEY_ENV) or None
    if key_file is not None:
        read_key_file(key_file)  # a key that cannot be used: one line, before anything runs
        extra["signing_key"] = str(Path(key_file).resolve())
    if args.gains:
        extra["gains"] = str(Path(args.gains).resolve())  # every process reads the same K
    extra.update(zenoh_security_extra(args))  # checked before anything runs
    if args.zenoh:
        _check_endpoint(args.zenoh)
        extra["endpoint"] = args.zenoh
    # else: the run's own Unix socket, made by the launcher (`own_bus`)
    if args.ports:
        try:
            extra["quad_port"], extra["ugv_port"] = (int(p) for p in args.ports.split(","))
        except ValueError:
            raise CliError(f"--ports must be QUAD,UGV port numbers, got {args.ports!r}") from None
        if extra["quad_port"] == extra["ugv_port"]:
            raise CliError(f"--ports {args.ports}: the two ports must differ")
        for sim, port in (("quad-sim", extra["quad_port"]), ("ugv-sim", extra["ugv_port"])):
            _check_free(f"--ports {args.ports} ({sim})", socket.SOCK_DGRAM, _LOOPBACK, port)
    # else: free ports the launcher binds and hands to the sims (`own_ports`)
    try:
        extra["run_id"] = check_run_id(args.run_id) if args.run_id else secrets.token_hex(4)
    except ValueError as exc:
        raise CliError(f"--run-id: {exc}") from None
    opts = SitlOptions(
        scenario=args.scenario, delay_s=args.delay, duration_s=args.duration, seed=args.seed,
        realtime=args.realtime, overload_limit_s=args.overload_limit,
        gcs_control=args.gcs_control, quad_controller=args.quad_controller,
        ugv_controller=args.ugv_controller, loss=args.loss, jitter_s=args.jitter,
        outages=tuple(args.outage) if args.outage else None, **extra,
    )  # fmt: skip
    try:  # what every process will resolve, checked once here
        opts.resolve()
    except ScenarioError as exc:
        raise CliError(f"scenario {args.scenario}: {exc}") from None
    out = _out_dir(args, sc.name)
    status = _Progress(not args.quiet)
    live = None
    if args.foxglove is not None:  # the recorder serves it (it has every row)
        live = f"{_LOOPBACK}:{args.foxglove}"
        print(f"tandem run: live view on ws://{live} once the recorder is up (Foxglove: "
              "open connection, Foxglove WebSocket)", file=sys.stderr, flush=True)  # fmt: skip
    lag_lines = _LagLines(out / "logs", status) if args.realtime else None

    def progress(t_s: float) -> None:
        status(t_s, sc.duration_s)
        if lag_lines is not None:
            lag_lines.poll()

    engine = "sitl-realtime" if args.realtime else "sitl-lockstep"
    try:
        wall = launch(opts, out, force=args.force, foxglove=live, progress=progress,
                      own_bus=not args.zenoh, own_ports=not args.ports)  # fmt: skip
    except LaunchError as exc:
        status.done()
        if lag_lines is not None:
            lag_lines.poll(final=True)
        _summary_of_cut(out, sc.name, engine, exc)
        cut = _read_summary(out)
        if cut.get("ended_by") == "overloaded":  # a sim ended it (its exit status made exc)
            print(_overloaded_line(cut, out), file=sys.stderr)
        else:
            print(_disk_full_line(out) or f"tandem run: {exc}", file=sys.stderr)
        return 1
    except LaunchStopped as exc:  # SIGINT, SIGTERM, SIGHUP: every process stopped and reaped
        with contextlib.suppress(OSError):  # after SIGHUP the terminal may be gone
            status.done()
            if lag_lines is not None:
                lag_lines.poll(final=True)
            print(f"tandem run: stopped by {exc}; what was recorded is in {out / 'run.mcap'}",
                  file=sys.stderr)  # fmt: skip
        _summary_of_cut(out, sc.name, engine, exc)
        return 128 + exc.signum
    status.done()
    if lag_lines is not None:
        lag_lines.poll(final=True)
    summary_path = out / "summary.json"
    summary = _read_summary(out)
    if not summary:
        said = (f"'s {summary_path} is not a readable summary" if summary_path.exists()
                else f" wrote no {summary_path}")  # fmt: skip
        print(_disk_full_line(out) or f"tandem run: the recorder{said}", file=sys.stderr)
        return 1
    # the whole run, start-up of the processes included, and the factor of that wall time
    # (the one `tandem run` prints beside it); the sims' stepping alone: loop_wall_s
    summary["wall_s"] = wall
    end, loop = summary.get("end_time_s") or 0.0, summary.get("loop_wall_s")
    summary["real_time_factor"] = end / wall if wall > 0 else math.inf
    summary["loop_real_time_factor"] = end / loop if loop else None
    if args.plots:
        from tandem.analysis.logformat.reader import read_log
        from tandem.analysis.plots import plot_run
        from tandem.sitl.sim.engine import run_inprocess

        twin = None
        if sc.noise_on or sc.wind_on or sc.drag_on:
            ideal = dataclasses.replace(sc, noise_on=False, wind_on=False, drag_on=False)
            twin = run_inprocess(ideal, keep=_TWIN_TOPICS).rows
        rows = read_log(out / "run.mcap", _PLOT_TOPICS).rows
        with _naming(out):  # a full disk: one line naming the folder
            summary["plots"] = [str(p) for p in plot_run(rows, out, sc.name, twin=twin)]
    write_atomic(summary_path, json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_human(summary, out)
    if summary.get("ended_by") == "no_data":  # the recorder got nothing to judge
        print(f"tandem run: no_data: {summary.get('ended_detail')}", file=sys.stderr)
        return 1
    if summary.get("ended_by") == "overloaded":  # (a sim that ended it exits non-zero)
        print(_overloaded_line(summary, out), file=sys.stderr)
        return 1
    return 0


# free space under which a SITL run whose recorder failed is taken to have filled its disk
_FULL_DISK_BYTES = 1024 * 1024


def _disk_full_line(out: Path) -> str | None:
    """A SITL run that failed (a process's exit status, or no summary from the recorder):
    the one line to say if the run's folder is on a full disk (under 1 MiB free). The
    processes cannot say it themselves: their stderr goes to DIR/logs/, on the same disk."""
    try:
        st = os.statvfs(out)
    except OSError:
        return None
    if st.f_bavail * st.f_frsize >= _FULL_DISK_BYTES:
        return None
    return (f"tandem run: error: No space left on device: {out} (the run's processes could "
            f"not write their files; what was recorded is in {out / 'run.mcap'})")  # fmt: skip


def _read_summary(out: Path) -> dict:
    """DIR/summary.json, or {} if there is none readable."""
    try:
        summary = json.loads(read_text(out / "summary.json", "summary", SUMMARY_LIMIT))
    except (FileReadError, ValueError, RecursionError):
        return {}
    return summary if isinstance(summary, dict) else {}


def _overloaded_line(summary: dict, out: Path) -> str:
    """The one line of a real-time run that a sim ended because it could not keep up."""
    return (f"tandem run: overloaded: {summary.get('ended_detail')}; the run could not keep up "
            "with the wall clock (a loaded machine, or a controller slower than real time); "
            f"what was recorded is in {out / 'run.mcap'}")  # fmt: skip


def _summary_of_cut(out: Path, scenario: str, engine: str, exc) -> None:
    """A run cut short: the recorder's summary.json says how it ended (kept as it is); if
    the recorder wrote none (it died, or never started), the launcher's own account."""
    path = out / "summary.json"
    if _read_summary(out):  # (not an empty one a full disk left)
        return
    log_path = out / "run.mcap"
    summary = {
        "scenario": scenario, "engine": engine,
        "completed": False, "ended_by": getattr(exc, "ended_by", None) or "interrupted",
        "ended_detail": getattr(exc, "detail", None), "summary_by": "launcher",
        "log": log_path.name if log_path.exists() else None,
    }  # fmt: skip
    with contextlib.suppress(OSError):
        write_atomic(path, json.dumps(summary, indent=2) + "\n")


def _print_human(s: dict, out: Path) -> None:
    end, wall, loop = s["end_time_s"], s["wall_s"], s.get("loop_wall_s")
    # each factor is the sim time over the wall time printed beside it
    simulated = f"{end:g} s in {wall:.2f} s wall ({_factor(end, wall)} real time"
    if loop:  # SITL: the sims' stepping alone, without the start-up of the processes
        simulated += f"; stepping {loop:.2f} s, {_factor(end, loop)}"
    rows = [
        ("scenario", s["scenario"]),
        ("engine", s["engine"]),
        ("delay", f"{s['delay_s']:g} s"),
        ("simulated", simulated + ")"),
        ("final xy error", f"{fmt_value(s['final_xy_error_m'])} m"),
        ("max xy error", f"{fmt_value(s['max_xy_error_m'])} m"),
        ("trend", f"{s['trend']} (envelope rate {fmt_value(s['error_envelope_rate_per_s'])} /s)"),
        (
            "landed",
            fmt_value(s["landed"]) + (f" at {s['touchdown_time_s']:.3f} s" if s["landed"] else ""),
        ),
        ("descents/aborts", f"{s['descents']}/{s['aborts']}"),
        ("log", str(out / s["log"]) if s.get("log") else "none"),
    ]
    if s.get("plots"):
        rows.append(("plots", ", ".join(s["plots"])))
    if s.get("completed") is False:
        rows.insert(3, ("ended by", f"{s.get('ended_by')}: {s.get('ended_detail')}"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _factor(sim_s: float, wall_s: float) -> str:
    """sim_s / wall_s as "0.98x" (two decimals under 10x, one above)."""
    if wall_s <= 0:
        return "infx"
    f = sim_s / wall_s
    return f"{f:.2f}x" if f < 10 else f"{f:.1f}x"
