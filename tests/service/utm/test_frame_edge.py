"""WGS-84 at the API edge, through uvicorn over HTTP: /v1/frame, forecasts, vehicles, plans and
conflict checks in ``frame=wgs84``, the altitude references, and the 422s that name the field."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

import httpx
import numpy as np
import pytest

from sim.frames import AltitudeReference, GeoReference
from tests.conftest import free_udp_port
from tests.service.bridge.test_bridge import Vehicle, e7
from tests.service.conftest import READ_KEY, WRITE_KEY, Running
from tests.sim.test_frames import EPSG_ENU_M, EPSG_ORIGIN, EPSG_POINT

TIMEOUT = httpx.Timeout(30.0)
N_M = 47.3  # the geoid undulation the tests' service is given
REF_AMSL = (EPSG_ORIGIN[0], EPSG_ORIGIN[1], EPSG_ORIGIN[2] - N_M)  # the EPSG example's origin, its altitude AMSL


def get(s: Running, path: str, **params: object) -> httpx.Response:
    return httpx.get(f"{s.base}{path}", params=params, headers=s.headers(READ_KEY), timeout=TIMEOUT)


def post(s: Running, path: str, body: dict[str, Any]) -> httpx.Response:
    return httpx.post(f"{s.base}{path}", json=body, headers=s.headers(WRITE_KEY), timeout=TIMEOUT)


def forecast_request(
    ref: GeoReference | None, alt: AltitudeReference = AltitudeReference.WGS84, offset_m: tuple[float, float, float] = (800.0, -300.0, 0.0)
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The same forecast request in ENU and, through ``ref``, in WGS-84; its first position at
    ``offset_m`` + (0, 0, 10)."""
    t = [0.0, 0.5, 1.0, 1.5]
    pos = np.array([[0.0, 0.0, 10.0], [1.0, 0.5, 10.2], [2.0, 1.0, 10.4], [3.0, 1.5, 10.6]]) + offset_m
    sp = pos + np.array([2.0, 1.0, 0.0])
    wp = np.array([[60.0, 20.0, 15.0], [120.0, 80.0, 20.0]]) + offset_m
    enu = {
        "vehicle_type": "paper-quadrotor",
        "history": {"t_s": t, "positions_m": pos.tolist(), "setpoints_m": sp.tolist()},
        "plan": {"waypoints": [{"t_s": 12.0, "position_m": wp[0].tolist()}, {"t_s": 24.0, "position_m": wp[1].tolist()}]},
        "horizon_s": 30.0,
        "step_s": 1.0,
    }
    if ref is None:
        return enu, {}

    def geo(p: np.ndarray) -> list[list[float]]:
        return np.stack(ref.to_geodetic(p, alt), axis=-1).tolist()

    wgs = {
        **enu,
        "frame": "wgs84",
        "alt_reference": alt.value,
        "history": {"t_s": t, "positions_geo": geo(pos), "setpoints_geo": geo(sp)},
        "plan": {"waypoints": [{"t_s": 12.0, "position_geo": geo(wp)[0]}, {"t_s": 24.0, "position_geo": geo(wp)[1]}]},
    }
    return enu, wgs


def test_frame_reports_the_reference_and_its_altitudes_or_that_there_is_none(serve: Callable[..., Running]) -> None:
    none = get(serve(), "/v1/frame")
    assert none.status_code == 200 and none.json()["known"] is False and "TRAJCAST_REFERENCE" in none.json()["reason"]
    assert get(serve(), "/v1/frame/geodetic", east_m=1.0, north_m=2.0).status_code == 409
    s = serve(reference=REF_AMSL, geoid_undulation_m=N_M)
    f = get(s, "/v1/frame").json()
    assert f["known"] and (f["lat_deg"], f["lng_deg"]) == (55.0, 5.0) and f["alt_amsl_m"] == pytest.approx(REF_AMSL[2])
    assert f["alt_wgs84_m"] == pytest.approx(200.0) and f["geoid_undulation_m"] == N_M and f["geoid_source"] == "settings"
    assert sorted(f["altitude_references"]) == ["amsl", "wgs84"]


def test_single_point_conversions_match_the_published_epsg_example(serve: Callable[..., Running]) -> None:
    s = serve(reference=REF_AMSL, geoid_undulation_m=N_M)
    east, north, up = EPSG_ENU_M
    g = get(s, "/v1/frame/geodetic", east_m=east, north_m=north, up_m=up).json()
    assert (g["lat_deg"], g["lng_deg"]) == pytest.approx(EPSG_POINT[:2], abs=1e-8) and g["alt_reference"] == "wgs84"
    assert g["alt_m"] == pytest.approx(EPSG_POINT[2], abs=0.01)
    amsl = get(s, "/v1/frame/geodetic", east_m=east, north_m=north, up_m=up, alt_reference="amsl").json()
    assert amsl["alt_m"] == pytest.approx(EPSG_POINT[2] - N_M, abs=0.01)
    back = get(s, "/v1/frame/enu", lat_deg=EPSG_POINT[0], lng_deg=EPSG_POINT[1], alt_m=EPSG_POINT[2]).json()
    np.testing.assert_allclose(back["position_enu_m"], EPSG_ENU_M, atol=0.01)


def test_a_wgs84_forecast_is_the_enu_forecast_converted(serve: Callable[..., Running]) -> None:
    s = serve(reference=REF_AMSL, geoid_undulation_m=N_M)
    ref = GeoReference(*REF_AMSL, N_M)
    for alt in AltitudeReference:
        enu_req, wgs_req = forecast_request(ref, alt)
        enu, wgs = post(s, "/v1/forecasts", enu_req), post(s, "/v1/forecasts", wgs_req)
        assert enu.status_code == 200 and wgs.status_code == 200, (enu.text, wgs.text)
        a, b = enu.json(), wgs.json()
        assert b["frame"] == "wgs84" and b["alt_reference"] == alt.value and b["positions_m"] is None and b["lower_m"] is None
        back = ref.to_enu_m(*np.array(b["positions_geo"]).T, alt)
        np.testing.assert_allclose(back, a["positions_m"], atol=1e-3)  # the same forecast, to a millimetre
        np.testing.assert_allclose(ref.to_enu_m(*np.array(b["baseline_tracking_geo"]).T, alt), a["baseline_tracking_m"], atol=1e-3)
        if a["lower_m"] is not None:
            np.testing.assert_allclose(b["half_width_m"], (np.array(a["upper_m"]) - np.array(a["lower_m"])) / 2.0, atol=1e-6)


def test_a_stateless_wgs84_forecast_needs_no_service_reference(serve: Callable[..., Running]) -> None:
    """With no reference, the request is read in a frame at its own first position and answered in
    it: the forecast of the same motion in ENU with that position as the origin."""
    s = serve()
    somewhere = GeoReference(-33.86, 151.21, 40.0, 0.0)
    _, wgs_req = forecast_request(somewhere, offset_m=(0.0, 0.0, -10.0))  # its first position at somewhere's origin
    enu_req, _ = forecast_request(None, offset_m=(0.0, 0.0, -10.0))
    wgs, enu = post(s, "/v1/forecasts", wgs_req), post(s, "/v1/forecasts", enu_req)
    assert wgs.status_code == 200 and enu.status_code == 200, wgs.text
    back = somewhere.to_enu_m(*np.array(wgs.json()["positions_geo"]).T, AltitudeReference.WGS84)
    np.testing.assert_allclose(back, enu.json()["positions_m"], atol=1e-3)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda b: b["history"]["positions_geo"][0].__setitem__(0, 91.0), "history.positions_geo.0.0"),
        (lambda b: b["history"]["setpoints_geo"][1].__setitem__(1, -180.5), "history.setpoints_geo.1.1"),
        (lambda b: b.__setitem__("alt_reference", "above_terrain"), "alt_reference"),
        (lambda b: b.__setitem__("frame", "enu"), "history.positions_geo"),
        (lambda b: b["plan"]["waypoints"][0].__setitem__("position_m", [0.0, 0.0, 0.0]), "position_m"),
        (lambda b: b["history"].__setitem__("positions_m", [[0.0, 0.0, 0.0]] * 4), "positions_m"),
    ],
)
def test_bad_wgs84_input_is_a_422_naming_the_field(serve: Callable[..., Running], change: Callable[[dict[str, Any]], None], field: str) -> None:
    s = serve(reference=REF_AMSL, geoid_undulation_m=N_M)
    _, body = forecast_request(GeoReference(*REF_AMSL, N_M))
    change(body)
    r = post(s, "/v1/forecasts", body)
    assert r.status_code == 422 and field in r.text, r.text


def test_ellipsoid_heights_without_a_known_undulation_are_a_422_on_alt_reference(serve: Callable[..., Running]) -> None:
    s = serve(reference=REF_AMSL)  # no geoid_undulation_m, no vehicle to learn it from
    _, body = forecast_request(GeoReference(*REF_AMSL, 0.0))
    r = post(s, "/v1/forecasts", body)
    assert r.status_code == 422 and "alt_reference" in r.text and "geoid undulation" in r.text, r.text
    amsl = post(s, "/v1/forecasts", {**body, "alt_reference": "amsl"})
    assert amsl.status_code == 200, amsl.text
    batch = post(s, "/v1/forecasts/batch", {"vehicles": [{**body, "alt_reference": "amsl"}, body]})
    assert batch.status_code == 422 and "vehicles[1].alt_reference" in batch.text, batch.text
    assert get(s, "/v1/frame").json()["altitude_references"] == ["amsl"]
    bad = get(s, "/v1/frame/enu", lat_deg=91.0, lng_deg=0.0)
    assert bad.status_code == 422 and "lat_deg" in bad.text


def test_live_vehicles_in_wgs84_are_where_their_gps_says_and_plans_and_checks_take_wgs84(serve: Callable[..., Running]) -> None:
    """A vehicle over UDP, its GPS_RAW_INT carrying alt_ellipsoid: the service learns the undulation
    from it and lists the vehicle at its own latitude, longitude and height, in either reference."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"])
    lat, lon, amsl_m, n_m = 47.3977, 8.5456, 488.25, 48.1
    v = Vehicle(7)

    def frames(t_ms: int) -> list[bytes]:
        gps = v.mav.gps_raw_int_encode(t_ms * 1000, 3, e7(lat), e7(lon), round(amsl_m * 1000), 80, 120, 0, 0, 12, round((amsl_m + n_m) * 1000), 600, 900, 150)
        glob = v.mav.global_position_int_encode(t_ms, e7(lat), e7(lon), round(amsl_m * 1000), 0, 0, 0, 0, 0)
        return [v.heartbeat(), v.pack(gps), v.pack(glob)]

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        deadline, t_ms = time.monotonic() + 20.0, 1000
        while True:
            for f in frames(t_ms):
                sock.sendto(f, ("127.0.0.1", port))
            t_ms += 100
            r = get(s, "/v1/vehicles", frame="wgs84")
            if r.status_code == 200 and r.json()["vehicles"] and r.json()["vehicles"][0]["position_geo"]:
                break
            assert time.monotonic() < deadline, f"the vehicle was not placed: {r.text}"
            time.sleep(0.1)
    [veh] = r.json()["vehicles"]
    p = veh["position_geo"]
    assert veh["position_enu_m"] is None and p["alt_reference"] == "wgs84"
    assert (p["lat_deg"], p["lng_deg"]) == pytest.approx((lat, lon), abs=1e-7) and p["alt_m"] == pytest.approx(amsl_m + n_m, abs=0.01)
    f = get(s, "/v1/frame").json()
    assert f["geoid_undulation_m"] == pytest.approx(n_m) and f["geoid_source"] == "GPS_RAW_INT of 7:1"
    amsl = get(s, f"/v1/vehicles/{veh['id']}", frame="wgs84", alt_reference="amsl").json()["position_geo"]
    assert amsl["alt_m"] == pytest.approx(amsl_m, abs=0.01)
    assert get(s, "/v1/vehicles", frame="mercator").status_code == 422
    # a plan in WGS-84, read in the service's frame
    ref = GeoReference(f["lat_deg"], f["lng_deg"], f["alt_amsl_m"], n_m)
    wp = np.stack(ref.to_geodetic(np.array([[100.0, 50.0, 20.0]]), AltitudeReference.WGS84), axis=-1)[0].tolist()
    plan = httpx.put(
        f"{s.base}/v1/vehicles/{veh['id']}/plan",
        json={"frame": "wgs84", "waypoints": [{"t_s": time.monotonic() + 30.0, "position_geo": wp}]},
        headers=s.headers(WRITE_KEY),
        timeout=TIMEOUT,
    )
    assert plan.status_code == 200, plan.text
    # a conflict check in WGS-84: two tracks 20 m apart at the same height lose 50 m separation
    t = [0.0, 10.0, 20.0]
    a = np.stack(ref.to_geodetic(np.array([[0.0, 0.0, 30.0], [100.0, 0.0, 30.0], [200.0, 0.0, 30.0]]), AltitudeReference.WGS84), axis=-1)
    b = np.stack(ref.to_geodetic(np.array([[0.0, 20.0, 30.0], [100.0, 20.0, 30.0], [200.0, 20.0, 30.0]]), AltitudeReference.WGS84), axis=-1)
    check = post(
        s,
        "/v1/conflicts/check",
        {"frame": "wgs84", "t_s": t, "trajectories": [{"id": "a", "positions_geo": a.tolist()}, {"id": "b", "positions_geo": b.tolist()}]},
    )
    assert check.status_code == 200, check.text
    [c] = check.json()["conflicts"]
    assert c["h_dist_cpa_m"] == pytest.approx(20.0, abs=0.01)
    mixed = post(
        s,
        "/v1/conflicts/check",
        {"frame": "wgs84", "t_s": t, "trajectories": [{"id": "a", "positions_geo": a.tolist()}, {"id": "b", "positions_m": [[0, 0, 0]] * 3}]},
    )
    assert mixed.status_code == 422 and "trajectories[1].positions_m" in mixed.text, mixed.text
