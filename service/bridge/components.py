"""What speaks MAVLink but is not a vehicle: ground stations, companion computers, gimbals, cameras.

A system's HEARTBEAT says what it is (``type``, a MAV_TYPE) and who flies it (``autopilot``, a
MAV_AUTOPILOT). A component is a vehicle unless its autopilot is MAV_AUTOPILOT_INVALID (what ground
stations, companion computers and peripherals send) or its type is one of :data:`NON_VEHICLE_TYPES`.
Before its first HEARTBEAT nothing is known: it counts as a vehicle (telemetry without a HEARTBEAT is
what a vehicle sends, link state ``no_heartbeat``), so nothing a vehicle sent is hidden.

Names come from pymavlink's own enums (``enums["MAV_TYPE"]``), not from a copied table.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

# MAV_TYPEs of things that are not vehicles. Looked up by name so that a dialect without one of them
# (an older pymavlink) simply has fewer.
_NON_VEHICLE_NAMES = (
    "MAV_TYPE_ANTENNA_TRACKER",
    "MAV_TYPE_GCS",
    "MAV_TYPE_ONBOARD_CONTROLLER",
    "MAV_TYPE_GIMBAL",
    "MAV_TYPE_ADSB",
    "MAV_TYPE_CAMERA",
    "MAV_TYPE_CHARGING_STATION",
    "MAV_TYPE_FLARM",
    "MAV_TYPE_SERVO",
    "MAV_TYPE_ODID",
    "MAV_TYPE_BATTERY",
    "MAV_TYPE_PARACHUTE",
    "MAV_TYPE_LOG",
    "MAV_TYPE_OSD",
    "MAV_TYPE_IMU",
    "MAV_TYPE_GPS",
    "MAV_TYPE_WINCH",
    "MAV_TYPE_ILLUMINATOR",
)
NON_VEHICLE_TYPES: frozenset[int] = frozenset(int(getattr(mavlink, n)) for n in _NON_VEHICLE_NAMES if hasattr(mavlink, n))
_NON_VEHICLE_ARRAY = np.array(sorted(NON_VEHICLE_TYPES), dtype=np.float64)


class ComponentKind(enum.Enum):
    """What a MAVLink component is, from its HEARTBEAT."""

    VEHICLE = "vehicle"
    UNKNOWN = "unknown"  # no HEARTBEAT yet: treated as a vehicle
    GROUND_STATION = "ground_station"
    COMPANION = "companion"  # MAV_TYPE_ONBOARD_CONTROLLER
    GIMBAL = "gimbal"
    CAMERA = "camera"
    ADSB = "adsb"
    OTHER = "other"  # another non-vehicle type, or a vehicle type with MAV_AUTOPILOT_INVALID


_KIND_OF_TYPE = {
    mavlink.MAV_TYPE_GCS: ComponentKind.GROUND_STATION,
    mavlink.MAV_TYPE_ONBOARD_CONTROLLER: ComponentKind.COMPANION,
    mavlink.MAV_TYPE_GIMBAL: ComponentKind.GIMBAL,
    mavlink.MAV_TYPE_CAMERA: ComponentKind.CAMERA,
    mavlink.MAV_TYPE_ADSB: ComponentKind.ADSB,
}


def vehicle_mask(mav_type: NDArray[np.float64], autopilot: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Which components are vehicles, from their HEARTBEAT's type and autopilot (NaN: none yet, a vehicle)."""
    heard = ~np.isnan(mav_type)
    not_vehicle = heard & ((autopilot == mavlink.MAV_AUTOPILOT_INVALID) | np.isin(mav_type, _NON_VEHICLE_ARRAY))
    return ~not_vehicle


def kind_of(mav_type: float, autopilot: float) -> ComponentKind:
    """One component's kind (NaN type: no HEARTBEAT yet)."""
    if np.isnan(mav_type):
        return ComponentKind.UNKNOWN
    t = int(mav_type)
    if t in _KIND_OF_TYPE:
        return _KIND_OF_TYPE[t]
    if t in NON_VEHICLE_TYPES or int(autopilot) == mavlink.MAV_AUTOPILOT_INVALID:
        return ComponentKind.OTHER
    return ComponentKind.VEHICLE


def enum_name(enum_name: str, value: float) -> str:
    """pymavlink's name of an enum value (``MAV_TYPE_GCS``), or the number when it has none."""
    if np.isnan(value):
        return "unknown"
    entry = mavlink.enums.get(enum_name, {}).get(int(value))
    return entry.name if entry is not None else str(int(value))


@dataclass(frozen=True)
class ComponentInfo:
    """A MAVLink component that is not a vehicle, as the service lists it."""

    uid: str
    sysid: int
    compid: int
    address: str
    kind: ComponentKind
    mav_type: str  # pymavlink's MAV_TYPE name
    autopilot: str  # pymavlink's MAV_AUTOPILOT name
    last_heartbeat_age_s: float | None
    messages: int
