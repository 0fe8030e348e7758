"""The two onboard controllers: local linearization plus each one's half of (13).

The built-in implementations of the interface of `tandem.vehicles.controller_api`:
every engine (in-process, lockstep and real-time SITL) drives them through
`step(inp)`. Each uses the newest peer sample delivered (stamped τ earlier in
lockstep) and its own history at that sample's stamp for the delayed error e1.

Initial function (what each controller applies for t < τ, before the peer's
first sample is due): every delayed term is zero. The UGV stands still
(v̄ = 0); the quadrotor applies only its own undelayed terms (−k22 ẏ1 − k23 ÿ1
− k24 y1⁽³⁾) and the e1 term is zero. In RFDE terms the history is
ξ(θ) = 0 for θ ∈ [−τ, 0) with ξ(0) the initial state; `tandem.analysis.rfde_sim`
integrates the delay equation with the same initial function.

Radio-loss failsafe (ours; the paper's radio never fails), documented like an
autopilot's: once the newest peer sample is older than τ + `grace_s` (for t ≥ τ +
grace_s; before, the initial function applies), each controller switches to a hold
and blends into it over `blend_s`: the quadrotor holds the horizontal position it had
when the hold began (v = −h1 (x − x_hold) − h2 ẋ − h3 ẍ − h4 x⁽³⁾ per axis, all four
poles at −`hold_pole_radps`: (s + p)⁴; faster than the joint law's, which is tuned for
the delay, so that it brakes) and the altitude reference it had, aborting a descent
(a /landing abort); the UGV brings v̄ to 0. When samples come back (the newest again
no older than τ + grace_s: the delay buffer is full again, since the sample stamped
t − τ is there), each blends back into the joint law over `blend_s`: its command is
α·(joint law) + (1 − α)·(hold), α moving by Δt/blend_s a step, so the command never
jumps by more than the two laws' difference times Δt/blend_s (plus the laws' own
change) in a step. States are reported in `failsafe` (0 joint law, 1 hold, 2
resuming) and logged on /failsafe when they change.

Run-time changes (ours): `retune(section, field, value)` changes one scenario parameter
(landing thresholds, the failsafe's times, the attitude filter's crossover) from the next
step on; the real-time SITL calls it for a ground station's PARAM_SET
(`tandem.sitl.procs.vehicle_params`). The engines never call it in lockstep or in process.

Radio samples: `QuadSample` (t, x, ẋ, ẍ, x⁽³⁾, y, ẏ, ÿ, y⁽³⁾, z, landed) and
`UgvSample` (t, X, Y, θ, v̄x, v̄y) of `tandem.vehicles.controller_api`.

The quadrotor forms ẍ, x⁽³⁾ (and y's) from its attitude estimate, its measured
rates and its exact dynamic-extension states (see `tandem.vehicles.quad_linearization`).
The attitude estimate is a complementary filter, as autopilots use: the measured
rates integrated, pulled towards the measured angles with crossover L
(φ̂' = φ̇_m + L (φ_m − φ̂)); with noise-free measurements it equals the true
attitude exactly, step for step. The paper does not say how its derived
quantities were formed (DESIGN.md); forming ẍ = z1 sin θ_m from the raw 5°-noisy
angle puts ≈ 0.9 m/s² of white noise into the law. The UGV's sample carries its
measured pose and the velocity it commands. Neither side filters what it
receives from the other (section IV).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

from tandem.vehicles.controller_api import (
    FAILSAFE_HOLD,
    FAILSAFE_JOINT,
    FAILSAFE_RESUMING,
    NO_EVENT,
    QuadCommand,
    QuadInput,
    QuadOutput,
    QuadReport,
    QuadSample,
    UgvCommand,
    UgvInput,
    UgvOutput,
    UgvReport,
    UgvSample,
)
from tandem.vehicles.joint import validate_gain
from tandem.vehicles.landing import (
    EVENT_ABORT,
    EVENT_DESCENT,
    EVENT_TOUCHDOWN,
    PHASE_CODE,
    LandingPhase,
    LandingSupervisor,
)
from tandem.vehicles.quad_linearization import linearizing_input, output_derivatives
from tandem.vehicles.quadrotor import hover_thrust
from tandem.vehicles.reference_filter import (
    filter_coefficients,
    filter_euler_step,
    filter_rest_state,
)
from tandem.vehicles.ugv import ugv_linearizing_input

__all__ = [
    "BUILTIN_CONTROLLERS",
    "AltitudeGains",
    "EstimatorParams",
    "FailsafeParams",
    "QuadController",
    "UgvController",
    "YawGains",
]


# The import references of the built-in controllers: the paper's law (13), the one law
# for which the analysis predicts a delay margin (scenario default; `tandem check`).
BUILTIN_CONTROLLERS = {
    "quad": "tandem.vehicles.controllers:QuadController",
    "ugv": "tandem.vehicles.controllers:UgvController",
}


@dataclass(frozen=True)
class AltitudeGains:
    """Gains of the z tracking law (4) and its reference filter (section IV)."""

    k1: float = 8.0  # on e⁽³⁾
    k2: float = 24.0  # on ë
    k3: float = 32.0  # on ė
    k4: float = 16.0  # on e
    filter_pole_radps: float = 2.0  # 5th-order low-pass with all poles at −2


@dataclass(frozen=True)
class EstimatorParams:
    """The quadrotor's attitude complementary filter (ours, see the module docstring)."""

    attitude_crossover_radps: float = 1.0  # L: gyro below, angle measurement above

    def __post_init__(self) -> None:
        if self.attitude_crossover_radps < 0.0:
            raise ValueError("estimator attitude_crossover_radps must be non-negative")


@dataclass(frozen=True)
class YawGains:
    """Gains of the yaw law (5) (section IV); ψ_d = 0."""

    k_psi1: float = 24.0  # on ψ̇ − ψ̇_d
    k_psi2: float = 144.0  # on ψ − ψ_d


@dataclass(frozen=True)
class FailsafeParams:
    """The built-in controllers' radio-loss hold (ours, see the module docstring)."""

    grace_s: float = 0.25  # hold once the newest peer sample is older than τ + grace_s
    blend_s: float = 1.0  # blend into the hold, and back into the joint law, over this long
    hold_pole_radps: float = 0.5  # the quadrotor's position hold: four poles at −p

    def __post_init__(self) -> None:
        for name in ("grace_s", "blend_s", "hold_pole_radps"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"failsafe {name} must be positive")

    @property
    def hold_gains(self) -> tuple[float, float, float, float]:
        """(h1..h4) of the position hold: the coefficients of (s + p)⁴."""
        p = self.hold_pole_radps
        return (p**4, 4.0 * p**3, 6.0 * p**2, 4.0 * p)


class _Failsafe:
    """The hold's state machine and blend factor α (1: the joint law alone)."""

    def __init__(self, scenario: Any) -> None:
        self.tau_s = scenario.delay_steps * scenario.control_dt_s
        self.dt_s = scenario.control_dt_s
        self.set_params(getattr(scenario, "failsafe", FailsafeParams()))
        self.state = FAILSAFE_JOINT
        self.alpha = 1.0

    def set_params(self, fs: FailsafeParams) -> None:
        """Use `fs` from the next `update` on (its state and α are kept)."""
        self.params = fs
        self.after_s = self.tau_s + fs.grace_s
        self.rate = self.dt_s / fs.blend_s

    def update(self, t_s: float, peer) -> int:
        """Advance one step; returns the transition (FAILSAFE_HOLD on entry, else 0)."""
        after = self.after_s
        lost = t_s >= after and (peer is None or t_s - peer[1] > after)
        entered = 0
        if lost:
            if self.state != FAILSAFE_HOLD:
                self.state = entered = FAILSAFE_HOLD
            self.alpha = max(0.0, self.alpha - self.rate)
        elif self.state != FAILSAFE_JOINT:
            self.state = FAILSAFE_RESUMING
            self.alpha = min(1.0, self.alpha + self.rate)
            if self.alpha >= 1.0:
                self.state = FAILSAFE_JOINT
        return entered


# What `retune` may change, per controller: scenario section → its fields.
_QUAD_RETUNABLE = {
    "landing": ("approach_altitude_m", "descent_time_s", "descend_error_m",
                "descend_speed_mps", "settle_s", "abort_margin_m", "filter_s", "press_m"),
    "failsafe": ("grace_s", "blend_s", "hold_pole_radps"),
    "estimator": ("attitude_crossover_radps",),
}  # fmt: skip
_UGV_RETUNABLE = {"failsafe": ("grace_s", "blend_s")}


def _retuned(obj: Any, section: str, name: str, value: float, allowed: dict) -> Any:
    """`obj` (a frozen parameter dataclass) with `name` = value, checked by the class (and
    finite here: the classes' `< 0` checks would let NaN through)."""
    if name not in allowed.get(section, ()):
        raise ValueError(f"{section}.{name} cannot be changed at run time")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{section}.{name} must be finite, got {value!r}")
    return replace(obj, **{name: value})


def _no_params(name: str, params: dict[str, Any] | None) -> None:
    if params:
        raise ValueError(f"the built-in {name} controller takes no params, got {sorted(params)}")


def _at(own: deque, back: int) -> tuple[float, float]:
    """The entry `back` steps before the newest of `own` (the oldest if it is older)."""
    return own[-1 - back] if back < len(own) else own[0]


# Records are built with tuple.__new__ on the hot path (0.13 µs instead of 0.39 µs for the
# generated __new__); the field order is each record's, as declared in controller_api.
_new = tuple.__new__


class QuadController:
    """Quadrotor onboard computer: (3)–(5), the dynamic extension and v1 of (13).

    Built from a scenario: K of its design, τ, the control period, the quadrotor,
    landing, deck, altitude, yaw and estimator parameters. The dynamic extension starts
    at hover thrust for the initial attitude and the altitude reference at rest at the
    initial height (the scenario's initial state).
    """

    vehicle = "quad"

    def __init__(self, scenario: Any, params: dict[str, Any] | None = None) -> None:
        _no_params("quadrotor", params)
        sc = scenario
        K = validate_gain(sc.design.gain)
        dt_s = sc.control_dt_s
        s0 = sc.quad_initial_state()
        self.estimator = sc.estimator
        self.att_gain = sc.estimator.attitude_crossover_radps * dt_s
        self.att = None  # (φ̂, θ̂, ψ̂) rad, set from the first measurement
        self.k21 = float(K[1, 0])
        self.k2d = tuple(float(v) for v in K[1, 1:])
        self.delay_steps = int(sc.delay_steps)
        self.tau_s = self.delay_steps * dt_s
        self.dt_s = dt_s
        self.params = sc.quad
        self.altitude = sc.altitude
        self.yaw = sc.yaw
        self.z1 = hover_thrust(sc.quad, s0[6], s0[8])  # u1 (m/s²), dynamic extension state
        self.z2 = 0.0  # u̇1 (m/s³)
        self.ref = filter_rest_state(s0[4])
        self.ref_coeffs = filter_coefficients(sc.altitude.filter_pole_radps)
        self.supervisor = LandingSupervisor(sc.landing, sc.deck, dt_s)
        self._own: deque = deque(maxlen=2 * self.delay_steps + 1)  # own (x, y), oldest first
        self.landed = False
        self.failsafe = _Failsafe(sc)
        self.hold_gains = getattr(sc, "failsafe", FailsafeParams()).hold_gains
        self.hold_xy = (0.0, 0.0)  # m, where the hold began
        self.hold_z = 0.0  # m, the altitude reference when the hold began

    def step(self, inp: QuadInput) -> QuadOutput:
        """One control step (see `tandem.vehicles.controller_api`)."""
        t_s = inp.t_s
        x, vx, y, vy, z, vz, phim, dphi, thm, dth, psim, dpsi = inp.measured  # the state (2)
        event = NO_EVENT
        if inp.on_deck and not self.landed:
            self.landed = True
            self.supervisor.touchdown()
            event = EVENT_TOUCHDOWN
        if self.att is None:
            self.att = (phim, thm, psim)
        phi, th, psi = self.att
        a_ = self.att_gain
        dt = self.dt_s
        self.att = (
            phi + dt * dphi + a_ * (phim - phi),
            th + dt * dth + a_ * (thm - th),
            psi + dt * dpsi + a_ * (psim - psi),
        )
        g = self.params.gravity_mps2
        ax, jx, ay, jy, az, jz = output_derivatives(phi, dphi, th, dth, self.z1, self.z2, g)
        self._own.append((x, y))
        sample = _new(QuadSample, (inp.step, t_s, x, vx, ax, jx, y, vy, ay, jy, z, self.landed))
        sup = self.supervisor
        if self.landed:
            report = _new(QuadReport, (0.0, 0.0, 0.0, 0.0, self.ref[0], PHASE_CODE[sup.phase],
                                       0.0, 0.0, ax, jx, ay, jy, event, self._est_error(),
                                       sup.aborts, FAILSAFE_JOINT))  # fmt: skip
            return _new(QuadOutput, (_new(QuadCommand, (0.0, 0.0, 0.0, 0.0)), sample, report))
        k22, k23, k24 = self.k2d
        ugv = inp.peer_latest
        fs = self.failsafe
        if fs.update(t_s, ugv) == FAILSAFE_HOLD:  # entering the hold: here, at this height
            self.hold_xy, self.hold_z = (x, y), self.ref[0]
            self.ref = filter_rest_state(self.ref[0])
            if sup.abort():
                event = EVENT_ABORT
        if ugv is not None and len(self._own) > self.delay_steps:
            e1x, e1y = self.joint_error(ugv, inp.step, x, y)
            tau = self.tau_s
            _, _, X, Y, heading, vbx, vby = ugv  # the sample's fields (UgvSample)
            rel_pos = (x - X - tau * vbx, y - Y - tau * vby)
            rel_vel = (vx - vbx, vy - vby)
        else:
            e1x = e1y = 0.0
            rel_pos = rel_vel = None
            heading = 0.0
        v1 = -self.k21 * e1x - (k22 * vx + k23 * ax + k24 * jx)
        v2 = -self.k21 * e1y - (k22 * vy + k23 * ay + k24 * jy)
        alpha = fs.alpha
        if alpha < 1.0:  # in, or blending out of, the hold (see the module docstring)
            h1, h2, h3, h4 = self.hold_gains
            hx, hy = self.hold_xy
            v1 = alpha * v1 - (1.0 - alpha) * (h1 * (x - hx) + h2 * vx + h3 * ax + h4 * jx)
            v2 = alpha * v2 - (1.0 - alpha) * (h1 * (y - hy) + h2 * vy + h3 * ay + h4 * jy)
        # altitude: supervisor command → reference filter → tracking law (4)
        if fs.state == FAILSAFE_HOLD:
            cmd = self.hold_z
        else:
            phase_before = sup.phase
            cmd = sup.update(t_s, rel_pos, rel_vel, heading)
            if sup.just_aborted:
                self.ref = filter_rest_state(self.ref[0])
            if sup.phase is not phase_before:
                event = EVENT_DESCENT if sup.phase is LandingPhase.DESCENT else EVENT_ABORT
        r = self.ref
        a = self.altitude
        v3 = r[4] - a.k1 * (jz - r[3]) - a.k2 * (az - r[2]) - a.k3 * (vz - r[1]) - a.k4 * (z - r[0])
        self.ref = filter_euler_step(r, cmd, self.ref_coeffs, self.dt_s)
        w1, u2, u3 = linearizing_input(
            (v1, v2, v3), phi, dphi, th, dth, self.z1, self.z2, self.params.arm_length_m
        )
        u4 = -self.yaw.k_psi1 * dpsi - self.yaw.k_psi2 * psi  # (5) with ψ_d = 0
        command = _new(QuadCommand, (self.z1, u2, u3, u4))
        self.z1 += self.dt_s * self.z2
        self.z2 += self.dt_s * w1
        report = _new(QuadReport, (
            v1, v2, v3, w1, r[0], PHASE_CODE[sup.phase], e1x, e1y, ax, jx, ay, jy, event,
            self._est_error(), sup.aborts, fs.state,
        ))  # fmt: skip
        return _new(QuadOutput, (command, sample, report))

    def retune(self, section: str, name: str, value: float) -> None:
        """Change one scenario parameter from the next step on (a ground station's
        PARAM_SET in real time): section "landing" (any LandingParams field but trigger),
        "failsafe" (grace_s, blend_s, hold_pole_radps) or "estimator"
        (attitude_crossover_radps). ValueError for anything else, a value that is not
        finite, or one the parameter class refuses; nothing changes then."""
        if section == "landing":
            sup = self.supervisor
            sup.params = _retuned(sup.params, section, name, value, _QUAD_RETUNABLE)
        elif section == "failsafe":
            fs = _retuned(self.failsafe.params, section, name, value, _QUAD_RETUNABLE)
            self.failsafe.set_params(fs)
            self.hold_gains = fs.hold_gains
        elif section == "estimator":
            self.estimator = _retuned(self.estimator, section, name, value, _QUAD_RETUNABLE)
            self.att_gain = self.estimator.attitude_crossover_radps * self.dt_s
        else:
            raise ValueError(f"{section}.{name} cannot be changed at run time")

    def joint_error(self, ugv: UgvSample, step: int, x_m: float, y_m: float) -> tuple[float, float]:
        """e1 of (13) per axis: own position at the sample's stamp minus the UGV's (m).

        The one place a variant of the law changes (see examples/predictive_quad.py);
        step: the current control step; x_m, y_m: the current measured position.
        """
        xd, yd = _at(self._own, step - ugv.seq)
        return xd - ugv.X_m, yd - ugv.Y_m

    def _est_error(self) -> float:
        """The supervisor's estimated horizontal error (m), NaN before any UGV sample."""
        err = self.supervisor.estimate_m
        return math.nan if err is None else math.hypot(*err)

    @property
    def phase(self) -> LandingPhase:
        """The landing phase of the supervisor."""
        return self.supervisor.phase


class UgvController:
    """UGV onboard computer: v̄ of (13) from τ-old samples, then the law (8).

    Once a sample says the quadrotor has landed, the UGV stops (v̄ = 0).
    """

    vehicle = "ugv"

    def __init__(self, scenario: Any, params: dict[str, Any] | None = None) -> None:
        _no_params("UGV", params)
        K = validate_gain(scenario.design.gain)
        self.k1 = tuple(float(v) for v in K[0])
        self.delay_steps = int(scenario.delay_steps)
        self.params = scenario.ugv
        self._own: deque = deque(maxlen=2 * self.delay_steps + 1)  # own (x, y), oldest first
        self.stopped = False
        self.failsafe = _Failsafe(scenario)

    def retune(self, section: str, name: str, value: float) -> None:
        """Change one scenario parameter from the next step on (a ground station's
        PARAM_SET in real time): section "failsafe" (grace_s, blend_s). ValueError for
        anything else, a value that is not finite, or one the parameter class refuses;
        nothing changes then."""
        fs = _retuned(self.failsafe.params, section, name, value, _UGV_RETUNABLE)
        self.failsafe.set_params(fs)

    def step(self, inp: UgvInput) -> UgvOutput:
        """One control step (see `tandem.vehicles.controller_api`)."""
        X, Y, th = inp.measured
        self._own.append((X, Y))
        quad = inp.peer_latest
        if quad is not None and quad.landed:
            self.stopped = True
        if self.stopped or quad is None or len(self._own) <= self.delay_steps:
            vbx = vby = 0.0
        else:
            seq, _, x, vx, ax, jx, y, vy, ay, jy, _, _ = quad  # the sample's fields (QuadSample)
            Xd, Yd = _at(self._own, inp.step - seq)
            k11, k12, k13, k14 = self.k1
            vbx = -(k11 * (x - Xd) + k12 * vx + k13 * ax + k14 * jx)
            vby = -(k11 * (y - Yd) + k12 * vy + k13 * ay + k14 * jy)
        fs = self.failsafe
        fs.update(inp.t_s, quad)
        if fs.alpha < 1.0:  # the hold stops the UGV (v̄ → 0), blending (module docstring)
            vbx, vby = fs.alpha * vbx, fs.alpha * vby
        v, w = ugv_linearizing_input((vbx, vby), th, self.params)
        return _new(UgvOutput, (
            _new(UgvCommand, (v, w)),
            _new(UgvSample, (inp.step, inp.t_s, X, Y, th, vbx, vby)),
            _new(UgvReport, (vbx, vby, fs.state)),
        ))  # fmt: skip
