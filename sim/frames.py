"""Units and frames: the one module that owns every conversion.

Conventions used everywhere in trajcast:

- SI units; models and the API use a local ENU frame (x east, y north, z up), metres, seconds.
- NED (x north, y east, z down) exists only at the MAVLink boundary.
- Geodetic coordinates are WGS-84.

Anything that converts feet, knots, or swaps ENU and NED does it through this module.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

M_PER_FT = 0.3048  # exact, international foot
FT_PER_M = 1.0 / M_PER_FT
M_S_PER_KNOT = 1852.0 / 3600.0  # exact, international knot
KNOT_PER_M_S = 1.0 / M_S_PER_KNOT


def m_to_ft(value_m: float) -> float:
    return value_m * FT_PER_M


def ft_to_m(value_ft: float) -> float:
    return value_ft * M_PER_FT


def knots_to_m_s(value_kn: float) -> float:
    return float(value_kn) * M_S_PER_KNOT


def m_s_to_knots(value_m_s: float) -> float:
    return float(value_m_s) * KNOT_PER_M_S


_SWAP = np.array([1, 0, 2])
_FLIP = np.array([1.0, 1.0, -1.0])


def enu_to_ned(vec_enu: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) ENU -> NED: swap the horizontal axes, negate the vertical one."""
    v = np.asarray(vec_enu, dtype=float)
    return v[..., _SWAP] * _FLIP  # a copy, as np.stack made it; a third of its time (hot in the bridge)


def ned_to_enu(vec_ned: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) NED -> ENU; the same swap, it is its own inverse."""
    return enu_to_ned(vec_ned)


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)  # in [-pi, pi]
    return math.pi if wrapped == -math.pi else wrapped


def wrap_angle_array_rad(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Vectorised :func:`wrap_angle_rad`, result in (-pi, pi]."""
    a = np.asarray(angle_rad, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def yaw_ned_to_enu_rad(yaw_ned_rad: ArrayLike) -> NDArray[np.float64]:
    """Heading NED (from north, clockwise, as MAVLink and PX4 log it) -> yaw ENU (from east,
    counter-clockwise): ``pi/2 - yaw``, wrapped to (-pi, pi]. Elementwise; NaN stays NaN."""
    return wrap_angle_array_rad(np.pi / 2.0 - np.asarray(yaw_ned_rad, dtype=float))


def yaw_enu_to_ned_rad(yaw_enu_rad: ArrayLike) -> NDArray[np.float64]:
    """Yaw ENU -> heading NED; the same reflection, it is its own inverse."""
    return yaw_ned_to_enu_rad(yaw_enu_rad)


def heading_frame_to_ned(vec_frd: ArrayLike, heading_ned_rad: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) forward, right, down in a frame turned by the heading (yaw only: MAVLink's
    MAV_FRAME_BODY_NED / BODY_OFFSET_NED as PX4 reads them) -> NED. ``heading_ned_rad`` (...,)
    from north, clockwise."""
    v = np.asarray(vec_frd, dtype=float)
    h = np.asarray(heading_ned_rad, dtype=float)
    c, s = np.cos(h), np.sin(h)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


# --- attitude: ENU / body FLU (the simulator) <-> NED / body FRD (MAVLink) ------------------------


def attitude_enu_to_ned_rad(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> tuple[NDArray[np.float64], ...]:
    """ZYX Euler angles of a body FLU in ENU -> the same attitude as FRD in NED (what ATTITUDE
    carries): roll is unchanged, pitch changes sign, yaw becomes the heading pi/2 - yaw. Its own
    inverse. Angular rates convert with the same signs (p, -q, -r)."""
    return np.asarray(roll_rad, dtype=float), -np.asarray(pitch_rad, dtype=float), yaw_ned_to_enu_rad(yaw_rad)


# --- geodetic (WGS-84) <-> ECEF <-> local ENU -------------------------------------------------------

WGS84_A_M = 6378137.0  # semi-major axis
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared


def geodetic_to_ecef_m(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> NDArray[np.float64]:
    """WGS-84 latitude, longitude (degrees) and height above the ellipsoid (m) -> ECEF (..., 3) m."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(alt_m, dtype=float)
    sin_lat = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)  # prime vertical radius of curvature
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sin_lat
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(ecef_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """ECEF (..., 3) m -> (lat_deg, lon_deg, alt_m) on WGS-84; Bowring's closed form refined by two
    fixed-point iterations (far below a millimetre from the ground to orbit)."""
    p_ecef = np.asarray(ecef_m, dtype=float)
    x, y, z = p_ecef[..., 0], p_ecef[..., 1], p_ecef[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    theta = np.arctan2(z * WGS84_A_M, p * WGS84_B_M)
    lat = np.arctan2(z + _EP2 * WGS84_B_M * np.sin(theta) ** 3, p - WGS84_E2 * WGS84_A_M * np.cos(theta) ** 3)
    for _ in range(2):
        h = _height_m(p, z, lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    h = _height_m(p, z, lat)
    return np.degrees(lat), np.degrees(lon), h


def _height_m(p: NDArray[np.float64], z: NDArray[np.float64], lat: NDArray[np.float64]) -> NDArray[np.float64]:
    """Height above the ellipsoid of a point at distance p from the axis and z from the equator,
    at latitude lat; well conditioned at every latitude, the poles included."""
    s, c = np.sin(lat), np.cos(lat)
    return p * c + z * s - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * s**2)


def enu_rotation(lat0_deg: float, lon0_deg: float) -> NDArray[np.float64]:
    """(3, 3) rows: the east, north and up unit vectors at (lat0, lon0) in ECEF."""
    lat, lon = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


# A latitude and longitude both within this of zero: what ArduPilot and PX4 send before a GPS fix.
NULL_ISLAND_DEG = 1e-6


def geodetic_problem(lat_deg: float, lon_deg: float, alt_m: float) -> str | None:
    """Why a WGS-84 position cannot anchor a frame (not finite, out of range, or 0/0, the
    "no fix yet" value autopilots send), or None when it can."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m)):
        return f"not finite (lat {lat_deg}, lon {lon_deg}, alt {alt_m})"
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        return f"out of the WGS-84 range (lat {lat_deg:.7f}, lon {lon_deg:.7f})"
    if abs(lat_deg) < NULL_ISLAND_DEG and abs(lon_deg) < NULL_ISLAND_DEG:
        return "lat = lon = 0, what an autopilot sends before a GPS fix"
    if not -1.0e4 <= alt_m <= 1.0e5:
        return f"altitude {alt_m:.1f} m is not near the Earth's surface"
    return None


class LocalFrame:
    """A local ENU tangent frame at a WGS-84 reference point; exact both ways (through ECEF)."""

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0 and math.isfinite(alt_m)):
            raise ValueError(f"reference point out of range: lat {lat_deg}, lon {lon_deg}, alt {alt_m}")
        self.lat_deg, self.lon_deg, self.alt_m = float(lat_deg), float(lon_deg), float(alt_m)
        self._origin = geodetic_to_ecef_m(lat_deg, lon_deg, alt_m)
        self._rot = enu_rotation(lat_deg, lon_deg)

    def to_enu_m(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> NDArray[np.float64]:
        """Geodetic -> (..., 3) ENU metres from the reference point."""
        return (geodetic_to_ecef_m(lat_deg, lon_deg, alt_m) - self._origin) @ self._rot.T

    def to_geodetic(self, pos_enu_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(..., 3) ENU metres -> (lat_deg, lon_deg, alt_m)."""
        return ecef_to_geodetic(np.asarray(pos_enu_m, dtype=float) @ self._rot + self._origin)

    def __repr__(self) -> str:
        return f"LocalFrame(lat_deg={self.lat_deg}, lon_deg={self.lon_deg}, alt_m={self.alt_m})"
