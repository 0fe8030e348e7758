"""`tandem design --delay S`: a gain K chosen for the radio's delay.

Optimizes K for the delay (`tandem.analysis.delay_design`): the rightmost characteristic
root at τ and the predicted stationary wander (`tandem.analysis.wander`), subject to a
delay margin of at least R·τ (`--robustness R`, default 1.5). The design options of
`tandem margin` (--poles, --lqr-q/--lqr-r, --gains, --scenario) give the starting
design (default: the default LQR); a scenario also gives the noise, gusts and drag of
the wander term (default: section IV's, as in seed-delay-*). Prints the design's margin,
rightmost roots at τ and predicted RMS wander beside the default LQR's; `--out FILE`
writes {"K": [[…], […]]}, readable by `tandem margin --gains FILE` and usable as a
scenario's `[design] method = "given"` K.

Bad input (τ ≤ 0, robustness < 1, no feasible design) raises `AnalysisError`: one line
and exit status 2 through `tandem.sitl.cli.main`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.textfmt import fmt_list
from tandem.sitl.cli.analysis import _add_design_options, resolve_subject

__all__ = ["register"]


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {v}")
    return v


def _figures(K: np.ndarray, tau_s: float, model) -> dict:
    """Margin, rightmost roots at τ and the predicted wander of K (JSON-ready)."""
    from tandem.analysis.delay_design import FINAL_NODES
    from tandem.analysis.margin import delay_margin
    from tandem.analysis.roots import rightmost_roots
    from tandem.analysis.wander import joint_wander
    from tandem.vehicles.joint import rfde_matrices

    A0, A1 = rfde_matrices(K)
    margin = delay_margin(A0, A1).delay_margin_s
    roots = rightmost_roots(A0, A1, tau_s, count=4, nodes=FINAL_NODES)
    try:
        w = joint_wander(K, tau_s, model)
        wander = {
            "rms_m": w.rms_m,
            "rms_x_m": w.rms_x_m,
            "rms_y_m": w.rms_y_m,
            "abs_error_m": float(w.abs_error_m),
            "contributions_m2": w.contributions_m2,
        }
    except AnalysisError:  # unstable at τ: no stationary wander
        wander = None
    return {
        "K": [[float(v) for v in row] for row in K],
        "delay_margin_s": None if math.isinf(margin) else float(margin),
        "rightmost_roots": [[r.root.real, r.root.imag] for r in roots],
        "rightmost_per_s": float(roots[0].root.real),
        "wander": wander,
    }


def _wander_model(args: argparse.Namespace):
    from tandem.analysis.wander import WanderModel

    if args.scenario is None:
        return WanderModel()
    from tandem.sitl.scenario import ScenarioError, load_scenario

    try:
        return WanderModel.from_scenario(load_scenario(args.scenario))
    except ScenarioError as exc:
        raise AnalysisError(f"--scenario {args.scenario}: {exc}") from None


def _cmd_design(args: argparse.Namespace) -> int:
    from tandem.analysis.delay_design import delay_aware_design
    from tandem.vehicles.design import lqr_design

    if args.a0 is not None or args.a1 is not None:
        raise AnalysisError("tandem design starts from a gain design, not --a0/--a1 matrices")
    if not (math.isfinite(args.delay) and args.delay > 0.0):
        raise AnalysisError(f"--delay must be positive and finite, got {args.delay:g}")
    if not (math.isfinite(args.robustness) and args.robustness >= 1.0):
        raise AnalysisError(f"--robustness must be at least 1, got {args.robustness:g}")
    out_path = Path(args.out) if args.out is not None else None
    if out_path is not None and out_path.is_dir():
        raise AnalysisError(f"--out {out_path}: is a folder, not a file")
    subject = resolve_subject(args)
    model = _wander_model(args)
    result = delay_aware_design(
        args.delay,
        robustness=args.robustness,
        objective=args.objective,
        start=[(subject.label, subject.design.gain)],
        wander_model=model,
        rescale=not args.keep_scale,
        iterations=args.iterations,
    )
    default = _figures(lqr_design().gain, args.delay, model)
    designed = _figures(result.K, args.delay, model)
    if out_path is not None:
        text = json.dumps(result.gains_dict(), indent=2) + "\n"
        try:
            out_path.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise AnalysisError(
                f"--out {out_path}: cannot write ({exc.strerror or exc.__class__.__name__})"
            ) from None
    if args.json:
        print(json.dumps({
            "tau_s": args.delay,
            "robustness": args.robustness,
            "objective": args.objective,
            "objective_value": result.objective_value,
            "start": result.start,
            "iterations": result.iterations,
            "evaluations": result.evaluations,
            "wall_time_s": result.wall_time_s,
            "design": designed,
            "default_lqr": default,
            "out": None if out_path is None else str(out_path),
        }, indent=2))  # fmt: skip
        return 0
    print(f"delay         τ = {args.delay:g} s, margin ≥ {args.robustness:g}·τ = "
          f"{args.robustness * args.delay:.4g} s, objective {args.objective}")  # fmt: skip
    print(f"start         {result.start}")
    print(f"search        {result.iterations} BFGS steps, {result.evaluations} evaluations, "
          f"{result.wall_time_s:.2f} s")  # fmt: skip
    print(f"K             [{fmt_list(result.K[0])}]")
    print(f"              [{fmt_list(result.K[1])}]")
    print()
    print(f"  {'':22}  {'designed':>12}  {'default LQR':>12}")
    for name, key, fmt in (
        ("delay margin (s)", "delay_margin_s", "{:12.4g}"),
        ("rightmost root (1/s)", "rightmost_per_s", "{:12.5f}"),
    ):
        cells = [
            "        none" if f[key] is None else fmt.format(f[key]) for f in (designed, default)
        ]
        print(f"  {name:22}  {cells[0]}  {cells[1]}")
    cells = [
        "    unstable" if f["wander"] is None else f"{f['wander']['rms_m']:12.4f}"
        for f in (designed, default)
    ]
    print(f"  {'RMS wander (m)':22}  {cells[0]}  {cells[1]}")
    print()
    print(f"rightmost roots at τ = {args.delay:g} s (designed):")
    for re, im in designed["rightmost_roots"]:
        print(f"  {re:12.6f} {im:+12.6f}j")
    if out_path is not None:
        print(f"wrote         {out_path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the design subcommand."""
    p = sub.add_parser(
        "design",
        help="a gain K chosen for the radio's delay",
        description="Optimizes K (2×4) for the delay τ: the rightmost characteristic root "
        "at τ and the predicted stationary RMS wander of e1, with a delay margin of at "
        "least R·τ. Objectives: decay J = τ·α (α the rightmost root's real part at τ), "
        "wander J = ln(σ / 1 m) (σ the predicted RMS wander), balanced J = τ·α + ½ ln(σ "
        "/ 1 m). BFGS with a weak-Wolfe line search from the starting design (time-scaled "
        "to margin 1.25·R·τ) and one fixed-seed perturbation of it. The design option "
        "gives the start (default: the default LQR); --scenario also gives the noise, "
        "gusts and drag of the wander (default: section IV's).",
    )
    p.add_argument("--delay", type=_number, required=True, metavar="S", help="delay τ (s)")
    p.add_argument(
        "--robustness",
        type=_number,
        default=1.5,
        metavar="R",
        help="the delay margin must be at least R·τ (default 1.5; R ≥ 1)",
    )
    p.add_argument(
        "--objective",
        choices=("decay", "wander", "balanced"),
        default="balanced",
        help="decay: τ·α; wander: ln σ; balanced (default): τ·α + ½ ln σ",
    )
    p.add_argument(
        "--out", metavar="FILE", help='write {"K": [[4], [4]]} (for tandem margin --gains)'
    )
    p.add_argument(
        "--iterations",
        type=_count,
        default=25,
        metavar="N",
        help="BFGS steps per start (default 25; the work, hence the result, is fixed; 0: "
        "the starts as they are)",
    )
    p.add_argument(
        "--keep-scale",
        action="store_true",
        help="start from the design as given, not time-scaled to margin 1.25·R·τ (a start "
        "below the margin is first pushed above it; exit 2 naming the best margin reached "
        "if that fails)",
    )
    _add_design_options(p)
    p.set_defaults(func=_cmd_design)
