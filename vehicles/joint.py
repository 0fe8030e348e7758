"""The joint system (9) of one horizontal axis and the delayed law (13).

Per axis (x shown; y is identical with y2 and Y) the joint state is

    ξ = [e1, ẏ1, ÿ1, y1⁽³⁾],   e1 = y1 − X   (quadrotor minus UGV position, m)

and, with the quadrotor linearized to y1⁽⁴⁾ = v1 and the UGV to Ẋ = v̄x,

    ξ̇ = A ξ + B [v̄x, v1]ᵀ,   A = shift matrix,  B = [[−1, 0], [0, 0], [0, 0], [0, 1]]   (9)

The undelayed law (10) is [v̄x, v1] = −K ξ with K ∈ R^{2×4}. The delayed law (13)
makes each vehicle delay the term of e1 that is its own:

    v̄x(t) = −K[0, :] · ξ(t − τ)                                        (UGV)
    v1(t)  = −K[1, 0] e1(t − τ) − K[1, 1:] · ξ[1:](t)                   (quadrotor)

so the closed loop is the RFDE (11) ξ̇ = A0 ξ(t) + A1 ξ(t − τ) with

    A0 = A − B K_now,   A1 = −B K_del,
    K_now = [[0, 0, 0, 0], [0, k22, k23, k24]],  K_del = [[k11, k12, k13, k14], [k21, 0, 0, 0]].

`rfde_matrices` is the one function that builds A0 and A1; the analysis package
calls it. The two halves of (13), as each onboard computer evaluates them from the
samples it has, are in `tandem.vehicles.controllers` (scalar code on the hot path); the
test that the engine follows the RFDE built here ties the two together.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "JOINT_A",
    "JOINT_B",
    "STATE_NAMES",
    "joint_states",
    "rfde_matrices",
    "split_gain",
    "validate_gain",
]

STATE_NAMES = ("e1_m", "dy_mps", "ddy_mps2", "dddy_mps3")

JOINT_A = np.array(
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]]
)
JOINT_A.setflags(write=False)
JOINT_B = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
JOINT_B.setflags(write=False)


def validate_gain(K: np.ndarray) -> np.ndarray:
    """Return K as a float (2, 4) array or raise ValueError naming what is wrong."""
    K = np.asarray(K, dtype=float)
    if K.shape != (2, 4):
        raise ValueError(f"gain matrix K must have shape (2, 4), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("gain matrix K contains NaN or infinite entries")
    return K


def split_gain(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split K into (K_now, K_del) of (13): the undelayed and the delayed gains, each (2, 4)."""
    K = validate_gain(K)
    K_now = np.zeros((2, 4))
    K_now[1, 1:] = K[1, 1:]
    K_del = K - K_now
    return K_now, K_del


def rfde_matrices(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A0, A1 (each 4×4) of the RFDE (11) closed by the delayed law (13) with gain K (2×4).

    A0 + A1 = A − B K is the undelayed closed loop of (10).
    """
    K_now, K_del = split_gain(K)
    A0 = JOINT_A - JOINT_B @ K_now
    A1 = -JOINT_B @ K_del
    return A0, A1


def joint_states(
    quad_s: list[float], ugv_q: list[float], z1: float, z2: float, g: float
) -> tuple[np.ndarray, np.ndarray]:
    """ξ for the x and the y axis (each (4,)) from the true states of both vehicles.

    quad_s: the 12-state (2); ugv_q: [X, Y, θ]; z1, z2: the dynamic-extension states.
    ÿ1 and y1⁽³⁾ come from the model's output map (`output_derivatives`).
    """
    from tandem.vehicles.quad_linearization import output_derivatives

    ax, jx, ay, jy, _, _ = output_derivatives(quad_s[6], quad_s[7], quad_s[8], quad_s[9], z1, z2, g)
    xi_x = np.array([quad_s[0] - ugv_q[0], quad_s[1], ax, jx])
    xi_y = np.array([quad_s[2] - ugv_q[1], quad_s[3], ay, jy])
    return xi_x, xi_y
