"""`tandem check --report DIR`: the figures of a check and one self-contained HTML page.

Figures (PNG, matplotlib without a screen):

- error_envelope.png: the relative error per axis against time with the predicted
  envelope ±A e^{σ(t − t0)} (σ the rightmost root's real part, A and t0 from the fit
  window's start), and |e| on a log scale with the same envelope: parallel lines mean
  the observed decay rate is the predicted one;
- relative_position.png, ground_tracks.png, quad_position.png (`tandem.analysis.plots`);
- delay_histogram.png: the realized delay of each radio direction, τ and ± half a
  control step marked.

report.html embeds every image (base64) and the numbers table, so it can be mailed.
"""

from __future__ import annotations

import base64
import dataclasses
import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tandem.analysis.check import CheckResult
from tandem.analysis.logformat.reader import RunLog, column
from tandem.analysis.plots import plot_run, save_figure
from tandem.analysis.textfmt import fmt_value as _fmt

__all__ = ["write_report"]


def _envelope_figure(log: RunLog, result: CheckResult, path: Path) -> Path:
    rows = log.rows
    t = column(rows, "/relative", "t_s")
    ex = column(rows, "/relative", "ex_m")
    ey = column(rows, "/relative", "ey_m")
    exy = column(rows, "/relative", "exy_m")
    step = max(1, t.size // 20000)  # enough points for a figure
    t, ex, ey, exy = t[::step], ex[::step], ey[::step], exy[::step]
    sigma = result.predicted.rightmost_root.real
    fit = result.observed.fit
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    a1.plot(t, ex, lw=0.8, label="x − X")
    a1.plot(t, ey, lw=0.8, label="y − Y")
    a2.semilogy(t, np.maximum(exy, 1e-12), lw=0.8, color="C2", label="|e| (xy)")
    if fit is not None:
        t0 = fit.t_start_s
        amp_xy = float(np.hypot.reduce(fit.amplitude_m))  # bounds |e| (xy)
        amp_axis = max(fit.amplitude_m)  # bounds each axis
        tt = t[t <= result.observed.free_end_s]
        grow = np.exp(sigma * (tt - t0))
        top = 1.15 * float(np.nanmax(np.abs(np.concatenate([ex, ey])))) or 1.0
        a1.plot(
            tt,
            amp_axis * grow,
            "k--",
            lw=0.9,
            label=f"predicted envelope ±A e^(σ(t − t0)), σ = {sigma:.4g} /s, t0 = {t0:.1f} s",
        )
        a1.plot(tt, -amp_axis * grow, "k--", lw=0.9)
        a1.set_ylim(-top, top)
        a2.semilogy(tt, amp_xy * grow, "k--", lw=0.9, label="predicted envelope")
        fitted = amp_xy * np.exp(fit.decay_rate_per_s * (tt - t0))
        a2.semilogy(
            tt, fitted, ":", color="C3", lw=1.2, label=f"fitted σ = {fit.decay_rate_per_s:.4g} /s"
        )
        pos = exy[exy > 0]
        if pos.size:
            a2.set_ylim(0.3 * float(pos.min()), 3.0 * float(pos.max()))
        for a in (a1, a2):
            a.axvspan(fit.t_start_s, fit.t_end_s, color="0.9", zorder=0)
    if result.observed.touchdown_time_s is not None:
        for a in (a1, a2):
            a.axvline(result.observed.touchdown_time_s, color="C4", lw=0.8)
    a1.set(
        ylabel="relative position (m)",
        title=f"{result.scenario}: error and predicted envelope (fit window shaded)",
    )
    a2.set(xlabel="time (s)", ylabel="|e| (m)")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)  # a short run's error fills the upper right
    return save_figure(fig, path)


def _delay_figure(log: RunLog, result: CheckResult, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    r = result.radio
    radio = log.rows.get("/radio")
    ms = 1e3
    most = 1  # the largest bin's count
    for name, direction in (
        ("q2u_delay_s", "quadrotor → UGV"),
        ("u2q_delay_s", "UGV → quadrotor"),
    ):
        d = column(log.rows, "/radio", name) if radio is not None and radio.shape[0] else []
        d = np.asarray(d)[np.isfinite(d)] if len(d) else np.empty(0)
        if d.size:
            lo, hi = float(d.min()), float(d.max())
            if hi - lo < 1e-9:  # one value: a narrow bar at it, not a bin as wide as the band
                half_s = 0.1 * r.tolerance_s if r.tolerance_s > 0 else 1e-6
                bins = [(lo - half_s) * ms, (lo + half_s) * ms]
                label = f"{direction} ({d.size} samples, all {lo * ms:.6g} ms)"
            else:
                bins = 60
                label = f"{direction} ({d.size} samples)"
            counts, _, _ = ax.hist(d * ms, bins=bins, alpha=0.6, label=label)
            most = max(most, int(counts.max()))
    ax.axvline(r.nominal_delay_s * ms, color="k", lw=1, label=f"τ = {r.nominal_delay_s:g} s")
    ax.axvspan(
        (r.nominal_delay_s - r.tolerance_s) * ms,
        (r.nominal_delay_s + r.tolerance_s) * ms,
        color="0.85",
        zorder=0,
        label="± half a control step",
    )
    ax.set(
        xlabel="realized delay (ms)",
        ylabel="samples",
        yscale="log",
        title=f"{result.scenario}: realized radio delay",
    )
    # a bin of one sample still shows on the log axis; room above the tallest for the legend
    ax.set_ylim(0.5, 20.0 * most)
    ax.ticklabel_format(axis="x", useOffset=False)  # 999.5 ms, not −0.5 + 1e3
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return save_figure(fig, path)


def _table(result: CheckResult) -> list[tuple[str, str, str]]:
    p, o, r = result.predicted, result.observed, result.radio
    fit = o.fit
    rows = [
        (
            "delay τ (s)",
            _fmt(p.delay_s),
            f"mean {_fmt(r.q2u.mean_s)} / {_fmt(r.u2q.mean_s)}, max {_fmt(r.q2u.max_s)} / "
            f"{_fmt(r.u2q.max_s)} (q→u / u→q)",
        ),
        (
            "late / early / dropped",
            "0 / 0 / 0",
            f"{r.q2u.late + r.u2q.late} / {r.q2u.early + r.u2q.early} / {r.dropped} "
            f"of {r.expected_steps} steps",
        ),
        ("delay margin (s)", _fmt(p.delay_margin_s), ""),
        ("stable", _fmt(p.stable), _fmt(o.stable)),
        (
            "decay rate σ (1/s)",
            _fmt(p.rightmost_root.real),
            _fmt(None if fit is None else fit.decay_rate_per_s)
            + f" (tolerance ±{result.rate_tolerance_per_s:.3g})",
        ),
        (
            "frequency ω (rad/s)",
            _fmt(p.rightmost_root.imag),
            _fmt(None if fit is None else fit.frequency_rad_s),
        ),
        (
            "fit",
            "",
            "—"
            if fit is None
            else f"R² = {fit.r_squared:.4f}, {fit.t_start_s:.1f}–{fit.t_end_s:.1f} s, "
            f"{fit.periods:.2f} periods",
        ),
        ("envelope rate (1/s)", "", _fmt(o.envelope_rate_per_s)),
        (
            "final / max xy error (m)",
            "",
            f"{_fmt(o.final_xy_error_m)} / {_fmt(o.max_xy_error_m)}",
        ),
        (
            "landed",
            "",
            _fmt(o.landed) + (f" at {o.touchdown_time_s:.3f} s" if o.landed else ""),
        ),
    ]
    if result.rfde is not None:
        rows.append(
            (
                "RFDE deviation (m)",
                f"≤ {result.rfde.tolerance_m:.3g}",
                f"{result.rfde.max_deviation_m:.4g}"
                + ("" if result.rfde.judged else " (drag on: not judged)"),
            )
        )
    return rows


def write_report(log: RunLog, result: CheckResult, out_dir: str | Path) -> list[Path]:
    """Write the PNGs and report.html into out_dir (created); return their paths.

    log: read with at least `tandem.analysis.check.CHECK_TOPICS`; result: `check_run(log)`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = log.rows
    if log.truncated:
        rows = {k: v[v[:, 0] <= log.last_time_s + 1e-9] for k, v in rows.items()}
    view = dataclasses.replace(log, rows=rows)
    images = [_envelope_figure(view, result, out / "error_envelope.png")]
    images += plot_run(rows, out, result.scenario or "run")
    images.append(_delay_figure(view, result, out / "delay_histogram.png"))
    page = out / "report.html"
    page.write_text(_html(log, result, images), encoding="utf-8")
    return [*images, page]


def _html(log: RunLog, result: CheckResult, images: list[Path]) -> str:
    esc = html.escape
    color = {"consistent": "#1a7f37", "inconsistent": "#cf222e"}.get(result.verdict, "#9a6700")
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>tandem check: {esc(result.scenario)}</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px;"
        "text-align:left}img{max-width:100%}</style></head><body>",
        f"<h1>tandem check: {esc(result.scenario)}</h1>",
        f"<p>Log <code>{esc(log.path)}</code>; verdict "
        f"<b style='color:{color}'>{esc(result.verdict)}</b>"
        + (f"; truncated, checked up to {result.last_time_s:.3f} s" if result.truncated else "")
        + "</p>",
    ]
    if result.reasons:
        parts.append("<h2>Reasons</h2><ul>")
        parts += [f"<li>{esc(r.message)}</li>" for r in result.reasons]
        parts.append("</ul>")
    if result.notes:
        parts.append("<h2>Notes</h2><ul>")
        parts += [f"<li>{esc(n)}</li>" for n in result.notes]
        parts.append("</ul>")
    parts.append(
        "<h2>Predicted and observed</h2><table><tr><th></th><th>predicted</th>"
        "<th>observed</th></tr>"
    )
    for name, p, o in _table(result):
        parts.append(f"<tr><td>{esc(name)}</td><td>{esc(p)}</td><td>{esc(o)}</td></tr>")
    parts.append("</table><h2>Figures</h2>")
    for img in images:
        data = base64.b64encode(img.read_bytes()).decode("ascii")
        parts.append(f"<p><img alt='{esc(img.name)}' src='data:image/png;base64,{data}'></p>")
    parts.append("</body></html>")
    return "\n".join(parts)
