"""Fixtures and helpers of the UTM tests: a simulated fleet flying in this process (its true
positions recorded), the accuracy classes' limits, and GeoJSON checked by two libraries."""

from __future__ import annotations

import dataclasses
import json
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import geojson
import numpy as np
import pytest
import shapely
from shapely.geometry import shape

from sim.fleet.link import FleetLink, run
from sim.fleet.scenario import load_scenario
from sim.fleet.stack import Fleet
from sim.frames import M_PER_NMI

N_M = 47.4  # the geoid undulation the fleet's GPS receivers report (alt_ellipsoid - alt)
SKIP_S = 40.0  # the converging pair: both in the air, 250 m apart, flying head-on at 5 m/s (loss of separation at 60.1 s)


def limit_of(name: str) -> float:
    """The upper limit (m, m/s) of an F3411 accuracy class, read from its name: HA3m, HA005NM (0.05 NM), VA150m, SA03mps (0.3 m/s)."""
    m = re.fullmatch(r"[HVS]A(\d+)(m|NM|mps)", name)
    assert m, name
    digits, unit = m.groups()
    value = float(digits) / 10 ** (len(digits) - 1) if digits.startswith("0") else float(digits)
    return value * (M_PER_NMI if unit == "NM" else 1.0)


def valid_geojson(obj: dict[str, Any]) -> dict[str, Any]:
    """Through JSON text, validated by the geojson library; each geometry by shapely, with its rings'
    winding (exterior anticlockwise, holes clockwise) and closure."""
    text = json.dumps(obj, allow_nan=False)
    parsed = geojson.loads(text)
    assert parsed.is_valid, parsed.errors()
    for f in obj["features"] if obj["type"] == "FeatureCollection" else [obj]:
        geoms = f["geometry"]["geometries"] if f["geometry"]["type"] == "GeometryCollection" else [f["geometry"]]
        for g in geoms:
            s = shape(g)
            assert s.is_valid, shapely.validation.explain_validity(s)
            polygons = g["coordinates"] if g["type"] == "MultiPolygon" else [g["coordinates"]] if g["type"] == "Polygon" else []
            for rings in polygons:
                assert all(r[0] == r[-1] and len(r) >= 4 for r in rings)
                assert shapely.LinearRing(rings[0]).is_ccw, "exterior not anticlockwise"
                assert not any(shapely.LinearRing(r).is_ccw for r in rings[1:]), "a hole not clockwise"
            for p in g["coordinates"] if g["type"] in ("LineString", "MultiPoint") else [g["coordinates"]] if g["type"] == "Point" else []:
                assert -180 <= p[0] <= 180 and -90 <= p[1] <= 90
    return json.loads(text)


@dataclass
class LiveFleet:
    fleet: Fleet
    link: FleetLink
    t_mono_s: list[float]  # when each period's telemetry left (this process's time.monotonic, the service clock)
    pos_enu_m: list[np.ndarray]  # (B, 3) the vehicles' positions then, each from its own home
    lock: threading.Lock

    def flown_s(self) -> float:
        with self.lock:
            return self.t_mono_s[-1] - self.t_mono_s[0] if self.t_mono_s else 0.0

    def true_wgs84(self, t_s: float) -> np.ndarray:
        """(B, 3) each vehicle's latitude, longitude (degrees) and height above the ellipsoid (m) at service
        time t_s (waiting for the period after it: a time stamp may run a millisecond ahead of the send)."""
        deadline = time.monotonic() + 1.0
        while self.t_mono_s[-1] < t_s and time.monotonic() < deadline:
            time.sleep(0.005)
        with self.lock:
            t = np.array(self.t_mono_s)
            pos = np.array(self.pos_enu_m)
        assert t[0] <= t_s <= t[-1], (t_s, t[0], t[-1])
        at = np.array([[np.interp(t_s, t, pos[:, b, k]) for k in range(3)] for b in range(pos.shape[1])])
        lat, lon, amsl = self.link.home_geodetic(at)
        return np.column_stack([lat, lon, amsl + N_M])


@pytest.fixture
def live_fleet() -> Iterator[Callable[[int], LiveFleet]]:
    stop = threading.Event()
    threads: list[threading.Thread] = []

    def start(port: int) -> LiveFleet:
        scenario = load_scenario("converging", None, "paper-quadrotor")
        vehicles = [dataclasses.replace(v, geoid_undulation_m=N_M) for v in scenario.vehicles]
        fleet = Fleet(vehicles, scenario.wind, seed=0)
        link = FleetLink(fleet, [("127.0.0.1", port)] * fleet.n, bind_host="127.0.0.1")
        while fleet.t_s < SKIP_S - 1e-9:  # fast-forward, nothing sent
            fleet.step()
        live = LiveFleet(fleet, link, [], [], threading.Lock())
        step = fleet.step

        def recorded_step() -> None:  # run() sends each period's telemetry right after its step
            step()
            with live.lock:
                live.t_mono_s.append(time.monotonic())
                live.pos_enu_m.append(fleet.pos_m.copy())

        fleet.step = recorded_step  # type: ignore[method-assign]

        def fly() -> None:
            try:
                run(fleet, link, should_stop=stop.is_set)
            finally:
                link.close()

        thread = threading.Thread(target=fly, name="fleet", daemon=True)
        thread.start()
        threads.append(thread)
        return live

    yield start
    stop.set()
    for t in threads:
        t.join(timeout=10)
