"""End to end: the converging fleet flies in this process (its true positions recorded every period)
and speaks MAVLink over UDP to the service under uvicorn; ``GET /v1/rid/flights`` over HTTP is parsed
back into F3411-22a's types and checked against the fleet's true WGS-84 positions at each report's
time stamp, and the area filter against where the vehicles are."""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx
import numpy as np
import pytest
from implicitdict import ImplicitDict
from uas_standards.astm.f3411.v22a.api import GetFlightsResponse, RIDAircraftPosition, RIDAircraftState, Time

from service.utm.reference import UtcClock
from service.utm.rid import rid_flight_id
from sim.frames import LocalFrame
from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, Running
from tests.service.utm.conftest import N_M, LiveFleet, limit_of

SETTLE_S = 8.0  # flown before the checks: 5 s of recent positions, and the bridge's clock mapping past the fleet's start-up slip


def get_flights(s: Running, **params: str | float) -> httpx.Response:
    return httpx.get(f"{s.base}/v1/rid/flights", params=params, headers=s.headers(READ_KEY), timeout=30.0)


def parse_flights(r: httpx.Response) -> GetFlightsResponse:
    assert r.status_code == 200, r.text
    return ImplicitDict.parse(r.json(), GetFlightsResponse)


def service_s(t: Time) -> float:
    return UtcClock().service_s(t.value.datetime)


def position_error_m(frame: LocalFrame, p: RIDAircraftPosition, truth: np.ndarray) -> np.ndarray:
    """(horizontal, vertical) metres between a reported position and the truth (lat, lon, W84 height)."""
    d = frame.to_enu_m(p.lat, p.lng, p.alt) - frame.to_enu_m(*truth)
    return np.array([np.hypot(d[0], d[1]), abs(d[2])])


def claimed_m(p: RIDAircraftPosition, state: RIDAircraftState) -> np.ndarray:
    """(horizontal, vertical) metres a report allows itself: its accuracy classes' 95 % limits, and
    what its time stamp's accuracy allows at its speeds."""
    dt_s = state.timestamp_accuracy
    return np.array([limit_of(p.accuracy_h) + state.speed * dt_s, limit_of(p.accuracy_v) + abs(state.vertical_speed) * dt_s])


def square_around(lat: float, lon: float, half_m: float) -> str:
    """An F3411 polygon string: a square of side 2 half_m centred on (lat, lon)."""
    f = LocalFrame(lat, lon, 0.0)
    corners = np.array([[-half_m, -half_m, 0.0], [half_m, -half_m, 0.0], [half_m, half_m, 0.0], [-half_m, half_m, 0.0]])
    la, lo, _ = f.to_geodetic(corners)
    return ",".join(f"{a:.8f},{b:.8f}" for a, b in zip(la, lo, strict=True))


def test_remote_id_flights_match_the_fleets_true_positions(
    serve: Callable[..., Running], live_fleet: Callable[[int], LiveFleet], record_property: Callable[[str, object], None]
) -> None:
    """Each reported position lies within what the report claims (its accuracy classes, its time stamp's
    accuracy at its speed) of the truth at its time stamp; the worst errors are printed."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    fleet = live_fleet(port)
    scene = "47.3940,8.5420,47.4010,8.5540"  # 780 m x 900 m around both vehicles
    deadline = time.monotonic() + FLEET_START_S
    got = None
    while time.monotonic() < deadline:
        got = parse_flights(get_flights(s, view=scene))
        if len(got.flights) == 2 and all(f.current_state.position.alt != -1000 for f in got.flights) and fleet.flown_s() > SETTLE_S:
            break
        time.sleep(0.2)
    assert got is not None and len(got.flights) == 2, got
    vehicles = httpx.get(f"{s.base}/v1/vehicles", headers=s.headers(READ_KEY)).json()["vehicles"]
    rid_ids = {v["sysid"]: rid_flight_id(v["id"]) for v in vehicles}
    ref = fleet.link.homes[0]  # vehicle 1's home: lat, lon, AMSL
    frame = LocalFrame(ref.lat_deg, ref.lon_deg, ref.alt_m + N_M)
    worst = np.zeros(2)
    for _ in range(10):  # a few reports, each at its own time stamp
        flights = {f.id: f for f in parse_flights(get_flights(s, view=scene)).flights}
        assert set(flights) == set(rid_ids.values())
        for b, sysid in enumerate((1, 2)):
            state = flights[rid_ids[sysid]].current_state
            truth = fleet.true_wgs84(service_s(state.timestamp))[b]
            err = position_error_m(frame, state.position, truth)
            worst = np.maximum(worst, err)
            assert (err < claimed_m(state.position, state)).all(), (sysid, err, state.position, truth)
            assert state.position.height.reference == "TakeoffLocation"
            assert state.position.height.distance == pytest.approx(truth[2] - (ref.alt_m + N_M), abs=limit_of(state.position.accuracy_v))  # homes at 488 m AMSL
            assert (state.position.accuracy_h, state.position.accuracy_v, state.speed_accuracy) == ("HA3m", "VA3m", "SA1mps")
            assert state.operational_status == "Airborne" and flights[rid_ids[sysid]].aircraft_type == "Helicopter"
            assert state.speed == pytest.approx(5.0, abs=0.5)
            assert state.track == pytest.approx(90.0 if sysid == 1 else 270.0, abs=5.0)  # 1 flies east, 2 west
        time.sleep(0.2)
    record_property("rid_worst_error_h_m", round(float(worst[0]), 4))
    record_property("rid_worst_error_v_m", round(float(worst[1]), 4))
    print("remote ID position error against the truth, worst (horizontal, vertical) m:", worst.round(4))

    # the area: a 200 m square around vehicle 1 holds it alone; a view 3 km away holds nobody
    now_1 = fleet.true_wgs84(time.monotonic() - 0.05)[0]
    alone = parse_flights(get_flights(s, area=square_around(now_1[0], now_1[1], 100.0))).flights
    assert [f.id for f in alone] == [rid_ids[1]]
    assert parse_flights(get_flights(s, view="47.4200,8.5420,47.4260,8.5540")).flights == []

    # recent positions: the last 5 s at 1 Hz, in order, each where the vehicle was at its time
    f1 = next(f for f in parse_flights(get_flights(s, view=scene, recent_positions_duration=5)).flights if f.id == rid_ids[1])
    recent = f1.recent_positions
    assert 5 <= len(recent) <= 6
    times = np.array([service_s(p.time) for p in recent])
    assert (np.diff(times) > 0.9).all()
    for t, p in zip(times, recent, strict=True):
        err = position_error_m(frame, p.position, fleet.true_wgs84(t)[0])
        assert (err < claimed_m(p.position, f1.current_state)).all(), (t, err)

    # bad areas through HTTP: 422 (413 too large) naming the field, never a 5xx
    for params, status, field in (
        ({"area": "47.39,8.54,47.40,8.54,47.40"}, 422, "area"),
        ({"area": "47.39,8.54,47.40,8.55,47.40,8.54,47.39,8.55"}, 422, "area"),
        ({"area": "47.39,8.54,47.40,8.54"}, 422, "area"),
        ({"view": "91,8.54,47.40,8.55"}, 422, "view"),
        ({"view": "47.30,8.50,47.40,8.60"}, 413, "view"),
        ({"view": scene, "area": "47.39,8.54,47.40,8.54,47.40,8.55"}, 422, "area"),
        ({}, 422, "view"),
        ({"view": scene, "recent_positions_duration": 61}, 422, "recent_positions_duration"),
    ):
        r = get_flights(s, **params)
        assert r.status_code == status and r.json()["detail"].startswith(f"{field}: "), (params, r.status_code, r.text)
