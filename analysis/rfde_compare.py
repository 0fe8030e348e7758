"""A logged error against the RFDE (11) integrated from the same initial function.

For runs without noise and wind: the engine's initial function is ξ = 0 before t = 0,
ξ(0) from the first logged states, z1 = hover thrust, z2 = 0; the RFDE from it must
follow the logged error up to the free span's end (to the engine's Euler steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tandem.analysis.errors import AnalysisError
from tandem.analysis.rfde_sim import simulate_rfde

__all__ = [
    "RFDE_ABS_TOL_M",
    "RFDE_MAX_DT_S",
    "RFDE_REL_TOL",
    "RfdeComparison",
    "compare_rfde",
    "rfde_tolerance_m",
]

RFDE_REL_TOL = 0.01  # |e_log − e_rfde| ≤ 1 % of max |e_rfde| over the span ...
RFDE_ABS_TOL_M = 0.01  # ... + 1 cm (the engine's Euler steps against RK4)
RFDE_MAX_DT_S = 0.01  # the RFDE is integrated with τ/m ≤ 10 ms steps (RK4), interpolated


@dataclass(frozen=True)
class RfdeComparison:
    """Logged error against the RFDE from the same initial function (noise and wind off)."""

    max_deviation_m: float
    max_rfde_error_m: float
    tolerance_m: float
    t_end_s: float
    judged: bool  # False when drag is on (the RFDE has no drag): reported only


def rfde_tolerance_m(max_rfde_error_m: float) -> float:
    """Allowed max |e_log − e_rfde| (m): 1 % of max |e_rfde|, + 1 cm."""
    return RFDE_REL_TOL * max_rfde_error_m + RFDE_ABS_TOL_M


def compare_rfde(
    rows: dict[str, np.ndarray], K: np.ndarray, delay_s: float, scenario: dict, t_end_s: float
) -> tuple[float, float]:
    """(max |e_log − e_rfde|, max |e_rfde|) in m over t ≤ t_end_s, both axes.

    The RFDE starts from ξ(0) of the first /quad/state and /ugv/state rows (z1 = hover
    thrust at the initial attitude, z2 = 0) with ξ = 0 before (the engine's choice), and
    is integrated by `simulate_rfde` with steps τ/m ≤ RFDE_MAX_DT_S, linearly interpolated
    to the log's times.
    """
    from tandem.vehicles.joint import joint_states, rfde_matrices
    from tandem.vehicles.quadrotor import QuadParams, hover_thrust

    try:
        quad = QuadParams(**scenario.get("quad", {}))
    except (TypeError, ValueError) as exc:
        raise AnalysisError(f"scenario metadata: bad quad parameters: {exc}") from None
    qs0 = rows["/quad/state"][0, 1:13].tolist()
    us0 = rows["/ugv/state"][0, 1:4].tolist()
    z1 = hover_thrust(quad, qs0[6], qs0[8])
    xi = joint_states(qs0, us0, z1, 0.0, quad.gravity_mps2)
    A0, A1 = rfde_matrices(K)
    m = max(1, math.ceil(delay_s / RFDE_MAX_DT_S - 1e-9))
    dt = delay_s / m
    n = math.ceil(t_end_s / dt - 1e-9)
    rel = rows["/relative"]
    sel = rel[:, 0] <= t_end_s + 1e-9
    t_log = rel[sel, 0]
    dev = scale = 0.0
    for axis, xi0 in enumerate(xi):
        tg, X = simulate_rfde(A0, A1, delay_s, xi0, n * dt, dt_s=dt, history="zero")
        pred = np.interp(t_log, tg, X[:, 0])
        dev = max(dev, float(np.max(np.abs(rel[sel, 1 + axis] - pred))))
        scale = max(scale, float(np.max(np.abs(X[:, 0]))))
    return dev, scale
