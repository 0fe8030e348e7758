"""The two onboard controllers: local linearization plus each one's half of (13).

Both engines (in-process and SITL) run exactly this code. A controller is called
once per control step with its own noisy measurement and the peer's radio sample
stamped exactly τ earlier (None while t < τ), and returns its plant input and the
radio sample it sends now.

Initial function (what each controller applies for t < τ, before the peer's
first sample is due): every delayed term is zero. The UGV stands still
(v̄ = 0); the quadrotor applies only its own undelayed terms (−k22 ẏ1 − k23 ÿ1
− k24 y1⁽³⁾) and the e1 term is zero. In RFDE terms the history is
ξ(θ) = 0 for θ ∈ [−τ, 0) with ξ(0) the initial state; `tandem.analysis.rfde_sim`
integrates the delay equation with the same initial function.

Radio samples (plain tuples, sim time first):

- quadrotor → UGV, `QUAD_SAMPLE_FIELDS`: t, x, ẋ, ẍ, x⁽³⁾, y, ẏ, ÿ, y⁽³⁾, z, landed
- UGV → quadrotor, `UGV_SAMPLE_FIELDS`: t, X, Y, θ, v̄x, v̄y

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

from collections import deque
from dataclasses import dataclass

import numpy as np

from tandem.vehicles.joint import validate_gain
from tandem.vehicles.landing import DeckParams, LandingParams, LandingPhase, LandingSupervisor
from tandem.vehicles.quad_linearization import linearizing_input, output_derivatives
from tandem.vehicles.quadrotor import QuadParams
from tandem.vehicles.reference_filter import (
    filter_coefficients,
    filter_euler_step,
    filter_rest_state,
)
from tandem.vehicles.ugv import UgvParams, ugv_linearizing_input

__all__ = [
    "QUAD_SAMPLE_FIELDS",
    "UGV_SAMPLE_FIELDS",
    "AltitudeGains",
    "EstimatorParams",
    "QuadController",
    "UgvController",
    "YawGains",
]

QUAD_SAMPLE_FIELDS = (
    "t_s", "x_m", "vx_mps", "ax_mps2", "jx_mps3",
    "y_m", "vy_mps", "ay_mps2", "jy_mps3", "z_m", "landed",
)  # fmt: skip
UGV_SAMPLE_FIELDS = ("t_s", "X_m", "Y_m", "heading_rad", "vbar_x_mps", "vbar_y_mps")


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


class QuadController:
    """Quadrotor onboard computer: (3)–(5), the dynamic extension and v1 of (13)."""

    def __init__(
        self,
        K: np.ndarray,
        delay_steps: int,
        dt_s: float,
        params: QuadParams,
        z1_0: float,
        z_ref_0_m: float,
        landing: LandingParams,
        deck: DeckParams,
        altitude: AltitudeGains = AltitudeGains(),
        yaw: YawGains = YawGains(),
        estimator: EstimatorParams = EstimatorParams(),
    ) -> None:
        K = validate_gain(K)
        self.att_gain = estimator.attitude_crossover_radps * dt_s
        self.att = None  # (φ̂, θ̂, ψ̂) rad, set from the first measurement
        self.k21 = float(K[1, 0])
        self.k2d = tuple(float(v) for v in K[1, 1:])
        self.delay_steps = int(delay_steps)
        self.dt_s = dt_s
        self.params = params
        self.altitude = altitude
        self.yaw = yaw
        self.z1 = z1_0  # u1 (m/s²), dynamic extension state
        self.z2 = 0.0  # u̇1 (m/s³)
        self.ref = filter_rest_state(z_ref_0_m)
        self.ref_coeffs = filter_coefficients(altitude.filter_pole_radps)
        self.supervisor = LandingSupervisor(landing, deck, dt_s)
        self._own = deque(maxlen=self.delay_steps + 1)  # own (x, y) samples, oldest first
        self.landed = False

    def step(
        self, t_s: float, meas: list[float], ugv: tuple | None
    ) -> tuple[tuple[float, float, float, float], tuple, tuple]:
        """One control step.

        meas: the 12 measured states (2); ugv: the UGV sample stamped t − τ or None.
        Returns (u = [u1, u2, u3, u4], radio sample, diagnostics
        (v1, v2, v3, e1x_delayed, e1y_delayed, z_ref, w1)).
        """
        x, vx, y, vy, z, vz, phim, dphi, thm, dth, psim, dpsi = meas
        if self.att is None:
            self.att = (phim, thm, psim)
        phi, th, psi = self.att
        a_ = self.att_gain
        self.att = (
            phi + self.dt_s * dphi + a_ * (phim - phi),
            th + self.dt_s * dth + a_ * (thm - th),
            psi + self.dt_s * dpsi + a_ * (psim - psi),
        )
        g = self.params.gravity_mps2
        ax, jx, ay, jy, az, jz = output_derivatives(phi, dphi, th, dth, self.z1, self.z2, g)
        self._own.append((x, y))
        sample = (t_s, x, vx, ax, jx, y, vy, ay, jy, z, self.landed)
        if self.landed:
            self.supervisor.touchdown()
            return (0.0, 0.0, 0.0, 0.0), sample, (0.0, 0.0, 0.0, 0.0, 0.0, self.ref[0], 0.0)
        k22, k23, k24 = self.k2d
        if ugv is not None and len(self._own) > self.delay_steps:
            xd, yd = self._own[0]
            e1x = xd - ugv[1]
            e1y = yd - ugv[2]
            tau = self.delay_steps * self.dt_s
            rel_pos = (x - ugv[1] - tau * ugv[4], y - ugv[2] - tau * ugv[5])
            rel_vel = (vx - ugv[4], vy - ugv[5])
            heading = ugv[3]
        else:
            e1x = e1y = 0.0
            rel_pos = rel_vel = None
            heading = 0.0
        v1 = -self.k21 * e1x - (k22 * vx + k23 * ax + k24 * jx)
        v2 = -self.k21 * e1y - (k22 * vy + k23 * ay + k24 * jy)
        # altitude: supervisor command → reference filter → tracking law (4)
        cmd = self.supervisor.update(t_s, rel_pos, rel_vel, heading)
        if self.supervisor.just_aborted:
            self.ref = filter_rest_state(self.ref[0])
        r = self.ref
        a = self.altitude
        v3 = r[4] - a.k1 * (jz - r[3]) - a.k2 * (az - r[2]) - a.k3 * (vz - r[1]) - a.k4 * (z - r[0])
        self.ref = filter_euler_step(r, cmd, self.ref_coeffs, self.dt_s)
        w1, u2, u3 = linearizing_input(
            (v1, v2, v3), phi, dphi, th, dth, self.z1, self.z2, self.params.arm_length_m
        )
        u4 = -self.yaw.k_psi1 * dpsi - self.yaw.k_psi2 * psi  # (5) with ψ_d = 0
        u = (self.z1, u2, u3, u4)
        self.z1 += self.dt_s * self.z2
        self.z2 += self.dt_s * w1
        return u, sample, (v1, v2, v3, e1x, e1y, r[0], w1)

    def touchdown(self) -> None:
        """The plant reports contact with the deck: motors off from the next step."""
        self.landed = True
        self.supervisor.touchdown()

    @property
    def phase(self) -> LandingPhase:
        """The landing phase of the supervisor."""
        return self.supervisor.phase


class UgvController:
    """UGV onboard computer: v̄ of (13) from τ-old samples, then the law (8)."""

    def __init__(self, K: np.ndarray, delay_steps: int, params: UgvParams) -> None:
        K = validate_gain(K)
        self.k1 = tuple(float(v) for v in K[0])
        self.delay_steps = int(delay_steps)
        self.params = params
        self._own = deque(maxlen=self.delay_steps + 1)  # own (X, Y), oldest first
        self.stopped = False

    def step(
        self, t_s: float, meas: list[float], quad: tuple | None
    ) -> tuple[tuple[float, float], tuple, tuple]:
        """One control step.

        meas: measured [X, Y, θ]; quad: the quadrotor sample stamped t − τ or None.
        Returns ([v_x, ω], radio sample, diagnostics (v̄x, v̄y, e1x_delayed, e1y_delayed)).
        Once a sample says the quadrotor has landed, the UGV stops (v̄ = 0).
        """
        X, Y, th = meas
        self._own.append((X, Y))
        if quad is not None and quad[10]:
            self.stopped = True
        if self.stopped or quad is None or len(self._own) <= self.delay_steps:
            vbx = vby = e1x = e1y = 0.0
        else:
            Xd, Yd = self._own[0]
            k11, k12, k13, k14 = self.k1
            e1x = quad[1] - Xd
            e1y = quad[5] - Yd
            vbx = -(k11 * e1x + k12 * quad[2] + k13 * quad[3] + k14 * quad[4])
            vby = -(k11 * e1y + k12 * quad[6] + k13 * quad[7] + k14 * quad[8])
        vc = ugv_linearizing_input((vbx, vby), th, self.params)
        return vc, (t_s, X, Y, th, vbx, vby), (vbx, vby, e1x, e1y)
