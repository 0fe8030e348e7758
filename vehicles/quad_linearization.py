"""Dynamic extension and input–output feedback linearization (3) of model (1).

Outputs y = [x, y, z]. Thrust gets two integrators (dynamic extension):
z1 = u1, ż1 = z2, ż2 = w1. Differentiating the rows of (1) with φ̈ = l u2, θ̈ = l u3:

    x⁽³⁾ = z2 sθ + z1 cθ θ̇
    x⁽⁴⁾ = sθ w1 + z1 l cθ u3 + (2 z2 θ̇ cθ − z1 θ̇² sθ)

    y⁽³⁾ = −z2 sφ − z1 cφ φ̇
    y⁽⁴⁾ = −sφ w1 − z1 l cφ u2 + (−2 z2 φ̇ cφ + z1 φ̇² sφ)

    z⁽³⁾ = z2 cφ cθ − z1 (sφ cθ φ̇ + cφ sθ θ̇)
    z⁽⁴⁾ = cφ cθ w1 − z1 l sφ cθ u2 − z1 l cφ sθ u3
           − 2 z2 (sφ cθ φ̇ + cφ sθ θ̇) − z1 (cφ cθ (φ̇² + θ̇²) − 2 sφ sθ φ̇ θ̇)

(s = sin, c = cos), i.e. y⁽⁴⁾ = A(x) [w1, u2, u3]ᵀ + B(x) with

    A(x) = [[ sθ,        0,              z1 l cθ       ],
            [ −sφ,       −z1 l cφ,       0             ],
            [ cφ cθ,     −z1 l sφ cθ,    −z1 l cφ sθ   ]]

    B(x) = [ 2 z2 θ̇ cθ − z1 θ̇² sθ,
             −2 z2 φ̇ cφ + z1 φ̇² sφ,
             −2 z2 (sφ cθ φ̇ + cφ sθ θ̇) − z1 (cφ cθ (φ̇² + θ̇²) − 2 sφ sθ φ̇ θ̇) ]

det A = (z1 l)² (cφ² sθ² + cθ²), nonzero while there is thrust (z1 ≠ 0) and the
vehicle is not on its side. The law (3), [w1, u2, u3] = A⁻¹ (v − B), gives
y⁽⁴⁾ = v. Drag is not in the model the controller inverts: it is a disturbance.

The controller does not measure ẍ and x⁽³⁾: they are formed from the measured
angles and rates and the controller's own exact z1, z2 with the rows above (the
model's output map), as the paper's unfiltered controller would.
"""

from __future__ import annotations

from math import cos, sin

__all__ = ["decoupling", "linearizing_input", "output_derivatives"]

# The functions below run once per control step: `sin`/`cos` are bound at module level
# and `linearizing_input` repeats `decoupling`'s arithmetic inline (the same operations
# in the same order, so the same bits) instead of building and unpacking its tuples.


def output_derivatives(
    phi: float, dphi: float, theta: float, dtheta: float, z1: float, z2: float, g: float
) -> tuple[float, float, float, float, float, float]:
    """(ẍ, x⁽³⁾, ÿ, y⁽³⁾, z̈, z⁽³⁾) of model (1) without disturbance (m/s², m/s³)."""
    sphi, cphi = sin(phi), cos(phi)
    sth, cth = sin(theta), cos(theta)
    return (
        z1 * sth,
        z2 * sth + z1 * cth * dtheta,
        -z1 * sphi,
        -z2 * sphi - z1 * cphi * dphi,
        z1 * cphi * cth - g,
        z2 * cphi * cth - z1 * (sphi * cth * dphi + cphi * sth * dtheta),
    )


def decoupling(
    phi: float, dphi: float, theta: float, dtheta: float, z1: float, z2: float, arm_m: float
) -> tuple[tuple[tuple[float, float, float], ...], tuple[float, float, float]]:
    """A(x) (3×3, as nested tuples) and B(x) (3,) of (3); see the module docstring.

    `linearizing_input` repeats these expressions inline: change both together.
    """
    sphi, cphi = sin(phi), cos(phi)
    sth, cth = sin(theta), cos(theta)
    a = z1 * arm_m
    A = (
        (sth, 0.0, a * cth),
        (-sphi, -a * cphi, 0.0),
        (cphi * cth, -a * sphi * cth, -a * cphi * sth),
    )
    mix = sphi * cth * dphi + cphi * sth * dtheta
    B = (
        2.0 * z2 * dtheta * cth - z1 * dtheta * dtheta * sth,
        -2.0 * z2 * dphi * cphi + z1 * dphi * dphi * sphi,
        -2.0 * z2 * mix
        - z1 * (cphi * cth * (dphi * dphi + dtheta * dtheta) - 2.0 * sphi * sth * dphi * dtheta),
    )
    return A, B


def linearizing_input(
    v: tuple[float, float, float],
    phi: float, dphi: float, theta: float, dtheta: float, z1: float, z2: float, arm_m: float,
) -> tuple[float, float, float]:  # fmt: skip
    """[w1, u2, u3] = A⁻¹(x) (v − B(x)) of (3), by Cramer's rule on the sparse 3×3.

    With A = [[a11, 0, a13], [a21, a22, 0], [a31, a32, a33]]:
    det A = a11 a22 a33 + a13 (a21 a32 − a22 a31).
    Raises ValueError when A is singular (no thrust, or the vehicle on its side).
    A and B are `decoupling`'s, computed inline (same operations, same order).
    """
    sphi, cphi = sin(phi), cos(phi)
    sth, cth = sin(theta), cos(theta)
    a = z1 * arm_m
    # A(x), the non-zero entries
    a11, a13 = sth, a * cth
    a21, a22 = -sphi, -a * cphi
    a31, a32, a33 = cphi * cth, -a * sphi * cth, -a * cphi * sth
    # r = v − B(x)
    mix = sphi * cth * dphi + cphi * sth * dtheta
    r1 = v[0] - (2.0 * z2 * dtheta * cth - z1 * dtheta * dtheta * sth)
    r2 = v[1] - (-2.0 * z2 * dphi * cphi + z1 * dphi * dphi * sphi)
    r3 = v[2] - (
        -2.0 * z2 * mix
        - z1 * (cphi * cth * (dphi * dphi + dtheta * dtheta) - 2.0 * sphi * sth * dphi * dtheta)
    )
    m = a21 * a32 - a22 * a31
    det = a11 * a22 * a33 + a13 * m
    if abs(det) < 1e-12:
        raise ValueError("feedback linearization (3) is singular: thrust z1 is zero")
    w1 = (r1 * a22 * a33 + a13 * (r2 * a32 - a22 * r3)) / det
    u2 = (a11 * r2 * a33 - r1 * a21 * a33 + a13 * (a21 * r3 - r2 * a31)) / det
    u3 = (a11 * (a22 * r3 - r2 * a32) + r1 * m) / det
    return w1, u2, u3
