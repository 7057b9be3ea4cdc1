"""End to end: a fleet vehicle over UDP (MAVLink 2, ``trajcast fleet``) and the service under uvicorn.
The vehicle declares a corridor as F3548 volumes, flies along it, then drifts off it; the service
warns (predicted_nonconforming) before the vehicle leaves and then finds it nonconforming, in
/v1/conformance, /v1/vehicles and the stream. Its live operational intent parses as F3548."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import shapely
from implicitdict import ImplicitDict
from uas_standards.astm.f3548.v21.api import Volume4D
from websockets.sync.client import connect

from sim.frames import AltitudeReference, GeoReference
from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, WRITE_KEY, Running
from tests.service.test_stream import next_of, ws_url

TIMEOUT = httpx.Timeout(30.0)
REF = (47.397742, 8.545594, 488.0)
SKIP_S = 45.0
DRIFT_S, DRIFT_M_S, HALF_WIDTH_M = 60.0, 1.5, 20.0  # from fleet time 60 s it drifts north at 1.5 m/s off a 40 m wide corridor
SCENARIO = f"""
description = "east at 5 m/s along a declared corridor, then drifting north off it"
reference = [{REF[0]}, {REF[1]}, {REF[2]}]

[[vehicle]]
sysid = 1
home_enu_m = [0.0, 0.0, 0.0]
yaw_deg = 90.0
path = [[25.0, 0.0, 0.0, 30.0], [{DRIFT_S}, 175.0, 0.0, 30.0], [180.0, 775.0, {DRIFT_M_S * 120.0}, 30.0]]
"""


def corridor(ref: GeoReference) -> dict[str, Any]:
    """The declared corridor as one F3548 Volume4D: 40 m wide along the path, -10..50 m up, for 10 minutes."""
    enu = np.array([[-50.0, -HALF_WIDTH_M, 0.0], [1500.0, -HALF_WIDTH_M, 0.0], [1500.0, HALF_WIDTH_M, 0.0], [-50.0, HALF_WIDTH_M, 0.0]])
    lat, lng, _ = ref.to_geodetic(enu, AltitudeReference.WGS84)
    lo, hi = (float(ref.to_geodetic(np.array([0.0, 0.0, z]), AltitudeReference.WGS84)[2]) for z in (-10.0, 50.0))
    now = datetime.now(UTC)
    return {
        "volume": {
            "outline_polygon": {"vertices": [{"lat": float(a), "lng": float(b)} for a, b in zip(lat, lng, strict=True)]},
            "altitude_lower": {"value": lo, "reference": "W84", "units": "M"},
            "altitude_upper": {"value": hi, "reference": "W84", "units": "M"},
        },
        "time_start": {"value": (now - timedelta(seconds=10)).isoformat().replace("+00:00", "Z"), "format": "RFC3339"},
        "time_end": {"value": (now + timedelta(minutes=10)).isoformat().replace("+00:00", "Z"), "format": "RFC3339"},
    }


def test_a_vehicle_drifting_off_its_declared_intent_is_warned_before_it_leaves(
    serve: Callable[..., Running], tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5, reference=REF)
    scenario = tmp_path / "drift.toml"
    scenario.write_text(SCENARIO)
    argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", str(scenario), "--target", f"udp:127.0.0.1:{port}", "--skip", str(SKIP_S)]
    fleet = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    read, write = s.headers(READ_KEY), s.headers(WRITE_KEY)
    try:
        deadline = time.monotonic() + FLEET_START_S
        while True:
            vehicles = httpx.get(f"{s.base}/v1/vehicles", headers=read, timeout=TIMEOUT).json()["vehicles"]
            if vehicles and vehicles[0]["position_enu_m"]:
                break
            assert time.monotonic() < deadline and fleet.poll() is None, "the fleet vehicle did not arrive"
            time.sleep(0.2)
        uid = vehicles[0]["id"]
        started = time.monotonic()  # the fleet's clock passed SKIP_S about now
        frame = httpx.get(f"{s.base}/v1/frame", headers=read, timeout=TIMEOUT).json()
        while frame["geoid_undulation_m"] is None:  # learned from the vehicle's GPS_RAW_INT
            assert time.monotonic() - started < 10.0, frame
            time.sleep(0.2)
            frame = httpx.get(f"{s.base}/v1/frame", headers=read, timeout=TIMEOUT).json()
        ref = GeoReference(frame["lat_deg"], frame["lng_deg"], frame["alt_amsl_m"], frame["geoid_undulation_m"])
        r = httpx.put(f"{s.base}/v1/vehicles/{uid}/operational-intent", json={"volumes": [corridor(ref)]}, headers=write, timeout=TIMEOUT)
        assert r.status_code == 200 and r.json()["volumes"] == 1, r.text
        # its own intent from its live forecast, as F3548, holding where it is
        live = httpx.get(f"{s.base}/v1/vehicles/{uid}/operational-intent?confidence=0.9&horizon_s=30", headers=read, timeout=TIMEOUT)
        assert live.status_code == 200, live.text
        first = ImplicitDict.parse(live.json()["volumes"][0], Volume4D)
        assert live.json()["vehicle_id"] == uid and first.volume.altitude_lower.reference == "W84"
        here = httpx.get(f"{s.base}/v1/vehicles/{uid}?frame=wgs84", headers=read, timeout=TIMEOUT).json()["position_geo"]
        outline = shapely.Polygon([(p.lng, p.lat) for p in first.volume.outline_polygon.vertices])
        assert outline.buffer(2e-5).covers(shapely.Point(here["lng_deg"], here["lat_deg"]))  # within ~2 m (it moved since)
        # conforming along the corridor, warned, then out
        seen: dict[str, dict[str, Any]] = {}
        out = None
        while out is None:
            assert time.monotonic() - started < 60.0 and fleet.poll() is None, seen
            got = httpx.get(f"{s.base}/v1/conformance", headers=read, timeout=TIMEOUT).json()["vehicles"]
            if not got:  # no live cycle since the intent was declared
                time.sleep(0.1)
                continue
            [c] = got
            assert c["id"] == uid and c["source"] == "operational_intent"
            seen.setdefault(c["state"], c)
            if c["state"] == "nonconforming":
                out = c
            time.sleep(0.2)
        assert "conforming" in seen and "predicted_nonconforming" in seen, seen
        warned = seen["predicted_nonconforming"]
        assert out["warned_s"] is not None and out["warned_s"] < out["outside_since_s"]
        lead = out["warning_lead_s"]
        assert lead == pytest.approx(out["outside_since_s"] - out["warned_s"])
        exit_error = warned["predicted_exit_s"] - out["outside_since_s"]
        timings = {"warning_lead_s": lead, "predicted_exit_error_s": exit_error, "true_drift_to_exit_s": (HALF_WIDTH_M + 1.0) / DRIFT_M_S}
        for name, value in timings.items():
            record_property(name, round(value, 3))
        print("conformance e2e:", {k: round(v, 2) for k, v in timings.items()})
        assert lead > 5.0, timings  # the drift takes 14 s to leave; the warning comes within a few cycles of its start
        assert abs(exit_error) < 3.0, timings
        assert out["distance_m"] > 1.0 and "outside its volumes" in out["reason"]
        listed = httpx.get(f"{s.base}/v1/vehicles", headers=read, timeout=TIMEOUT).json()["vehicles"]
        assert listed[0]["conformance"] == "nonconforming"
        metrics = httpx.get(f"{s.base}/metrics", headers=read, timeout=TIMEOUT).text
        assert 'trajcast_conformance_vehicles{state="nonconforming"} 1.0' in metrics, metrics[-2000:]
        with connect(ws_url(s, f"api_key={READ_KEY}")) as ws:
            snap = next_of(ws, "frame")  # the first: in full, the vehicle's detail with it
        [v] = snap["details"]
        assert v["conformance"]["state"] == "nonconforming" and v["conformance"]["warned_s"] == pytest.approx(out["warned_s"], abs=1e-3)
        [alert] = [a for a in snap["alerts"] if a.get("kind") == "conformance"]
        assert alert["vehicle"] == uid and alert["level"] == "warning" and alert["state"] == "nonconforming"
    finally:
        fleet.terminate()
        fleet.wait(timeout=10)
