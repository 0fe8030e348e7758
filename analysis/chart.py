"""PNG charts of a design's delay robustness (matplotlib, Agg backend).

1. Delay margin against a scaling factor s of the closed-loop poles (log–log).
   With a pole set, each point is a fresh placement of poles·s (`place_design`), so the
   curve shows how the non-unique two-input placement changes with speed. Any other
   design is time-scaled: (A0, A1) → (s·A0, s·A1), which multiplies every closed-loop
   pole (with and without delay) by s and divides the margin by s exactly; for a gain K
   of (9) this is the same as the gain K_s = diag(s, s⁴) K diag(1, s, s², s³)⁻¹, so the
   curve is the straight line τ̄(1)/s. With a pole set that line is drawn for reference.
2. The real part of the rightmost characteristic root against τ (from 0 to 1.5 τ̄, or
   to a span set by the slowest undelayed pole when the margin is infinite), with the
   margin marked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.margin import check_rfde_matrices, delay_margin
from tandem.analysis.roots import rightmost_roots
from tandem.vehicles.design import DesignError, place_design

__all__ = [
    "MARGIN_CHART_NAME",
    "ROOTS_CHART_NAME",
    "MarginCurve",
    "RootCurve",
    "margin_vs_scale",
    "plot_margin_vs_scale",
    "plot_rightmost_vs_tau",
    "pole_scaling",
    "rightmost_vs_tau",
    "scale_grid",
    "time_scaling",
    "write_charts",
]

MARGIN_CHART_NAME = "margin_vs_scale.png"
ROOTS_CHART_NAME = "rightmost_vs_tau.png"

RfdeFactory = Callable[[float], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class MarginCurve:
    """Delay margin (s) at each scale factor; NaN where the design failed, inf if none."""

    scales: tuple[float, ...]
    margins_s: tuple[float, ...]
    scaling: str  # "poles" (re-placed) or "time" (s·A0, s·A1)


@dataclass(frozen=True)
class RootCurve:
    """Real part (1/s) of the rightmost root at each delay τ (s)."""

    taus_s: tuple[float, ...]
    rightmost_real_per_s: tuple[float, ...]
    margin_s: float


def scale_grid(lo: float = 0.1, hi: float = 10.0, count: int = 41) -> np.ndarray:
    """`count` log-spaced scale factors from lo to hi (shape (count,)); 1 is on the default grid."""
    if not (0.0 < lo < hi and math.isfinite(hi)) or count < 2:
        raise AnalysisError(f"scale grid needs 0 < lo < hi and count ≥ 2, got {lo}, {hi}, {count}")
    return np.logspace(math.log10(lo), math.log10(hi), int(count))


def time_scaling(A0, A1) -> RfdeFactory:
    """s ↦ (s·A0, s·A1): every root times s, margin divided by s."""
    A0, A1 = check_rfde_matrices(A0, A1)
    return lambda s: (s * A0, s * A1)


def pole_scaling(poles: Sequence[complex]) -> RfdeFactory:
    """s ↦ RFDE matrices of `place_design(poles·s)` (a new placement for each s)."""
    p = np.asarray(poles, dtype=complex)
    return lambda s: place_design(p * s).rfde()


def margin_vs_scale(factory: RfdeFactory, scales, scaling: str) -> MarginCurve:
    """Exact delay margin of factory(s) for each s in `scales` (1-D)."""
    out = []
    for s in np.asarray(scales, dtype=float):
        try:
            A0, A1 = factory(float(s))
            out.append(delay_margin(A0, A1).delay_margin_s)
        except (DesignError, AnalysisError):
            out.append(math.nan)
    return MarginCurve(tuple(float(s) for s in scales), tuple(out), scaling)


def rightmost_vs_tau(A0, A1, taus=None, points: int = 121) -> RootCurve:
    """Rightmost root's real part for each τ in `taus` (1-D, s); default grid see module doc."""
    A0, A1 = check_rfde_matrices(A0, A1)
    margin = delay_margin(A0, A1).delay_margin_s
    if taus is None:
        if math.isfinite(margin):
            tau_max = 1.5 * margin
        else:
            slowest = float(np.max(np.linalg.eigvals(A0 + A1).real))
            tau_max = 10.0 / abs(slowest)
        taus = np.linspace(0.0, tau_max, points)
    taus = np.asarray(taus, dtype=float)
    re = [rightmost_roots(A0, A1, float(t), count=1)[0].root.real for t in taus]
    return RootCurve(tuple(float(t) for t in taus), tuple(float(r) for r in re), margin)


def plot_margin_vs_scale(curve: MarginCurve, path: Path, title: str) -> Path:
    """Write the margin-vs-scale chart to `path` (PNG); returns the path."""
    s = np.asarray(curve.scales)
    m = np.asarray(curve.margins_s)
    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=120)
    try:
        finite = np.isfinite(m)
        label = "re-placed poles·s" if curve.scaling == "poles" else "time-scaled (s·A0, s·A1)"
        ax.loglog(s[finite], m[finite], "o-", ms=3, label=label)
        i1 = int(np.argmin(np.abs(np.log(s))))
        if np.isfinite(m[i1]) and curve.scaling == "poles":
            ax.loglog(s, m[i1] * s[i1] / s, "--", lw=1, color="gray", label="τ̄(1)/s")
        if np.any(np.isinf(m)):
            ax.plot([], [], " ", label=f"{int(np.sum(np.isinf(m)))} points: no finite margin")
        ax.set_xlabel("pole scale factor s")
        ax.set_ylabel("delay margin τ̄ (s)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path


def plot_rightmost_vs_tau(curve: RootCurve, path: Path, title: str) -> Path:
    """Write the rightmost-real-part-vs-τ chart to `path` (PNG); returns the path."""
    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=120)
    try:
        ax.plot(curve.taus_s, curve.rightmost_real_per_s, "-", lw=1.5, label="max Re s")
        ax.axhline(0.0, color="black", lw=0.8)
        if math.isfinite(curve.margin_s):
            ax.axvline(
                curve.margin_s, color="red", ls="--", lw=1, label=f"τ̄ = {curve.margin_s:.5g} s"
            )
        else:
            ax.plot([], [], " ", label="τ̄ = ∞ (stable for all delays)")
        ax.set_xlabel("delay τ (s)")
        ax.set_ylabel("real part of the rightmost root (1/s)")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path


def write_charts(
    A0, A1, out_dir: Path, *, poles: Sequence[complex] | None = None, label: str = ""
) -> tuple[Path, Path]:
    """Both charts for (A0, A1) into `out_dir` (created); poles → re-placement scaling.

    Returns (margin chart path, roots chart path).
    """
    A0, A1 = check_rfde_matrices(A0, A1)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if poles is not None:
        curve = margin_vs_scale(pole_scaling(poles), scale_grid(), "poles")
    else:
        curve = margin_vs_scale(time_scaling(A0, A1), scale_grid(), "time")
    suffix = f" — {label}" if label else ""
    p1 = plot_margin_vs_scale(curve, out_dir / MARGIN_CHART_NAME, f"Delay margin{suffix}")
    p2 = plot_rightmost_vs_tau(
        rightmost_vs_tau(A0, A1), out_dir / ROOTS_CHART_NAME, f"Rightmost root{suffix}"
    )
    return p1, p2
