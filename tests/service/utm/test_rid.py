"""The Remote ID mapping: a vehicle as an F3411-22a RIDFlight, each field from what the vehicle sent,
parsed back into the uas-standards types; the accuracy classes from the enums' own limits."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pymap3d
import pytest
from implicitdict import ImplicitDict
from pymavlink.dialects.v20 import common as mavlink
from uas_standards.astm.f3411.v22a.api import (
    HorizontalAccuracy,
    RIDFlight,
    RIDHeightReference,
    RIDOperationalStatus,
    SpeedAccuracy,
    UAType,
    VerticalAccuracy,
)

from service.bridge.view import LinkState, VehicleInfo
from service.schemas.rid import RIDFlightOut
from service.utm.area import parse_polygon, parse_view
from service.utm.reference import UtcClock
from service.utm.rid import (
    FORBIDDEN_ID_CHARS,
    UNKNOWN_ALT_M,
    aircraft_type,
    horizontal_accuracy,
    in_flight,
    operational_status,
    rid_flight,
    rid_flight_id,
    speed_accuracy,
    vertical_accuracy,
)
from sim.fleet.px4 import LandedState
from sim.frames import GeoReference
from tests.service.utm.conftest import limit_of

REF = (47.397742, 8.545594, 488.0)  # lat, lon, AMSL
N_M = 47.4  # geoid undulation near Zurich, m
SIGMA_95_H = math.sqrt(-2.0 * math.log(0.05))  # a circular 2-D normal's 95 % radius, per sigma
SIGMA_95_1D = 1.959963984540054
AROUND = parse_view("47.3900,8.5350,47.4050,8.5550")  # the reference, 1.6 km x 1.5 km


def vehicle(**changes: Any) -> VehicleInfo:
    base: dict[str, Any] = dict(
        uid="1:1@127.0.0.1:14550",
        sysid=1,
        compid=1,
        address="127.0.0.1:14550",
        vehicle_type="paper-quadrotor",
        link_state=LinkState.LIVE,
        armed=True,
        mode="MISSION",
        landed_state=LandedState.IN_AIR,
        mav_type=mavlink.MAV_TYPE_QUADROTOR,
        autopilot=mavlink.MAV_AUTOPILOT_PX4,
        position_enu_m=(120.0, -80.0, 30.0),
        velocity_enu_m_s=(3.0, 4.0, -0.5),
        position_t_s=1000.0,
        setpoint_enu_m=None,
        setpoint_velocity_enu_m_s=None,
        setpoint_yaw_rad=None,
        wind_enu_m_s=None,
        last_heartbeat_age_s=0.2,
        data_age_s=0.05,
        messages=100,
        reboots=0,
        out_of_order=0,
        position_source="local",
        gps_h_acc_m=0.8,
        gps_v_acc_m=1.2,
        gps_vel_acc_m_s=0.2,
        home_alt_amsl_m=REF[2],
        system_status=mavlink.MAV_STATE_ACTIVE,
    )
    base.update(changes)
    return VehicleInfo(**base)


def clock() -> UtcClock:
    return UtcClock(monotonic=lambda: 1000.0, wall=lambda: 1_750_000_000.0)  # service 1000 s = this UTC


def parsed(flight: RIDFlight) -> RIDFlight:
    """Through JSON and back into the uas-standards type, and through the response schema."""
    wire = json.loads(json.dumps(flight))
    RIDFlightOut.model_validate(wire)
    return ImplicitDict.parse(wire, RIDFlight)


@pytest.mark.parametrize(
    ("enum", "fn", "per_sigma"),
    [(HorizontalAccuracy, horizontal_accuracy, SIGMA_95_H), (VerticalAccuracy, vertical_accuracy, SIGMA_95_1D), (SpeedAccuracy, speed_accuracy, SIGMA_95_1D)],
)
def test_accuracy_classes_are_the_finest_whose_limit_holds_the_95_percent_bound(enum: Any, fn: Any, per_sigma: float) -> None:
    classes = sorted((limit_of(e.value), e) for e in enum if not e.value.endswith(("Plus", "Unknown")))
    unknown = next(e for e in enum if e.value.endswith("Unknown"))
    worst = next(e for e in enum if e.value.endswith("Plus"))
    for limit, cls in classes:
        assert fn(0.999 * limit / per_sigma) == cls, (limit, cls)
        coarser = next((c for lim, c in classes if lim > limit), worst)
        assert fn(1.001 * limit / per_sigma) == coarser, (limit, cls)
    assert fn(1e9) == worst
    assert fn(None) == fn(math.nan) == unknown


def test_the_simulated_receiver_figures_fall_in_the_3_m_and_1_m_s_classes() -> None:
    """The fleet's GPS says h_acc 0.8 m, v_acc 1.2 m, vel_acc 0.2 m/s (1-sigma): 1.96 m, 2.35 m, 0.39 m/s at 95 %."""
    assert horizontal_accuracy(0.8) == HorizontalAccuracy.HA3m
    assert vertical_accuracy(1.2) == VerticalAccuracy.VA3m
    assert speed_accuracy(0.2) == SpeedAccuracy.SA1mps


@pytest.mark.parametrize(
    ("mav_type", "ua_type"),
    [
        (mavlink.MAV_TYPE_QUADROTOR, UAType.Helicopter),
        (mavlink.MAV_TYPE_HEXAROTOR, UAType.Helicopter),
        (mavlink.MAV_TYPE_HELICOPTER, UAType.Helicopter),
        (mavlink.MAV_TYPE_FIXED_WING, UAType.Aeroplane),
        (mavlink.MAV_TYPE_VTOL_TILTROTOR, UAType.HybridLift),
        (mavlink.MAV_TYPE_AIRSHIP, UAType.Airship),
        (mavlink.MAV_TYPE_GENERIC, UAType.NotDeclared),
        (None, UAType.NotDeclared),
        (mavlink.MAV_TYPE_GROUND_ROVER, UAType.Other),
    ],
)
def test_aircraft_type_from_mav_type(mav_type: int | None, ua_type: UAType) -> None:
    assert aircraft_type(mav_type) == ua_type


def test_operational_status_and_what_counts_as_a_flight() -> None:
    assert operational_status(vehicle()) == RIDOperationalStatus.Airborne
    assert operational_status(vehicle(landed_state=LandedState.TAKEOFF)) == RIDOperationalStatus.Airborne
    assert operational_status(vehicle(landed_state=LandedState.ON_GROUND)) == RIDOperationalStatus.Ground
    assert operational_status(vehicle(landed_state=LandedState.UNDEFINED)) == RIDOperationalStatus.Undeclared
    assert operational_status(vehicle(system_status=mavlink.MAV_STATE_EMERGENCY)) == RIDOperationalStatus.Emergency
    assert operational_status(vehicle(system_status=mavlink.MAV_STATE_FLIGHT_TERMINATION, landed_state=LandedState.ON_GROUND)) == RIDOperationalStatus.Emergency
    assert in_flight(vehicle()) and in_flight(vehicle(armed=False)) and in_flight(vehicle(landed_state=LandedState.ON_GROUND))
    assert not in_flight(vehicle(armed=False, landed_state=LandedState.ON_GROUND))
    assert not in_flight(vehicle(armed=False, landed_state=LandedState.UNDEFINED))


def test_flight_ids_escape_what_f3411_forbids_and_stay_apart() -> None:
    uids = ["1:1@127.0.0.1:14550", "1:1@[::1]:14550", "a~3Ab", "a:b", "x#y%z/w?v\\u", "plain-id.1"]
    ids = [rid_flight_id(u) for u in uids]
    assert len(set(ids)) == len(ids)
    assert not any(c in i for i in ids for c in FORBIDDEN_ID_CHARS if c != "~")
    assert rid_flight_id("plain-id.1") == "plain-id.1"


def test_a_flight_has_the_vehicles_position_in_wgs84_with_its_ellipsoid_height() -> None:
    ref = GeoReference(*REF, geoid_undulation_m=N_M)
    v = vehicle()
    flight = parsed(rid_flight(v, ref, clock(), AROUND))
    state = flight.current_state
    # independently: pymap3d's ENU -> geodetic at the reference's ellipsoid point
    lat, lon, h = pymap3d.enu2geodetic(*v.position_enu_m, REF[0], REF[1], REF[2] + N_M, ell=pymap3d.Ellipsoid.from_name("wgs84"))
    assert state.position.lat == pytest.approx(float(lat), abs=1e-9)
    assert state.position.lng == pytest.approx(float(lon), abs=1e-9)
    assert state.position.alt == pytest.approx(float(h), abs=1e-6)
    assert state.position.height.reference == RIDHeightReference.TakeoffLocation
    assert state.position.height.distance == pytest.approx(float(h) - (REF[2] + N_M), abs=1e-6)
    assert state.position.pressure_altitude == UNKNOWN_ALT_M and state.position.extrapolated is False
    assert (state.position.accuracy_h, state.position.accuracy_v, state.speed_accuracy) == ("HA3m", "VA3m", "SA1mps")
    assert state.timestamp.value.datetime == datetime.fromtimestamp(1_750_000_000.0, tz=UTC)
    assert state.timestamp.value.endswith("Z") and state.timestamp_accuracy == pytest.approx(0.1)
    assert state.speed == pytest.approx(5.0) and state.vertical_speed == pytest.approx(-0.5)
    assert state.track == pytest.approx(math.degrees(math.atan2(3.0, 4.0)))  # east 3, north 4: 36.87 degrees
    assert flight.aircraft_type == UAType.Helicopter and state.operational_status == RIDOperationalStatus.Airborne
    assert flight.id == "1~3A1~40127.0.0.1~3A14550"
    assert "simulated" not in json.loads(json.dumps(rid_flight(v, ref, clock(), AROUND)))  # not claimed either way


def test_without_the_geoid_undulation_the_altitude_is_unknown_never_amsl() -> None:
    ref = GeoReference(*REF)  # undulation unknown
    state = parsed(rid_flight(vehicle(), ref, clock(), AROUND)).current_state
    assert state.position.alt == UNKNOWN_ALT_M and state.position.accuracy_v == VerticalAccuracy.VAUnknown
    assert state.position.height.distance == pytest.approx(30.0, abs=0.01)  # above takeoff, known either way
    assert state.position.accuracy_h == HorizontalAccuracy.HA3m


@pytest.mark.parametrize(
    ("vel", "track", "speed", "climb"),
    [
        ((0.0, 5.0, 0.0), 0.0, 5.0, 0.0),
        ((5.0, 0.0, 1.0), 90.0, 5.0, 1.0),
        ((0.0, -5.0, 0.0), 180.0, 5.0, 0.0),
        ((-5.0, 0.0, -2.0), 270.0, 5.0, -2.0),
        ((-1e-17, 5.0, 0.0), 0.0, 5.0, 0.0),  # a hair west of north rounds to 360.0: wrapped to 0
        ((0.2, 0.1, 0.0), 361.0, math.hypot(0.2, 0.1), 0.0),  # slower than its 95 % speed uncertainty: no track
        ((300.0, 0.0, 80.0), 90.0, 254.25, 62.0),  # F3411's ceilings
        ((0.0, 0.0, -90.0), 361.0, 0.0, -62.0),
    ],
)
def test_track_speed_and_vertical_speed(vel: tuple[float, float, float], track: float, speed: float, climb: float) -> None:
    state = parsed(rid_flight(vehicle(velocity_enu_m_s=vel), GeoReference(*REF, N_M), clock(), AROUND)).current_state
    assert state.track == pytest.approx(track, abs=1e-6) and 0.0 <= state.track <= 361.0 and state.track != 360.0
    assert state.speed == pytest.approx(speed) and state.vertical_speed == pytest.approx(climb)


def test_no_velocity_or_no_receiver_figures_give_the_unknown_values() -> None:
    v = vehicle(velocity_enu_m_s=None, gps_h_acc_m=None, gps_v_acc_m=None, gps_vel_acc_m_s=None, home_alt_amsl_m=None)
    flight = parsed(rid_flight(v, GeoReference(*REF, N_M), clock(), AROUND))
    state = flight.current_state
    assert (state.speed, state.track, state.vertical_speed) == (255, 361, 63)
    assert (state.position.accuracy_h, state.position.accuracy_v, state.speed_accuracy) == ("HAUnknown", "VAUnknown", "SAUnknown")
    assert "height" not in state.position


def test_the_area_filters_and_recent_positions_keep_the_entry_and_exit() -> None:
    ref = GeoReference(*REF, N_M)
    # a vehicle flying east along y = -80 m at 10 m/s for 60 s, now at x = 300 m
    t = 1000.0 - np.arange(60, -1, -1, dtype=float)
    pos = np.column_stack([300.0 - 10.0 * (1000.0 - t), np.full_like(t, -80.0), np.full_like(t, 30.0)])
    v = vehicle(position_enu_m=tuple(pos[-1]), velocity_enu_m_s=(10.0, 0.0, 0.0))
    lat, lon, _ = ref.to_geodetic(np.array([[-50.0, -200.0, 0.0], [50.0, -200.0, 0.0], [50.0, 0.0, 0.0], [-50.0, 0.0, 0.0]]))
    box = parse_polygon(",".join(f"{a},{b}" for a, b in zip(lat, lon, strict=True)))  # x in [-50, 50] m
    assert rid_flight(v, ref, clock(), box) is None  # now at x = 300: outside, and no recent positions asked for
    flight = parsed(rid_flight(v, ref, clock(), box, (t, pos)))
    xs = np.array([ref.to_enu_m(p.position.lat, p.position.lng, p.position.alt - N_M)[0] for p in flight.recent_positions])
    np.testing.assert_allclose(xs, np.arange(-60.0, 61.0, 10.0), atol=1e-6)  # -50..50 inside, and -60 and 60 either side
    times = [p.time.value.datetime.timestamp() for p in flight.recent_positions]
    assert times == sorted(times)
    assert parsed(rid_flight(v, ref, clock(), AROUND)).current_state.position.lat == pytest.approx(float(ref.to_geodetic(pos[-1])[0]))
