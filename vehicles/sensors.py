"""Measurement noise of section IV: zero-mean Gaussian on every measurement.

σ: position 10 cm, velocity 10 cm/s, angles 5°, angular rates 0.1°/s. No process
noise. The standard-normal samples come from a passed-in generator (in blocks,
for speed); this module only scales them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["NoiseParams", "measure_quad", "measure_ugv", "quad_sigmas", "ugv_sigmas"]


@dataclass(frozen=True)
class NoiseParams:
    """Standard deviations of the measurement noise (section IV)."""

    position_m: float = 0.10
    velocity_mps: float = 0.10
    angle_rad: float = math.radians(5.0)
    rate_radps: float = math.radians(0.1)

    def __post_init__(self) -> None:
        for name in ("position_m", "velocity_mps", "angle_rad", "rate_radps"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"noise parameter {name} must be non-negative")


def quad_sigmas(p: NoiseParams) -> tuple[float, ...]:
    """σ of each of the 12 quadrotor measurements, in the state order (2)."""
    pos, vel, ang, rate = p.position_m, p.velocity_mps, p.angle_rad, p.rate_radps
    return (pos, vel, pos, vel, pos, vel, ang, rate, ang, rate, ang, rate)


def ugv_sigmas(p: NoiseParams) -> tuple[float, float, float]:
    """σ of the UGV measurements [X, Y, θ]."""
    return (p.position_m, p.position_m, p.angle_rad)


def measure_quad(s: list[float], n: tuple[float, ...], sig: tuple[float, ...]) -> list[float]:
    """Noisy measurement of the 12-state s from 12 N(0, 1) samples n and σ `quad_sigmas`."""
    return [a + b * c for a, b, c in zip(s, n, sig, strict=True)]


def measure_ugv(q: list[float], n: tuple[float, ...], sig: tuple[float, ...]) -> list[float]:
    """Noisy measurement of the UGV [X, Y, θ] from 3 N(0, 1) samples and σ `ugv_sigmas`."""
    return [q[0] + n[0] * sig[0], q[1] + n[1] * sig[1], q[2] + n[2] * sig[2]]
