"""Units and frames: the one module that owns every conversion.

Conventions used everywhere in trajcast:

- SI units; models and the API use a local ENU frame (x east, y north, z up), metres, seconds.
- NED (x north, y east, z down) exists only at the MAVLink boundary.
- Geodetic coordinates are WGS-84.

Anything that converts feet, knots, or swaps ENU and NED does it through this module.
"""

from __future__ import annotations

import enum
import math

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

M_PER_FT = 0.3048  # exact, international foot
FT_PER_M = 1.0 / M_PER_FT
M_PER_NMI = 1852.0  # exact, international nautical mile
M_S_PER_KNOT = M_PER_NMI / 3600.0  # exact, international knot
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
# pymap3d does the geodesy, on its exact WGS-84 ellipsoid (no flat-earth shortcut anywhere).

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
WGS84_A_M = float(WGS84.semimajor_axis)  # 6378137 m
WGS84_B_M = float(WGS84.semiminor_axis)


def geodetic_to_ecef_m(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> NDArray[np.float64]:
    """WGS-84 latitude, longitude (degrees) and height above the ellipsoid (m) -> ECEF (..., 3) m."""
    lat, lon, h = np.broadcast_arrays(np.asarray(lat_deg, dtype=float), np.asarray(lon_deg, dtype=float), np.asarray(alt_m, dtype=float))
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h, ell=WGS84, deg=True)
    return np.stack([np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(z, dtype=float)], axis=-1)


def ecef_to_geodetic(ecef_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """ECEF (..., 3) m -> (lat_deg, lon_deg, alt_m) on WGS-84, alt_m above the ellipsoid."""
    p = np.asarray(ecef_m, dtype=float)
    lat, lon, h = pymap3d.ecef2geodetic(p[..., 0], p[..., 1], p[..., 2], ell=WGS84, deg=True)
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float), np.asarray(h, dtype=float)


def enu_rotation(lat0_deg: float, lon0_deg: float) -> NDArray[np.float64]:
    """(3, 3) rows: the east, north and up unit vectors at (lat0, lon0) in ECEF (pymap3d's)."""
    rows = [pymap3d.enu2uvw(*axis, lat0_deg, lon0_deg, deg=True) for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
    return np.array(rows, dtype=float)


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


# --- altitude references and the service's geodetic reference ------------------------------------


class AltitudeReference(enum.StrEnum):
    """What an altitude is measured from. Only these two convert exactly; trajcast has no terrain
    model and no vehicle's home, so "above terrain" or "relative" altitudes are refused where a
    geodetic altitude is asked for."""

    WGS84 = "wgs84"  # height above the WGS-84 ellipsoid: F3548's "W84", GPS_RAW_INT.alt_ellipsoid
    AMSL = "amsl"  # above mean sea level (the geoid): GLOBAL_POSITION_INT.alt, HOME_POSITION.altitude


class GeoReferenceError(ValueError):
    """A geodetic conversion the reference cannot make (an ellipsoid height with no known geoid
    undulation)."""


class GeoReference:
    """The service's geodetic reference: a local ENU frame at a WGS-84 point, exact both ways.

    MAVLink's positions are AMSL; F3548's are WGS-84 ellipsoid heights. They differ by the geoid
    undulation N (ellipsoid height = AMSL + N), which only a model of the geoid or the GPS receiver
    knows: trajcast takes it from the settings or from the first vehicle whose GPS_RAW_INT carries
    ``alt_ellipsoid``, and treats it as constant over the service's area (the geoid's slope is a few
    centimetres a kilometre). Until it is known, ellipsoid heights are refused (GeoReferenceError).

    The ENU frame is the tangent frame at the reference's ellipsoid point, so its heights are exact
    ellipsoidal geometry when N was known as the reference was made; N learned later (:meth:`learn`)
    serves the WGS-84 heights, while the frame's geometry keeps the N it was made with (off by at most
    N * d / R horizontally, 1 cm at 1.4 km for N = 47 m).
    """

    def __init__(self, lat_deg: float, lon_deg: float, alt_amsl_m: float, geoid_undulation_m: float | None = None, source: str = "settings") -> None:
        if geoid_undulation_m is not None and not (math.isfinite(geoid_undulation_m) and abs(geoid_undulation_m) <= GEOID_UNDULATION_MAX_M):
            raise ValueError(f"geoid undulation {geoid_undulation_m} m is not one (the geoid lies within {GEOID_UNDULATION_MAX_M:g} m of the ellipsoid)")
        self._frame_n_m = 0.0 if geoid_undulation_m is None else float(geoid_undulation_m)
        self.frame = LocalFrame(lat_deg, lon_deg, alt_amsl_m + self._frame_n_m)  # ValueError when out of range
        self.lat_deg, self.lon_deg, self.alt_m = float(lat_deg), float(lon_deg), float(alt_amsl_m)  # alt_m: AMSL
        self.geoid_undulation_m = None if geoid_undulation_m is None else float(geoid_undulation_m)
        self.geoid_source = source if geoid_undulation_m is not None else None

    @property
    def alt_amsl_m(self) -> float:
        return self.alt_m

    @property
    def alt_wgs84_m(self) -> float | None:
        return None if self.geoid_undulation_m is None else self.alt_m + self.geoid_undulation_m

    def learn(self, geoid_undulation_m: float, source: str) -> bool:
        """Take a geoid undulation if none is known yet (True when taken)."""
        if self.geoid_undulation_m is not None or not (math.isfinite(geoid_undulation_m) and abs(geoid_undulation_m) <= GEOID_UNDULATION_MAX_M):
            return False
        self.geoid_undulation_m, self.geoid_source = float(geoid_undulation_m), source
        return True

    def _undulation(self) -> float:
        if self.geoid_undulation_m is None:
            raise GeoReferenceError(
                "WGS-84 ellipsoid heights need the geoid undulation, which is not known yet: set the service's "
                "geoid_undulation_m, or let a vehicle send GPS_RAW_INT with alt_ellipsoid"
            )
        return self.geoid_undulation_m

    def to_enu_m(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, reference: AltitudeReference = AltitudeReference.AMSL) -> NDArray[np.float64]:
        """Geodetic (altitude per ``reference``) -> (..., 3) ENU metres from the reference point."""
        alt = np.asarray(alt_m, dtype=float)
        h_m = alt + self._frame_n_m if reference is AltitudeReference.AMSL else alt - self._undulation() + self._frame_n_m
        return self.frame.to_enu_m(lat_deg, lon_deg, h_m)

    def to_geodetic(
        self, pos_enu_m: ArrayLike, reference: AltitudeReference = AltitudeReference.AMSL
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(..., 3) ENU metres -> (lat_deg, lon_deg, alt_m), alt_m per ``reference``."""
        lat, lon, h_m = self.frame.to_geodetic(pos_enu_m)
        amsl = h_m - self._frame_n_m
        return lat, lon, amsl if reference is AltitudeReference.AMSL else amsl + self._undulation()

    def convert_altitude(self, alt_m: ArrayLike, source: AltitudeReference, target: AltitudeReference) -> NDArray[np.float64]:
        """An altitude from one reference to the other (the constant undulation)."""
        alt = np.asarray(alt_m, dtype=float)
        if source is target:
            return alt
        return alt + self._undulation() if target is AltitudeReference.WGS84 else alt - self._undulation()

    def __repr__(self) -> str:
        return f"GeoReference(lat_deg={self.lat_deg}, lon_deg={self.lon_deg}, alt_amsl_m={self.alt_m}, geoid_undulation_m={self.geoid_undulation_m})"


GEOID_UNDULATION_MAX_M = 120.0  # EGM96 spans -107 m .. +86 m
