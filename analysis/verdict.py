"""The verdict on a checked run: findings with their numbers, and the result record.

Each part of a check (the radio, the error's stability and decay rate, the RFDE
comparison, the stationary wander of a noisy run) turns into `Findings`: reasons (a
failed check, or one that leaves the run undetermined) and notes (said, not judged). The
verdict is "inconsistent" when a reason fails, "undetermined" when reasons only leave it
open, "consistent" without reasons.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from tandem.analysis.decay_fit import FIT_MIN_PERIODS, FIT_MIN_R2, good_fit
from tandem.analysis.error_observation import ErrorObservation
from tandem.analysis.prediction import Predicted
from tandem.analysis.radio_stats import DelayStats, RadioCheck
from tandem.analysis.rfde_compare import RfdeComparison
from tandem.analysis.trend import STEADY_RATE_PER_S

__all__ = [
    "LATE_MAX_TAU",
    "LATE_STEPS_MAX",
    "RATE_ABS_TOL_PER_S",
    "RATE_REL_TOL",
    "WANDER_MIN_PERIODS",
    "WANDER_REL_TOL",
    "CheckResult",
    "Finding",
    "Findings",
    "Reason",
    "WanderCheck",
    "error_findings",
    "observed_findings",
    "radio_findings",
    "rate_tolerance",
    "rfde_findings",
    "verdict_of",
    "wander_findings",
]

RATE_REL_TOL = 0.10  # observed σ within 10 % of the rightmost root's real part ...
RATE_ABS_TOL_PER_S = 0.002  # ... or within 0.002 /s, whichever is larger (near zero)
# Late steps (a control step that used a sample older than t − τ) are a fault only beyond
# either bound; below both they are reported (real time on a loaded machine: a few ms)
LATE_STEPS_MAX = 0.01  # fraction of the control steps after τ
LATE_MAX_TAU = 0.10  # worst lateness, as a fraction of τ
# Stationary wander (noise or wind on): the observed RMS of the horizontal error over the
# settled window within 25 % of the predicted (the design's acceptance figure), widened by
# twice the observed RMS's own standard error (batch means) on a short window; judged
# only on a window of at least 5 periods of the dominant mode
WANDER_REL_TOL = 0.25
WANDER_MIN_PERIODS = 5.0


class Finding(Enum):
    """Why a run is not consistent with the prediction (value: readable message)."""

    DELAY = "realized radio delay differs from the nominal τ"
    DROPPED = "control steps without a delivered radio sample"
    STABILITY = "observed stability differs from the prediction"
    DECAY_RATE = "observed decay rate differs from the rightmost root's real part"
    FIT = "the error is not a damped oscillation"
    RFDE = "the error deviates from the delay equation (11)"
    WANDER = "observed stationary wander differs from the predicted"
    TOO_SHORT = "the log is too short to decide"
    CUT_SHORT = "the run was cut short (judged on what was recorded)"


@dataclass(frozen=True)
class Reason:
    """One finding with its numbers; `fails` False means it leaves the verdict undetermined."""

    finding: Finding
    message: str
    fails: bool = True


@dataclass(frozen=True)
class Findings:
    """Reasons and notes of one part of a check, in the order they are reported."""

    reasons: tuple[Reason, ...] = ()
    notes: tuple[str, ...] = ()

    def __add__(self, other: Findings) -> Findings:
        return Findings(self.reasons + other.reasons, self.notes + other.notes)


def rate_tolerance(predicted_rate_per_s: float) -> float:
    """Allowed |σ_observed − σ_predicted| (1/s): 10 % of |σ_predicted|, at least 0.002 /s."""
    return max(RATE_REL_TOL * abs(predicted_rate_per_s), RATE_ABS_TOL_PER_S)


def verdict_of(reasons: tuple[Reason, ...]) -> str:
    """The verdict: "inconsistent" if a reason fails, "undetermined" if any is left.

    Without reasons: "consistent".
    """
    if any(r.fails for r in reasons):
        return "inconsistent"
    return "undetermined" if reasons else "consistent"


def _link_note(name: str, c) -> str:
    spans = ", ".join(f"{a:g}–{b:g} s" for a, b in c.outage_spans_s) or "none"
    return (f"radio {name}: {c.carried} samples carried, {c.delivered} delivered, {c.late} "
            f"late, {c.dropped} dropped (random loss), {c.outage} lost in outages "
            f"(stamps {spans})")  # fmt: skip


def radio_findings(radio: RadioCheck, *, impaired: bool = False) -> Findings:
    """The transport: early, late and dropped steps; what the radio did; a log that ends
    before τ.

    Early steps fail. Late steps fail when more than LATE_STEPS_MAX of the steps, or any
    by more than LATE_MAX_TAU·τ; fewer and smaller are a note with their numbers.
    impaired: the scenario asked for radio impairments: nothing of the transport fails,
    it is reported (the constant-delay prediction does not apply, see `check_run`).
    """
    tau = radio.nominal_delay_s
    reasons = []
    notes = []
    steps = max(1, radio.expected_steps)
    for name, d in (("quadrotor→UGV", radio.q2u), ("UGV→quadrotor", radio.u2q)):
        if not (d.late or d.early):
            continue
        text = (f"radio delay {name}: mean {d.mean_s:.6g} s, max {d.max_s:.6g} s, min "
                f"{d.min_s:.6g} s against the nominal τ = {tau:g} s; {d.late} late and "
                f"{d.early} early of {d.count} control steps (used a sample more than "
                f"{radio.tolerance_s:g} s older or newer than t − τ)")  # fmt: skip
        small = (not d.early and d.late <= LATE_STEPS_MAX * steps
                 and d.max_s - tau <= LATE_MAX_TAU * tau)  # fmt: skip
        if impaired or small:
            bound = "" if impaired else (f"; within ≤ {LATE_STEPS_MAX:.0%} of the steps and "
                                         f"≤ {LATE_MAX_TAU:.0%} of τ late")  # fmt: skip
            notes.append(text + bound)
        else:
            reasons.append(Reason(Finding.DELAY, text))
    for name, c in (("quadrotor→UGV", radio.q2u_link), ("UGV→quadrotor", radio.u2q_link)):
        if c is not None and (impaired or c.late or c.dropped or c.outage):
            notes.append(_link_note(name, c))
    if radio.dropped and impaired:
        notes.append(f"radio: {radio.dropped} of {radio.expected_steps} control steps after "
                     f"τ = {tau:g} s had no peer sample at all")  # fmt: skip
    elif radio.dropped:
        reasons.append(
            Reason(
                Finding.DROPPED,
                (
                    f"radio: {radio.dropped} of {radio.expected_steps} control steps after τ "
                    f"= {tau:g} s had no delivered sample"
                ),
            )
        )
    if radio.expected_steps == 0:
        reasons.append(Reason(Finding.TOO_SHORT, f"the log ends before τ = {tau:g} s", False))
    return Findings(tuple(reasons), tuple(notes))


def error_findings(pred: Predicted, obs: ErrorObservation, *, ideal: bool) -> Findings:
    """Observed stability and decay rate against the prediction.

    ideal: no noise and no wind, so the error must be a damped oscillation (a poor fit
    is a reason) and its decay rate is compared; with them only stability is judged (the
    fitted σ of a noise-driven error is noted, not compared).
    Stability is called only on enough signal: a good fit (≥ 0.75 period) or a tail of
    three periods of the dominant mode (`observe_error`); else the run is undetermined.
    """
    tau = pred.delay_s
    reasons: list[Reason] = []
    notes: list[str] = []
    fit = obs.fit
    sigma_pred = pred.rightmost_root.real
    tol = rate_tolerance(sigma_pred)
    if obs.stable is None:
        if obs.trend is None or fit is None:
            periods = "" if fit is None else f" ({fit.periods:.2f} periods fitted)"
            reasons.append(
                Reason(Finding.TOO_SHORT, f"too little error signal to call stability{periods}: "
                       "needs a good fit over ≥ 0.75 period, three periods of tail or a tenfold "
                       "decay over two", False)
            )  # fmt: skip
        else:
            notes.append(f"observed error is marginal (rate within ±{STEADY_RATE_PER_S:g} /s)")
    elif obs.stable != pred.stable:
        reasons.append(
            Reason(
                Finding.STABILITY,
                (
                    f"predicted {'stable' if pred.stable else 'unstable'} (τ = {tau:g} s, margin "
                    f"{pred.delay_margin_s:.6g} s) but the error is "
                    f"{'decaying' if obs.stable else 'growing'}"
                ),
            )
        )
    if good_fit(fit) and not ideal:
        notes.append(
            f"decay rate not compared: noise/wind-driven error (fitted σ "
            f"{fit.decay_rate_per_s:.4g} /s, rightmost root {sigma_pred:.4g} /s, R² = "
            f"{fit.r_squared:.3f}, {fit.periods:.2f} periods)"
        )
    elif good_fit(fit):
        diff = fit.decay_rate_per_s - sigma_pred
        if abs(diff) > tol:
            reasons.append(
                Reason(
                    Finding.DECAY_RATE,
                    (
                        f"fitted decay rate {fit.decay_rate_per_s:.6g} /s against the rightmost "
                        f"root's real part {sigma_pred:.6g} /s (difference {diff:+.3g}, tolerance "
                        f"±{tol:.3g})"
                    ),
                )
            )
    elif fit is None:
        if not any(r.finding is Finding.TOO_SHORT for r in reasons):
            reasons.append(Reason(Finding.TOO_SHORT, "no fit window (too few samples)", False))
    elif ideal:
        reasons.append(
            Reason(
                Finding.FIT,
                (
                    f"a damped sinusoid explains R² = {fit.r_squared:.3f} of the error over "
                    f"{fit.t_start_s:.1f}–{fit.t_end_s:.1f} s ({fit.periods:.2f} periods); "
                    f"need R² ≥ {FIT_MIN_R2} over ≥ {FIT_MIN_PERIODS} period"
                ),
                fails=fit.periods >= FIT_MIN_PERIODS,
            )
        )
    else:
        notes.append(
            f"decay rate not compared: noise/wind-driven error (fit R² = {fit.r_squared:.3f}, "
            f"{fit.periods:.2f} periods)"
        )
    return Findings(tuple(reasons), tuple(notes))


@dataclass(frozen=True)
class WanderCheck:
    """Predicted and observed stationary wander of a noisy run (see `check_run`).

    predicted_m: √(E e1x² + E e1y²) from `tandem.analysis.wander` (abs_error_m: its
    quadrature error); window_s: the settled window (None: the run has none); observed_m:
    the RMS of the horizontal error over it (None without a window); periods: its length
    in period_s, the dominant mode's period; standard_error: the observed RMS's relative
    standard error from batch means (one batch a period); tolerance: WANDER_REL_TOL + 2 ×
    standard_error; judged: the window holds WANDER_MIN_PERIODS periods (else why says
    what is missing).
    """

    predicted_m: float
    abs_error_m: float
    period_s: float
    window_s: tuple[float, float] | None
    observed_m: float | None
    periods: float
    standard_error: float | None
    tolerance: float | None
    judged: bool
    why: str = ""

    @property
    def difference(self) -> float | None:
        """observed / predicted − 1 (None without an observed RMS)."""
        if self.observed_m is None or self.predicted_m <= 0.0:
            return None
        return self.observed_m / self.predicted_m - 1.0


def wander_findings(w: WanderCheck | None) -> Findings:
    """The wander: a reason when the judged difference exceeds the tolerance, else a note
    with the numbers (or why it was not judged)."""
    if w is None:
        return Findings()
    if not w.judged:
        note = f"wander not judged: {w.why} (predicted RMS {w.predicted_m:.4g} m)"
        return Findings(notes=(note,))
    a, b = w.window_s
    text = (f"stationary wander: observed RMS {w.observed_m:.4g} m over {a:.1f}–{b:.1f} s "
            f"({w.periods:.1f} periods) against the predicted {w.predicted_m:.4g} m "
            f"(difference {w.difference:+.1%}, tolerance ±{w.tolerance:.1%}: "
            f"{WANDER_REL_TOL:.0%} + 2 × standard error {w.standard_error:.1%})")  # fmt: skip
    if abs(w.difference) > w.tolerance:
        return Findings((Reason(Finding.WANDER, text),))
    return Findings(notes=(text,))


USER_LAW = "controllers are not the law (13): no delay margin predicted"
IMPAIRED = ("the scenario impairs the radio (loss, outages or jitter): the delay is not the "
            "constant τ the margin is predicted for")  # fmt: skip


def observed_findings(obs: ErrorObservation, why: str = USER_LAW) -> Findings:
    """No prediction applies (why: a user law, an impaired radio): judge what the run shows."""
    notes = [f"{why}; judged on the observed behaviour"]
    reasons: list[Reason] = []
    if obs.diverged or obs.stable is False:
        what = "user law" if why == USER_LAW else "impaired radio"
        reasons.append(Reason(Finding.STABILITY, f"the observed error grows ({what})"))
    elif obs.stable is None and not obs.landed:
        reasons.append(
            Reason(Finding.TOO_SHORT, "too little error signal to call stability", False)
        )
    return Findings(tuple(reasons), tuple(notes))


def rfde_findings(rfde: RfdeComparison) -> Findings:
    """A deviation from the RFDE beyond its tolerance: a reason, or a note when drag is on."""
    dev, tol = rfde.max_deviation_m, rfde.tolerance_m
    if dev > tol:
        if not rfde.judged:
            return Findings(notes=(f"deviation from the RFDE {dev:.3g} m (drag on: not judged)",))
        message = (
            f"logged error deviates from the RFDE (11) by up to {dev:.4g} m over "
            f"0–{rfde.t_end_s:.1f} s (tolerance {tol:.3g} m)"
        )
        return Findings((Reason(Finding.RFDE, message),))
    return Findings()


@dataclass(frozen=True)
class CheckResult:
    """The verdict on one log and everything it rests on."""

    verdict: str  # "consistent", "inconsistent" or "undetermined"
    reasons: tuple[Reason, ...]
    notes: tuple[str, ...]
    scenario: str
    predicted: Predicted
    radio: RadioCheck
    observed: ErrorObservation
    rfde: RfdeComparison | None
    rate_tolerance_per_s: float
    truncated: bool
    last_time_s: float
    law: str = "paper"  # "user": controllers not of the form (13), no prediction applies
    # the log's outcome record: False and how for a run cut short; None: no record
    completed: bool | None = None
    ended_by: str | None = None
    wander: WanderCheck | None = None  # noisy runs of the law (13) (None: not predicted)

    @property
    def predicted_wander_m(self) -> float | None:
        """The predicted stationary RMS of the horizontal error (None: not predicted)."""
        return None if self.wander is None else self.wander.predicted_m

    @property
    def observed_wander_m(self) -> float | None:
        """Its observed RMS over the settled window (None: no window)."""
        return None if self.wander is None else self.wander.observed_m

    def to_dict(self) -> dict:
        """JSON-ready (complex numbers as [re, im], infinities as None)."""
        p, o, r = self.predicted, self.observed, self.radio
        fit = o.fit
        return _clean(
            {
                "verdict": self.verdict,
                "reasons": [x.message for x in self.reasons],
                "reason_codes": [x.finding.name.lower() for x in self.reasons],
                "notes": list(self.notes),
                "scenario": self.scenario,
                "law": self.law,
                "truncated": self.truncated,
                "last_time_s": self.last_time_s,
                "completed": self.completed,
                "ended_by": self.ended_by,
                "predicted": {
                    "delay_s": p.delay_s,
                    "delay_margin_s": p.delay_margin_s,
                    "crossing_frequency_rad_s": p.crossing_frequency_rad_s,
                    "rightmost_root": p.rightmost_root,
                    "roots": list(p.roots),
                    "stable": p.stable,
                    "transient_s": p.transient_s,
                },
                "observed": {
                    "delay_s": {
                        "nominal": r.nominal_delay_s,
                        "tolerance": r.tolerance_s,
                        # both directions together: the mean, the p99 and max of the worse one
                        "mean": _mean2(r.q2u, r.u2q),
                        "p99": _max2(r.q2u.p99_s, r.u2q.p99_s),
                        "max": _max2(r.q2u.max_s, r.u2q.max_s),
                        "q2u": asdict(r.q2u),
                        "u2q": asdict(r.u2q),
                        "expected_steps": r.expected_steps,
                        "dropped": r.dropped,
                    },
                    "decay_rate_per_s": None if fit is None else fit.decay_rate_per_s,
                    "frequency_rad_s": None if fit is None else fit.frequency_rad_s,
                    "fit": None if fit is None else {**asdict(fit), "periods": fit.periods},
                    "envelope_rate_per_s": o.envelope_rate_per_s,
                    "final_xy_error_m": o.final_xy_error_m,
                    "max_xy_error_m": o.max_xy_error_m,
                    "stable": o.stable,
                    "diverged": o.diverged,
                    "landed": o.landed,
                    "touchdown_time_s": o.touchdown_time_s,
                    "free_end_s": o.free_end_s,
                },
                "rfde": None if self.rfde is None else asdict(self.rfde),
                "rate_tolerance_per_s": self.rate_tolerance_per_s,
                "predicted_wander_m": self.predicted_wander_m,
                "observed_wander_m": self.observed_wander_m,
                "wander": None
                if self.wander is None
                else {**asdict(self.wander), "difference": self.wander.difference},
            }
        )


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, complex):
        return [_clean(v.real), _clean(v.imag)]
    if isinstance(v, np.floating | np.integer | np.bool_):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _mean2(a: DelayStats, b: DelayStats) -> float | None:
    n = a.count + b.count
    if n == 0:
        return None
    return ((a.mean_s or 0.0) * a.count + (b.mean_s or 0.0) * b.count) / n


def _max2(a: float | None, b: float | None) -> float | None:
    vals = [v for v in (a, b) if v is not None]
    return max(vals) if vals else None
