"""`tandem check`, `tandem log info/export`, `tandem sweep`: logs and delay sweeps.

The analysis lives in `analysis/` (logread, check, report); this module parses the
arguments, wires the in-process engine (`tandem.sitl.sim.engine`) to it for sweeps, and prints.
Exit statuses: 0 consistent / success, 1 inconsistent or undetermined, 2 bad input.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from tandem.sitl.cli.main import EXIT_NEGATIVE, EXIT_OK, CliError

__all__ = [
    "check_main",
    "empirical_limit",
    "info_main",
    "log_export_main",
    "parse_delays",
    "register",
    "sweep_main",
    "sweep_scenario",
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
    i = lsub.add_parser("info", help="duration, topics, rates, gaps, scenario")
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
        help="run the in-process engine over delays (and seeds): observed vs predicted decay",
        description=(
            "Run SCENARIO with landing disabled at each delay (and seed 1..N) with the "
            "in-process engine, fit the error's decay rate and compare it with the rightmost "
            "characteristic root. Writes DIR/sweep.csv and DIR/sweep.png."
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
    s.add_argument("--out", type=Path, metavar="DIR", help="output folder (default runs/sweep-…)")
    s.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    s.add_argument("--json", action="store_true", help="print the result as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")
    s.set_defaults(func=sweep_main)


def _read(path: Path, topics=None):
    from tandem.analysis.logformat.reader import read_log

    if path.is_dir():
        raise CliError(f"{path} is a folder, not a log file")
    if not path.exists():
        raise CliError(f"no such file: {path}")
    return read_log(path, topics)


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isinf(v):
            return "∞"
        return f"{v:.6g}{unit}"
    return f"{v}{unit}"


def _print_table(rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


# ---------------------------------------------------------------------- check


def check_main(args: argparse.Namespace) -> int:
    """`tandem check LOG`: the verdict; exit 0 consistent, 1 otherwise."""
    from tandem.analysis.check import CHECK_TOPICS, check_run

    log = _read(args.log, CHECK_TOPICS)
    result = check_run(log)
    out = result.to_dict()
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
    rows = [
        ("scenario", d["scenario"]),
        ("verdict", d["verdict"]),
        (
            "delay τ",
            f"{_fmt(p['delay_s'])} s nominal; realized mean {_fmt(dl['mean'])} s, "
            f"p99 {_fmt(dl['p99'])} s, max {_fmt(dl['max'])} s; "
            f"{dl['dropped']} of {dl['expected_steps']} steps dropped",
        ),
        ("delay margin", f"{_fmt(p['delay_margin_s'])} s"),
        ("stable", f"predicted {_fmt(p['stable'])}, observed {_fmt(o['stable'])}"),
        (
            "decay rate",
            f"predicted {_fmt(root[0])} /s, fitted {_fmt(o['decay_rate_per_s'])} /s "
            f"(±{d['rate_tolerance_per_s']:.3g})",
        ),
        (
            "frequency",
            f"predicted {_fmt(root[1])} rad/s, fitted {_fmt(o['frequency_rad_s'])} rad/s",
        ),
        (
            "fit",
            "—"
            if fit is None
            else f"R² {fit['r_squared']:.4f} over "
            f"{fit['t_start_s']:.1f}–{fit['t_end_s']:.1f} s ({fit['periods']:.2f} periods)",
        ),
        ("final xy error", f"{_fmt(o['final_xy_error_m'])} m"),
        (
            "landed",
            _fmt(o["landed"]) + (f" at {o['touchdown_time_s']:.3f} s" if o["landed"] else ""),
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
    rows.append(
        (
            "log",
            ("truncated, read up to " if d["truncated"] else "complete, ")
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
    if n < 3 or name in EVENT_TOPICS:
        return out
    dt = np.diff(times_s)
    med = float(np.median(dt))
    out["median_period_s"] = med
    out["rate_hz"] = 1.0 / med if med > 0 else None
    if med > 0:
        gap = np.nonzero(dt > GAP_FACTOR * med)[0]
        out["gaps"] = int(gap.size)
        out["gap_total_s"] = float(np.sum(dt[gap] - med))
        worst = gap[np.argsort(dt[gap])[::-1][:5]]
        out["largest_gaps"] = [
            {"from_s": float(times_s[k]), "to_s": float(times_s[k + 1]), "length_s": float(dt[k])}
            for k in sorted(worst)
        ]
    return out


def info_main(args: argparse.Namespace) -> int:
    """`tandem log info LOG`: like `mcap info`, with the scenario."""
    log = _read(args.log, ())
    sc, design = log.scenario, log.design
    topics = [_topic_info(k, v.times_s, v.message_encoding) for k, v in log.topics.items()]
    firsts = [t["first_s"] for t in topics if t["count"]]
    start = min(firsts) if firsts else 0.0
    info = {
        "path": str(args.log),
        "size_bytes": args.log.stat().st_size,
        "truncated": log.truncated,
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
            (
                "state",
                (
                    f"TRUNCATED (no footer): intact up to {log.last_time_s:.3f} s"
                    if log.truncated
                    else "complete"
                )
                + (f", {log.skipped_chunks} damaged chunks skipped" if log.skipped_chunks else ""),
            ),
            ("time", f"{start:.3f} – {log.max_time_s:.3f} s ({info['duration_s']:.3f} s)"),
            ("messages", str(info["messages"])),
            (
                "scenario",
                f"{s['name']}: τ = {_fmt(s['delay_s'])} s, {_fmt(s['duration_s'])} s at "
                f"{s['physics_rate_hz']}/{s['control_rate_hz']} Hz, seed {s['seed']}, "
                f"noise/wind/drag {env}",
            ),
            ("design", f"{design.get('method')} K = {design.get('K')}"),
            ("engine", str(info["engine"])),
        ]
    )
    print()
    print(f"{'topic':<16} {'count':>8} {'rate (Hz)':>10} {'first (s)':>10} {'last (s)':>10}  gaps")
    for t in topics:
        rate = "events" if t["events"] else _fmt(t["rate_hz"])
        gaps = "" if t["events"] else str(t["gaps"])
        if t["gaps"]:
            g = max(t["largest_gaps"], key=lambda x: x["length_s"])
            gaps += (
                f" (total {t['gap_total_s']:.3g} s; largest {g['length_s']:.3g} s "
                f"at {g['from_s']:.3f} s)"
            )
        print(
            f"{t['topic']:<16} {t['count']:>8} {rate:>10} {_fmt(t['first_s']):>10} "
            f"{_fmt(t['last_s']):>10}  {gaps}"
        )
    return EXIT_OK


# --------------------------------------------------------------------- export


def log_export_main(args: argparse.Namespace) -> int:
    """`tandem log export LOG --csv DIR`: DIR/<topic>.csv, header = the schema's columns."""
    from tandem.analysis.logformat.schema import TOPICS

    log = _read(args.log)
    out = args.csv
    if out.exists() and not out.is_dir():
        raise CliError(f"--csv {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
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
        print(json.dumps({"truncated": log.truncated, "files": written}, indent=2))
    else:
        for w in written:
            print(f"{w['topic']:<16} {w['rows']:>8} rows  {w['path']}")
        if log.truncated:
            print(
                f"(log truncated: topics may end at different times; intact up to "
                f"{log.last_time_s:.3f} s)"
            )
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


def sweep_scenario(sc, delay_s: float, seed: int, duration_s: float | None = None):
    """The scenario at this delay and seed with landing disabled (checked by with_overrides).

    Landing is disabled (timed trigger, descent at 1e9 s) so that the error is never frozen
    by a touchdown and its decay can be fitted over the whole run.
    """
    from tandem.sitl.scenario import with_overrides

    out = with_overrides(sc, delay_s=delay_s, duration_s=duration_s, seed=seed)
    landing = dataclasses.replace(out.landing, trigger="timed", descent_time_s=1e9)
    return dataclasses.replace(out, landing=landing)


def _sweep_one(job: tuple) -> dict:
    """Worker: one run, observed error; returns a CSV row (dict)."""
    from tandem.analysis.check import MARGINAL_RATE_PER_S, good_fit, observe_error
    from tandem.sitl.sim.engine import run_inprocess

    sc, transient_s = job
    wall0 = time.perf_counter()
    rec = run_inprocess(sc)
    noisy = sc.noise_on or sc.wind_on
    obs = observe_error(rec.rows, transient_s=transient_s, noisy=noisy)
    fit = obs.fit
    good = good_fit(fit)
    rate = fit.decay_rate_per_s if good else obs.envelope_rate_per_s
    if obs.diverged:
        trend = "diverged"
    elif rate is None:
        trend = "unknown"
    elif rate > MARGINAL_RATE_PER_S:
        trend = "diverging"
    elif rate < -MARGINAL_RATE_PER_S:
        trend = "converging"
    else:
        trend = "steady"
    return {
        "delay_s": sc.delay_s,
        "seed": sc.seed,
        "observed_decay_rate_per_s": rate,
        "rate_source": "fit" if good else "envelope",
        "fit_decay_rate_per_s": None if fit is None else fit.decay_rate_per_s,
        "fit_frequency_rad_s": None if fit is None else fit.frequency_rad_s,
        "fit_r_squared": None if fit is None else fit.r_squared,
        "envelope_rate_per_s": obs.envelope_rate_per_s,
        "observed_trend": trend,
        "observed_stable": trend in ("converging", "steady"),
        "final_xy_error_m": obs.final_xy_error_m,
        "max_xy_error_m": obs.max_xy_error_m,
        "diverged": obs.diverged,
        "landed": obs.landed,
        "end_time_s": rec.end_time_s,
        "wall_s": time.perf_counter() - wall0,
    }


def empirical_limit(rows: list[dict]) -> tuple[float | None, float | None]:
    """(last, first_bad): the largest swept delay up to which every run (all seeds, all
    smaller delays) is converging or steady, and the smallest delay with a run that is not.

    last is None when already the smallest delay fails; first_bad None when none fails.
    """
    delays = sorted({r["delay_s"] for r in rows})
    last = None
    for d in delays:
        if all(r["observed_stable"] for r in rows if r["delay_s"] == d):
            last = d
        else:
            return last, d
    return last, None


def _sweep_plot(rows, pred_curve, margin_s, limit, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tandem.analysis.check import MARGINAL_RATE_PER_S

    fig, ax = plt.subplots(figsize=(9, 5))
    d_fine, s_fine = pred_curve
    ax.plot(d_fine, s_fine, "-", color="k", lw=1.2, label="predicted: rightmost root's real part")
    seeds = sorted({r["seed"] for r in rows})
    for i, seed in enumerate(seeds):
        sel = [r for r in rows if r["seed"] == seed and r["observed_decay_rate_per_s"] is not None]
        ax.plot(
            [r["delay_s"] for r in sel],
            [r["observed_decay_rate_per_s"] for r in sel],
            "o",
            ms=5,
            color=f"C{i % 10}",
            alpha=0.8,
            label=f"observed (seed {seed})" if len(seeds) > 1 else "observed decay rate",
        )
    ax.axhspan(
        -MARGINAL_RATE_PER_S,
        MARGINAL_RATE_PER_S,
        color="0.9",
        zorder=0,
        label=f"steady band ±{MARGINAL_RATE_PER_S:g} /s",
    )
    ax.axhline(0.0, color="0.5", lw=0.6)
    if math.isfinite(margin_s):
        ax.axvline(margin_s, color="C3", lw=1.2, label=f"predicted margin {margin_s:.5g} s")
    last, bad = limit
    if last is not None:
        text = f"empirical limit ≥ {last:g} s" + (f" (< {bad:g} s)" if bad is not None else "")
        ax.axvline(last, color="C2", ls="--", lw=1.2, label=text)
    ax.set(
        xlabel="delay τ (s)",
        ylabel="decay rate (1/s)",
        title=f"{title}: observed decay rate vs predicted",
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


class _SweepProgress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.done = total, enabled, 0
        self.t0 = time.perf_counter()

    def __call__(self, row: dict) -> None:
        self.done += 1
        if not self.enabled:
            return
        rate = row["observed_decay_rate_per_s"]
        rate_s = "—" if rate is None else f"{rate:+.5f} /s"
        sys.stderr.write(
            f"sweep {self.done}/{self.total}  τ = {row['delay_s']:g} s  seed {row['seed']}  "
            f"{rate_s} ({row['observed_trend']})  [{time.perf_counter() - self.t0:.1f} s]\n"
        )
        sys.stderr.flush()


def sweep_main(args: argparse.Namespace) -> int:
    """`tandem sweep SCENARIO --delays A:B:S`: runs, sweep.csv, sweep.png."""
    import multiprocessing

    from tandem.analysis.check import predict
    from tandem.analysis.roots import rightmost_roots
    from tandem.sitl.scenario import ScenarioError, load_scenario
    from tandem.vehicles.joint import rfde_matrices

    delays = parse_delays(args.delays)
    if args.seeds < 1:
        raise CliError(f"--seeds must be at least 1, got {args.seeds}")
    if args.jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {args.jobs}")
    try:
        base = load_scenario(args.scenario)
        seeds = list(range(1, args.seeds + 1))
        if not (base.noise_on or base.wind_on) and len(seeds) > 1:
            if not args.quiet:
                print(
                    "sweep: no noise and no wind: every seed gives the same run; seed 1 only",
                    file=sys.stderr,
                )
            seeds = [1]
        scs = [sweep_scenario(base, d, s, args.duration) for d in delays for s in seeds]
    except ScenarioError as exc:
        raise CliError(f"scenario {args.scenario}: {exc}") from None
    out = args.out or Path("runs") / f"sweep-{base.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    K = base.design.gain
    preds = {d: predict(K, d) for d in delays}
    jobs = [(sc, preds[sc.delay_s].transient_s) for sc in scs]
    progress = _SweepProgress(len(jobs), not args.quiet)
    rows: list[dict] = []
    if args.jobs == 1 or len(jobs) == 1:
        for job in jobs:
            rows.append(_sweep_one(job))
            progress(rows[-1])
    else:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(min(args.jobs, len(jobs))) as pool:
            for row in pool.imap_unordered(_sweep_one, jobs):
                rows.append(row)
                progress(row)
    rows.sort(key=lambda r: (r["delay_s"], r["seed"]))
    for r in rows:
        p = preds[r["delay_s"]]
        r["predicted_real_part_per_s"] = p.rightmost_root.real
        r["predicted_frequency_rad_s"] = p.rightmost_root.imag
        r["predicted_stable"] = p.stable
    margin = preds[delays[0]].delay_margin_s
    limit = empirical_limit(rows)
    fields = [
        "delay_s",
        "seed",
        "observed_decay_rate_per_s",
        "predicted_real_part_per_s",
        "predicted_stable",
        "observed_stable",
        "observed_trend",
        "final_xy_error_m",
        "landed",
        "rate_source",
        "fit_decay_rate_per_s",
        "fit_frequency_rad_s",
        "fit_r_squared",
        "envelope_rate_per_s",
        "predicted_frequency_rad_s",
        "max_xy_error_m",
        "diverged",
        "end_time_s",
        "wall_s",
    ]
    csv_path = out / "sweep.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in fields})
    lo, hi = min(delays), max(delays)
    d_fine = np.linspace(lo, hi, 121) if hi > lo else np.array([lo])
    A0, A1 = rfde_matrices(K)
    s_fine = [rightmost_roots(A0, A1, float(d), count=1)[0].root.real for d in d_fine]
    png = _sweep_plot(rows, (d_fine, s_fine), margin, limit, out / "sweep.png", base.name)
    summary = {
        "scenario": base.name,
        "delays_s": delays,
        "seeds": seeds,
        "duration_s": scs[0].duration_s,
        "landing": "disabled (timed trigger, descent at 1e9 s)",
        "predicted_margin_s": margin,
        "empirical_limit_s": limit[0],
        "first_unstable_delay_s": limit[1],
        "csv": str(csv_path),
        "png": str(png),
        "runs": rows,
    }
    if args.json:
        print(json.dumps(summary, indent=2, default=lambda v: None))
        return EXIT_OK
    print(f"{'delay (s)':>9} {'seed':>4} {'predicted σ':>12} {'observed σ':>12}  trend")
    for r in rows:
        print(
            f"{r['delay_s']:>9g} {r['seed']:>4} {r['predicted_real_part_per_s']:>12.5f} "
            f"{_fmt(r['observed_decay_rate_per_s']):>12}  {r['observed_trend']}"
        )
    last, bad = limit
    print(f"predicted margin  {_fmt(margin)} s")
    if last is None:
        print(f"empirical limit   below {delays[0]:g} s (not every run converging/steady there)")
    elif bad is None:
        print(f"empirical limit   ≥ {last:g} s (every swept delay converging/steady)")
    else:
        print(
            f"empirical limit   {last:g} s (every seed converging/steady up to it; "
            f"not at {bad:g} s)"
        )
    print(f"wrote             {csv_path}, {png}")
    return EXIT_OK
