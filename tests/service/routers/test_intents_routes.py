"""Operational intents over HTTP (uvicorn): POST /v1/operational-intents parsed back into F3548's
Volume4D field by field and checked to hold the forecast, the 409s without a reference or geoid
undulation, and the 422s of a declared intent's bad volumes."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import numpy as np
import pytest
import shapely
from implicitdict import ImplicitDict
from uas_standards.astm.f3548.v21.api import Volume4D

from sim.frames import AltitudeReference, GeoReference
from tests.service.conftest import READ_KEY, WRITE_KEY, Running

TIMEOUT = httpx.Timeout(60.0)
REF = (47.397742, 8.545594, 488.0)
N_M = 47.3
T0 = 1.7e9  # UNIX seconds


def request(confidence: float = 0.95) -> dict[str, Any]:
    t = [T0 + k * 0.1 for k in range(21)]
    pos = [[5.0 * (tk - T0), 0.0, 30.0] for tk in t]
    sp = [[p[0] + 2.5, 0.0, 30.0] for p in pos]
    plan = {"waypoints": [{"t_s": T0 + 12.0, "position_m": [60.0, 0.0, 30.0]}, {"t_s": T0 + 32.0, "position_m": [60.0, 100.0, 35.0]}]}
    history = {"t_s": t, "positions_m": pos, "setpoints_m": sp}
    return {"vehicle_type": "paper-quadrotor", "history": history, "plan": plan, "horizon_s": 40.0, "confidence": confidence}


def post(s: Running, path: str, body: dict[str, Any]) -> httpx.Response:
    return httpx.post(f"{s.base}{path}", json=body, headers=s.headers(READ_KEY), timeout=TIMEOUT)


def parsed(r: httpx.Response) -> list[Volume4D]:
    assert r.status_code == 200, r.text
    return [ImplicitDict.parse(v, Volume4D) for v in r.json()["volumes"]]


def test_a_submitted_plan_becomes_f3548_volumes_that_hold_its_forecast(serve: Callable[..., Running]) -> None:
    s = serve(reference=REF, geoid_undulation_m=N_M)
    ref = GeoReference(*REF, N_M)
    r = post(s, "/v1/operational-intents", request())
    vols = parsed(r)
    body = r.json()
    assert body["confidence"] == 0.95 and body["interval_level"] == pytest.approx(0.9) and body["scale"] > 1.0
    assert body["horizon_s"] == pytest.approx(40.0) and body["t_now_s"] == pytest.approx(T0 + 2.0) and body["vehicle_id"] is None
    assert body["intent"] == "declared_plan" and 0.0 <= body["added_m3s_share"] <= body["max_added_share"] == 0.25
    assert body["slices"] == 40 and 1 <= len(vols) <= 40 and body["added_area_m2"] >= 0.0
    starts, ends = [], []
    for v in vols:
        v3 = v.volume
        assert v3.get("outline_circle") is None and len(v3.outline_polygon.vertices) >= 3
        for alt in (v3.altitude_lower, v3.altitude_upper):
            assert alt.reference == "W84" and alt.units == "M"
        assert v3.altitude_lower.value < v3.altitude_upper.value
        for tm in (v.time_start, v.time_end):
            assert tm.format == "RFC3339" and tm.value.endswith("Z")
        starts.append(v.time_start.value.datetime)
        ends.append(v.time_end.value.datetime)
    utc = datetime.fromtimestamp(T0 + 2.0, tz=UTC)
    assert abs(starts[0] - utc) < timedelta(milliseconds=1) and abs(ends[-1] - (utc + timedelta(seconds=40))) < timedelta(milliseconds=1)
    assert all(abs(e - s2) < timedelta(milliseconds=1) for e, s2 in zip(ends, starts[1:], strict=False))
    # the forecast of the same request, every point inside a volume of its time (lat/lng polygon, W84 bounds)
    fc = post(s, "/v1/forecasts", {k: v for k, v in request().items() if k != "confidence"}).json()
    lat, lng, h = ref.to_geodetic(np.array(fc["positions_m"]), AltitudeReference.WGS84)
    for t, a, b, c in zip(fc["t_s"], lat, lng, h, strict=True):
        when = datetime.fromtimestamp(t, tz=UTC)
        holders = [
            v
            for v in vols
            if v.time_start.value.datetime <= when <= v.time_end.value.datetime
            and shapely.Polygon([(p.lng, p.lat) for p in v.volume.outline_polygon.vertices]).covers(shapely.Point(b, a))
            and v.volume.altitude_lower.value <= c <= v.volume.altitude_upper.value
        ]
        assert holders, (t, a, b, c)
    wider = post(s, "/v1/operational-intents", request(0.99)).json()
    assert wider["tube_area_m2"] > body["tube_area_m2"] and wider["scale"] > body["scale"]


def test_no_reference_or_no_geoid_is_a_409_that_says_how_to_set_it(serve: Callable[..., Running]) -> None:
    r = post(serve(), "/v1/operational-intents", request())
    assert r.status_code == 409 and "TRAJCAST_REFERENCE" in r.text
    r = post(serve(reference=REF), "/v1/operational-intents", request())
    assert r.status_code == 409 and "geoid_undulation_m" in r.text
    s = serve(reference=REF, geoid_undulation_m=N_M)
    assert httpx.get(f"{s.base}/v1/vehicles/1/operational-intent", headers=s.headers(READ_KEY), timeout=TIMEOUT).status_code == 404
    bad = post(s, "/v1/operational-intents", {**request(), "confidence": 1.5})
    assert bad.status_code == 422 and "confidence" in bad.text
    bad = httpx.get(f"{s.base}/v1/vehicles/1/operational-intent?confidence=0.2", headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert bad.status_code == 422 and "confidence" in bad.text


def volume(**changes: Any) -> dict[str, Any]:
    now = datetime.now(UTC)
    v: dict[str, Any] = {
        "volume": {
            "outline_polygon": {"vertices": [{"lat": a, "lng": b} for a, b in ((47.397, 8.545), (47.397, 8.547), (47.399, 8.547), (47.399, 8.545))]},
            "altitude_lower": {"value": 500.0, "reference": "W84", "units": "M"},
            "altitude_upper": {"value": 600.0, "reference": "W84", "units": "M"},
        },
        "time_start": {"value": now.isoformat().replace("+00:00", "Z"), "format": "RFC3339"},
        "time_end": {"value": (now + timedelta(minutes=10)).isoformat().replace("+00:00", "Z"), "format": "RFC3339"},
    }
    for path, value in changes.items():
        node = v
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        last = keys[-1]
        if value is None:
            del node[last]
        else:
            node[int(last) if last.isdigit() else last] = value
    return v


VERTICES = "volume.outline_polygon.vertices"
START = datetime.now(UTC).isoformat().replace("+00:00", "Z")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"time_end.value": "2001-01-01T00:00:00Z"}, "volumes.0"),  # end before start
        ({VERTICES: [{"lat": a, "lng": b} for a, b in ((47.397, 8.545), (47.399, 8.547), (47.397, 8.547), (47.399, 8.545))]}, "outline_polygon"),  # crossing
        ({VERTICES: [{"lat": 47.397, "lng": 8.545}, {"lat": 47.399, "lng": 8.547}]}, "outline_polygon.vertices"),
        ({f"{VERTICES}.1.lat": 91.0}, "outline_polygon.vertices.1.lat"),
        ({f"{VERTICES}.2.lng": -180.5}, "outline_polygon.vertices.2.lng"),
        ({"volume.altitude_lower.reference": "EGM96"}, "altitude_lower.reference"),
        ({"volume.altitude_upper.units": "FT"}, "altitude_upper.units"),
        ({"volume.altitude_lower.value": 700.0}, "volumes.0.volume"),  # lower above upper
        ({"time_start.value": "2030-01-01T00:00:00"}, "time_start.value"),  # no time zone
        ({"time_start.format": "ISO8601"}, "time_start.format"),
        ({"time_end": None}, "time_end"),
        ({"volume.outline_circle": {"center": {"lat": 47.398, "lng": 8.546}, "radius": {"value": 50.0, "units": "M"}}}, "volumes.0.volume"),  # two outlines
    ],
)
def test_bad_declared_volumes_are_a_422_naming_the_field(serve: Callable[..., Running], changes: dict[str, Any], field: str) -> None:
    s = serve(reference=REF, geoid_undulation_m=N_M)
    r = httpx.put(f"{s.base}/v1/vehicles/1/operational-intent", json={"volumes": [volume(**changes)]}, headers=s.headers(WRITE_KEY), timeout=TIMEOUT)
    assert r.status_code == 422 and field in r.text, r.text


def test_declared_volumes_need_a_convertible_altitude_and_a_vehicle(serve: Callable[..., Running]) -> None:
    s = serve(reference=REF)  # no geoid undulation: W84 heights cannot be converted
    r = httpx.put(f"{s.base}/v1/vehicles/1/operational-intent", json={"volumes": [volume()]}, headers=s.headers(WRITE_KEY), timeout=TIMEOUT)
    assert r.status_code == 422 and "volumes[0].volume.altitude_lower" in r.text and "geoid" in r.text, r.text
    s = serve(reference=REF, geoid_undulation_m=N_M)
    circle = {"center": {"lat": 47.398, "lng": 8.546}, "radius": {"value": 50.0}}
    ok = {"volumes": [volume(), volume(**{"volume.outline_polygon": None, "volume.outline_circle": circle})]}
    r = httpx.put(f"{s.base}/v1/vehicles/1/operational-intent", json=ok, headers=s.headers(WRITE_KEY), timeout=TIMEOUT)
    assert r.status_code == 404 and "bridge" in r.text  # valid volumes; no such vehicle
    assert httpx.put(f"{s.base}/v1/vehicles/1/operational-intent", json=ok, headers=s.headers(READ_KEY), timeout=TIMEOUT).status_code == 403
    c = httpx.get(f"{s.base}/v1/conformance", headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert c.status_code == 200 and c.json()["vehicles"] == [] and c.json()["t_s"] is None


def test_an_intent_as_geojson_is_valid_rfc_7946_with_the_same_volumes(serve: Callable[..., Running]) -> None:
    import geojson
    from shapely.geometry import shape

    s = serve(reference=REF, geoid_undulation_m=N_M)
    vols = parsed(post(s, "/v1/operational-intents", request()))
    r = post(s, "/v1/operational-intents?format=geojson", request())
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json", r.text
    fc = geojson.loads(r.text)
    assert fc.is_valid and fc["type"] == "FeatureCollection" and len(fc["features"]) == len(vols)
    for f, v in zip(fc["features"], vols, strict=True):
        assert f.is_valid and f["geometry"]["type"] == "Polygon"
        p = f["properties"]
        assert p["altitude_reference"] == "wgs84" and p["confidence"] == 0.95
        assert (p["alt_lower_m"], p["alt_upper_m"]) == (v.volume.altitude_lower.value, v.volume.altitude_upper.value)
        assert (p["time_start"], p["time_end"]) == (v.time_start.value, v.time_end.value)
        ring = shapely.Polygon([(q.lng, q.lat) for q in v.volume.outline_polygon.vertices])
        assert shape(f["geometry"]).hausdorff_distance(ring) < 1e-6  # degrees, the 1e-7 rounding
