"""F3411's areas: the view box and the polygon, their checks (each naming its field) and which points
they hold, across the antimeridian and around the poles; geodesic edges against pymap3d's Vincenty."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
import shapely
from pymap3d.vincenty import vdist, vreckon

from service.errors_http import http_status
from service.utm.area import MAX_DIAMETER_M, AreaError, AreaTooLargeError, parse_polygon, parse_view, polygon_from_vertices

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
# a 1 km square near Zurich, anticlockwise (south-west, south-east, north-east, north-west)
SQUARE = "47.3930,8.5400,47.3930,8.5532,47.4020,8.5532,47.4020,8.5400"


def reversed_pairs(text: str) -> str:
    v = text.split(",")
    pairs = [f"{v[k]},{v[k + 1]}" for k in range(0, len(v), 2)]
    return ",".join(pairs[::-1])


@pytest.mark.parametrize(
    ("field", "text", "says", "status"),
    [
        ("area", "47.39,8.54,47.40,8.54,47.40", "even count", 422),
        ("area", "91,8.54,47.40,8.54,47.40,8.55", "latitude 91 is outside [-90, 90]", 422),
        ("area", "47.39,8.54,-90.5,8.54,47.40,8.55", "point 2: latitude -90.5", 422),
        ("area", "47.39,8.54,47.40,181,47.40,8.55", "longitude 181", 422),
        ("area", "47.39,8.54,47.40,8.54", "at least 3", 422),
        ("area", "47.39,8.54,47.40,8.55,47.40,8.54,47.39,8.55", "edges cross", 422),  # a bow tie
        ("area", "47.39,8.54,47.40,8.54,47.40,8.55,47.39,8.54", "vertex 4 repeats vertex 1 (F3411 polygons are not closed", 422),
        ("area", "47.39,8.54,47.40,8.54,47.40,8.55,47.40,8.54", "vertex 4 repeats vertex 2", 422),
        ("area", "47.39,8.54,47.40,8.54,47.41,8.54", "no area", 422),  # collinear
        ("area", "47.39,8.54,47.40,eight,47.40,8.55", "value 4 ('eight') is not a number", 422),
        ("area", "47.39,8.54,nan,8.54,47.40,8.55", "not finite", 422),
        ("area", "47.0,8.5,47.1,8.5,47.1,8.6", "more than the 7 km allowed", 413),
        ("view", "47.39,8.54,47.40", "even count", 422),
        ("view", "47.39,8.54,47.40,8.55,47.41,8.56", "3 points: a view is two opposite corners", 422),
        ("view", "47.39,8.54,47.39,8.55", "no area", 422),
        ("view", "95,8.54,47.40,8.55", "latitude 95", 422),
        ("view", "47.30,8.50,47.40,8.60", "more than the 7 km allowed", 413),
    ],
)
def test_bad_areas_name_the_field(field: str, text: str, says: str, status: int) -> None:
    parse = parse_polygon if field == "area" else parse_view
    with pytest.raises(AreaError) as err:
        parse(text)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ") and says in str(err.value), str(err.value)
    assert http_status(err.value)[0] == status
    assert isinstance(err.value, AreaTooLargeError) == (status == 413)


def test_the_size_limit_is_the_distance_between_corners_on_the_ellipsoid() -> None:
    """A view just under 7 km of diagonal passes, just over fails; the chord it measures is the
    geodesic (Vincenty) to a millimetre."""
    lat1, lng1 = 47.39, 8.54
    for d_m, ok in ((MAX_DIAMETER_M - 1.0, True), (MAX_DIAMETER_M + 1.0, False)):
        lat2, lng2 = vreckon(lat1, lng1, d_m, 40.0, ell=WGS84)
        text = f"{lat1},{lng1},{float(lat2)},{float(lng2)}"
        if ok:
            box = parse_view(text)
            assert box.diameter_m == pytest.approx(float(vdist(lat1, lng1, lat2, lng2, ell=WGS84)[0]), abs=1e-3)
        else:
            with pytest.raises(AreaTooLargeError):
                parse_view(text)


def test_a_view_holds_what_lies_between_its_corners_whichever_corners_are_given() -> None:
    inside, outside = ([47.395, 8.545], [47.3955, 8.5499]), ([47.401, 8.545], [47.395, 8.5501], [47.389, 8.539])
    for text in ("47.39,8.54,47.40,8.55", "47.40,8.55,47.39,8.54", "47.39,8.55,47.40,8.54"):
        box = parse_view(text)
        assert box.contains(*np.array(inside).T).all()
        assert not box.contains(*np.array(outside).T).any()


def test_a_view_across_the_antimeridian_is_the_short_way_round() -> None:
    box = parse_view("-16.80,179.98,-16.78,-179.99")  # Fiji, 3.3 km wide
    assert box.diameter_m < 4000.0
    assert box.contains([-16.79, -16.79, -16.79], [179.99, 180.0, -179.995]).all()
    assert not box.contains([-16.79, -16.79], [0.0, 179.97]).any()


def test_a_view_at_the_pole() -> None:
    box = parse_view("89.99,0,90,10")
    assert box.contains([90.0, 89.995], [0.0, 5.0]).all()
    assert not box.contains([89.995, -90.0], [20.0, 0.0]).any()


def test_a_polygon_holds_the_same_points_in_either_winding() -> None:
    lat = np.linspace(47.3925, 47.4025, 41)
    lng = np.linspace(8.5395, 8.5537, 41)
    grid_lat, grid_lng = (a.ravel() for a in np.meshgrid(lat, lng))
    a = parse_polygon(SQUARE).contains(grid_lat, grid_lng)
    b = parse_polygon(reversed_pairs(SQUARE)).contains(grid_lat, grid_lng)
    assert (a == b).all() and 0 < a.sum() < a.size
    # the square's edges run along parallels and meridians to within the parallels' curvature: a
    # point 2 m inside each edge's midpoint is in, 2 m outside is out
    deg_lat = 2.0 / 111_200.0
    deg_lng = 2.0 / (111_200.0 * np.cos(np.radians(47.4)))
    mid_lat, mid_lng = (47.3930 + 47.4020) / 2, (8.5400 + 8.5532) / 2
    probes_in = ([47.3930 + deg_lat, mid_lng], [47.4020 - deg_lat, mid_lng], [mid_lat, 8.5400 + deg_lng], [mid_lat, 8.5532 - deg_lng])
    probes_out = ([47.3930 - deg_lat, mid_lng], [47.4020 + deg_lat, mid_lng], [mid_lat, 8.5400 - deg_lng], [mid_lat, 8.5532 + deg_lng])
    square = parse_polygon(SQUARE)
    assert square.contains(*np.array(probes_in).T).all()
    assert not square.contains(*np.array(probes_out).T).any()


def test_polygon_edges_are_geodesics_to_a_millimetre() -> None:
    """F3411's polygon edges are shortest paths: the geodesic's midpoint (Vincenty) between two
    vertices 6.9 km apart lies on the tangent-plane edge within a millimetre."""
    lat0, lng0 = 47.39, 8.54
    lat1, lng1 = (float(x) for x in vreckon(lat0, lng0, 6900.0, 60.0, ell=WGS84))
    lat2, lng2 = (float(x) for x in vreckon(lat0, lng0, 500.0, 150.0, ell=WGS84))
    poly = polygon_from_vertices([lat0, lat1, lat2], [lng0, lng1, lng2], "area")
    d_m, az = vdist(lat0, lng0, lat1, lng1, ell=WGS84)
    mid_lat, mid_lng = vreckon(lat0, lng0, float(d_m) / 2.0, float(az), ell=WGS84)
    mid = poly.frame.to_enu_m(float(mid_lat), float(mid_lng), 0.0)
    assert shapely.Point(mid[0], mid[1]).distance(poly.plane.exterior) < 1e-3


def test_polygons_across_the_antimeridian_and_around_the_poles() -> None:
    fiji = parse_polygon("-16.80,179.98,-16.80,-179.99,-16.78,-179.99,-16.78,179.98")
    assert fiji.contains([-16.79, -16.79, -16.79], [179.99, 180.0, -180.0]).all()
    assert not fiji.contains([-16.79, 16.79], [0.0, -0.005]).any()  # nor the far side of the Earth through the tangent plane
    north = parse_polygon("89.99,0,89.99,120,89.99,-120")  # a triangle around the North Pole, 1.9 km across
    assert north.contains([90.0, 89.997, 89.997], [0.0, 60.0, -170.0]).all()  # its inner circle: 558 m
    assert not north.contains([-90.0, 89.98, 89.994, 0.0], [0.0, 0.0, 60.0, 0.0]).any()
    south = parse_polygon("-89.99,0,-89.99,-120,-89.99,120")
    assert south.contains([-90.0], [45.0]).all() and not south.contains([90.0], [45.0]).any()
    with pytest.raises(AreaError, match="vertex 3 repeats vertex 2"):  # the pole is one point, whatever its longitude
        parse_polygon("89.99,0,90,0,90,90")
