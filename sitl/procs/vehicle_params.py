"""The ground-station parameters of each vehicle: the one table the sims, the
controllers, the README and the tests read.

Each sim offers its vehicle's parameters over the MAVLink parameter protocol
(`tandem.comms.gcs.GcsParam`), with values from the resolved scenario of the run, in
the order of `QUAD_PARAMS` / `UGV_PARAMS` (the PARAM_VALUE param_index, and the
`param_index` column of the /params log topic). On the wire every parameter is
MAV_PARAM_TYPE_REAL32 (integer ones hold exact whole numbers; see `tandem.comms.gcs`).

Who applies a PARAM_SET (`side`):

- "sim": the sim itself, at its next control step (the measurement noise σ; writable
  only when the scenario has noise on);
- "controller": the sim forwards the new value to its vehicle's controller over Zenoh
  (`tandem.comms.keys.params`), which applies it at its next control step through the
  controller's `retune(section, field, value)` (the built-in controllers have one; a
  user controller without it makes these read-only);
- "fixed": read-only for the run (τ, the rates, the design's K, the deck, the gains
  the analysis of the run depends on).

Rules (`gcs_params`): in lockstep every PARAM_SET is refused (it would make the run
depend on when a datagram arrives in wall time: not reproducible); in real time a
writable parameter within its range (`param_range`: the table's, narrowed by what the
scenario implies, e.g. the abort margin within the deck) is applied at the next control
step and logged on /params. A refusal is answered with PARAM_VALUE of the unchanged
value and a STATUSTEXT giving the reason.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from tandem.comms.gcs import GcsParam

__all__ = [
    "LOCKSTEP_REFUSAL",
    "PARAMS",
    "QUAD_PARAMS",
    "UGV_PARAMS",
    "UNSIGNED_REFUSAL",
    "VEHICLE_CODE",
    "VehicleParam",
    "apply_sim_param",
    "gcs_params",
    "param_by_name",
    "param_range",
    "readme_table",
]

Side = Literal["sim", "controller", "fixed"]

LOCKSTEP_REFUSAL = (
    "lockstep run: a set would make it depend on wall-clock arrival (not reproducible); "
    "use --realtime"
)
UNSIGNED_REFUSAL = (
    "unsigned ground station: parameter changes need signing (--signing-key, the same "
    "passphrase in the ground station) or --gcs-control"
)
VEHICLE_CODE = {"quad": 1, "ugv": 2}  # the /params vehicle column (as /failsafe's)


@dataclass(frozen=True)
class VehicleParam:
    """One ground-station parameter of a vehicle.

    name: the MAVLink param_id (≤ 16 characters); unit: as the README shows it ("-" for
    none); side: who applies a PARAM_SET ("sim", "controller", "fixed"); section, field:
    the scenario's dataclass field it is (section None: a run-level value); value: its
    value in a resolved scenario; lo_value, hi_value: the accepted range of a set;
    integer: a whole number; limits: the scenario's narrower bounds, if any (see
    `param_range`), said in limits_note.
    """

    name: str
    unit: str
    side: Side
    description: str
    value: Callable[[Any], float]
    section: str | None = None
    field: str | None = None
    lo_value: float = -math.inf
    hi_value: float = math.inf
    integer: bool = False
    limits: Callable[[Any], tuple[float, float]] | None = None
    limits_note: str = ""


def param_range(sc: Any, p: VehicleParam) -> tuple[float, float]:
    """The range (lo, hi) a set of `p` must fall in for the resolved scenario `sc`:
    [lo_value, hi_value], narrowed by `limits` (the bounds the scenario implies, e.g.
    the deck's size). Never wider than the table's range, which is what a controller
    checks again (`tandem.sitl.procs.controller.ParamsIn`); a scenario's own value may lie
    outside it (a scenario file is the user's choice, a run-time set is checked)."""
    lo, hi = p.lo_value, p.hi_value
    if p.limits is not None:
        lo_sc, hi_sc = p.limits(sc)
        lo, hi = max(lo, lo_sc), min(hi, hi_sc)
    return lo, hi


def _f(section: str, field: str) -> Callable[[Any], float]:
    return lambda sc: float(getattr(getattr(sc, section), field))


def _k(i: int, j: int) -> Callable[[Any], float]:
    return lambda sc: float(sc.design.K[i][j])


# K of (10)/(13): v̄ = −K1·[e1, ẏ1, ÿ1, y1⁽³⁾] (UGV, m/s) and v = −K2·[...] (quadrotor, m/s⁴)
_K_UNITS = (("1/s", "-", "s", "s^2"), ("1/s^4", "1/s^3", "1/s^2", "1/s"))
_K_PARAMS = tuple(
    VehicleParam(f"TND_K{i + 1}{j + 1}", _K_UNITS[i][j], "fixed",
                 f"gain K[{i + 1},{j + 1}] of (13), the run's design ("
                 + ("UGV" if i == 0 else "quadrotor") + " row)", _k(i, j))
    for i in range(2) for j in range(4)
)  # fmt: skip

_RUN_PARAMS = (
    VehicleParam("TND_DELAY_S", "s", "fixed", "radio delay τ", lambda sc: float(sc.delay_s)),
    VehicleParam("TND_CTRL_HZ", "Hz", "fixed", "control rate",
                 lambda sc: float(sc.control_rate_hz), integer=True),
    VehicleParam("TND_PHYS_HZ", "Hz", "fixed", "physics rate (Euler steps)",
                 lambda sc: float(sc.physics_rate_hz), integer=True),
    VehicleParam("ENV_NOISE", "-", "fixed", "measurement noise on (1) or off (0)",
                 lambda sc: float(sc.noise_on), integer=True),
    *_K_PARAMS,
)  # fmt: skip

_DECK = (
    VehicleParam("DECK_TOP_M", "m", "fixed", "deck top above the ground", _f("deck", "top_m")),
    VehicleParam("DECK_LEN_M", "m", "fixed", "deck length (UGV body x)", _f("deck", "length_m")),
    VehicleParam("DECK_WID_M", "m", "fixed", "deck width (UGV body y)", _f("deck", "width_m")),
)


def _failsafe(quad: bool) -> tuple[VehicleParam, ...]:
    out = (
        VehicleParam("FS_GRACE_S", "s", "controller",
                     "radio-loss hold once the newest peer sample is older than τ + this",
                     _f("failsafe", "grace_s"), "failsafe", "grace_s", 0.001, 600.0),
        VehicleParam("FS_BLEND_S", "s", "controller",
                     "blend into the hold and back over this long",
                     _f("failsafe", "blend_s"), "failsafe", "blend_s", 0.001, 600.0),
    )  # fmt: skip
    if quad:
        out += (
            VehicleParam("FS_HOLD_POLE", "rad/s", "controller",
                         "position hold: four poles at −this",
                         _f("failsafe", "hold_pole_radps"), "failsafe", "hold_pole_radps",
                         0.01, 10.0),
        )  # fmt: skip
    return out


def _noise(name: str, unit: str, what: str, field: str, hi: float) -> VehicleParam:
    return VehicleParam(name, unit, "sim", f"measurement noise σ, {what}", _f("noise", field),
                        "noise", field, 0.0, hi)  # fmt: skip


QUAD_PARAMS: tuple[VehicleParam, ...] = (
    *_RUN_PARAMS,
    VehicleParam("LND_TRIGGER", "-", "fixed", "descent trigger: 0 safe, 1 timed",
                 lambda sc: 0.0 if sc.landing.trigger == "safe" else 1.0, integer=True),
    VehicleParam("LND_APPR_ALT", "m", "controller", "approach altitude",
                 _f("landing", "approach_altitude_m"), "landing", "approach_altitude_m",
                 0.5, 100.0, limits=lambda sc: (sc.deck.top_m, math.inf),
                 limits_note="at least the deck top"),
    VehicleParam("LND_DESC_T_S", "s", "controller", "timed trigger: descent time",
                 _f("landing", "descent_time_s"), "landing", "descent_time_s", 0.0, 86400.0),
    VehicleParam("LND_DESC_ERR", "m", "controller",
                 "safe trigger: descend once the estimated horizontal error is below this",
                 _f("landing", "descend_error_m"), "landing", "descend_error_m", 0.001, 10.0),
    VehicleParam("LND_DESC_SPD", "m/s", "controller",
                 "safe trigger: ... and the relative speed below this",
                 _f("landing", "descend_speed_mps"), "landing", "descend_speed_mps",
                 0.001, 10.0),
    VehicleParam("LND_SETTLE_S", "s", "controller", "safe trigger: ... for this long",
                 _f("landing", "settle_s"), "landing", "settle_s", 0.0, 600.0),
    VehicleParam("LND_ABORT_MRG", "m", "controller",
                 "abort once the estimate is this close to the deck edge",
                 _f("landing", "abort_margin_m"), "landing", "abort_margin_m", 0.0, 1.0,
                 limits=lambda sc: (0.0, 0.5 * min(sc.deck.length_m, sc.deck.width_m)),
                 limits_note="at most half the deck's smaller side (beyond it no point "
                 "is on the deck)"),
    VehicleParam("LND_FILT_S", "s", "controller", "time constant of the estimate's low-pass",
                 _f("landing", "filter_s"), "landing", "filter_s", 0.001, 100.0),
    VehicleParam("LND_PRESS_M", "m", "controller", "the descent aims this far below the deck",
                 _f("landing", "press_m"), "landing", "press_m", 0.0, 1.0,
                 limits=lambda sc: (0.0, sc.deck.top_m),
                 limits_note="at most the deck top: the aim stays above the ground"),
    *_DECK,
    _noise("SNS_POS_SD", "m", "position", "position_m", 10.0),
    _noise("SNS_VEL_SD", "m/s", "velocity", "velocity_mps", 10.0),
    _noise("SNS_ANG_SD", "rad", "attitude angles", "angle_rad", 1.0),
    _noise("SNS_RATE_SD", "rad/s", "body rates", "rate_radps", 1.0),
    *_failsafe(quad=True),
    VehicleParam("EST_ATT_L", "rad/s", "controller", "attitude filter crossover L",
                 _f("estimator", "attitude_crossover_radps"), "estimator",
                 "attitude_crossover_radps", 0.0, 100.0,
                 limits=lambda sc: (0.0, float(sc.control_rate_hz)),
                 limits_note="at most the control rate: the filter's gain L·Δt per step "
                 "stays ≤ 1"),
    VehicleParam("ALT_K1", "1/s", "fixed", "z law (4) gain on e⁽³⁾", _f("altitude", "k1")),
    VehicleParam("ALT_K2", "1/s^2", "fixed", "z law (4) gain on ë", _f("altitude", "k2")),
    VehicleParam("ALT_K3", "1/s^3", "fixed", "z law (4) gain on ė", _f("altitude", "k3")),
    VehicleParam("ALT_K4", "1/s^4", "fixed", "z law (4) gain on e", _f("altitude", "k4")),
    VehicleParam("ALT_REF_POLE", "rad/s", "fixed", "z reference filter: 5 poles at −this",
                 _f("altitude", "filter_pole_radps")),
    VehicleParam("YAW_KPSI1", "1/s", "fixed", "yaw law (5) gain on ψ̇", _f("yaw", "k_psi1")),
    VehicleParam("YAW_KPSI2", "1/s^2", "fixed", "yaw law (5) gain on ψ", _f("yaw", "k_psi2")),
    VehicleParam("QUAD_MASS_KG", "kg", "fixed", "mass (drag is a force)",
                 _f("quad", "mass_kg")),
    VehicleParam("QUAD_ARM_M", "m", "fixed", "arm length l", _f("quad", "arm_length_m")),
    VehicleParam("QUAD_CD", "-", "fixed", "drag coefficient Cd",
                 _f("quad", "drag_coefficient")),
    VehicleParam("QUAD_AREA_M2", "m^2", "fixed", "frontal area A",
                 _f("quad", "frontal_area_m2")),
)  # fmt: skip

UGV_PARAMS: tuple[VehicleParam, ...] = (
    *_RUN_PARAMS,
    *_DECK,
    _noise("SNS_POS_SD", "m", "position X, Y", "position_m", 10.0),
    _noise("SNS_ANG_SD", "rad", "heading", "angle_rad", 1.0),
    *_failsafe(quad=False),
    VehicleParam("UGV_XICR_M", "m", "fixed", "x_ICR of the plant (6)", _f("ugv", "x_icr_m")),
    VehicleParam("UGV_X0_M", "m", "fixed", "x0 of the law (8)", _f("ugv", "x0_m")),
)  # fmt: skip

PARAMS = {"quad": QUAD_PARAMS, "ugv": UGV_PARAMS}


def param_by_name(vehicle: str, name: str) -> tuple[int, VehicleParam]:
    """(index, parameter) of `name` in `vehicle`'s table; KeyError if it has none."""
    for i, p in enumerate(PARAMS[vehicle]):
        if p.name == name:
            return i, p
    raise KeyError(f"{vehicle} has no parameter {name}")


def gcs_params(sc: Any, vehicle: str, realtime: bool, retunable: bool) -> list[GcsParam]:
    """The vehicle's parameters with the values of the resolved scenario `sc`.

    realtime: False in lockstep (the endpoint is then told to refuse every set, see
    `LOCKSTEP_REFUSAL`; writability is still shown as it would be in real time).
    retunable: the vehicle's controller has `retune` (else "controller" parameters are
    read-only).
    """
    out = []
    for p in PARAMS[vehicle]:
        writable, why = True, ""
        if p.side == "fixed":
            writable, why = False, "fixed for the run"
        elif p.side == "sim" and not sc.noise_on:
            writable, why = False, "noise is off in this scenario"
        elif p.side == "controller" and not retunable:
            writable, why = False, "the run's controller has no retune()"
        lo, hi = param_range(sc, p)
        out.append(GcsParam(p.name, p.value(sc), writable, lo, hi, p.integer,
                            why or "read-only"))  # fmt: skip
    del realtime  # the lockstep refusal is the endpoint's (refuse_param_set)
    return out


def apply_sim_param(noise: Any, vehicle: str, name: str, value: float) -> Any:
    """The scenario's NoiseParams `noise` with the sim-side parameter `name` set to value
    (ValueError if `name` is not a sim-side parameter of `vehicle`)."""
    _, p = param_by_name(vehicle, name)
    if p.side != "sim" or p.section != "noise" or p.field is None:
        raise ValueError(f"{vehicle} parameter {name} is not applied by the sim")
    return dataclasses.replace(noise, **{p.field: float(value)})


def readme_table(vehicle: str) -> str:
    """The README's markdown table of `vehicle`'s parameters (index, name, unit, who
    applies a PARAM_SET, range, meaning)."""
    lines = ["| # | name | unit | set | range | meaning |", "|---|---|---|---|---|---|"]
    for i, p in enumerate(PARAMS[vehicle]):
        side = {"sim": "sim", "controller": "controller", "fixed": "read-only"}[p.side]
        rng = "" if p.side == "fixed" else f"{p.lo_value:g} … {p.hi_value:g}"
        what = p.description + (" (integer)" if p.integer else "")
        if p.limits_note:
            what += f"; {p.limits_note}"
        lines.append(f"| {i} | `{p.name}` | {p.unit} | {side} | {rng} | {what} |")
    return "\n".join(lines)
