"""Quadrotor model (1) as the paper writes it, with the missing φ̈ row restored.

Paper inertial frame: x, y horizontal, z up (m). State (2), 12 entries:

    s = [x, ẋ, y, ẏ, z, ż, φ, φ̇, θ, θ̇, ψ, ψ̇]     (m, m/s, rad, rad/s)

Inputs u = [u1, u2, u3, u4]: u1 collective thrust per unit mass (m/s²), u2, u3 roll
and pitch moment inputs (1/(m·s²), multiplied by the arm length l), u4 yaw
acceleration (rad/s²). Model (1):

    ẍ = u1 sin θ + a_x
    ÿ = −u1 sin φ + a_y
    z̈ = u1 cos φ cos θ − g + a_z
    φ̈ = u2 l        (the row missing from the left-hand side of (1))
    θ̈ = u3 l
    ψ̈ = u4

a = [a_x, a_y, a_z] is an external acceleration (aerodynamic drag, m/s²). As the
paper writes it, ẍ has no cos φ factor; we implement it as written (DESIGN.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import cos, sin

import numpy as np

__all__ = [
    "QUAD_STATE_NAMES",
    "QuadParams",
    "hover_thrust",
    "quad_derivative",
    "quad_euler_step",
]

QUAD_STATE_NAMES = (
    "x_m", "vx_mps", "y_m", "vy_mps", "z_m", "vz_mps",
    "phi_rad", "dphi_radps", "theta_rad", "dtheta_radps", "psi_rad", "dpsi_radps",
)  # fmt: skip


@dataclass(frozen=True)
class QuadParams:
    """Quadrotor parameters (section IV unless stated)."""

    arm_length_m: float = 1.0  # l, section IV
    gravity_mps2: float = 9.81  # g
    mass_kg: float = 1.5  # ours: the paper gives none; drag is a force, so it needs one
    drag_coefficient: float = 0.5  # Cd, section IV
    frontal_area_m2: float = 0.2027  # A, section IV
    air_density_kgpm3: float = 1.225  # ISA sea level

    def __post_init__(self) -> None:
        for name in ("arm_length_m", "gravity_mps2", "mass_kg", "frontal_area_m2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"quadrotor parameter {name} must be positive")
        if self.drag_coefficient < 0.0 or self.air_density_kgpm3 < 0.0:
            raise ValueError("quadrotor drag coefficient and air density must be non-negative")

    @property
    def drag_per_mass_1pm(self) -> float:
        """½ ρ Cd A / m (1/m): drag acceleration = −this · |v_air| v_air."""
        return (
            0.5
            * self.air_density_kgpm3
            * self.drag_coefficient
            * self.frontal_area_m2
            / self.mass_kg
        )


def hover_thrust(params: QuadParams, phi_rad: float, theta_rad: float) -> float:
    """u1 (m/s²) that makes z̈ = 0 at the given roll and pitch: g / (cos φ cos θ)."""
    return params.gravity_mps2 / (math.cos(phi_rad) * math.cos(theta_rad))


def quad_derivative(
    s: np.ndarray, u: np.ndarray, params: QuadParams, accel_mps2=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """ṡ of model (1): s (12,), u (4,), accel (3,) external acceleration → (12,)."""
    u1, u2, u3, u4 = (float(v) for v in u)
    phi, theta = float(s[6]), float(s[8])
    l = params.arm_length_m  # noqa: E741 (the paper's symbol)
    return np.array(
        [
            s[1],
            u1 * math.sin(theta) + accel_mps2[0],
            s[3],
            -u1 * math.sin(phi) + accel_mps2[1],
            s[5],
            u1 * math.cos(phi) * math.cos(theta) - params.gravity_mps2 + accel_mps2[2],
            s[7],
            u2 * l,
            s[9],
            u3 * l,
            s[11],
            u4,
        ]
    )


def quad_euler_step(
    s: list[float], u: tuple[float, float, float, float], params: QuadParams,
    accel_mps2: tuple[float, float, float], dt_s: float,
) -> list[float]:  # fmt: skip
    """One explicit Euler step of model (1) on a plain list (the engines' hot path).

    Same equations as `quad_derivative`; returns a new 12-list.
    """
    x, vx, y, vy, z, vz, phi, dphi, theta, dtheta, psi, dpsi = s
    u1, u2, u3, u4 = u
    ax, ay, az = accel_mps2
    l = params.arm_length_m  # noqa: E741
    return [
        x + dt_s * vx,
        vx + dt_s * (u1 * sin(theta) + ax),
        y + dt_s * vy,
        vy + dt_s * (-u1 * sin(phi) + ay),
        z + dt_s * vz,
        vz + dt_s * (u1 * cos(phi) * cos(theta) - params.gravity_mps2 + az),
        phi + dt_s * dphi,
        dphi + dt_s * u2 * l,
        theta + dt_s * dtheta,
        dtheta + dt_s * u3 * l,
        psi + dt_s * dpsi,
        dpsi + dt_s * u4,
    ]
