"""`tandem check`, `tandem log info/export`, `tandem sweep`: logs and delay sweeps.

The analysis lives in `analysis/` (logformat, check, report) and the sweep in
`tandem.sitl.sim.sweep`; this module parses the arguments, calls them, and prints.
Exit statuses: 0 consistent / success, 1 inconsistent or undetermined, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from tandem.analysis.textfmt import fmt_value
from tandem.sitl.cli.main import (
    EXIT_NEGATIVE,
    EXIT_OK,
    CliError,
    default_run_folder,
    writable_folder,
)

__all__ = [
    "check_main",
    "info_main",
    "log_export_main",
    "parse_delays",
    "register",
    "sweep_main",
]

GAP_FACTOR = 1.5  # an interval longer than 1.5 × the topic's median period is a gap


def register(sub: argparse._SubParsersAction) -> None:
    """Add the log-analysis subcommands: check, log (info, export), sweep."""
    c = sub.add_parser(
        "check",
        help="check a run's log against the predicted delay margin and roots",
        description=(
            "Compare a logged run with what the analysis predicts for its design and delay: "
            "stability, decay rate of the error, the realized radio delay, and (without "
            "noise and wind) the delay equation (11). Exit 0 consistent, 1 inconsistent or "
            "undetermined, 2 unreadable input."
        ),
    )
    c.add_argument("log", type=Path, help="run.mcap")
    c.add_argument("--report", type=Path, metavar="DIR", help="write figures and report.html")
    c.add_argument("--json", action="store_true", help="print the result as JSON")
    c.set_defaults(func=check_main)

    lg = sub.add_parser("log", help="inspect or export a run's log")
    lsub = lg.add_subparsers(dest="log_command", metavar="SUBCOMMAND", parser_class=type(lg))
    lsub.required = True
    i = lsub.add_parser(
        "info",
        help="duration, topics, rates, gaps, scenario; complete, truncated or damaged",
        description=(
            "Describe a run's log: its state, time span, topics (count, rate, gaps) and "
            "scenario. The state is complete (the file as its writer closed it), TRUNCATED "
            "(the file does not end with its footer and closing magic: the writer was killed "
            "or the file was cut; how is said, and up to when every periodic topic is "
            "intact) or DAMAGED (something in it disagrees with its records: a chunk that "
            "cannot be read, a message index, chunk index, statistics record, footer or CRC; "
            "one line each). The times and counts are those of the records: a chunk whose "
            "message indexes do not fit it is read record by record instead. Exit 0 when "
            "the log could be read, whatever its state (as for a truncated log); 2 when it "
            "cannot be read (not a regular file, not MCAP, no run metadata)."
        ),
    )
    i.add_argument("log", type=Path, help="run.mcap")
    i.add_argument("--json", action="store_true", help="print as JSON")
    i.set_defaults(func=info_main)
    e = lsub.add_parser("export", help="one CSV per topic")
    e.add_argument("log", type=Path, help="run.mcap")
    e.add_argument("--csv", type=Path, metavar="DIR", required=True, help="output folder")
    e.add_argument("--json", action="store_true", help="print the written files as JSON")
    e.set_defaults(func=log_export_main)

    s = sub.add_parser(
        "sweep",
        help="empirical limits over delays × seeds × designs × wind levels (Dask)",
        description=(
            "Run SCENARIO at each delay, seed 1..N, design and wind level with the in-process "
            "engine, two runs a job (landing disabled: the class of the tail — converging, "
            "bounded with its amplitude, diverging — and the RMS wander; the scenario's "
            "landing rule: success and time to land), on Dask distributed (a LocalCluster of "
            "--jobs workers, or --scheduler). Writes DIR/sweep.csv (a row a job, appended as "
            "jobs finish; a rerun with the same --out runs only the jobs missing), "
            "DIR/sweep_summary.csv (per delay over seeds, beside the predicted margin), "
            "DIR/sweep_summary.png and DIR/sweep.png. Exit 0 done, 2 bad input, 130 "
            "interrupted (the table is valid: rerun to resume)."
        ),
    )
    s.add_argument("scenario", help="built-in scenario name or .toml path")
    s.add_argument(
        "--delays",
        required=True,
        metavar="START:STOP:STEP",
        help="delays in s, STOP included when on the grid, e.g. 5:8:0.25",
    )
    s.add_argument("--seeds", type=int, default=1, metavar="N", help="seeds 1..N (default 1)")
    s.add_argument("--duration", type=float, metavar="S", help="override the duration (s)")
    s.add_argument(
        "--gains",
        action="append",
        default=[],
        metavar="FILE",
        help='another design: JSON {"K": [[4], [4]]} (tandem design --out); repeatable; '
        "the scenario's own design is always swept first",
    )
    s.add_argument(
        "--wind",
        metavar="W20[,W20…]",
        help="Dryden w20 levels (m/s); > 0 turns wind on at that level, 0 off "
        "(default: the scenario's wind)",
    )
    s.add_argument("--out", type=Path, metavar="DIR", help="output folder (default runs/sweep-…)")
    s.add_argument("--jobs", type=int, default=2, help="LocalCluster worker processes (default 2)")
    s.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="an existing Dask scheduler (`dask scheduler`; workers: `dask worker ADDRESS`)",
    )
    s.add_argument("--serial", action="store_true", help="run in this process, no Dask")
    s.add_argument("--json", action="store_true", help="print the result as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")
    s.set_defaults(func=sweep_main)


def _read(path: Path, topics=None):
    """The log at `path` (`read_log`: a regular file only, read with a size bound; a FIFO,
    a device or a folder is one line and exit 2, before anything is read from it)."""
    from tandem.analysis.logformat.reader import read_log

    if path.is_dir():
        raise CliError(f"{path} is a folder, not a log file")
    if not path.exists():
        raise CliError(f"no such file: {path}")
    return read_log(path, topics)


_DAMAGE_ROWS = 10  # the damaged log's problems listed by `log info` (--json: every one)


def _state_text(log) -> str:
    """The one-line state of a log: complete, TRUNCATED (how) or DAMAGED (how many)."""
    parts = []
    if log.damage:
        n = len(log.damage)
        parts.append(f"DAMAGED ({n} problem{'s' if n > 1 else ''}, below)")
    if log.truncated:
        parts.append(f"TRUNCATED ({log.cut}): intact up to {log.last_time_s:.3f} s")
    return ", ".join(parts) or "complete"


def _damage_rows(log) -> list[tuple[str, str]]:
    rows = [("damage", d) for d in log.damage[:_DAMAGE_ROWS]]
    if len(log.damage) > _DAMAGE_ROWS:
        rows.append(("damage", f"… and {len(log.damage) - _DAMAGE_ROWS} more (--json)"))
    return rows


def _print_table(rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


# ---------------------------------------------------------------------- check


def check_main(args: argparse.Namespace) -> int:
    """`tandem check LOG`: the verdict; exit 0 consistent, 1 otherwise."""
    from tandem.analysis.check import CHECK_TOPICS, check_run

    if args.report:  # before the reading and the analysis
        writable_folder(args.report, "--report")
    log = _read(args.log, CHECK_TOPICS)
    result = check_run(log)
    out = result.to_dict()
    out["log_state"], out["damage"] = log.state, list(log.damage)
    if args.report:
        from tandem.analysis.report import write_report

        out["report"] = [str(p) for p in write_report(log, result, args.report)]
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print_check(out)
    return EXIT_OK if result.verdict == "consistent" else EXIT_NEGATIVE


def _print_check(d: dict) -> None:
    p, o = d["predicted"], d["observed"]
    dl = o["delay_s"]
    root = p["rightmost_root"]
    fit = o["fit"]
    paper = d["law"] == "paper"

    def pred(key, unit: str) -> str:  # the predicted value, for the law (13) only
        if not paper:
            return ""
        v = p[key] if isinstance(key, str) else root[key]
        return f"predicted {fmt_value(v)}{unit}, "

    rows = [
        ("scenario", d["scenario"]),
        ("verdict", d["verdict"]),
        (
            "delay τ",
            f"{fmt_value(p['delay_s'])} s nominal; realized mean {fmt_value(dl['mean'])} s, "
            f"p99 {fmt_value(dl['p99'])} s, max {fmt_value(dl['max'])} s; "
            f"{dl['dropped']} of {dl['expected_steps']} steps dropped",
        ),
        (
            "delay margin",
            f"{fmt_value(p['delay_margin_s'])} s"
            if d["law"] == "paper"
            else "— (controllers not of the form (13): judged on the observed behaviour)",
        ),
        ("stable", f"{pred('stable', '')}observed {fmt_value(o['stable'])}"),
        (
            "decay rate",
            f"{pred(0, ' /s')}fitted {fmt_value(o['decay_rate_per_s'])} /s"
            + (f" (±{d['rate_tolerance_per_s']:.3g})" if paper else ""),
        ),
        ("frequency", f"{pred(1, ' rad/s')}fitted {fmt_value(o['frequency_rad_s'])} rad/s"),
        (
            "fit",
            "—"
            if fit is None
            else f"R² {fit['r_squared']:.4f} over "
            f"{fit['t_start_s']:.1f}–{fit['t_end_s']:.1f} s ({fit['periods']:.2f} periods)",
        ),
        ("final xy error", f"{fmt_value(o['final_xy_error_m'])} m"),
        (
            "landed",
            fmt_value(o["landed"]) + (f" at {o['touchdown_time_s']:.3f} s" if o["landed"] else ""),
        ),
    ]
    if d["rfde"] is not None:
        r = d["rfde"]
        rows.append(
            (
                "RFDE deviation",
                f"{r['max_deviation_m']:.4g} m (tolerance "
                f"{r['tolerance_m']:.3g} m{'' if r['judged'] else ', not judged: drag on'})",
            )
        )
    state = d.get("log_state") or ("truncated" if d["truncated"] else "complete")
    n = len(d.get("damage") or ())
    damaged = f" ({n} problem{'s' if n > 1 else ''}: see the notes)" if n else ""
    rows.append(
        (
            "log",
            f"{state}{damaged}, "
            + ("read up to " if d["truncated"] else "")
            + f"{d['last_time_s']:.3f} s",
        )
    )
    rows += [("reason", r) for r in d["reasons"]]
    rows += [("note", n) for n in d["notes"]]
    if d.get("report"):
        rows.append(("report", d["report"][-1]))
    _print_table(rows)


# ----------------------------------------------------------------------- info


def _topic_info(name: str, times_s: np.ndarray, encoding: str) -> dict:
    from tandem.analysis.logformat.reader import EVENT_TOPICS

    n = int(times_s.size)
    out: dict = {
        "topic": name,
        "encoding": encoding,
        "count": n,
        "first_s": float(times_s[0]) if n else None,
        "last_s": float(times_s[-1]) if n else None,
        "rate_hz": None,
        "median_period_s": None,
        "gaps": 0,
        "gap_total_s": 0.0,
        "largest_gaps": [],
        "events": name in EVENT_TOPICS,
    }
    if name in EVENT_TOPICS:
        return out
    # rows of several writers or directions share a time (/mavlink, /radio/link): the
    # rate and the gaps are those of the distinct times
    times_s = np.unique(times_s)
    if times_s.size < 3:
        return out
    dt = np.diff(times_s)
    med = float(np.median(dt))
    out["median_period_s"] = med
    if med > 0:
        # the rate: intervals over the time they span, gaps left out (1 / the median period
        # said 30.303 Hz for 30 Hz frames on a 1 ms grid, 33 and 34 ms apart)
        is_gap = dt > GAP_FACTOR * med
        steady = dt[~is_gap]
        out["rate_hz"] = steady.size / float(np.sum(steady))
        gap = np.nonzero(is_gap)[0]
        out["gaps"] = int(gap.size)
        out["gap_total_s"] = float(np.sum(dt[gap] - med))
        worst = gap[np.argsort(dt[gap])[::-1][:5]]
        out["largest_gaps"] = [
            {"from_s": float(times_s[k]), "to_s": float(times_s[k + 1]), "length_s": float(dt[k])}
            for k in sorted(worst)
        ]
    return out


def info_main(args: argparse.Namespace) -> int:
    """`tandem log info LOG`: like `mcap info`, with the scenario and the log's state
    (complete, truncated or damaged, and what is damaged). Exit 0 whenever the log could
    be read, damaged or truncated too: the state line says which (2: it could not be)."""
    log = _read(args.log, ())
    sc, design = log.scenario, log.design
    topics = [_topic_info(k, v.times_s, v.message_encoding) for k, v in log.topics.items()]
    firsts = [t["first_s"] for t in topics if t["count"]]
    start = min(firsts) if firsts else 0.0
    info = {
        "path": str(args.log),
        "size_bytes": args.log.stat().st_size,
        "state": log.state,
        "truncated": log.truncated,
        "cut": log.cut or None,
        "damage": list(log.damage),
        "skipped_chunks": log.skipped_chunks,
        "start_s": start,
        "end_s": log.max_time_s,
        "duration_s": log.max_time_s - start,
        "intact_until_s": log.last_time_s,
        "messages": sum(t["count"] for t in topics),
        "topics": topics,
        "scenario": {
            k: sc.get(k)
            for k in (
                "name",
                "description",
                "delay_s",
                "duration_s",
                "physics_rate_hz",
                "control_rate_hz",
                "seed",
                "noise_on",
                "wind_on",
                "drag_on",
            )
        },
        "design": {
            k: design.get(k)
            for k in ("method", "K", "q_diag", "r_diag", "poles")
            if design.get(k) is not None
        },
        "engine": log.engine.get("engine"),
        "metadata": sorted(log.metadata),
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return EXIT_OK
    s = info["scenario"]
    env = "/".join("on" if s[k] else "off" for k in ("noise_on", "wind_on", "drag_on"))
    _print_table(
        [
            ("log", f"{info['path']} ({info['size_bytes'] / 1e6:.1f} MB)"),
            ("state", _state_text(log)),
            *_damage_rows(log),
            ("time", f"{start:.3f} – {log.max_time_s:.3f} s ({info['duration_s']:.3f} s)"),
            ("messages", str(info["messages"])),
            (
                "scenario",
                f"{s['name']}: τ = {fmt_value(s['delay_s'])} s, {fmt_value(s['duration_s'])} s at "
                f"{s['physics_rate_hz']}/{s['control_rate_hz']} Hz, seed {s['seed']}, "
                f"noise/wind/drag {env}",
            ),
            ("design", f"{design.get('method')} K = {design.get('K')}"),
            ("engine", str(info["engine"])),
        ]
    )
    print()
    w = max([16, *(len(t["topic"]) for t in topics)])
    print(f"{'topic':<{w}} {'count':>8} {'rate (Hz)':>10} {'first (s)':>10} {'last (s)':>10}  gaps")
    for t in topics:
        rate = "events" if t["events"] else fmt_value(t["rate_hz"])
        gaps = "" if t["events"] else str(t["gaps"])
        if t["gaps"]:
            g = max(t["largest_gaps"], key=lambda x: x["length_s"])
            gaps += (
                f" (total {t['gap_total_s']:.3g} s; largest {g['length_s']:.3g} s "
                f"at {g['from_s']:.3f} s)"
            )
        print(
            f"{t['topic']:<{w}} {t['count']:>8} {rate:>10} {fmt_value(t['first_s']):>10} "
            f"{fmt_value(t['last_s']):>10}  {gaps}"
        )
    return EXIT_OK


# --------------------------------------------------------------------- export


def log_export_main(args: argparse.Namespace) -> int:
    """`tandem log export LOG --csv DIR`: DIR/<topic>.csv, header = the schema's columns."""
    from tandem.analysis.logformat.schema import TOPICS

    out = writable_folder(args.csv, "--csv")  # before the reading
    log = _read(args.log)
    written = []
    for topic, rows in log.rows.items():
        path = out / (topic.strip("/").replace("/", "_") + ".csv")
        np.savetxt(
            path,
            rows,
            fmt="%.9f",
            delimiter=",",
            header=",".join(TOPICS[topic].columns),
            comments="",
        )
        written.append({"topic": topic, "rows": int(rows.shape[0]), "path": str(path)})
    if args.json:
        print(json.dumps({"truncated": log.truncated, "state": log.state,
                          "damage": list(log.damage), "files": written}, indent=2))  # fmt: skip
    else:
        for w in written:
            print(f"{w['topic']:<16} {w['rows']:>8} rows  {w['path']}")
        if log.truncated:
            print(
                f"(log truncated: topics may end at different times; intact up to "
                f"{log.last_time_s:.3f} s)"
            )
        if log.damage:
            print(f"(log damaged, {len(log.damage)} problems: tandem log info lists them)")
    return EXIT_OK


# ---------------------------------------------------------------------- sweep


def parse_delays(text: str) -> list[float]:
    """START:STOP:STEP (s) → the delays START + k·STEP ≤ STOP (+1e-9), at most 1000."""
    parts = text.split(":")
    if len(parts) != 3:
        raise CliError(f"--delays {text!r}: expected START:STOP:STEP, e.g. 5:8:0.25")
    try:
        start, stop, step = (float(p) for p in parts)
    except ValueError:
        raise CliError(f"--delays {text!r}: START, STOP and STEP must be numbers") from None
    if not all(math.isfinite(v) for v in (start, stop, step)):
        raise CliError(f"--delays {text!r}: values must be finite")
    if step <= 0:
        raise CliError(f"--delays {text!r}: STEP must be positive")
    if start <= 0 or stop < start:
        raise CliError(f"--delays {text!r}: need 0 < START ≤ STOP")
    n = math.floor((stop - start) / step + 1e-9) + 1
    if n > 1000:
        raise CliError(f"--delays {text!r}: {n} delays (at most 1000)")
    return [round(start + k * step, 12) for k in range(n)]


class _SweepProgress:
    """A progress line on stderr per finished job: a bar, done / total, elapsed, ETA."""

    WIDTH = 24

    def __init__(self, total: int, resumed: int, enabled: bool) -> None:
        self.total, self.resumed, self.enabled = total, resumed, enabled
        self.t0 = time.perf_counter()

    def __call__(self, row: dict, done: int, total: int) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        ran = done - self.resumed
        eta = elapsed / ran * (total - done) if ran else math.nan
        fill = round(self.WIDTH * done / total)
        amp = row["tail_amplitude_m"]
        cls = row["tail_class"] + ("" if amp is None or row["tail_class"] != "bounded"
                                   else f" {amp:.3g} m")  # fmt: skip
        sys.stderr.write(
            f"[{'#' * fill}{'.' * (self.WIDTH - fill)}] {done}/{total}  "
            f"τ = {row['delay_s']:g} s seed {row['seed']} {row['design']}: {cls}, "
            f"{'landed' if row['landing_success'] else 'no landing'}  "
            f"elapsed {elapsed:.0f} s  ETA {eta:.0f} s\n"
        )
        sys.stderr.flush()


def _winds(text: str | None) -> list[float | None]:
    if text is None:
        return [None]
    try:
        levels = [float(v) for v in text.split(",")]
    except ValueError:
        raise CliError(f"--wind {text!r}: expected comma-separated numbers (m/s)") from None
    if not levels or not all(math.isfinite(v) and v >= 0.0 for v in levels):
        raise CliError(f"--wind {text!r}: levels must be finite and ≥ 0")
    return levels


def _designs(files: list[str]):
    from tandem.sitl.scenario import ScenarioError, read_gains
    from tandem.sitl.sim.sweep import Design
    from tandem.vehicles.design import DesignError

    out = [Design("scenario")]
    for f in files:
        try:
            K = read_gains(f).gain
        except (ScenarioError, DesignError) as exc:
            raise CliError(str(exc)) from None
        out.append(Design(Path(f).stem, tuple(tuple(float(v) for v in r) for r in K)))
    return out


def _limit_text(lim) -> list[str]:
    def one(last, bad, word):
        if last is None:
            return f"below {bad:g} s (not every seed {word} at the smallest delay)"
        if bad is None:
            return f"≥ {last:g} s (every swept delay {word})"
        return f"{last:g} s (every seed {word} up to it; not at {bad:g} s)"

    return [
        f"empirical limit   {one(lim.converging_s, lim.first_not_converging_s, 'converging')}",
        f"bounded up to     {one(lim.bounded_s, lim.first_unbounded_s, 'converging or bounded')}",
    ]


def sweep_main(args: argparse.Namespace) -> int:
    """`tandem sweep SCENARIO --delays A:B:S`: jobs on Dask, the tables and figures."""
    from tandem.sitl.scenario import ScenarioError, load_scenario
    from tandem.sitl.sim.sweep import JobTable, SweepError, plan_sweep, run_sweep

    delays = parse_delays(args.delays)
    if args.seeds < 1:
        raise CliError(f"--seeds must be at least 1, got {args.seeds}")
    if args.jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {args.jobs}")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise CliError(f"--scheduler {args.scheduler!r}: expected an address like tcp://HOST:8786")
    winds, designs = _winds(args.wind), _designs(args.gains)
    try:
        base = load_scenario(args.scenario)
        plan = plan_sweep(base, delays, args.seeds, args.duration, designs=designs,
                          winds_mps=winds)  # fmt: skip
    except (ScenarioError, SweepError) as exc:
        raise CliError(f"scenario {args.scenario}: {exc}") from None
    if len(plan.seeds) < args.seeds and not args.quiet:
        print(
            "sweep: no noise and no wind: every seed gives the same run; seed 1 only",
            file=sys.stderr,
        )
    out = args.out or default_run_folder(base.name, prefix="sweep-")  # (kept under runs/)
    writable_folder(out, "--out")
    try:
        resumed = sum(j.key in JobTable(out / "sweep.csv").rows for j in plan.jobs)
        progress = _SweepProgress(len(plan.jobs), resumed, not args.quiet)
        if resumed and not args.quiet:
            print(f"sweep: {resumed} of {len(plan.jobs)} jobs already in {out / 'sweep.csv'}",
                  file=sys.stderr)  # fmt: skip
        result = run_sweep(plan, out, workers=args.jobs, scheduler=args.scheduler,
                           serial=args.serial, on_row=progress)  # fmt: skip
    except SweepError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        print(f"tandem sweep: interrupted; the jobs finished are in {out / 'sweep.csv'} "
              "(rerun with the same --out to resume)", file=sys.stderr)  # fmt: skip
        return 130
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, default=lambda v: None))
        return EXIT_OK
    print(f"{'design':<10} {'w20':>4} {'τ (s)':>6} {'σ pred':>9} {'success':>7} "
          f"{'land med/max (s)':>17} {'RMS (m)':>8}  class")  # fmt: skip
    for s in result.summary:
        land = (f"{s['time_to_land_median_s']:.1f}/{s['time_to_land_max_s']:.1f}"
                if s["landings"] else "—")  # fmt: skip
        cls = s["tail_class"]
        if cls == "bounded" and s["bounded_amplitude_m"] is not None:
            cls += f" ({s['bounded_amplitude_m']:.3g} m)"
        print(
            f"{s['design']:<10} {s['wind_w20_mps']:>4.3g} {s['delay_s']:>6g} "
            f"{s['predicted_real_part_per_s']:>+9.5f} {s['landing_success_rate']:>7.0%} "
            f"{land:>17} {fmt_value(s['rms_wander_m']):>8}  {cls}"
        )
    for lim in result.limits:
        print(f"-- design {lim.design}, w20 {lim.wind_w20_mps:g} m/s")
        print(f"predicted margin  {fmt_value(lim.predicted_margin_s)} s")
        for line in _limit_text(lim):
            print(line)
    print(f"jobs              {result.jobs_run} run, {result.jobs_resumed} from the table, "
          f"{result.wall_s:.1f} s")  # fmt: skip
    print(f"wrote             {result.csv_path}, {result.summary_csv_path},")
    print(f"                  {result.summary_png_path}, {result.png_path}")
    return EXIT_OK
