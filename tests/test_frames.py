"""tandem.comms.frames: paper frame (z up, FLU body) ↔ MAVLink NED/FRD, and NED ↔ geodetic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tandem.comms import frames
from tandem.comms.frames import (
    EARTH_RADIUS_M,
    global_to_ned,
    ned_to_global,
    ned_to_paper_euler,
    ned_to_paper_position,
    ned_to_paper_rates,
    ned_to_paper_ugv_pose,
    ned_to_paper_velocity,
    paper_to_ned_euler,
    paper_to_ned_position,
    paper_to_ned_rates,
    paper_to_ned_ugv_pose,
    paper_to_ned_velocity,
    wrap_pi,
)

HOME = (43.4723, -80.5449, 330.0)  # deg, deg, m (Waterloo)

coord_m = st.floats(-1e6, 1e6, allow_nan=False)
angle_rad = st.floats(-10.0, 10.0, allow_nan=False)
small_angle_rad = st.floats(-1.5, 1.5, allow_nan=False)  # pitch within (−π/2, π/2)
local_m = st.floats(-1000.0, 1000.0, allow_nan=False)


def _angle_close(a: float, b: float, tol: float = 1e-12) -> bool:
    return abs(wrap_pi(a - b)) <= tol


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-world rotation for ZYX Euler angles (same convention both sides)."""
    return _rz(yaw) @ _ry(pitch) @ _rx(roll)


# --- specific values ---------------------------------------------------------


def test_public_names_are_exported():
    for name in frames.__all__:
        assert hasattr(frames, name)


def test_paper_x_is_north():
    assert paper_to_ned_position(1.0, 0.0, 0.0) == (1.0, 0.0, 0.0)


def test_paper_y_is_west():
    north, east, down = paper_to_ned_position(0.0, 1.0, 0.0)
    assert (north, east, down) == (0.0, -1.0, 0.0)


def test_paper_z_up_is_negative_down():
    assert paper_to_ned_position(0.0, 0.0, 5.0) == (0.0, 0.0, -5.0)


def test_velocities_map_like_positions():
    assert paper_to_ned_velocity(1.0, 2.0, 3.0) == (1.0, -2.0, -3.0)


def test_paper_yaw_plus_90_deg_faces_west():
    roll, pitch, yaw = paper_to_ned_euler(0.0, 0.0, math.radians(90.0))
    assert (roll, pitch) == (0.0, -0.0)
    assert yaw == pytest.approx(math.radians(-90.0))


def test_positive_paper_pitch_noses_down_in_ned():
    # ẍ = u1 sin θ: θ > 0 accelerates towards +x = north, i.e. nose down: NED pitch < 0.
    _, pitch, _ = paper_to_ned_euler(0.0, 0.1, 0.0)
    assert pitch == -0.1


def test_rates_signs():
    assert paper_to_ned_rates(0.1, 0.2, 0.3) == (0.1, -0.2, -0.3)


def test_yaw_wrap_is_half_open():
    assert wrap_pi(math.pi) == math.pi
    assert wrap_pi(-math.pi) == math.pi
    assert paper_to_ned_euler(0.0, 0.0, math.pi)[2] == math.pi
    assert paper_to_ned_euler(0.0, 0.0, 3 * math.pi / 2)[2] == pytest.approx(math.pi / 2)


def test_ugv_pose():
    north, east, yaw = paper_to_ned_ugv_pose(0.0, 1.0, math.radians(45.0))
    assert (north, east) == (0.0, -1.0)
    assert yaw == pytest.approx(math.radians(-45.0))


# --- the rotation is what it claims to be --------------------------------------


@given(small_angle_rad, small_angle_rad, angle_rad)
def test_euler_mapping_is_rotation_pi_about_x(phi, theta, psi):
    """R_ned(roll, pitch, yaw) = Rx(π) · R_paper(φ, θ, ψ) · Rx(π) (world and body both flipped)."""
    flip = np.diag([1.0, -1.0, -1.0])  # Rx(π)
    expected = flip @ _zyx(phi, theta, psi) @ flip
    got = _zyx(*paper_to_ned_euler(phi, theta, psi))
    np.testing.assert_allclose(got, expected, atol=1e-12)


@given(coord_m, coord_m, coord_m)
def test_position_mapping_is_rotation_pi_about_x(x, y, z):
    flip = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_array_equal(paper_to_ned_position(x, y, z), flip @ np.array([x, y, z]))


# --- round trips ---------------------------------------------------------------


@given(coord_m, coord_m, coord_m)
def test_position_round_trip(x, y, z):
    assert ned_to_paper_position(*paper_to_ned_position(x, y, z)) == (x, y, z)
    assert paper_to_ned_position(*ned_to_paper_position(x, y, z)) == (x, y, z)


@given(coord_m, coord_m, coord_m)
def test_velocity_round_trip(vx, vy, vz):
    assert ned_to_paper_velocity(*paper_to_ned_velocity(vx, vy, vz)) == (vx, vy, vz)
    assert paper_to_ned_velocity(*ned_to_paper_velocity(vx, vy, vz)) == (vx, vy, vz)


@given(angle_rad, angle_rad, angle_rad)
def test_rates_round_trip(p, q, r):
    assert ned_to_paper_rates(*paper_to_ned_rates(p, q, r)) == (p, q, r)
    assert paper_to_ned_rates(*ned_to_paper_rates(p, q, r)) == (p, q, r)


@given(angle_rad, angle_rad, angle_rad)
def test_euler_round_trip(phi, theta, psi):
    phi2, theta2, psi2 = ned_to_paper_euler(*paper_to_ned_euler(phi, theta, psi))
    assert (phi2, theta2) == (phi, theta)
    assert _angle_close(psi2, psi)
    assert -math.pi < psi2 <= math.pi


@given(angle_rad, angle_rad, st.floats(-math.pi, math.pi, exclude_min=True))
def test_euler_round_trip_from_ned_is_exact_for_wrapped_yaw(roll, pitch, yaw):
    assert paper_to_ned_euler(*ned_to_paper_euler(roll, pitch, yaw)) == pytest.approx(
        (roll, pitch, yaw), abs=1e-15
    )


@given(coord_m, coord_m, angle_rad)
def test_ugv_round_trip(x, y, heading):
    x2, y2, heading2 = ned_to_paper_ugv_pose(*paper_to_ned_ugv_pose(x, y, heading))
    assert (x2, y2) == (x, y)
    assert _angle_close(heading2, heading)


@given(angle_rad)
def test_wrap_range(a):
    w = wrap_pi(a)
    assert -math.pi < w <= math.pi
    assert _angle_close(w, a)


# --- geodetic ------------------------------------------------------------------


def test_one_metre_north_in_degrees_of_latitude():
    lat, lon, alt = ned_to_global(1.0, 0.0, 0.0, *HOME)
    dlat = lat - HOME[0]
    assert dlat == pytest.approx(math.degrees(1.0 / EARTH_RADIUS_M), rel=1e-9)
    assert dlat == pytest.approx(8.99e-6, rel=1e-3)  # 8.983e-6 deg on the 6378137 m sphere
    assert lon == HOME[1]
    assert alt == HOME[2]


def test_one_metre_east_scales_with_cos_latitude():
    _, lon, _ = ned_to_global(0.0, 1.0, 0.0, *HOME)
    expected = math.degrees(1.0 / (EARTH_RADIUS_M * math.cos(math.radians(HOME[0]))))
    assert lon - HOME[1] == pytest.approx(expected, rel=1e-9)


def test_down_is_minus_altitude():
    assert ned_to_global(0.0, 0.0, -5.0, *HOME)[2] == pytest.approx(335.0)


@given(local_m, local_m, local_m)
def test_global_round_trip_under_a_millimetre_over_a_kilometre(north, east, down):
    back = global_to_ned(*ned_to_global(north, east, down, *HOME), *HOME)
    assert back == pytest.approx((north, east, down), abs=1e-6)


@given(st.floats(-89.0, 89.0), st.floats(-180.0, 180.0), local_m, local_m)
def test_global_round_trip_anywhere(lat0, lon0, north, east):
    lat, lon, _ = ned_to_global(north, east, 0.0, lat0, lon0, 0.0)
    assert -180.0 < lon <= 180.0
    back = global_to_ned(lat, lon, 0.0, lat0, lon0, 0.0)
    assert back[:2] == pytest.approx((north, east), abs=1e-6)


def test_flat_earth_error_against_great_circle_is_small():
    """A model check, not a tautology: 1 km north/east vs the haversine distance."""
    lat, lon, _ = ned_to_global(1000.0, 1000.0, 0.0, *HOME)
    p1, p2 = math.radians(HOME[0]), math.radians(lat)
    dp, dl = p2 - p1, math.radians(lon - HOME[1])
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    d_m = 2 * EARTH_RADIUS_M * math.asin(math.sqrt(h))
    assert d_m == pytest.approx(math.hypot(1000.0, 1000.0), rel=1e-4)
