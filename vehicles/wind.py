"""Dryden gusts (MIL-F-8785C, low altitude) and the drag they cause.

Parameters (ours; the paper says only "Dryden"): the low-altitude model
(h < 1000 ft) at a fixed reference altitude h (the 5 m approach altitude),
wind at 20 ft W20 = 2.5 kt (light air, Beaufort 1; σ_u ≈ 0.25 m/s at 5 m), and
the airspeed V that turns
the spatial spectra into time (a hovering vehicle has none: we take the mean
wind speed a gust field is carried by, 5 m/s). In feet, as the standard writes it:

    σ_w = 0.1 W20,   σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4
    L_w = h,         L_u = L_v = h / (0.177 + 0.000823 h)^1.2

Forming filters driven by unit white noise, scaled so that each component's
stationary standard deviation is its σ (the standard's gain σ√(2L/πV) assumes
noise of spectral density π):

    H_u(s) = σ_u √(2 L_u/V) / (1 + (L_u/V) s)
    H_v(s) = σ_v √(L_v/V) (1 + √3 (L_v/V) s) / (1 + (L_v/V) s)²,   H_w likewise

Gust axes: u along the paper's x, v along y, w along z (up). Integrated by the
same explicit Euler step as the plants, the white noise sample being n/√dt with
n ~ N(0, 1) drawn from a passed-in generator's block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import sqrt

__all__ = [
    "DrydenParams",
    "DrydenState",
    "drag_accel",
    "dryden_coefficients",
    "dryden_euler_step",
    "dryden_scales",
]

_FT = 0.3048  # m per ft
_KT = 0.514444  # m/s per knot


@dataclass(frozen=True)
class DrydenParams:
    """Dryden gust parameters (ours, see the module docstring)."""

    altitude_m: float = 5.0  # reference altitude h of the low-altitude model
    w20_mps: float = 2.5 * _KT  # wind at 20 ft; ours: 2.5 kt (MIL "light" is 15 kt)
    airspeed_mps: float = 5.0  # V in the forming filters
    mean_wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # steady wind, paper frame

    def __post_init__(self) -> None:
        if not 10 * _FT <= self.altitude_m < 1000 * _FT:
            raise ValueError(
                "Dryden altitude_m must be within the low-altitude model, 3.05–304.8 m"
            )
        if self.w20_mps < 0.0 or not self.airspeed_mps > 0.0:
            raise ValueError("Dryden w20_mps must be >= 0 and airspeed_mps > 0")


def dryden_scales(p: DrydenParams) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """((σ_u, σ_v, σ_w) in m/s, (L_u, L_v, L_w) in m) of MIL-F-8785C low altitude."""
    h_ft = p.altitude_m / _FT
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * p.w20_mps
    sigma_uv = sigma_w / k**0.4
    l_w = h_ft * _FT
    l_uv = h_ft / k**1.2 * _FT
    return (sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, l_w)


@dataclass
class DrydenState:
    """Filter states: u (1), v (2), w (2)."""

    u: float = 0.0
    v1: float = 0.0
    v2: float = 0.0
    w1: float = 0.0
    w2: float = 0.0


def dryden_coefficients(p: DrydenParams, dt_s: float) -> tuple[float, ...]:
    """Constants of `dryden_euler_step` for one parameter set and step (precomputed once)."""
    (su, sv, sw), (lu, lv, lw) = dryden_scales(p)
    V = p.airspeed_mps
    tu, tv, tw = lu / V, lv / V, lw / V
    return (
        su * math.sqrt(2.0 * tu), sv * math.sqrt(tv), math.sqrt(3.0) * tv,
        sw * math.sqrt(tw), math.sqrt(3.0) * tw,
        dt_s / tu, dt_s / (tv * tv), 2.0 * tv, dt_s / (tw * tw), 2.0 * tw,
        1.0 / math.sqrt(dt_s), dt_s,
    )  # fmt: skip


def dryden_euler_step(
    st: DrydenState, p: DrydenParams, noise: tuple[float, float, float], coeffs: tuple
) -> tuple[float, float, float]:
    """Advance the filters one step in place; return the gust velocity (m/s, paper frame).

    noise: three N(0, 1) samples; coeffs: `dryden_coefficients(p, dt_s)`.
    """
    ku, kv, cv, kw, cw, au, av, bv, aw, bw, rdt, dt = coeffs
    n0, n1, n2 = noise
    u, v1, v2, w1, w2 = st.u, st.v1, st.v2, st.w1, st.w2
    m = p.mean_wind_mps
    st.u = u + au * (n0 * rdt - u)
    st.v1 = v1 + dt * v2
    st.v2 = v2 + av * (n1 * rdt - v1 - bv * v2)
    st.w1 = w1 + dt * w2
    st.w2 = w2 + aw * (n2 * rdt - w1 - bw * w2)
    return ku * u + m[0], kv * (v1 + cv * v2) + m[1], kw * (w1 + cw * w2) + m[2]


def drag_accel(
    v_mps: tuple[float, float, float], wind_mps: tuple[float, float, float], k_1pm: float
) -> tuple[float, float, float]:
    """Drag acceleration −k |v_air| v_air (m/s²), v_air = v − wind; k = ½ρCdA/m (1/m)."""
    vx, vy, vz = v_mps
    wx, wy, wz = wind_mps
    ax, ay, az = vx - wx, vy - wy, vz - wz
    n = sqrt(ax * ax + ay * ay + az * az)
    return -k_1pm * n * ax, -k_1pm * n * ay, -k_1pm * n * az
