"""Volumes as ASTM F3548-21 Volume4D (uas-standards), parsed back into the standard's types and checked
field by field against pymap3d's own conversions, and the way back."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import numpy as np
import pymap3d
import pytest
import shapely
from implicitdict import ImplicitDict
from uas_standards.astm.f3548.v21.api import Volume4D

from service.utm.f3548 import GeoidUnknownError, from_volume4d, to_volume4d
from service.utm.reference import UtcClock
from service.utm.volumes import Volume
from sim.frames import GeoReference

REF = (47.397742, 8.545594, 488.0)
N_M = 47.3
POLY = np.array([[800.0, -300.0], [1400.0, -250.0], [1350.0, 300.0], [900.0, 200.0]])


def test_out_every_field_parses_back_and_holds_the_prism() -> None:
    ref = GeoReference(*REF, N_M)
    clock = UtcClock(monotonic=lambda: 1000.0, wall=lambda: 1.7e9)
    vol = Volume(POLY, 20.0, 60.0, 1010.0, 1070.5)
    [v4] = [ImplicitDict.parse(json.loads(json.dumps(v)), Volume4D) for v in to_volume4d([vol], ref, clock)]
    v3 = v4.volume
    assert v3.altitude_lower.reference == "W84" and v3.altitude_lower.units == "M"
    assert v3.altitude_upper.reference == "W84" and v3.altitude_upper.units == "M"
    assert v4.time_start.format == "RFC3339" and v4.time_end.format == "RFC3339"
    assert v4.time_start.value.endswith("Z") and v4.time_end.value.endswith("Z")
    assert v4.time_start.value.datetime == datetime.fromtimestamp(1.7e9 + 10.0, tz=UTC)
    assert v4.time_end.value.datetime == datetime.fromtimestamp(1.7e9 + 70.5, tz=UTC)
    assert v3.get("outline_circle") is None
    # vertices: pymap3d's ENU -> geodetic at the reference's ellipsoid point
    h0 = REF[2] + N_M
    mid = 40.0
    lat, lng, _ = pymap3d.enu2geodetic(POLY[:, 0], POLY[:, 1], np.full(4, mid), REF[0], REF[1], h0, ell=pymap3d.Ellipsoid.from_name("wgs84"))
    got = np.array([[p.lat, p.lng] for p in v3.outline_polygon.vertices])
    order = np.argsort(got[:, 0])
    np.testing.assert_allclose(got[order], np.column_stack([lat, lng])[np.argsort(lat)], atol=1e-9)
    # the altitudes hold every point of the prism's bottom and top faces (sampled inside the polygon)
    shape = shapely.Polygon(POLY)
    xs, ys = np.meshgrid(np.linspace(800, 1400, 40), np.linspace(-300, 300, 40))
    inside = [(x, y) for x, y in zip(xs.ravel(), ys.ravel(), strict=True) if shape.contains(shapely.Point(x, y))]
    px, py = np.array(inside).T
    _, _, h_bottom = pymap3d.enu2geodetic(px, py, np.full(px.size, 20.0), REF[0], REF[1], h0)
    _, _, h_top = pymap3d.enu2geodetic(px, py, np.full(px.size, 60.0), REF[0], REF[1], h0)
    assert v3.altitude_lower.value <= h_bottom.min() + 1e-6
    assert v3.altitude_upper.value >= h_top.max() - 1e-6
    assert h_bottom.min() - v3.altitude_lower.value < 0.2 and v3.altitude_upper.value - h_top.max() < 0.2  # tight


def test_back_to_the_service_volume_within_centimetres() -> None:
    ref = GeoReference(*REF, N_M)
    clock = UtcClock()
    vol = Volume(POLY, 20.0, 60.0, 1010.0, 1070.5)
    [back] = from_volume4d([ImplicitDict.parse(json.loads(json.dumps(v)), Volume4D) for v in to_volume4d([vol], ref, clock)], ref, clock)
    a = shapely.Polygon(vol.polygon_enu_m)
    b = shapely.Polygon(back.polygon_enu_m)
    assert a.hausdorff_distance(b) < 1e-3  # m
    assert back.z_min_m == pytest.approx(20.0, abs=0.3) and back.z_max_m == pytest.approx(60.0, abs=0.3)
    assert back.t_start_s == pytest.approx(1010.0, abs=1e-5) and back.t_end_s == pytest.approx(1070.5, abs=1e-5)


def test_without_the_geoid_undulation_out_is_a_state_error_saying_how_to_set_it() -> None:
    with pytest.raises(GeoidUnknownError, match="geoid_undulation_m"):
        to_volume4d([Volume(POLY, 0.0, 1.0, 0.0, 1.0)], GeoReference(*REF), UtcClock())
