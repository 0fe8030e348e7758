"""PNG figures of a run like the paper's figures 1–5, and of a delay sweep (matplotlib,
no screen needed); `save_figure`, the one way every figure of the package is written.

Inputs are the per-topic arrays of a run (columns as in `tandem.analysis.logformat.schema`).
Paper figures: 1 and 4 relative position, 2 and 5 ground tracks, 3 the
quadrotor's position; figures 1–3 are its τ = 1 s run, 4–5 its τ = 6.2 s run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tandem.analysis.logformat.reader import column
from tandem.analysis.trend import STEADY_RATE_PER_S

__all__ = ["plot_run", "plot_sweep", "plot_sweep_summary", "save_figure"]

DPI = 110


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """Lay out fig, write it to path (PNG at `DPI`), close it; return path."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_run(
    rows: dict[str, np.ndarray], out_dir: Path, title: str,
    twin: dict[str, np.ndarray] | None = None, twin_label: str = "ideal",
) -> list[Path]:  # fmt: skip
    """Write relative_position.png, ground_tracks.png, quad_position.png; return the paths.

    twin: an optional second run (e.g. the same scenario without noise and wind),
    drawn dashed on the relative-position figure as in the paper's figure 4.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    t = column(rows, "/relative", "t_s")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(t, column(rows, "/relative", "ex_m"), label="x − X")
    ax.plot(t, column(rows, "/relative", "ey_m"), label="y − Y")
    if twin is not None:
        tt = column(twin, "/relative", "t_s")
        ax.plot(
            tt, column(twin, "/relative", "ex_m"), "--", color="C0", label=f"x − X ({twin_label})"
        )
        ax.plot(
            tt, column(twin, "/relative", "ey_m"), "--", color="C1", label=f"y − Y ({twin_label})"
        )
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set(xlabel="time (s)", ylabel="relative position (m)",
           title=f"{title}: quadrotor − UGV (paper figs. 1, 4)")  # fmt: skip
    ax.legend()
    ax.grid(True, alpha=0.3)
    paths.append(save_figure(fig, out_dir / "relative_position.png"))

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(column(rows, "/quad/state", "x_m"), column(rows, "/quad/state", "y_m"), "--",
            label="quadrotor")  # fmt: skip
    ax.plot(column(rows, "/ugv/state", "X_m"), column(rows, "/ugv/state", "Y_m"), "-", label="UGV")
    ax.plot(*rows["/quad/state"][0, [1, 3]], "o", color="C0")
    ax.plot(*rows["/ugv/state"][0, [1, 2]], "o", color="C1")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{title}: ground tracks (paper figs. 2, 5)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.grid(True, alpha=0.3)
    paths.append(save_figure(fig, out_dir / "ground_tracks.png"))

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    tq = column(rows, "/quad/state", "t_s")
    for ax, name, label in zip(axes, ("x_m", "y_m", "z_m"), ("x (m)", "y (m)", "z (m)"),
                               strict=True):  # fmt: skip
        ax.plot(tq, column(rows, "/quad/state", name))
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: quadrotor position (paper fig. 3)")
    axes[-1].set_xlabel("time (s)")
    paths.append(save_figure(fig, out_dir / "quad_position.png"))
    return paths


def plot_sweep(
    runs: Sequence[dict],
    predicted: tuple[np.ndarray, Sequence[float]],
    margin_s: float,
    limit: tuple[float | None, float | None],
    path: Path,
    title: str,
) -> Path:
    """Observed decay rate of each run against the predicted one, over the delay; write path.

    runs: rows with delay_s, seed and observed_decay_rate_per_s (None: not drawn);
    predicted: (delays (m,), the rightmost root's real part at each (m,));
    limit: (the empirical limit, the first delay past it), either None.
    """
    fig, ax = plt.subplots(figsize=(9, 5))
    d_fine, s_fine = predicted
    ax.plot(d_fine, s_fine, "-", color="k", lw=1.2, label="predicted: rightmost root's real part")
    seeds = sorted({r["seed"] for r in runs})
    for i, seed in enumerate(seeds):
        sel = [r for r in runs if r["seed"] == seed and r["observed_decay_rate_per_s"] is not None]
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
        -STEADY_RATE_PER_S,
        STEADY_RATE_PER_S,
        color="0.9",
        zorder=0,
        label=f"steady band ±{STEADY_RATE_PER_S:g} /s",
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
    return save_figure(fig, path)


_CLASS_STYLE = {  # tail class → (marker, colour)
    "converging": ("o", "C2"),
    "bounded": ("s", "C1"),
    "undetermined": ("x", "0.5"),
    "diverging": ("^", "C3"),
    "diverged": ("v", "k"),
}


def plot_sweep_summary(
    summary: Sequence[dict], limits: Sequence[dict], path: Path, title: str
) -> Path:
    """A sweep's aggregate over the delay, one line per (design, wind level); write path.

    summary: rows of `tandem.sitl.sim.sweep.SUMMARY_FIELDS`; limits: dicts of its
    `Limits` fields. Panels: landing success rate; time to land (median, bar to the max)
    and RMS wander of the settled tail; the tail class (marker) at the bounded amplitude
    or the RMS wander, with the predicted margin and the empirical limits marked.
    """
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    groups: dict[tuple, list[dict]] = {}
    for s in summary:
        groups.setdefault((s["design"], s["wind_w20_mps"]), []).append(s)
    for i, ((design, wind), group) in enumerate(groups.items()):
        ss = sorted(group, key=lambda s: s["delay_s"])
        color = f"C{i % 10}"
        label = design if len(groups) == 1 else f"{design}, w20 {wind:g} m/s"
        d = np.array([s["delay_s"] for s in ss])

        def val(key: str, ss: list[dict] = ss) -> np.ndarray:
            return np.array([math.nan if s[key] is None else s[key] for s in ss], dtype=float)

        axes[0].plot(d, val("landing_success_rate"), "o-", color=color, label=label)
        med, top = val("time_to_land_median_s"), val("time_to_land_max_s")
        axes[1].errorbar(
            d,
            med,
            yerr=[np.zeros_like(med), top - med],
            fmt="o-",
            color=color,
            capsize=3,
            label=f"time to land (median, max): {label}",
        )
        axes[1].plot(
            d,
            val("rms_wander_m") * 10.0,
            "d--",
            color=color,
            alpha=0.6,
            label=f"RMS wander × 10 (m): {label}",
        )
        amp = val("bounded_amplitude_m")
        y = np.where(np.isfinite(amp), amp, val("rms_wander_m"))
        axes[2].plot(d, y, "-", color=color, lw=0.8, alpha=0.6)
        for cls, (marker, c) in _CLASS_STYLE.items():
            sel = np.array([s["tail_class"] == cls for s in ss])
            if sel.any():
                axes[2].plot(
                    d[sel],
                    np.nan_to_num(y[sel]),
                    marker,
                    color=c,
                    ms=7,
                    label=cls if i == 0 else None,
                )
        margin = ss[0]["predicted_margin_s"]
        if margin is not None and math.isfinite(margin):
            for ax in axes:
                ax.axvline(margin, color=color, lw=1.0, ls=":")
    for lim in limits:
        for key, ls, text in (
            ("converging_s", "--", "converging up to"),
            ("bounded_s", "-.", "bounded up to"),
        ):
            if lim[key] is not None:
                axes[2].axvline(
                    lim[key],
                    color="C2" if key == "converging_s" else "C1",
                    ls=ls,
                    lw=1.0,
                    label=f"{text} {lim[key]:g} s ({lim['design']})",
                )
    axes[0].set(
        ylabel="landing success rate",
        ylim=(-0.05, 1.05),
        title=f"{title}: sweep over seeds (dotted: predicted margin)",
    )
    axes[1].set(ylabel="time to land (s)")
    axes[2].set(xlabel="delay τ (s)", ylabel="bounded amplitude / RMS wander (m)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)
