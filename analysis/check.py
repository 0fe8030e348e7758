"""Check a logged run against what the delay analysis predicts for its design and τ.

The parts, one module each:

- predicted (`tandem.analysis.prediction`, from the log's design K alone): A0, A1 of
  (11), the exact delay margin, the rightmost characteristic roots at the run's nominal
  delay τ, stable ⇔ τ < margin;
- the radio (`tandem.analysis.radio_stats`, `/radio`, `/radio/link`): the realized delay
  of each direction (mean, p99, max), late, early and dropped steps, and what the radio
  did with each sample (delivered, late, dropped, outages as spans); the analysis assumes
  a constant delay (section III): early or dropped steps make the run inconsistent, and
  late ones beyond 1 % of the steps or 10 % of τ (fewer and smaller are noted with their
  numbers); a scenario that impairs the radio on purpose gets its transport reported,
  not judged, and its stability judged on what the run shows (no margin applies);
- the relative position error (`tandem.analysis.error_observation`, `/relative`): a
  damped sinusoid (`tandem.analysis.decay_fit`) fitted on both axes at once over the fit
  window; its decay rate σ and frequency ω are the observed mode;
- observed stability: diverged → unstable; else, when the fit explains the error
  (R² ≥ `FIT_MIN_R2`), the trend (`tandem.analysis.trend`) of σ: above
  `STEADY_RATE_PER_S` unstable, below −that stable, marginal (None) between; else
  (noise-driven error) the same bands on the envelope rate;
- the stationary wander of a noisy run (noise or wind on, the law (13), a radio not
  impaired, predicted stable; `check_wander`): the RMS of the horizontal error e1
  predicted by `tandem.analysis.wander` for the log's K, τ and the scenario's noise,
  gusts and drag, against the RMS observed over the *settled window*: from the time the
  slowest mode has shrunk the initial error to 1 % of the predicted RMS (ln(100 |e1(0)| /
  σ) / |α|, α the rightmost root's real part; at least 20 s: the rule of
  tests/benchmarks/wander_check.py) to the first descent (minus the safe rule's settle_s,
  over which the descent condition has already selected a small error), touchdown,
  divergence or the end of the log, whichever comes first. A descent changes the loop's
  conditions (the rule picks a moment of small error, then the quadrotor descends and
  may abort), so what follows the first descent is not stationary wander. Judged only
  on a window of ≥ `WANDER_MIN_PERIODS` periods of the dominant mode (2π/ω; 2π/|α| for a
  real root), within `WANDER_REL_TOL` (25 %) plus twice the observed RMS's standard
  error (batch means, one batch a period): else a note (a safe-rule landing usually
  descends before the window opens);
- for runs without noise and wind (`tandem.analysis.rfde_compare`): the largest deviation
  of the logged error from the RFDE (11) simulated with the engine's initial function
  (ξ = 0 before t = 0, ξ(0) from the first logged states, z1 = hover thrust, z2 = 0), up
  to the free span's end.

A run cut short (the log's `outcome` metadata record says completed false: a process
died, the run was interrupted, a peer went silent) is judged on what is there: every part
above runs on the rows up to the common end of the topics the check reads (the cut
leaves the streams of different processes ending at different times: a controller's
last batch of rows, or its radio records, may be lost with it, and those missing tails
are not the radio's fault), and a reason that does not fail says "cut short: ended_by X
at t = T s". So a cut-short run is never "consistent": at best "undetermined" (exit
status 1, as for any verdict but "consistent"), "inconsistent" only if what was recorded
fails a check.

Verdict (`tandem.analysis.verdict`): "consistent" when every check passes,
"inconsistent" when one fails (the reasons say which), "undetermined" when the log
cannot decide (too short, no fit, cut short). This module reads the log's metadata and runs the
parts; the names below are importable from here as well as from their modules.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from tandem.analysis.decay_fit import FIT_MIN_PERIODS, FIT_MIN_R2, DecayFit, fit_decay, good_fit
from tandem.analysis.error_observation import FIT_FLOOR_M, ErrorObservation, observe_error
from tandem.analysis.errors import AnalysisError
from tandem.analysis.logformat.reader import RunLog, column
from tandem.analysis.logformat.schema import EVENT_DESCENT
from tandem.analysis.prediction import Predicted, predict
from tandem.analysis.radio_stats import DelayStats, RadioCheck, check_radio
from tandem.analysis.rfde_compare import (
    RFDE_ABS_TOL_M,
    RFDE_REL_TOL,
    RfdeComparison,
    compare_rfde,
    rfde_tolerance_m,
)
from tandem.analysis.verdict import (
    IMPAIRED,
    RATE_ABS_TOL_PER_S,
    RATE_REL_TOL,
    WANDER_MIN_PERIODS,
    WANDER_REL_TOL,
    CheckResult,
    Finding,
    Findings,
    Reason,
    WanderCheck,
    error_findings,
    observed_findings,
    radio_findings,
    rate_tolerance,
    rfde_findings,
    verdict_of,
    wander_findings,
)
from tandem.vehicles.controllers import BUILTIN_CONTROLLERS

__all__ = [
    "CHECK_TOPICS",
    "FIT_FLOOR_M",
    "FIT_MIN_PERIODS",
    "FIT_MIN_R2",
    "RATE_ABS_TOL_PER_S",
    "RATE_REL_TOL",
    "RFDE_ABS_TOL_M",
    "RFDE_REL_TOL",
    "WANDER_MIN_PERIODS",
    "WANDER_REL_TOL",
    "WANDER_SETTLE_MIN_S",
    "CheckResult",
    "DecayFit",
    "DelayStats",
    "ErrorObservation",
    "Finding",
    "Predicted",
    "RadioCheck",
    "Reason",
    "RfdeComparison",
    "WanderCheck",
    "check_radio",
    "check_run",
    "check_wander",
    "compare_rfde",
    "fit_decay",
    "good_fit",
    "law_of",
    "observe_error",
    "predict",
    "rate_tolerance",
    "settle_time_s",
    "wander_model_of",
]

# Topics `check_run` reads (pass to `read_log` to skip the others).
CHECK_TOPICS = (
    "/relative", "/radio", "/quad/state", "/ugv/state", "/landing", "/contact", "/quad/command",
    "/radio/link",
)  # fmt: skip

# The built-in controllers: the law (13), for which the analysis predicts a margin.
PAPER_LAW = (BUILTIN_CONTROLLERS["quad"], BUILTIN_CONTROLLERS["ugv"])


def law_of(scenario: dict) -> str:
    """ "paper" when the log's controllers are the built-in law (13) (or the log predates
    user controllers), "user" otherwise: then no margin applies."""
    c = scenario.get("controller")
    if not isinstance(c, dict):
        return "paper"
    return "paper" if (c.get("quad"), c.get("ugv")) == PAPER_LAW else "user"


def impaired_radio(scenario: dict) -> bool:
    """Whether the log's scenario impaired the radio (its `[radio]` table)."""
    r = scenario.get("radio")
    if not isinstance(r, dict):
        return False
    return bool(r.get("loss") or r.get("jitter_s") or r.get("outages"))


def _scenario_field(sc: dict, name: str, kind=float):
    try:
        v = sc[name]
        return bool(v) if kind is bool else kind(v)
    except (KeyError, TypeError, ValueError):
        raise AnalysisError(f"scenario metadata has no valid {name!r}") from None


def _cut(rows: dict[str, np.ndarray], t_end_s: float) -> dict[str, np.ndarray]:
    return {k: v[v[:, 0] <= t_end_s + 1e-9] for k, v in rows.items()}


# Topics whose ends bound what a cut-short run is checked on (the ones the parts read).
_CUT_TOPICS = ("/relative", "/quad/state", "/ugv/state", "/quad/command", "/radio")


def _cut_short(log: RunLog) -> tuple[Findings, float | None]:
    """A run cut short (outcome completed false): the reason that says so, and the time up
    to which every stream the check reads is present (None: not cut short)."""
    o = log.outcome
    if not o or o.get("completed") is not False:
        return Findings(), None
    ends = [float(log.rows[t][-1, 0]) for t in _CUT_TOPICS if t in log.rows and len(log.rows[t])]
    upto = min(ends) if ends else 0.0
    try:
        at = float(o.get("end_time_s"))
    except (TypeError, ValueError):
        at = log.last_time_s
    detail = f" ({o['detail']})" if o.get("detail") else ""
    message = (f"cut short: ended_by {o.get('ended_by') or 'unknown'} at t = {at:.3f} s{detail}; "
               f"checked up to {upto:.3f} s, where every stream checked is present")  # fmt: skip
    return Findings((Reason(Finding.CUT_SHORT, message, fails=False),)), upto


_DAMAGE_NOTES = 5  # a damaged log's problems named in the notes (the rest counted)


def _log_notes(log: RunLog) -> Findings:
    notes = []
    if log.truncated:
        how = "writer did not close it" if log.cut in ("", "no footer") else log.cut
        notes.append(f"log truncated ({how}): checked up to {log.last_time_s:.3f} s")
    if log.skipped_chunks:
        notes.append(f"{log.skipped_chunks} damaged chunk(s) skipped")
    notes += [f"log damaged: {d}" for d in log.damage[:_DAMAGE_NOTES]]
    if len(log.damage) > _DAMAGE_NOTES:
        notes.append(f"log damaged: {len(log.damage) - _DAMAGE_NOTES} more problems "
                     "(tandem log info --json lists them)")  # fmt: skip
    return Findings(notes=tuple(notes))


WANDER_SETTLE_MIN_S = 20.0  # the settled window starts no earlier (wander_check.py's rule)
_SETTLE_FRACTION = 0.01  # the initial error shrunk to 1 % of the predicted RMS


def wander_model_of(sc: dict):
    """The `WanderModel` of a log's scenario metadata (`Scenario.to_dict()`): the noise,
    gusts and drag that ran. AnalysisError naming what is missing or malformed."""
    from tandem.analysis.wander import WanderModel
    from tandem.vehicles.controllers import EstimatorParams
    from tandem.vehicles.quadrotor import QuadParams
    from tandem.vehicles.sensors import NoiseParams
    from tandem.vehicles.wind import DrydenParams

    def part(name, cls):
        v = sc.get(name, {})
        if not isinstance(v, dict):
            raise AnalysisError(f"scenario metadata: {name!r} is not a table")
        try:  # tuples travel as JSON lists
            return cls(**{k: tuple(x) if isinstance(x, list) else x for k, x in v.items()})
        except (TypeError, ValueError) as exc:
            raise AnalysisError(f"scenario metadata: {name!r}: {exc}") from None

    view = SimpleNamespace(
        noise_on=_scenario_field(sc, "noise_on", bool),
        noise=part("noise", NoiseParams),
        wind_on=_scenario_field(sc, "wind_on", bool),
        wind=part("wind", DrydenParams),
        drag_on=bool(sc.get("drag_on", False)),
        quad=part("quad", QuadParams),
        control_dt_s=1.0 / _scenario_field(sc, "control_rate_hz"),
        estimator=part("estimator", EstimatorParams),
    )
    return WanderModel.from_scenario(view)


def settle_time_s(e0_m: float, predicted_m: float, rightmost_per_s: float) -> float:
    """When the slowest mode (rate α < 0) has shrunk an initial error e0 to 1 % of the
    predicted RMS: ln(e0 / (0.01 σ)) / |α|, at least WANDER_SETTLE_MIN_S (inf for α ≥ 0)."""
    if not rightmost_per_s < 0.0:
        return math.inf
    ratio = e0_m / (_SETTLE_FRACTION * predicted_m) if predicted_m > 0.0 else math.inf
    t = math.log(ratio) / -rightmost_per_s if ratio > 1.0 else 0.0
    return max(WANDER_SETTLE_MIN_S, t)


def _first_descent(rows: dict[str, np.ndarray]) -> float | None:
    land = rows.get("/landing")
    if land is None or not land.shape[0]:
        return None
    hit = land[column(rows, "/landing", "event") == EVENT_DESCENT]
    return float(hit[0, 0]) if hit.shape[0] else None


def check_wander(rows: dict[str, np.ndarray], K: np.ndarray, pred: Predicted, sc: dict,
                 free_end_s: float) -> WanderCheck | Findings:  # fmt: skip
    """The wander of a noisy run (see the module docstring), or Findings with the note
    saying why it is not predicted."""
    from tandem.analysis.wander import joint_wander

    try:
        model = wander_model_of(sc)
        w = joint_wander(K, pred.delay_s, model)
    except AnalysisError as exc:
        return Findings(notes=(f"wander not predicted: {exc}",))
    alpha, omega = pred.rightmost_root.real, abs(pred.rightmost_root.imag)
    period = 2.0 * math.pi / (omega if omega > 1e-12 else abs(alpha))
    rel = rows["/relative"]
    t = rel[:, 0]
    start = settle_time_s(float(column(rows, "/relative", "exy_m")[0]), w.rms_m, alpha)
    end = free_end_s
    descent = _first_descent(rows)
    landing = sc.get("landing") if isinstance(sc.get("landing"), dict) else {}
    lead = 0.0
    if descent is not None:
        lead = float(landing.get("settle_s", 0.0)) if landing.get("trigger") == "safe" else 0.0
        end = min(end, descent - lead)
    span = end - start
    base = {"predicted_m": w.rms_m, "abs_error_m": float(w.abs_error_m), "period_s": period}
    cut = "the free span's end"
    if descent is not None and end < free_end_s:
        cut = f"{lead:g} s before the first descent" if lead else "the first descent"
    if span <= 0.0:
        why = f"no settled window (settled from {start:.1f} s; {cut} at {end:.1f} s)"
        return WanderCheck(**base, window_s=None, observed_m=None, periods=0.0,
                           standard_error=None, tolerance=None, judged=False, why=why)  # fmt: skip
    inside = (t >= start) & (t <= end)
    sq = rel[inside, 1] ** 2 + rel[inside, 2] ** 2
    periods = span / period
    if periods < WANDER_MIN_PERIODS or sq.size < 2:
        why = (f"the settled window {start:.1f}–{end:.1f} s ({cut}) holds {periods:.1f} "
               f"periods of {period:.3g} s, fewer than {WANDER_MIN_PERIODS:g}")  # fmt: skip
        return WanderCheck(**base, window_s=(start, end), observed_m=None, periods=periods,
                           standard_error=None, tolerance=None, judged=False, why=why)  # fmt: skip
    ms = float(np.mean(sq))
    n_batches = int(periods)
    batches = np.array([np.mean(b) for b in np.array_split(sq, n_batches)])
    se = 0.5 * float(np.std(batches, ddof=1)) / ms / math.sqrt(n_batches) if ms > 0 else 0.0
    return WanderCheck(**base, window_s=(start, end), observed_m=math.sqrt(ms),
                       periods=periods, standard_error=se,
                       tolerance=WANDER_REL_TOL + 2.0 * se, judged=True)  # fmt: skip


def check_run(log: RunLog) -> CheckResult:
    """Check one run log (read with at least CHECK_TOPICS); see the module docstring."""
    from tandem.vehicles.joint import validate_gain

    sc = log.scenario
    tau = _scenario_field(sc, "delay_s")
    control_dt = 1.0 / _scenario_field(sc, "control_rate_hz")
    noise, wind = _scenario_field(sc, "noise_on", bool), _scenario_field(sc, "wind_on", bool)
    drag = bool(sc.get("drag_on", False))
    try:  # (not design_from_dict: it imports python-control, 1.4 s, for a check done below)
        K = validate_gain(log.design["K"])
    except (KeyError, TypeError, ValueError) as exc:
        raise AnalysisError(f"design metadata: no valid gain matrix K ({exc})") from None
    if log.outcome and log.outcome.get("ended_by") == "no_data":  # the recorder got none
        raise AnalysisError(f"{log.path}: nothing to judge: the run ended with no_data "
                            f"({log.outcome.get('detail')})")  # fmt: skip
    for topic in ("/relative", "/quad/state", "/ugv/state"):
        if topic not in log.rows or log.rows[topic].shape[0] < 2:
            raise AnalysisError(f"{log.path}: no {topic} rows to check")
    rows = _cut(log.rows, log.last_time_s) if log.truncated else dict(log.rows)
    cut, upto = _cut_short(log)
    if upto is not None:
        rows = _cut(rows, upto)

    pred = predict(K, tau)
    radio = check_radio(rows, tau, control_dt)
    obs = observe_error(rows, transient_s=pred.transient_s, noisy=noise or wind,
                        period_s=pred.period_s)  # fmt: skip
    ideal = not noise and not wind
    law = law_of(sc)
    impaired = impaired_radio(sc)
    found = cut + _log_notes(log) + radio_findings(radio, impaired=impaired)
    if law == "user":
        found += observed_findings(obs)
    elif impaired:
        found += observed_findings(obs, IMPAIRED)
    else:
        found += error_findings(pred, obs, ideal=ideal)
    wander = None
    if not ideal and law == "paper" and not impaired and pred.stable and not obs.diverged:
        got = check_wander(rows, K, pred, sc, obs.free_end_s)
        if isinstance(got, Findings):
            found += got
        else:
            wander = got
            found += wander_findings(wander)
    rfde = None
    if ideal and law == "paper" and not impaired:
        dev, scale = compare_rfde(rows, K, tau, sc, obs.free_end_s)
        rfde = RfdeComparison(dev, scale, rfde_tolerance_m(scale), obs.free_end_s, not drag)
        found += rfde_findings(rfde)
    return CheckResult(
        verdict=verdict_of(found.reasons),
        reasons=found.reasons,
        notes=found.notes,
        scenario=str(sc.get("name", "")),
        predicted=pred,
        radio=radio,
        observed=obs,
        rfde=rfde,
        rate_tolerance_per_s=rate_tolerance(pred.rightmost_root.real),
        truncated=log.truncated,
        last_time_s=log.last_time_s,
        law=law,
        completed=log.outcome.get("completed") if log.outcome else None,
        ended_by=log.outcome.get("ended_by") if log.outcome else None,
        wander=wander,
    )
