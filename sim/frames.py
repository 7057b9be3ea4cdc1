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


def enu_to_ned(vec_enu: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) ENU -> NED: swap the horizontal axes, negate the vertical one."""
    v = np.asarray(vec_enu, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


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
