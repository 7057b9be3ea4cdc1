"""GeoJSON through the real service under uvicorn: forecasts (single, batch) and conflict checks with
format=geojson or Accept: application/geo+json, validated by geojson and shapely, and their positions
against the same answers in JSON with frame=wgs84."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import httpx
import numpy as np
import pytest
import shapely

from service.utm.geojson import GEOJSON_MEDIA_TYPE
from sim.frames import AltitudeReference, GeoReference, LocalFrame
from tests.service.conftest import READ_KEY, WRITE_KEY, Running
from tests.service.utm.conftest import N_M, valid_geojson

REFERENCE = (47.397742, 8.545594, 488.0)
TIMEOUT = httpx.Timeout(30.0)


def forecast_body(x0: float = 0.0, **changes: object) -> dict[str, Any]:
    body: dict[str, Any] = {
        "vehicle_type": "paper-quadrotor",
        "history": {"t_s": [0.0, 0.5, 1.0], "positions_m": [[x0, 0.0, 10.0]] * 3, "setpoints_m": [[x0, 0.0, 10.0]] * 3},
        "plan": {"waypoints": [{"t_s": 11.0, "position_m": [x0 + 50.0, 0.0, 10.0]}]},
        "horizon_s": 20.0,
        "step_s": 2.0,
    }
    return body | changes


def in_wgs84(body: dict[str, Any]) -> dict[str, Any]:
    """A forecast request's ENU positions as [lat_deg, lng_deg, alt_m] above the ellipsoid (frame wgs84)."""
    ref = GeoReference(*REFERENCE, geoid_undulation_m=N_M)

    def conv(points: list[list[float]]) -> list[list[float]]:
        lat, lng, alt = ref.to_geodetic(np.array(points, dtype=float), AltitudeReference.WGS84)
        return np.column_stack([lat, lng, alt]).tolist()

    h = body["history"]
    history = {"t_s": h["t_s"], "positions_geo": conv(h["positions_m"]), "setpoints_geo": conv(h["setpoints_m"])}
    waypoints = [{"t_s": w["t_s"], "position_geo": conv([w["position_m"]])[0]} for w in body["plan"]["waypoints"]]
    return body | {"frame": "wgs84", "history": history, "plan": {"waypoints": waypoints}}


def geo(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == GEOJSON_MEDIA_TYPE
    return valid_geojson(r.json())


def by_kind(fc: dict[str, Any], kind: str, index: int = 0) -> dict[str, Any]:
    [f] = [f for f in fc["features"] if f["properties"]["kind"] == kind and f["properties"].get("index", 0) == index]
    return f


def test_a_forecast_in_geojson_is_the_wgs84_answer_with_its_tube(serve: Callable[..., Running]) -> None:
    s = serve(reference=REFERENCE, geoid_undulation_m=N_M)
    url, h = f"{s.base}/v1/forecasts", s.headers(READ_KEY)
    fc = geo(httpx.post(url, params={"format": "geojson"}, json=forecast_body(), headers=h, timeout=TIMEOUT))
    assert geo(httpx.post(url, json=forecast_body(), headers=h | {"Accept": GEOJSON_MEDIA_TYPE}, timeout=TIMEOUT)) == fc
    as_json = httpx.post(url, json=in_wgs84(forecast_body()), headers=h, timeout=TIMEOUT)  # the same request in WGS-84
    enu = httpx.post(url, json=forecast_body(), headers=h, timeout=TIMEOUT)
    assert as_json.status_code == 200 and enu.headers["content-type"] == "application/json" and "positions_m" in enu.json()
    path = by_kind(fc, "forecast")
    assert path["geometry"]["type"] == "LineString" and path["properties"]["altitude_reference"] == "wgs84"
    assert path["properties"]["t_s"] == pytest.approx(enu.json()["t_s"]) and "times" not in path["properties"]  # the caller's clock: no UTC
    c = np.array(path["geometry"]["coordinates"])
    g = np.array(as_json.json()["positions_geo"])
    np.testing.assert_allclose(c[:, [1, 0]], g[:, :2], atol=1e-7)  # [lng, lat] against [lat_deg, lng_deg]
    np.testing.assert_allclose(c[:, 2], g[:, 2], atol=1e-3)
    # the tube holds every interval box: the JSON answer's lower/upper bounds, east and north
    tube = by_kind(fc, "interval")
    frame = LocalFrame(REFERENCE[0], REFERENCE[1], REFERENCE[2] + N_M)
    rings = tube["geometry"]["coordinates"]
    footprint = shapely.Polygon(frame.to_enu_m(np.array(rings[0])[:, 1], np.array(rings[0])[:, 0], np.zeros(len(rings[0])))[:, :2])
    lo, hi = np.array(enu.json()["lower_m"]), np.array(enu.json()["upper_m"])
    for a, b in zip(lo, hi, strict=True):
        assert footprint.buffer(0.05).covers(shapely.box(a[0], a[1], b[0], b[1]))
    assert tube["properties"]["alt_lower_m"] == pytest.approx(REFERENCE[2] + N_M + lo[:, 2].min(), abs=0.01)
    assert tube["properties"]["alt_upper_m"] == pytest.approx(REFERENCE[2] + N_M + hi[:, 2].max(), abs=0.01)
    assert by_kind(fc, "baseline_tracking")["geometry"]["type"] == "LineString"
    # a batch: one collection, each forecast's features by index
    batch = {"vehicles": [forecast_body(), forecast_body(x0=100.0)]}
    both = geo(httpx.post(f"{url}/batch", params={"format": "geojson"}, json=batch, headers=h, timeout=TIMEOUT))
    assert {f["properties"]["index"] for f in both["features"]} == {0, 1} and len(both["features"]) == 6
    assert by_kind(both, "forecast", 0) == path
    # an unknown format names the field
    r = httpx.post(url, params={"format": "kml"}, json=forecast_body(), headers=h, timeout=TIMEOUT)
    assert r.status_code == 422 and r.json()["detail"].startswith("format: "), r.text


def test_geojson_needs_a_reference_for_enu_positions_but_not_for_wgs84_ones(serve: Callable[..., Running]) -> None:
    s = serve()  # no reference, no bridge
    url, h = f"{s.base}/v1/forecasts", s.headers(READ_KEY)
    r = httpx.post(url, params={"format": "geojson"}, json=forecast_body(), headers=h, timeout=TIMEOUT)
    assert r.status_code == 409 and "reference" in r.json()["detail"]
    hist = {"t_s": [0.0, 0.5, 1.0], "positions_geo": [[47.39, 8.54, 500.0]] * 3, "setpoints_geo": [[47.39, 8.54, 500.0]] * 3}
    plan = {"waypoints": [{"t_s": 11.0, "position_geo": [47.39, 8.5405, 500.0]}]}  # 38 m east
    body = forecast_body(frame="wgs84", alt_reference="amsl", history=hist, plan=plan)
    fc = geo(httpx.post(url, params={"format": "geojson"}, json=body, headers=h, timeout=TIMEOUT))
    path = by_kind(fc, "forecast")
    assert path["properties"]["altitude_reference"] == "amsl"  # as the request gave it: said, not passed off as ellipsoid heights
    end = path["geometry"]["coordinates"][-1]
    assert end[0] == pytest.approx(8.5405, abs=2e-5) and end[1] == pytest.approx(47.39, abs=1e-5) and end[2] == pytest.approx(500.0, abs=0.5)
    empty = geo(httpx.get(f"{s.base}/v1/vehicles", params={"format": "geojson"}, headers=h))
    assert empty == {"type": "FeatureCollection", "features": []}
    assert geo(httpx.get(f"{s.base}/v1/conflicts", params={"format": "geojson"}, headers=h))["features"] == []


def test_a_conflict_check_in_geojson_draws_both_paths_to_the_cpa(serve: Callable[..., Running]) -> None:
    s = serve(reference=REFERENCE, geoid_undulation_m=N_M)
    t = [float(k) for k in range(61)]
    a = [[-300.0 + 5.0 * k, 0.0, 30.0] for k in range(61)]
    b = [[300.0 - 5.0 * k, 10.0, 35.0] for k in range(61)]
    far = [[0.0, 5000.0, 30.0]] * 61
    body = {"t_s": t, "trajectories": [{"id": "a", "positions_m": a}, {"id": "b", "positions_m": b}, {"id": "c", "positions_m": far}]}
    fc = geo(httpx.post(f"{s.base}/v1/conflicts/check", params={"format": "geojson"}, json=body, headers=s.headers(WRITE_KEY)))
    [f] = fc["features"]
    assert (f["properties"]["a"], f["properties"]["b"]) == ("a", "b") and f["properties"]["t_cpa_s"] == pytest.approx(60.0)
    path_a, path_b, cpa_a, cpa_b = f["geometry"]["geometries"]
    frame = LocalFrame(REFERENCE[0], REFERENCE[1], REFERENCE[2] + N_M)
    at = [frame.to_enu_m(p["coordinates"][1], p["coordinates"][0], p["coordinates"][2]) for p in (cpa_a, cpa_b)]
    np.testing.assert_allclose(at[0], [0.0, 0.0, 30.0], atol=0.02)
    np.testing.assert_allclose(at[1], [0.0, 10.0, 35.0], atol=0.02)
    assert len(path_a["coordinates"]) == len(path_b["coordinates"]) == 61
