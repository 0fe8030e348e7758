"""The one place where the paper's frame meets MAVLink's NED.

Paper side (sections II-A and II-B): the inertial frame (x, y, z) has z **up**
(z̈ = u1 cos φ cos θ − g); the quadrotor body frame is forward-left-up (FLU),
with ZYX Euler angles (ψ yaw about z, θ pitch about y, φ roll about x), so that
ẍ = u1 sin θ and ÿ = −u1 sin φ as in model (1). The UGV pose is (X, Y, θ) with
θ the heading measured from +X towards +Y (model (6)).

MAVLink side: LOCAL_POSITION_NED is north-east-down, the body frame is
forward-right-down (FRD), Euler angles are ZYX (roll, pitch, yaw), yaw from
north towards east.

The two are related by a rotation of π about the x axis (the same for the
inertial and the body frame):

    north = x,   east = −y,   down = −z       (positions, and velocities alike)
    roll_ned = φ,   pitch_ned = −θ,   yaw_ned = −ψ  (wrapped to (−π, π])
    p = φ̇,   q = −θ̇,   r = −ψ̇
    UGV: north = X,   east = −Y,   yaw_ned = −heading

Rates: the paper's model treats the Euler-angle rates (φ̇, θ̇, ψ̇) as the body
rates (small-angle use); we report them as MAVLink's rollspeed, pitchspeed and
yawspeed with the signs above. This is exact for the Euler-rate vector and only
approximate (to first order in φ, θ) for the true FRD body rates.

Geodetic (`ned_to_global`, `global_to_ned`, the home `DEFAULT_HOME`): re-exported from
`tandem.vehicles.geodesy`, where the flat-earth model is described.

All functions are pure: floats in, tuples of floats out.
"""

from __future__ import annotations

import math

from tandem.vehicles.geodesy import DEFAULT_HOME, EARTH_RADIUS_M, global_to_ned, ned_to_global

__all__ = [
    "DEFAULT_HOME",
    "EARTH_RADIUS_M",
    "global_to_ned",
    "ned_to_global",
    "ned_to_paper_euler",
    "ned_to_paper_position",
    "ned_to_paper_rates",
    "ned_to_paper_ugv_pose",
    "ned_to_paper_velocity",
    "paper_to_ned_euler",
    "paper_to_ned_position",
    "paper_to_ned_rates",
    "paper_to_ned_ugv_pose",
    "paper_to_ned_velocity",
    "wrap_pi",
]


def wrap_pi(angle_rad: float) -> float:
    """The angle wrapped to (−π, π] (rad in, rad out)."""
    w = math.remainder(angle_rad, math.tau)
    if w <= -math.pi:
        w += math.tau
    return w


# --- positions and velocities ----------------------------------------------


def paper_to_ned_position(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """Paper inertial (x, y, z up) in m → NED (north_m, east_m, down_m).

    north = x, east = −y, down = −z.
    """
    return x_m, -y_m, -z_m


def ned_to_paper_position(
    north_m: float, east_m: float, down_m: float
) -> tuple[float, float, float]:
    """NED (north_m, east_m, down_m) → paper inertial (x_m, y_m, z_m), z up.

    x = north, y = −east, z = −down.
    """
    return north_m, -east_m, -down_m


def paper_to_ned_velocity(
    vx_m_s: float, vy_m_s: float, vz_m_s: float
) -> tuple[float, float, float]:
    """Paper inertial velocity (ẋ, ẏ, ż up) in m/s → NED (vn_m_s, ve_m_s, vd_m_s).

    vn = ẋ, ve = −ẏ, vd = −ż.
    """
    return vx_m_s, -vy_m_s, -vz_m_s


def ned_to_paper_velocity(
    vn_m_s: float, ve_m_s: float, vd_m_s: float
) -> tuple[float, float, float]:
    """NED velocity (vn_m_s, ve_m_s, vd_m_s) → paper inertial (ẋ, ẏ, ż) in m/s, z up.

    ẋ = vn, ẏ = −ve, ż = −vd.
    """
    return vn_m_s, -ve_m_s, -vd_m_s


# --- attitude --------------------------------------------------------------


def paper_to_ned_euler(
    phi_rad: float, theta_rad: float, psi_rad: float
) -> tuple[float, float, float]:
    """Paper ZYX Euler angles of the FLU body (φ, θ, ψ) → NED/FRD (roll, pitch, yaw) in rad.

    roll = φ, pitch = −θ, yaw = −ψ wrapped to (−π, π]. Roll and pitch are passed
    through unwrapped (the paper's small angles).
    """
    return phi_rad, -theta_rad, wrap_pi(-psi_rad)


def ned_to_paper_euler(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float]:
    """NED/FRD ZYX Euler angles (roll, pitch, yaw) → paper FLU (φ, θ, ψ) in rad.

    φ = roll, θ = −pitch, ψ = −yaw wrapped to (−π, π] (the paper's ψ is not
    wrapped by its controller; unwrap on the paper side if continuity matters).
    """
    return roll_rad, -pitch_rad, wrap_pi(-yaw_rad)


def paper_to_ned_rates(
    phi_dot_rad_s: float, theta_dot_rad_s: float, psi_dot_rad_s: float
) -> tuple[float, float, float]:
    """Paper Euler-angle rates (φ̇, θ̇, ψ̇) in rad/s → MAVLink (rollspeed, pitchspeed, yawspeed).

    p = φ̇, q = −θ̇, r = −ψ̇: the Euler-angle rates are reported as the body
    rates, as the paper's model treats them (small angles).
    """
    return phi_dot_rad_s, -theta_dot_rad_s, -psi_dot_rad_s


def ned_to_paper_rates(
    rollspeed_rad_s: float, pitchspeed_rad_s: float, yawspeed_rad_s: float
) -> tuple[float, float, float]:
    """MAVLink (rollspeed, pitchspeed, yawspeed) in rad/s → paper (φ̇, θ̇, ψ̇) in rad/s.

    φ̇ = p, θ̇ = −q, ψ̇ = −r (small-angle identification of body and Euler rates).
    """
    return rollspeed_rad_s, -pitchspeed_rad_s, -yawspeed_rad_s


# --- UGV -------------------------------------------------------------------


def paper_to_ned_ugv_pose(x_m: float, y_m: float, heading_rad: float) -> tuple[float, float, float]:
    """Paper UGV pose (X, Y, heading from +X towards +Y) → NED (north_m, east_m, yaw_rad).

    north = X, east = −Y, yaw = −heading wrapped to (−π, π].
    """
    return x_m, -y_m, wrap_pi(-heading_rad)


def ned_to_paper_ugv_pose(
    north_m: float, east_m: float, yaw_rad: float
) -> tuple[float, float, float]:
    """NED UGV pose (north_m, east_m, yaw_rad) → paper (X_m, Y_m, heading_rad).

    X = north, Y = −east, heading = −yaw wrapped to (−π, π].
    """
    return north_m, -east_m, wrap_pi(-yaw_rad)
