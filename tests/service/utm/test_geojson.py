"""GeoJSON output checked by two independent libraries: ``geojson`` (RFC 7946 structure: closed rings
of 4+ positions, valid members) and shapely (valid geometry, right-hand winding of RFC 7946 3.1.6);
what each shape covers checked in the tangent plane; the antimeridian cut, poles refused."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import shapely

from service.errors_http import http_status
from service.utm.geojson import (
    FormatError,
    GeoJSONError,
    GeoPath,
    conflict_feature,
    feature_collection,
    path_feature,
    point_feature,
    tube_feature,
    volume_feature,
    wants_geojson,
)
from service.utm.reference import UtcClock
from sim.frames import AltitudeReference, GeoReference, LocalFrame
from tests.service.utm.conftest import valid_geojson

W84, AMSL = AltitudeReference.WGS84, AltitudeReference.AMSL
REF = GeoReference(47.397742, 8.545594, 488.0, geoid_undulation_m=47.4)
CLOCK = UtcClock(monotonic=lambda: 0.0, wall=lambda: 1_750_000_000.0)


def straight(n: int = 31, east_m_s: float = 5.0, north_m_s: float = 0.0, ref: GeoReference = REF) -> GeoPath:
    t = np.arange(n, dtype=float)
    pos = np.column_stack([east_m_s * t, north_m_s * t, 30.0 + 0.5 * t])
    return GeoPath.from_enu(ref, 100.0 + t, pos)


def footprint_m(feature: dict[str, Any], frame: LocalFrame) -> shapely.Geometry:
    """A (Multi)Polygon feature's footprint back in a tangent plane (east, north m)."""
    g = feature["geometry"]
    polys = g["coordinates"] if g["type"] == "MultiPolygon" else [g["coordinates"]]
    out = []
    for rings in polys:
        en = [frame.to_enu_m(np.array(r)[:, 1], np.array(r)[:, 0], np.zeros(len(r)))[:, :2] for r in rings]
        out.append(shapely.Polygon(en[0], en[1:]))
    return shapely.union_all(out)


def test_a_path_is_a_line_string_in_lng_lat_alt_with_its_times() -> None:
    path = straight()
    f = valid_geojson(path_feature(path, {"vehicle": "1"}, clock=CLOCK, feature_id="fc-1"))
    c = np.array(f["geometry"]["coordinates"])
    assert f["geometry"]["type"] == "LineString" and f["id"] == "fc-1" and f["properties"]["vehicle"] == "1"
    np.testing.assert_allclose(c[:, 0], path.lng_deg, atol=1e-7)  # longitude first
    np.testing.assert_allclose(c[:, 1], path.lat_deg, atol=1e-7)
    np.testing.assert_allclose(c[:, 2], 488.0 + 47.4 + 30.0 + 0.5 * np.arange(31), atol=0.01)  # above the ellipsoid
    assert f["properties"]["altitude_reference"] == "wgs84" and f["properties"]["t_s"] == list(path.t_s)
    assert f["properties"]["times"][0] == "2025-06-15T15:08:20Z"  # 1_750_000_100 s
    no_geoid = GeoReference(47.397742, 8.545594, 488.0)  # undulation unknown: AMSL, and said so
    amsl = valid_geojson(path_feature(GeoPath.from_enu(no_geoid, path.t_s, np.column_stack([5.0 * np.arange(31), np.zeros(31), np.zeros(31)]))))
    assert amsl["properties"]["altitude_reference"] == "amsl" and amsl["geometry"]["coordinates"][0][2] == 488.0


def test_a_box_tube_covers_every_box_and_its_sweep_and_little_more() -> None:
    path = straight()  # 150 m east, boxes 4 m east-west by 6 m north-south
    f = valid_geojson(tube_feature(path, half_width_east_m=2.0, half_width_north_m=3.0, half_width_up_m=1.5, clock=CLOCK))
    assert f["geometry"]["type"] == "Polygon" and len(f["geometry"]["coordinates"]) == 1
    frame = LocalFrame(REF.lat_deg, REF.lon_deg, REF.alt_wgs84_m)
    area = footprint_m(f, frame)
    expected = shapely.box(-2.0, -3.0, 152.0, 3.0)  # the swept boxes of a straight path: one rectangle
    assert area.symmetric_difference(expected).area < 0.01 * expected.area
    assert area.buffer(0.05).covers(expected)
    props = f["properties"]
    # heights above the ellipsoid: 30 m up at the reference, 45 m up (ENU) 150 m east, 1.8 mm more (the Earth's curvature)
    assert props["alt_lower_m"] == pytest.approx(488.0 + 47.4 + 30.0 - 1.5, abs=1e-6)
    assert props["alt_upper_m"] == pytest.approx(488.0 + 47.4 + 45.0 + 1.5, abs=0.005)
    assert (props["t_start_s"], props["t_end_s"]) == (100.0, 130.0) and props["time_start"].endswith("Z")


def test_a_disc_tube_around_a_circle_has_a_clockwise_hole() -> None:
    """A vehicle circling at 100 m radius with 10 m discs: an annulus, its hole wound clockwise."""
    a = np.linspace(0.0, 2.0 * np.pi, 73)
    pos = np.column_stack([100.0 * np.cos(a), 100.0 * np.sin(a), np.full_like(a, 30.0)])
    centre = GeoPath.from_enu(REF, np.arange(a.size, dtype=float), pos)
    f = valid_geojson(tube_feature(centre, radius_m=10.0))
    rings = f["geometry"]["coordinates"]
    assert f["geometry"]["type"] == "Polygon" and len(rings) == 2
    frame = LocalFrame(REF.lat_deg, REF.lon_deg, REF.alt_wgs84_m)
    area = footprint_m(f, frame)
    ring = shapely.Point(0.0, 0.0).buffer(110.0, quad_segs=64).difference(shapely.Point(0.0, 0.0).buffer(90.0, quad_segs=64))
    assert area.symmetric_difference(ring).area < 0.02 * ring.area
    assert not area.covers(shapely.Point(0.0, 0.0)) and area.covers(shapely.Point(100.0, 0.0))


def test_a_volume_is_a_right_hand_polygon_whatever_the_winding_given() -> None:
    lat = np.array([47.39, 47.39, 47.40, 47.40])
    lng = np.array([8.54, 8.55, 8.55, 8.54])
    for la, lo in ((lat, lng), (lat[::-1], lng[::-1]), (np.append(lat, lat[0]), np.append(lng, lng[0]))):
        f = valid_geojson(volume_feature(la, lo, 500.0, 560.0, 10.0, 70.0, W84, {"volume": 0}, clock=CLOCK))
        assert len(f["geometry"]["coordinates"][0]) == 5
        expected = {"alt_lower_m": 500.0, "alt_upper_m": 560.0, "t_start_s": 10.0, "t_end_s": 70.0, "altitude_reference": "wgs84", "volume": 0}
        assert f["properties"].items() >= expected.items()
    with pytest.raises(GeoJSONError, match="at least 3"):
        volume_feature(lat[:2], lng[:2], 0, 1, 0, 1, W84)


def test_across_the_antimeridian_lines_and_polygons_are_cut_there() -> None:
    fiji = GeoReference(-16.79, 179.999, 10.0, geoid_undulation_m=50.0)
    path = straight(ref=fiji)  # 150 m east across 180 degrees
    f = valid_geojson(path_feature(path, clock=CLOCK))
    assert f["geometry"]["type"] == "MultiLineString"
    west, east = f["geometry"]["coordinates"]
    assert west[-1][0] == 180.0 and east[0][0] == -180.0 and west[-1][1] == east[0][1]
    t_w, t_e = f["properties"]["t_s"]
    assert t_w[-1] == t_e[0] and t_w[0] == 100.0 and t_e[-1] == 130.0 and len(f["properties"]["times"][1]) == len(east)
    assert len(west) + len(east) == 31 + 2  # every position, and the crossing point twice
    tube = valid_geojson(tube_feature(path, half_width_east_m=2.0, half_width_north_m=3.0))
    assert tube["geometry"]["type"] == "MultiPolygon" and len(tube["geometry"]["coordinates"]) == 2
    frame = LocalFrame(fiji.lat_deg, fiji.lon_deg, fiji.alt_wgs84_m)
    assert footprint_m(tube, frame).area == pytest.approx(154.0 * 6.0, rel=0.01)  # the two halves make the whole
    vol = valid_geojson(volume_feature([-16.80, -16.80, -16.78, -16.78], [179.99, -179.99, -179.99, 179.99], 0.0, 100.0, 0.0, 60.0, W84))
    assert vol["geometry"]["type"] == "MultiPolygon"
    assert {max(abs(p[0]) for p in poly[0]) for poly in vol["geometry"]["coordinates"]} == {180.0}


def test_a_polygon_around_a_pole_is_refused() -> None:
    """RFC 7946 has no faithful ring for it (a cap would need cutting at the pole and the antimeridian): 409."""
    with pytest.raises(GeoJSONError, match="pole") as err:
        volume_feature([89.99, 89.99, 89.99], [0.0, 120.0, -120.0], 0.0, 100.0, 0.0, 60.0, W84)
    assert http_status(err.value)[0] == 409
    near_pole = valid_geojson(volume_feature([89.99, 89.99, 89.995], [0.0, 10.0, 5.0], 0.0, 100.0, 0.0, 60.0, W84))  # beside it: fine
    assert near_pole["geometry"]["type"] == "Polygon"


def test_a_conflict_holds_both_paths_to_the_cpa_and_the_cpa_points() -> None:
    a = straight(east_m_s=5.0)
    b = GeoPath.from_enu(REF, a.t_s, np.column_stack([150.0 - 5.0 * np.arange(31.0), np.full(31, 10.0), np.full(31, 35.0)]))
    f = valid_geojson(feature_collection([conflict_feature(a, b, 115.5, {"pair": ["1", "2"], "h_dist_cpa_m": 10.0}, clock=CLOCK)]))["features"][0]
    path_a, path_b, cpa_a, cpa_b = f["geometry"]["geometries"]
    assert [g["type"] for g in (path_a, path_b, cpa_a, cpa_b)] == ["LineString", "LineString", "Point", "Point"]
    assert path_a["coordinates"][-1] == cpa_a["coordinates"] and path_b["coordinates"][-1] == cpa_b["coordinates"]
    frame = LocalFrame(REF.lat_deg, REF.lon_deg, REF.alt_wgs84_m)
    pa, pb = (frame.to_enu_m(c[1], c[0], c[2]) for c in (cpa_a["coordinates"], cpa_b["coordinates"]))
    np.testing.assert_allclose(pa[:2], [77.5, 0.0], atol=0.02)  # 15.5 s at 5 m/s
    np.testing.assert_allclose(pb[:2], [72.5, 10.0], atol=0.02)
    assert len(path_a["coordinates"]) == 17 and f["properties"]["geometries"] == ["path_a", "path_b", "cpa_a", "cpa_b"]
    assert f["properties"]["t_cpa_s"] == 115.5 and f["properties"]["pair"] == ["1", "2"]


def test_points_and_a_collection() -> None:
    fc = valid_geojson(feature_collection([point_feature(47.3977, 8.5456, 540.0, AMSL, {"id": "1"}), point_feature(47.3978, 8.5457, None, W84)]))
    assert fc["features"][0]["geometry"]["coordinates"] == [8.5456, 47.3977, 540.0] and len(fc["features"][1]["geometry"]["coordinates"]) == 2


@pytest.mark.parametrize(
    ("accept", "fmt", "want"),
    [
        (None, None, False),
        ("application/geo+json", None, True),
        ("application/json", None, False),
        ("*/*", None, False),
        ("application/geo+json;q=0.5, application/json", None, False),
        ("application/json;q=0.5, application/geo+json", None, True),
        ("application/geo+json, application/json", None, True),  # equal q: the first listed
        ("application/json, application/geo+json", None, False),
        ("application/geo+json;q=0", None, False),
        ("application/geo+json", "json", False),  # format= decides
        (None, "geojson", True),
        (None, "GeoJSON", True),
    ],
)
def test_geojson_is_wanted_by_format_or_accept(accept: str | None, fmt: str | None, want: bool) -> None:
    assert wants_geojson(accept, fmt) is want


def test_an_unknown_format_names_the_field() -> None:
    with pytest.raises(FormatError) as err:
        wants_geojson(None, "kml")
    assert str(err.value).startswith("format: 'kml'") and http_status(err.value)[0] == 422
