"""The live vehicles as ASTM F3411-22a Remote ID flights (the ``uas-standards`` v22a types).

What each field is filled from (a field trajcast cannot know is given F3411's "unknown" value, or
left out where the standard makes it optional):

- ``id``: the vehicle's id, F3411's forbidden characters escaped (:func:`rid_flight_id`).
- ``aircraft_type``: its HEARTBEAT's MAV_TYPE (:func:`aircraft_type`; multirotors are "Helicopter").
- ``current_state.timestamp``: the time of its newest position sample (the vehicle's own boot clock
  mapped onto the service clock by the bridge), in UTC through :class:`~service.utm.reference.UtcClock`.
  ``timestamp_accuracy``: :data:`TIMESTAMP_ACCURACY_S`.
- ``position.lat``/``lng``: its position in the shared ENU frame through the service's
  :class:`~sim.frames.GeoReference` (pymap3d, exact ellipsoid). ``alt``: height above the WGS-84
  ellipsoid, AMSL plus the geoid undulation. While the undulation is unknown (no setting, no GPS
  receiver that reports ``alt_ellipsoid``) ``alt`` is -1000, F3411's "unknown", and ``accuracy_v``
  "VAUnknown": an AMSL altitude is never passed off as an ellipsoid height. ``height``: above the
  takeoff location (its HOME_POSITION, which PX4 and ArduPilot set where they arm), known either way.
  ``pressure_altitude``: -1000 (trajcast reads no barometric altitude). ``extrapolated``: false, the
  positions are the vehicle's own estimates as sent.
- ``accuracy_h``, ``accuracy_v``, ``speed_accuracy``: its GPS receiver's own figures (GPS_RAW_INT
  ``h_acc``, ``v_acc``, ``vel_acc``, 1-sigma) taken to the 95 % bounds F3411's classes are (ADS-B NACp,
  GVA): 2.448 sigma horizontally (a circular 2-D normal), 1.960 sigma vertically and for speed; the
  "unknown" class when the receiver sends none.
- ``track`` (degrees clockwise from true north), ``speed`` (horizontal), ``vertical_speed``: its
  velocity; ``track`` is 361 (unknown) when the vehicle is not moving horizontally, slower than its
  95 % speed uncertainty or F3411's 0.25 m/s speed resolution.
- ``operational_status``: "Emergency" for HEARTBEAT system_status EMERGENCY or FLIGHT_TERMINATION;
  else "Airborne" or "Ground" by EXTENDED_SYS_STATE's landed state; "Undeclared" when it sends none.
- ``recent_positions`` (with ``recent_positions_duration``): its track resampled every
  :data:`RECENT_STEP_S` over that many seconds, those inside the area and the ones either side of
  each entry or exit (F3411 allows those transitional positions).
- ``simulated``: left out: nothing a MAVLink vehicle sends says whether it is real.

Listed are the vehicles in flight (armed, or a landed state of in the air, taking off or landing)
whose position, or a recent position asked for, is inside the area; a disarmed vehicle on the
ground is not a flight (F3411 lists aircraft in flight).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np
from implicitdict import StringBasedDateTime
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink
from uas_standards.astm.f3411.v22a import api
from uas_standards.astm.f3411.v22a.api import HorizontalAccuracy, SpeedAccuracy, UAType, VerticalAccuracy
from uas_standards.astm.f3411.v22a.constants import (
    MaxAbsVerticalSpeed,
    MaxSpeed,
    MinSpeedResolution,
    NetMaxNearRealTimeDataPeriodSeconds,
    SpecialHeight,
    SpecialSpeed,
    SpecialTrackDirection,
    SpecialVerticalSpeed,
)

from service.bridge.view import VehicleInfo
from service.utm.area import Area
from service.utm.reference import UtcClock, service_reference
from sim.fleet.px4 import LandedState
from sim.frames import M_PER_NMI, AltitudeReference, GeoReference
from trajcast.errors import BridgeError

if TYPE_CHECKING:
    from service.state import Services

MAX_RECENT_S = float(NetMaxNearRealTimeDataPeriodSeconds)  # 60 s: F3411's near-real-time limit
RECENT_STEP_S = 1.0  # recent positions this far apart (F3411's minimum refresh rate is 1 Hz)
# The bridge's sample times are the vehicle's clock plus the smallest delay seen (the link's latency
# floor: milliseconds on a LAN, tens on a telemetry radio), and UTC is the host's (NTP: milliseconds):
# a 95 % bound of 0.1 s, F3411's resolution for this field, is an assumption on those links, not a measurement.
TIMESTAMP_ACCURACY_S = 0.1
H95_PER_SIGMA = math.sqrt(-2.0 * math.log(0.05))  # 2.448: the 95 % radius of a circular 2-D normal, per sigma
V95_PER_SIGMA = NormalDist().inv_cdf(0.975)  # 1.960: the 95 % two-sided bound of a 1-D normal, per sigma
UNKNOWN_ALT_M = float(SpecialHeight)  # -1000 m, F3411's "invalid, no value or unknown" altitude

# F3411's classes: a 95 % bound strictly below the limit (metres, m/s), finest first
_H_CLASSES = (
    (1.0, HorizontalAccuracy.HA1m),
    (3.0, HorizontalAccuracy.HA3m),
    (10.0, HorizontalAccuracy.HA10m),
    (30.0, HorizontalAccuracy.HA30m),
    (0.05 * M_PER_NMI, HorizontalAccuracy.HA005NM),
    (0.1 * M_PER_NMI, HorizontalAccuracy.HA01NM),
    (0.3 * M_PER_NMI, HorizontalAccuracy.HA03NM),
    (0.5 * M_PER_NMI, HorizontalAccuracy.HA05NM),
    (1.0 * M_PER_NMI, HorizontalAccuracy.HA1NM),
    (2.0 * M_PER_NMI, HorizontalAccuracy.HA2NM),
    (4.0 * M_PER_NMI, HorizontalAccuracy.HA4NM),
    (10.0 * M_PER_NMI, HorizontalAccuracy.HA10NM),
)
_V_CLASSES = (
    (1.0, VerticalAccuracy.VA1m),
    (3.0, VerticalAccuracy.VA3m),
    (10.0, VerticalAccuracy.VA10m),
    (25.0, VerticalAccuracy.VA25m),
    (45.0, VerticalAccuracy.VA45m),
    (150.0, VerticalAccuracy.VA150m),
)
_S_CLASSES = ((0.3, SpeedAccuracy.SA03mps), (1.0, SpeedAccuracy.SA1mps), (3.0, SpeedAccuracy.SA3mps), (10.0, SpeedAccuracy.SA10mps))

_MULTIROTORS = ("QUADROTOR", "COAXIAL", "HELICOPTER", "HEXAROTOR", "OCTOROTOR", "TRICOPTER", "DODECAROTOR", "DECAROTOR", "GENERIC_MULTIROTOR")
_VTOLS = ("VTOL_DUOROTOR", "VTOL_QUADROTOR", "VTOL_TILTROTOR", "VTOL_RESERVED2", "VTOL_RESERVED3", "VTOL_RESERVED4", "VTOL_RESERVED5")
_UA_TYPES: dict[str, UAType] = {
    **dict.fromkeys(_MULTIROTORS, UAType.Helicopter),
    **dict.fromkeys(_VTOLS, UAType.HybridLift),
    "GENERIC": UAType.NotDeclared,
    "FIXED_WING": UAType.Aeroplane,
    "AIRSHIP": UAType.Airship,
    "FREE_BALLOON": UAType.FreeBalloon,
    "ROCKET": UAType.Rocket,
    "FLAPPING_WING": UAType.Ornithopter,
    "KITE": UAType.Kite,
    "PARAFOIL": UAType.FreeFallOrParachute,
    "PARACHUTE": UAType.FreeFallOrParachute,
}
UA_TYPE_BY_MAV_TYPE: dict[int, UAType] = {int(getattr(mavlink, f"MAV_TYPE_{name}")): t for name, t in _UA_TYPES.items() if hasattr(mavlink, f"MAV_TYPE_{name}")}
EMERGENCY_STATES = frozenset({mavlink.MAV_STATE_EMERGENCY, mavlink.MAV_STATE_FLIGHT_TERMINATION})
AIRBORNE_STATES = frozenset({LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING})
FORBIDDEN_ID_CHARS = "\0\t\r\n#%/:?@[\\]~"  # F3411's, and "~", the escape character


def rid_flight_id(uid: str) -> str:
    """A vehicle id (``1:1@127.0.0.1:14550``) as a RIDFlightID: each character F3411 forbids (and the
    escape ``~`` itself) as ``~XX``, its hexadecimal code; one-to-one, so ids stay apart."""
    return "".join(f"~{ord(c):02X}" if c in FORBIDDEN_ID_CHARS else c for c in uid)


def _classify(bound: float | None, classes: Sequence[tuple[float, str]], worst: str, unknown: str) -> str:
    if bound is None or not math.isfinite(bound) or bound < 0.0:
        return unknown
    return next((c for limit, c in classes if bound < limit), worst)


def horizontal_accuracy(h_acc_m: float | None) -> HorizontalAccuracy:
    """F3411's horizontal accuracy class of a receiver's 1-sigma ``h_acc``."""
    bound = None if h_acc_m is None else h_acc_m * H95_PER_SIGMA
    return HorizontalAccuracy(_classify(bound, _H_CLASSES, HorizontalAccuracy.HA10NMPlus, HorizontalAccuracy.HAUnknown))


def vertical_accuracy(v_acc_m: float | None) -> VerticalAccuracy:
    """F3411's vertical accuracy class of a receiver's 1-sigma ``v_acc``."""
    bound = None if v_acc_m is None else v_acc_m * V95_PER_SIGMA
    return VerticalAccuracy(_classify(bound, _V_CLASSES, VerticalAccuracy.VA150mPlus, VerticalAccuracy.VAUnknown))


def speed_accuracy(vel_acc_m_s: float | None) -> SpeedAccuracy:
    """F3411's speed accuracy class of a receiver's 1-sigma ``vel_acc``."""
    bound = None if vel_acc_m_s is None else vel_acc_m_s * V95_PER_SIGMA
    return SpeedAccuracy(_classify(bound, _S_CLASSES, SpeedAccuracy.SA10mpsPlus, SpeedAccuracy.SAUnknown))


def aircraft_type(mav_type: int | None) -> UAType:
    """F3411's UA type of a MAV_TYPE: NotDeclared when unknown or generic, Other for the rest."""
    if mav_type is None:
        return UAType.NotDeclared
    return UA_TYPE_BY_MAV_TYPE.get(mav_type, UAType.Other)


def operational_status(v: VehicleInfo) -> api.RIDOperationalStatus:
    status = api.RIDOperationalStatus
    if v.system_status in EMERGENCY_STATES:
        return status.Emergency
    if v.landed_state in AIRBORNE_STATES:
        return status.Airborne
    if v.landed_state is LandedState.ON_GROUND:
        return status.Ground
    return status.Undeclared


def in_flight(v: VehicleInfo) -> bool:
    """Whether a vehicle is a flight F3411 lists: armed, or airborne by its landed state."""
    return v.armed or v.landed_state in AIRBORNE_STATES


def _time(clock: UtcClock, t_s: float) -> api.Time:
    return api.Time(value=StringBasedDateTime(clock.utc(t_s)))


def _positions(
    ref: GeoReference, v: VehicleInfo, pos_enu_m: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[api.RIDAircraftPosition]]:
    """(N, 3) shared ENU positions of a vehicle -> their latitudes, longitudes and RIDAircraftPositions."""
    lat, lng, amsl = (np.atleast_1d(a) for a in ref.to_geodetic(pos_enu_m, AltitudeReference.AMSL))
    n_m = ref.geoid_undulation_m
    acc_h = horizontal_accuracy(v.gps_h_acc_m)
    acc_v = vertical_accuracy(v.gps_v_acc_m) if n_m is not None else VerticalAccuracy.VAUnknown
    out = []
    for la, ln, h_amsl in zip(lat.tolist(), lng.tolist(), amsl.tolist(), strict=True):
        p = api.RIDAircraftPosition(
            lat=la,
            lng=ln,
            alt=h_amsl + n_m if n_m is not None else UNKNOWN_ALT_M,
            accuracy_h=acc_h,
            accuracy_v=acc_v,
            extrapolated=False,
            pressure_altitude=UNKNOWN_ALT_M,
        )
        if v.home_alt_amsl_m is not None:
            p.height = api.RIDHeight(distance=h_amsl - v.home_alt_amsl_m, reference=api.RIDHeightReference.TakeoffLocation)
        out.append(p)
    return lat, lng, out


def aircraft_state(v: VehicleInfo, position: api.RIDAircraftPosition, clock: UtcClock) -> api.RIDAircraftState:
    """A vehicle's current state (``v`` has a position)."""
    assert v.position_t_s is not None
    speed, track, climb = float(SpecialSpeed), float(SpecialTrackDirection), float(SpecialVerticalSpeed)
    s_acc = speed_accuracy(v.gps_vel_acc_m_s)
    if v.velocity_enu_m_s is not None and all(math.isfinite(c) for c in v.velocity_enu_m_s):
        east, north, up = v.velocity_enu_m_s
        ground = math.hypot(east, north)
        speed = min(ground, MaxSpeed)
        still_m_s = max(MinSpeedResolution, (v.gps_vel_acc_m_s or 0.0) * V95_PER_SIGMA)
        if ground >= still_m_s:
            track = math.degrees(math.atan2(east, north)) % 360.0
            track = 0.0 if track >= 360.0 else track
        climb = max(-MaxAbsVerticalSpeed, min(MaxAbsVerticalSpeed, up))
    else:
        s_acc = SpeedAccuracy.SAUnknown
    return api.RIDAircraftState(
        timestamp=_time(clock, v.position_t_s),
        timestamp_accuracy=TIMESTAMP_ACCURACY_S,
        operational_status=operational_status(v),
        position=position,
        track=track,
        speed=speed,
        speed_accuracy=s_acc,
        vertical_speed=climb,
    )


def _around(inside: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The points inside, and those next to one inside (an entry or exit)."""
    keep = inside.copy()
    keep[1:] |= inside[:-1]
    keep[:-1] |= inside[1:]
    return keep


def rid_flight(
    v: VehicleInfo, ref: GeoReference, clock: UtcClock, area: Area, recent: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
) -> api.RIDFlight | None:
    """A vehicle as a RIDFlight, or None when neither its position nor (given ``recent``: times and
    shared ENU positions, oldest first) a recent one is inside ``area``."""
    assert v.position_enu_m is not None
    lat, lng, [position] = _positions(ref, v, np.array([v.position_enu_m]))
    now_inside = bool(area.contains(lat, lng)[0])
    recent_positions: list[api.RIDRecentAircraftPosition] = []
    if recent is not None and recent[0].size:
        t_s, pos = recent
        r_lat, r_lng, positions = _positions(ref, v, pos)
        keep = _around(area.contains(r_lat, r_lng))
        recent_positions = [api.RIDRecentAircraftPosition(time=_time(clock, t), position=p) for t, p, k in zip(t_s.tolist(), positions, keep, strict=True) if k]
    if not now_inside and not recent_positions:
        return None
    flight = api.RIDFlight(
        id=rid_flight_id(v.uid),
        aircraft_type=aircraft_type(v.mav_type),
        current_state=aircraft_state(v, position, clock),
        recent_positions=recent_positions,
    )
    del flight["simulated"]  # unknown: not claimed either way
    return flight


def search_flights(services: Services, area: Area, recent_positions_duration_s: float = 0.0) -> api.GetFlightsResponse:
    """The flights in ``area`` now (and, with a duration, in its last that many seconds), as F3411's
    GetFlightsResponse. Raises NoReferenceError (409) only when there are vehicles to place and no
    geodetic reference."""
    bridge = services.bridge
    monotonic = bridge.clock if bridge is not None else time.monotonic
    clock = UtcClock(monotonic)
    now_s = monotonic()
    flights: list[api.RIDFlight] = []
    live = [v for v in services.vehicles() if v.position_enu_m is not None and v.invalid_reason is None and in_flight(v)]
    if live:
        ref = service_reference(services)
        for v in live:
            recent = None
            if recent_positions_duration_s > 0.0:
                try:
                    h = services.history(v.uid, recent_positions_duration_s, RECENT_STEP_S)
                    recent = (h.t_s, h.pos_enu_m)
                except BridgeError:  # gone, or unreadable since listed: no recent positions
                    recent = None
            flight = rid_flight(v, ref, clock, area, recent)
            if flight is not None:
                flights.append(flight)
    response = api.GetFlightsResponse(timestamp=_time(clock, now_s), flights=flights)
    del response["no_isas_present"]  # trajcast has no identification service areas to speak of
    return response
