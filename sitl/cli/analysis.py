"""`tandem margin`, `tandem roots` and `tandem chart`: delay robustness of a gain design.

Bad input raises `AnalysisError` (one line, exit status 2 through `tandem.sitl.cli.main`). Not
`tandem.sitl.cli.main.CliError`: under `python -m` that module could run as `__main__`, so the
`CliError` importable as `tandem.sitl.cli.main.CliError` is a different class from the one `main`
catches, and it would escape as a traceback.

All three take one design option (default: the default LQR design, Q = I4, R = 1000·I2):

    --poles P1 P2 P3 P4        pole placement (complex poles in parentheses: '(-1+2j)')
    --lqr-q D1..D4 / --lqr-r R1 R2   LQR weights (either may be given alone; the other
                               takes its default)
    --gains FILE               JSON {"K": [[4 numbers], [4 numbers]]} (the keys of a design
                               record, as printed by --json, are accepted; K is used)
    --scenario NAME            the design of a scenario (built-in name or TOML path)
    --a0 FILE --a1 FILE        any n×n pair of the RFDE (11), JSON nested lists or .npy
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from tandem.analysis.margin import MarginResult

from tandem.analysis.errors import AnalysisError
from tandem.analysis.roots import DEFAULT_NODES
from tandem.analysis.textfmt import fmt_list
from tandem.vehicles.design import (
    DEFAULT_LQR_Q_DIAG,
    DEFAULT_LQR_R_DIAG,
    GainDesign,
    lqr_design,
    place_design,
)

__all__ = ["Subject", "margin_to_dict", "register", "resolve_subject"]


@dataclass(frozen=True)
class Subject:
    """What is analysed: A0, A1 (n×n), the design they came from (None for --a0/--a1),
    the poles if it was a placement (for the chart's pole scaling) and a short label.
    """

    A0: np.ndarray
    A1: np.ndarray
    design: GainDesign | None
    poles: tuple[complex, ...] | None
    label: str

    def design_dict(self) -> dict:
        """JSON-ready description of the design or of the given matrices."""
        if self.design is not None:
            return self.design.to_dict()
        return {"method": "matrices", "A0": self.A0.tolist(), "A1": self.A1.tolist()}


def _complex_arg(text: str) -> complex:
    try:
        return complex(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _read_json(path: Path, option: str):
    from tandem.comms.files import MAX_DEPTH, nesting_depth, read_text

    text = read_text(path, option)  # a regular file of at most 1 MiB (else one line, exit 2)
    deep = False
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AnalysisError(
            f"{option} {path}: invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:  # (Python's parser recurses: past ~1000 levels)
        deep = True
    if deep or nesting_depth(raw) > MAX_DEPTH:
        raise AnalysisError(f"{option} {path}: arrays nested deeper than {MAX_DEPTH} levels")
    return raw


def _read_matrix(path_text: str, option: str) -> np.ndarray:
    path = Path(path_text)
    if path.suffix == ".npy":
        import io

        from tandem.comms.files import ARRAY_LIMIT, read_file

        data = read_file(path, option, ARRAY_LIMIT)  # a regular file of at most 16 MiB
        try:
            raw = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, EOFError, OSError) as exc:
            raise AnalysisError(f"{option} {path}: not a readable .npy array: {exc}") from None
    else:
        raw = _read_json(path, option)
        if isinstance(raw, dict):
            raise AnalysisError(f"{option} {path}: expected a JSON array of rows, got an object")
    try:
        M = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise AnalysisError(
            f"{option} {path}: not a numeric matrix (rows of numbers, all the same length)"
        ) from None
    if M.ndim != 2:
        raise AnalysisError(f"{option} {path}: expected a 2-dimensional matrix, got {M.ndim}-D")
    return M


def _read_gains(path_text: str) -> GainDesign:
    """A --gains file (`tandem.sitl.scenario.read_gains`, shared with `tandem run --gains`)."""
    from tandem.sitl.scenario import read_gains

    return read_gains(path_text)


def _scenario_design(name: str) -> GainDesign:
    try:
        from tandem.sitl.scenario import ScenarioError, load_scenario
    except ModuleNotFoundError as exc:
        if exc.name != "tandem.sitl.scenario":
            raise
        raise AnalysisError(
            "--scenario is not available: tandem.sitl.scenario is missing"
        ) from None
    try:
        return load_scenario(name).design
    except ScenarioError as exc:
        raise AnalysisError(f"--scenario {name}: {exc}") from None


def resolve_subject(args: argparse.Namespace) -> Subject:
    """The design chosen by the parsed design options (exactly one, or the default LQR)."""
    chosen = [
        opt
        for opt, given in (
            ("--poles", args.poles is not None),
            ("--lqr-q/--lqr-r", args.lqr_q is not None or args.lqr_r is not None),
            ("--gains", args.gains is not None),
            ("--scenario", args.scenario is not None),
            ("--a0/--a1", args.a0 is not None or args.a1 is not None),
        )
        if given
    ]
    if len(chosen) > 1:
        raise AnalysisError(f"choose one design option, got {' and '.join(chosen)}")
    poles = None
    if args.poles is not None:
        design = place_design(args.poles)
        poles = design.poles
        label = "place {" + fmt_list(args.poles) + "}"
    elif args.lqr_q is not None or args.lqr_r is not None:
        q = DEFAULT_LQR_Q_DIAG if args.lqr_q is None else tuple(args.lqr_q)
        r = DEFAULT_LQR_R_DIAG if args.lqr_r is None else tuple(args.lqr_r)
        design = lqr_design(q, r)
        label = f"LQR Q=diag({fmt_list(q)}) R=diag({fmt_list(r)})"
    elif args.gains is not None:
        design = _read_gains(args.gains)
        label = f"K from {args.gains}"
    elif args.scenario is not None:
        design = _scenario_design(args.scenario)
        label = f"scenario {args.scenario} ({design.method})"
    elif args.a0 is not None or args.a1 is not None:
        if args.a0 is None or args.a1 is None:
            raise AnalysisError("--a0 and --a1 must be given together")
        from tandem.analysis.margin import check_rfde_matrices

        A0, A1 = check_rfde_matrices(_read_matrix(args.a0, "--a0"), _read_matrix(args.a1, "--a1"))
        return Subject(A0, A1, None, None, f"A0 {args.a0}, A1 {args.a1}")
    else:
        design = lqr_design()
        label = "default LQR Q=I4 R=1000·I2"
    A0, A1 = design.rfde()
    return Subject(A0, A1, design, poles, label)


def _add_design_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "design (at most one; default: LQR with Q = I4, R = 1000·I2)",
    )
    g.add_argument(
        "--poles",
        nargs=4,
        type=_complex_arg,
        metavar="P",
        help="closed-loop poles placed with python-control's place; complex ones in "
        "parentheses, e.g. '(-1+1j)' '(-1-1j)' -3 -4",
    )
    g.add_argument(
        "--lqr-q", nargs=4, type=float, metavar="D", help="LQR Q diagonal (default 1 1 1 1)"
    )
    g.add_argument(
        "--lqr-r", nargs=2, type=float, metavar="R", help="LQR R diagonal (default 1000 1000)"
    )
    g.add_argument(
        "--gains",
        metavar="FILE",
        help='JSON {"K": [[4 numbers], [4 numbers]]} (or a "design" record from --json)',
    )
    g.add_argument("--scenario", metavar="NAME", help="design of a scenario (name or TOML path)")
    g.add_argument("--a0", metavar="FILE", help="A0 of the RFDE (11), JSON or .npy, n×n")
    g.add_argument("--a1", metavar="FILE", help="A1 of the RFDE (11), JSON or .npy, n×n")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def margin_to_dict(result: MarginResult) -> dict:
    """JSON-ready margin: an infinite margin is null with "stable_for_all_delays": true."""
    out: dict = {
        "delay_margin_s": _finite_or_none(result.delay_margin_s),
        "stable_for_all_delays": result.stable_for_all_delays,
        "crossing_frequency_rad_s": _finite_or_none(result.crossing_frequency_rad_s),
        "method": result.method,
        "crossings": [
            {"omega_rad_s": float(w), "theta_rad": float(t), "tau_s": float(tau)}
            for w, t, tau in result.crossings
        ],
        "tolerance": result.tolerance,
    }
    if result.grid is not None:
        g = result.grid
        out["grid"] = {
            "spacing": g.spacing,
            "omega_min_rad_s": g.omega_min_rad_s,
            "omega_max_rad_s": g.omega_max_rad_s,
            "points": g.points,
            "rtol": g.rtol,
        }
    return out


def _print_design(subject: Subject) -> None:
    print(f"design        {subject.label}")
    if subject.design is not None:
        K = subject.design.gain
        print(f"K             [{fmt_list(K[0])}]")
        print(f"              [{fmt_list(K[1])}]")
    else:
        print(f"matrices      n = {subject.A0.shape[0]}")


def _cmd_margin(args: argparse.Namespace) -> int:
    subject = resolve_subject(args)
    from tandem.analysis.margin import delay_margin

    result = delay_margin(subject.A0, subject.A1, method=args.method)
    if args.json:
        out = margin_to_dict(result)
        out["design"] = subject.design_dict()
        print(json.dumps(out, indent=2))
        return 0
    _print_design(subject)
    if result.method == "exact":
        print("method        exact (Kronecker-sum pencil, Newton-refined)")
    else:
        g = result.grid
        print(
            f"method        sweep (Theorem 3.1): {g.points} log-spaced ω in "
            f"[{g.omega_min_rad_s:.3g}, {g.omega_max_rad_s:.3g}] rad/s, brentq rtol {g.rtol:g}"
        )
    if result.stable_for_all_delays:
        print("delay margin  none (stable for all delays)")
        return 0
    print(f"delay margin  {result.delay_margin_s:.6g} s")
    print(f"crossing      ω = {result.crossing_frequency_rad_s:.6g} rad/s")
    print()
    print(f"  {'ω (rad/s)':>14}  {'θ (rad)':>12}  {'τ (s)':>14}")
    for w, t, tau in result.crossings:
        print(f"  {w:14.8g}  {t:12.8g}  {tau:14.8g}")
    return 0


def _cmd_roots(args: argparse.Namespace) -> int:
    subject = resolve_subject(args)
    from tandem.analysis.roots import rightmost_roots

    roots = rightmost_roots(subject.A0, subject.A1, args.tau, count=args.count, nodes=args.nodes)
    if args.json:
        out = {
            "tau_s": args.tau,
            "nodes": args.nodes,
            "roots": [
                {
                    "real_per_s": r.root.real,
                    "imag_rad_s": r.root.imag,
                    "residual": r.residual,
                    "converged": bool(r.converged),
                }
                for r in roots
            ],
            "design": subject.design_dict(),
        }
        print(json.dumps(out, indent=2))
        return 0
    _print_design(subject)
    print(f"delay         τ = {args.tau:g} s  (collocation N = {args.nodes}, Newton-refined)")
    print()
    print(f"  {'Re s (1/s)':>16}  {'Im s (rad/s)':>16}  {'residual':>10}  converged")
    for r in roots:
        print(
            f"  {r.root.real:16.9g}  {r.root.imag:16.9g}  {r.residual:10.2e}  "
            f"{'yes' if r.converged else 'NO'}"
        )
    return 0


def _cmd_chart(args: argparse.Namespace) -> int:
    subject = resolve_subject(args)
    from tandem.analysis.chart import write_charts
    from tandem.sitl.cli.main import writable_folder

    writable_folder(Path(args.out), "--out")
    paths = write_charts(
        subject.A0, subject.A1, Path(args.out), poles=subject.poles, label=subject.label
    )
    if args.json:
        print(json.dumps({"charts": [str(p) for p in paths], "design": subject.design_dict()}))
    else:
        for p in paths:
            print(p)
    return 0


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _delay(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError(f"must be finite and ≥ 0, got {text}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    """Add the margin, roots and chart subcommands."""
    p = sub.add_parser(
        "margin",
        help="delay margin of a design",
        description="Delay margin of the delayed closed loop (11)/(13): the smallest τ at "
        "which a characteristic root reaches the imaginary axis. "
        "Exact (Kronecker-sum pencil, default) or the paper's frequency sweep (Theorem 3.1). "
        "JSON: an infinite margin is delay_margin_s = null with stable_for_all_delays = true.",
    )
    _add_design_options(p)
    p.add_argument(
        "--method",
        choices=("exact", "sweep"),
        default="exact",
        help="exact: no grid (default); sweep: log-spaced grid refined by brentq",
    )
    p.set_defaults(func=_cmd_margin)

    p = sub.add_parser(
        "roots",
        help="rightmost characteristic roots at a delay",
        description="Rightmost roots of det(sI − A0 − A1 e^{−sτ}) by Chebyshev collocation "
        "of the infinitesimal generator, each refined by Newton's method; residual is "
        "σ_min(Δ(s)) / (|s| + ‖A0‖ + ‖A1‖|e^{−sτ}|).",
    )
    _add_design_options(p)
    p.add_argument("--tau", type=_delay, required=True, metavar="S", help="delay τ (s)")
    p.add_argument("--count", type=_positive_int, default=6, metavar="N", help="roots (6)")
    p.add_argument(
        "--nodes",
        type=_positive_int,
        default=DEFAULT_NODES,
        metavar="N",
        help=f"Chebyshev collocation N ({DEFAULT_NODES})",
    )
    p.set_defaults(func=_cmd_roots)

    p = sub.add_parser(
        "chart",
        help="PNG charts: margin vs pole scale, rightmost root vs τ",
        description="Writes margin_vs_scale.png and rightmost_vs_tau.png and prints their "
        "paths. Scale factor s on a log grid 0.1..10 (41 points): with --poles each point "
        "re-places poles·s; with any other design the loop is time-scaled (A0, A1) → "
        "(s·A0, s·A1), which multiplies every pole by s and divides the margin by s exactly "
        "(for a gain K: K_s = diag(s, s⁴) K diag(1, s, s², s³)⁻¹). The root chart spans "
        "τ from 0 to 1.5 times the margin (to 10/|slowest pole| if it is infinite).",
    )
    _add_design_options(p)
    p.add_argument("--out", default=".", metavar="DIR", help="output directory (created; .)")
    p.set_defaults(func=_cmd_chart)
