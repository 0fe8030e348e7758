"""Where the NED origin is on the Earth: the home point and the flat-earth projection.

`ned_to_global` is a flat-earth (equirectangular) projection about the home point on a
sphere of the WGS-84 equatorial radius 6378137 m. It is a model, not a geodesic: it is
self-consistent (round trips to well under 1 mm over 1 km). Against a great circle on its
own sphere it is within 1 mm for a 1 km offset due north or due east, and 5 cm short
(4e-5) for 1 km north plus 1 km east; against the WGS-84 ellipsoid it is off by up to
~0.3 % of the offset (a sphere is not the ellipsoid). On the wire, GLOBAL_POSITION_INT's
1e-7 deg steps are 1.1 cm north and 0.8 cm east at Waterloo.

Pure math (floats in, tuples of floats out), shared by the ground-station link
(`tandem.comms.frames` re-exports it) and the log's map messages
(`tandem.analysis.logformat.foxglove`), so both put a vehicle at the same place.
"""

from __future__ import annotations

import math

__all__ = ["DEFAULT_HOME", "EARTH_RADIUS_M", "global_to_ned", "ned_to_global"]

EARTH_RADIUS_M = 6378137.0  # m, WGS-84 equatorial radius (semi-major axis a)
# the NED origin's (lat_deg, lon_deg, alt_m AMSL): what ground stations (HOME_POSITION,
# GLOBAL_POSITION_INT) and Foxglove's map (LocationFix) are given
DEFAULT_HOME: tuple[float, float, float] = (43.4723, -80.5449, 330.0)  # Waterloo


def _wrap_rad(angle_rad: float) -> float:
    """The angle wrapped to (−π, π] (rad)."""
    w = math.remainder(angle_rad, math.tau)
    return w + math.tau if w <= -math.pi else w


def ned_to_global(
    north_m: float,
    east_m: float,
    down_m: float,
    home_lat_deg: float,
    home_lon_deg: float,
    home_alt_m: float,
) -> tuple[float, float, float]:
    """Local NED offset from home (m) → (lat_deg, lon_deg, alt_m), alt above the home datum.

    Flat-earth (equirectangular) about home on a sphere of radius 6378137 m:
    lat = lat0 + north/R, lon = lon0 + east/(R cos lat0), alt = alt0 − down.
    Longitude is wrapped to (−180, 180]. Undefined at the poles (cos lat0 = 0).
    """
    lat_deg = home_lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon_deg = home_lon_deg + math.degrees(
        east_m / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg)))
    )
    if not -180.0 < lon_deg <= 180.0:
        lon_deg = math.degrees(_wrap_rad(math.radians(lon_deg)))
    return lat_deg, lon_deg, home_alt_m - down_m


def global_to_ned(
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    home_lat_deg: float,
    home_lon_deg: float,
    home_alt_m: float,
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) → local NED offset from home (north_m, east_m, down_m).

    Inverse of `ned_to_global` (same flat-earth model); the longitude difference
    is taken the short way round the antimeridian.
    """
    north_m = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    dlon_rad = _wrap_rad(math.radians(lon_deg - home_lon_deg))
    east_m = dlon_rad * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return north_m, east_m, home_alt_m - alt_m
