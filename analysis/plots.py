"""PNG figures of a run like the paper's figures 1–5 (matplotlib, no screen needed).

Inputs are the per-topic arrays of a run (columns as in `tandem.analysis.logformat.schema`).
Paper figures: 1 and 4 relative position, 2 and 5 ground tracks, 3 the
quadrotor's position; figures 1–3 are its τ = 1 s run, 4–5 its τ = 6.2 s run.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tandem.analysis.logformat.schema import TOPICS

__all__ = ["plot_run"]


def _col(rows: dict[str, np.ndarray], topic: str, name: str) -> np.ndarray:
    return rows[topic][:, TOPICS[topic].columns.index(name)]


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
    t = _col(rows, "/relative", "t_s")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(t, _col(rows, "/relative", "ex_m"), label="x − X")
    ax.plot(t, _col(rows, "/relative", "ey_m"), label="y − Y")
    if twin is not None:
        tt = _col(twin, "/relative", "t_s")
        ax.plot(
            tt, _col(twin, "/relative", "ex_m"), "--", color="C0", label=f"x − X ({twin_label})"
        )
        ax.plot(
            tt, _col(twin, "/relative", "ey_m"), "--", color="C1", label=f"y − Y ({twin_label})"
        )
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set(xlabel="time (s)", ylabel="relative position (m)",
           title=f"{title}: quadrotor − UGV (paper figs. 1, 4)")  # fmt: skip
    ax.legend()
    ax.grid(True, alpha=0.3)
    paths.append(_save(fig, out_dir / "relative_position.png"))

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(_col(rows, "/quad/state", "x_m"), _col(rows, "/quad/state", "y_m"), "--",
            label="quadrotor")  # fmt: skip
    ax.plot(_col(rows, "/ugv/state", "X_m"), _col(rows, "/ugv/state", "Y_m"), "-", label="UGV")
    ax.plot(*rows["/quad/state"][0, [1, 3]], "o", color="C0")
    ax.plot(*rows["/ugv/state"][0, [1, 2]], "o", color="C1")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{title}: ground tracks (paper figs. 2, 5)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.grid(True, alpha=0.3)
    paths.append(_save(fig, out_dir / "ground_tracks.png"))

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    tq = _col(rows, "/quad/state", "t_s")
    for ax, name, label in zip(axes, ("x_m", "y_m", "z_m"), ("x (m)", "y (m)", "z (m)"),
                               strict=True):  # fmt: skip
        ax.plot(tq, _col(rows, "/quad/state", name))
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: quadrotor position (paper fig. 3)")
    axes[-1].set_xlabel("time (s)")
    paths.append(_save(fig, out_dir / "quad_position.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
