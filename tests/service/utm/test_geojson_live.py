"""GeoJSON of the live picture, end to end: the converging fleet flies in this process over UDP to the
service under uvicorn; vehicles (where each is, its track), a live forecast and the live conflict come
back as RFC 7946, validated by geojson and shapely, and placed against the fleet's true positions."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx
import numpy as np
import pytest

from service.utm.geojson import GEOJSON_MEDIA_TYPE
from sim.frames import LocalFrame
from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, Running
from tests.service.utm.conftest import N_M, LiveFleet, valid_geojson

SETTLE_S = 5.0  # flown before the checks: the bridge's clock mapping past the fleet's start-up slip
POSITION_TOLERANCE_M = 0.5  # the bridge places a vehicle to centimetres once settled (its time stamps to milliseconds at 5 m/s)


def get_geo(s: Running, path: str, **params: str | float) -> dict[str, Any]:
    r = httpx.get(f"{s.base}{path}", params={"format": "geojson", **params}, headers=s.headers(READ_KEY), timeout=30.0)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == GEOJSON_MEDIA_TYPE
    return valid_geojson(r.json())


def test_live_vehicles_forecast_and_conflict_in_geojson(serve: Callable[..., Running], live_fleet: Callable[[int], LiveFleet]) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    fleet = live_fleet(port)
    deadline = time.monotonic() + FLEET_START_S
    conflicts: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        conflicts = httpx.get(f"{s.base}/v1/conflicts", headers=s.headers(READ_KEY)).json()["conflicts"]
        if conflicts and fleet.flown_s() > SETTLE_S:
            break
        time.sleep(0.25)
    assert conflicts, "no live conflict"
    frame = LocalFrame(fleet.link.homes[0].lat_deg, fleet.link.homes[0].lon_deg, fleet.link.homes[0].alt_m + N_M)

    # the vehicles: where each is (against the truth at its time) and its track
    fc = get_geo(s, "/v1/vehicles")
    points = {f["properties"]["sysid"]: f for f in fc["features"] if f["properties"]["kind"] == "position"}
    tracks = {f["properties"]["sysid"]: f for f in fc["features"] if f["properties"]["kind"] == "track"}
    assert set(points) == set(tracks) == {1, 2}
    for b, sysid in enumerate((1, 2)):
        p = points[sysid]
        assert p["geometry"]["type"] == "Point" and p["properties"]["altitude_reference"] == "wgs84" and p["properties"]["time"].endswith("Z")
        lng, lat, alt = p["geometry"]["coordinates"]
        truth = fleet.true_wgs84(p["properties"]["t_s"])[b]
        err = frame.to_enu_m(lat, lng, alt) - frame.to_enu_m(*truth)
        assert np.linalg.norm(err) < POSITION_TOLERANCE_M, (sysid, err)
        line = tracks[sysid]
        assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == len(line["properties"]["times"]) >= 2
        assert np.diff(line["properties"]["t_s"]) == pytest.approx(1.0)
        assert line["geometry"]["coordinates"][-1][:2] == pytest.approx([lng, lat], abs=1e-6)  # the track ends where it is

    # a live forecast: the path with UTC times, its interval tube; in AMSL when asked, and said so
    fc = get_geo(s, "/v1/vehicles/1/forecast", horizon_s=20, step_s=1)
    path = next(f for f in fc["features"] if f["properties"]["kind"] == "forecast")
    tube = next(f for f in fc["features"] if f["properties"]["kind"] == "interval")
    assert path["geometry"]["type"] == "LineString" and len(path["properties"]["times"]) == 20
    assert tube["geometry"]["type"] == "Polygon" and tube["properties"]["alt_lower_m"] < tube["properties"]["alt_upper_m"]
    amsl = get_geo(s, "/v1/vehicles/1/forecast", horizon_s=20, step_s=1, frame="wgs84", alt_reference="amsl")
    path_amsl = next(f for f in amsl["features"] if f["properties"]["kind"] == "forecast")
    assert path_amsl["properties"]["altitude_reference"] == "amsl"
    assert path_amsl["geometry"]["coordinates"][0][2] == pytest.approx(path["geometry"]["coordinates"][0][2] - N_M, abs=1.0)  # a later cycle: moved a little

    # the live conflict: both forecasts to the closest point of approach, as far apart as the service says
    for mode in ("forecast", "state"):
        fc = get_geo(s, "/v1/conflicts", mode=mode)
        assert len(fc["features"]) == 1, (mode, fc)
        [f] = fc["features"]
        path_a, path_b, cpa_a, cpa_b = f["geometry"]["geometries"]
        assert path_a["coordinates"][-1] == cpa_a["coordinates"] and path_b["coordinates"][-1] == cpa_b["coordinates"]
        a, b = (frame.to_enu_m(c["coordinates"][1], c["coordinates"][0], c["coordinates"][2]) for c in (cpa_a, cpa_b))
        assert np.hypot(*(a - b)[:2]) == pytest.approx(f["properties"]["h_dist_cpa_m"], abs=0.5), (mode, a, b, f["properties"])
        assert f["properties"]["mode"] == mode and f["properties"]["time_cpa"].endswith("Z")
