"""The z reference low-pass of section IV: 5th order, all poles at −p (p = 2 /s).

G(s) = p⁵ / (s + p)⁵ in controllable canonical form, state r = [r, ṙ, r̈, r⁽³⁾, r⁽⁴⁾]
of the filtered reference, so the filter yields the derivatives up to the fourth
that the tracking law (4) needs. Integrated with the same explicit Euler step as
the plants.
"""

from __future__ import annotations

from math import comb

__all__ = ["filter_coefficients", "filter_euler_step", "filter_rest_state"]


def filter_coefficients(pole_radps: float) -> tuple[float, ...]:
    """c0..c4 with (s + p)⁵ = s⁵ + c4 s⁴ + … + c0; G(s) = c0 / (s + p)⁵."""
    if not pole_radps > 0.0:
        raise ValueError("reference filter pole must be positive (a pole at −p)")
    return tuple(comb(5, k) * pole_radps ** (5 - k) for k in range(5))


def filter_rest_state(value: float) -> list[float]:
    """Filter state at rest at `value` (all derivatives zero)."""
    return [value, 0.0, 0.0, 0.0, 0.0]


def filter_euler_step(
    r: list[float], command: float, coeffs: tuple[float, ...], dt_s: float
) -> list[float]:
    """One Euler step of the filter driven by the raw command (m)."""
    c0, c1, c2, c3, c4 = coeffs
    r0, r1, r2, r3, r4 = r
    r5 = c0 * (command - r0) - c1 * r1 - c2 * r2 - c3 * r3 - c4 * r4
    return [r0 + dt_s * r1, r1 + dt_s * r2, r2 + dt_s * r3, r3 + dt_s * r4, r4 + dt_s * r5]
