"""Skid-steered UGV: kinematic model (6) and its linearizing law (8).

Paper inertial frame (x, y horizontal, m). State q = [X, Y, θ] (m, m, rad), the
centre of mass and the heading of the body frame. Input v_c = [v_x, ω]
(m/s forward in the body frame, rad/s). Model (6):

    Ẋ = cos θ v_x + x_ICR sin θ ω
    Ẏ = sin θ v_x − x_ICR cos θ ω
    θ̇ = ω

With the controller's constant ICR projection x0 equal to x_ICR, the law (8)

    v_x = cos θ v̄x + sin θ v̄y,   ω = (sin θ v̄x − cos θ v̄y) / x0

gives [Ẋ, Ẏ] = [v̄x, v̄y] exactly (and exactly per Euler step too).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import cos, sin

__all__ = ["UGV_STATE_NAMES", "UgvParams", "ugv_euler_step", "ugv_linearizing_input"]

UGV_STATE_NAMES = ("X_m", "Y_m", "heading_rad")


@dataclass(frozen=True)
class UgvParams:
    """UGV parameters (section IV)."""

    x_icr_m: float = 0.037  # x_ICR of the plant (6), section IV
    x0_m: float = 0.037  # x0 used by the controller (8), section IV

    def __post_init__(self) -> None:
        if self.x0_m == 0.0:
            raise ValueError("UGV parameter x0_m must be non-zero (law (8) divides by it)")


def ugv_euler_step(
    q: list[float], vc: tuple[float, float], params: UgvParams, dt_s: float
) -> list[float]:
    """One explicit Euler step of model (6): q [X, Y, θ], vc [v_x, ω] → new q."""
    X, Y, th = q
    vx, om = vc
    s, c = sin(th), cos(th)
    xi = params.x_icr_m
    return [X + dt_s * (c * vx + xi * s * om), Y + dt_s * (s * vx - xi * c * om), th + dt_s * om]


def ugv_linearizing_input(
    vbar: tuple[float, float], heading_rad: float, params: UgvParams
) -> tuple[float, float]:
    """Law (8): [v_x, ω] from the desired inertial velocity v̄ = [v̄x, v̄y] (m/s)."""
    s, c = sin(heading_rad), cos(heading_rad)
    vbx, vby = vbar
    return c * vbx + s * vby, (s * vbx - c * vby) / params.x0_m
