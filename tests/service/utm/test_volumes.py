"""The service's 4-D volumes: validation, containment in space and time, and the signed distance
checked against shapely's own distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from service.utm.volumes import Volume, VolumeError, contains, distance_outside_m, polygon_problem, polygon_signed_distance_m, signed_distance_m, space_time_m3s

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


@pytest.mark.parametrize(
    ("vertices", "says"),
    [
        ([[0, 0], [1, 0]], "at least 3"),
        ([[0, 0], [1, 0], [1, 1], [0, 0]], "repeated"),
        ([[0, 0], [1, 1], [1, 0], [0, 1]], "cross"),
        ([[0, 0], [1, 1], [2, 2]], "no area"),
        ([[0, 0], [1, math.nan], [2, 2]], "not finite"),
    ],
)
def test_what_is_not_a_polygon_says_why(vertices: list[list[float]], says: str) -> None:
    why = polygon_problem(np.array(vertices, dtype=float))
    assert why is not None and says in why


def test_a_volume_refuses_reversed_bounds_and_is_made_counter_clockwise() -> None:
    with pytest.raises(VolumeError, match="z_min_m"):
        Volume(SQUARE, 5.0, 1.0, 0.0, 1.0)
    with pytest.raises(VolumeError, match="t_start_s"):
        Volume(SQUARE, 0.0, 1.0, 2.0, 1.0)
    with pytest.raises(VolumeError, match="polygon"):
        Volume(SQUARE[:2], 0.0, 1.0, 0.0, 1.0)
    v = Volume(SQUARE[::-1], 0.0, 1.0, 0.0, 1.0)
    assert shapely.Polygon(v.polygon_enu_m).exterior.is_ccw


def test_the_prism_distance_is_exact_inside_outside_above_and_at_a_corner() -> None:
    v = Volume(SQUARE, 0.0, 20.0, 0.0, 10.0)
    pts = np.array([[5.0, 5.0, 10.0], [15.0, 5.0, 10.0], [13.0, 14.0, 10.0], [5.0, 5.0, 23.0], [13.0, 14.0, 24.0], [5.0, 9.0, 19.5]])
    got = v.signed_distance_m(pts)
    np.testing.assert_allclose(got, [-5.0, 5.0, 5.0, 3.0, math.sqrt(9 + 16 + 16), -0.5])


def test_polygon_distances_match_shapely_on_a_concave_polygon(rng: np.random.Generator) -> None:
    poly = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 30.0], [20.0, 10.0], [0.0, 30.0]])  # a notch
    pts = rng.uniform(-20.0, 60.0, size=(2000, 2))
    got = polygon_signed_distance_m(poly, pts)
    shape = shapely.Polygon(poly)
    ref = np.array([shapely.distance(shape.exterior, shapely.Point(p)) for p in pts])
    inside = np.array([shape.contains(shapely.Point(p)) for p in pts])
    np.testing.assert_allclose(np.abs(got), ref, atol=1e-9)
    assert np.array_equal(got < 0, inside)


def test_time_decides_which_volumes_count() -> None:
    early = Volume(SQUARE, 0.0, 10.0, 0.0, 10.0)
    late = Volume(SQUARE + 100.0, 0.0, 10.0, 10.0, 20.0)
    p = np.array([[5.0, 5.0, 5.0], [105.0, 105.0, 5.0], [105.0, 105.0, 5.0], [5.0, 5.0, 5.0]])
    t = np.array([5.0, 5.0, 15.0, 25.0])
    d = signed_distance_m([early, late], t, p)
    assert d[0] < 0 and d[2] < 0  # each inside the volume of its time
    assert d[1] == pytest.approx(math.hypot(95.0, 95.0))  # at 5 s only the early one holds
    assert math.isinf(d[3])  # no volume at 25 s
    assert contains([early, late], t, p).tolist() == [True, False, True, False]
    assert distance_outside_m([early, late], p).tolist() == [0.0, 0.0, 0.0, 0.0]  # in space, whatever the time


def test_unbounded_volumes_and_space_time() -> None:
    column = Volume(SQUARE, -math.inf, 30.0, -math.inf, math.inf)
    assert contains([column], [1e9], [[5.0, 5.0, -1e4]]).tolist() == [True]
    v = Volume(SQUARE, 0.0, 2.0, 1.0, 4.0)
    assert space_time_m3s([v, v]) == pytest.approx(2 * 100.0 * 2.0 * 3.0)
