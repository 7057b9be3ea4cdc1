"""sim.frames: every conversion on points whose answer is known exactly, plus round trips.

The expected values are computed independently of the module under test: rotation matrices for
the attitude, the reduced-latitude parametrisation of the ellipsoid and a published EPSG example
for geodetic -> ECEF, and the radii of curvature for the local frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from sim import frames as fr

# PX4 SITL's home, the reference of the shipped fleet scenarios
REF_LAT, REF_LON, REF_ALT = 47.397742, 8.545594, 488.0
A = 6378137.0  # WGS-84 defining constants, written out again on purpose
F = 1.0 / 298.257223563
B = A * (1.0 - F)
E2 = F * (2.0 - F)


# --- helpers -------------------------------------------------------------------------------------
def _wrapped_diff(a: float | NDArray[np.float64], b: float | NDArray[np.float64]) -> NDArray[np.float64]:
    """a - b as an angle in [-pi, pi]."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return np.arctan2(np.sin(d), np.cos(d))


def _rot_zyx(roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    """Body -> world rotation of ZYX Euler angles: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _euler_zyx(r: NDArray[np.float64]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a body -> world rotation matrix (pitch away from +-pi/2)."""
    return math.atan2(r[2, 1], r[2, 2]), -math.asin(r[2, 0]), math.atan2(r[1, 0], r[0, 0])


def _ecef_reduced_latitude(lat_deg: float, lon_deg: float, h_m: float) -> NDArray[np.float64]:
    """Geodetic -> ECEF through the reduced latitude beta (tan beta = (b/a) tan phi): the surface
    point (a cos beta, b sin beta) in the meridian plane, then h along the ellipsoid normal."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    beta = math.atan2(B * math.sin(phi), A * math.cos(phi))
    p = A * math.cos(beta) + h_m * math.cos(phi)
    z = B * math.sin(beta) + h_m * math.sin(phi)
    return np.array([p * math.cos(lam), p * math.sin(lam), z])


def _radii(lat_deg: float) -> tuple[float, float]:
    """(meridian radius M, prime vertical radius N) of curvature at a latitude."""
    s2 = math.sin(math.radians(lat_deg)) ** 2
    return A * (1.0 - E2) / (1.0 - E2 * s2) ** 1.5, A / math.sqrt(1.0 - E2 * s2)


# --- units -----------------------------------------------------------------------------------------
def test_unit_constants_are_the_international_definitions() -> None:
    assert fr.ft_to_m(1.0) == 0.3048 and fr.m_to_ft(0.3048) == pytest.approx(1.0, abs=1e-15)
    assert fr.ft_to_m(1000.0) == pytest.approx(304.8, abs=1e-12)
    assert fr.knots_to_m_s(3600.0) == pytest.approx(1852.0, abs=1e-9)
    assert fr.m_s_to_knots(1852.0 / 3600.0) == pytest.approx(1.0, abs=1e-15)


# --- ENU <-> NED -------------------------------------------------------------------------------------
def test_enu_to_ned_swaps_the_horizontal_axes_and_negates_up() -> None:
    np.testing.assert_array_equal(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    # east 5 m, north 0, up 10 m  ->  north 0, east 5, down -10
    np.testing.assert_array_equal(fr.enu_to_ned([5.0, 0.0, 10.0]), [0.0, 5.0, -10.0])


def test_enu_ned_swap_is_an_involution_on_any_leading_shape(rng: np.random.Generator) -> None:
    v = rng.normal(size=(4, 7, 3)) * 100.0
    ned = fr.enu_to_ned(v)
    assert ned.shape == v.shape
    np.testing.assert_array_equal(ned[..., 0], v[..., 1])
    np.testing.assert_array_equal(ned[..., 1], v[..., 0])
    np.testing.assert_array_equal(ned[..., 2], -v[..., 2])
    np.testing.assert_array_equal(fr.ned_to_enu(ned), v)
    np.testing.assert_array_equal(fr.enu_to_ned(fr.enu_to_ned(v)), v)


# --- angles ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [(0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi), (-3 * math.pi, math.pi), (2 * math.pi, 0.0), (1.5 * math.pi, -0.5 * math.pi)],
)
def test_wrap_angle_is_in_the_half_open_interval(angle: float, wrapped: float) -> None:
    assert fr.wrap_angle_rad(angle) == pytest.approx(wrapped, abs=1e-12)
    assert float(fr.wrap_angle_array_rad(angle)) == pytest.approx(wrapped, abs=1e-12)


def test_wrap_angle_array_agrees_with_the_scalar_form(rng: np.random.Generator) -> None:
    a = rng.uniform(-50.0, 50.0, 500)
    out = fr.wrap_angle_array_rad(a)
    assert np.all(out > -math.pi) and np.all(out <= math.pi)
    np.testing.assert_allclose(out, [fr.wrap_angle_rad(x) for x in a], atol=1e-12)
    np.testing.assert_allclose(np.cos(out), np.cos(a), atol=1e-12)  # the same direction
    np.testing.assert_allclose(np.sin(out), np.sin(a), atol=1e-12)


@pytest.mark.parametrize(
    ("heading_ned", "yaw_enu"),
    [
        (0.0, math.pi / 2),  # facing north
        (math.pi / 2, 0.0),  # facing east
        (math.pi, -math.pi / 2),  # facing south
        (-math.pi / 2, math.pi),  # facing west: pi, not -pi
        (1.5 * math.pi, math.pi),  # west given as 270 degrees
        (math.radians(45.0), math.radians(45.0)),  # north-east is its own mirror image
        (math.radians(-135.0), math.radians(-135.0)),  # so is south-west
        (2 * math.pi, math.pi / 2),
    ],
)
def test_yaw_ned_to_enu_on_the_compass_points(heading_ned: float, yaw_enu: float) -> None:
    assert float(fr.yaw_ned_to_enu_rad(heading_ned)) == pytest.approx(yaw_enu, abs=1e-12)
    # the inverse maps back to the heading, as an angle
    assert float(_wrapped_diff(fr.yaw_enu_to_ned_rad(yaw_enu), heading_ned)) == pytest.approx(0.0, abs=1e-12)


def test_yaw_conversion_is_an_involution_elementwise_and_keeps_nan(rng: np.random.Generator) -> None:
    yaw = rng.uniform(-10.0, 10.0, 300)
    enu = fr.yaw_ned_to_enu_rad(yaw)
    assert enu.shape == yaw.shape and np.all(enu > -math.pi) and np.all(enu <= math.pi)
    np.testing.assert_allclose(_wrapped_diff(enu, math.pi / 2 - yaw), 0.0, atol=1e-12)
    np.testing.assert_allclose(_wrapped_diff(fr.yaw_enu_to_ned_rad(enu), yaw), 0.0, atol=1e-12)
    # the heading's direction vector (north, east) equals the yaw's direction vector (east, north) swapped
    np.testing.assert_allclose(np.cos(enu), np.sin(yaw), atol=1e-12)
    np.testing.assert_allclose(np.sin(enu), np.cos(yaw), atol=1e-12)
    out = fr.yaw_ned_to_enu_rad([0.0, math.nan])
    assert out[0] == pytest.approx(math.pi / 2) and math.isnan(out[1])


def test_attitude_enu_to_ned_signs_on_simple_attitudes() -> None:
    roll, pitch, yaw = fr.attitude_enu_to_ned_rad(0.1, 0.2, 0.0)  # FLU, facing east
    assert float(roll) == pytest.approx(0.1, abs=1e-15)  # roll unchanged
    assert float(pitch) == pytest.approx(-0.2, abs=1e-15)  # pitch changes sign
    assert float(yaw) == pytest.approx(math.pi / 2, abs=1e-15)  # facing east: heading 90 degrees
    _, _, yaw_north = fr.attitude_enu_to_ned_rad(0.0, 0.0, math.pi / 2)
    assert float(yaw_north) == pytest.approx(0.0, abs=1e-15)


def test_attitude_enu_to_ned_matches_the_rotation_matrices(rng: np.random.Generator) -> None:
    """R_ned_frd = S R_enu_flu D, S the ENU <-> NED swap, D = diag(1, -1, -1) the FRD <-> FLU flip."""
    s = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    d = np.diag([1.0, -1.0, -1.0])
    n = 200
    roll = rng.uniform(-math.pi, math.pi, n)
    pitch = rng.uniform(-1.4, 1.4, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    out_roll, out_pitch, out_yaw = fr.attitude_enu_to_ned_rad(roll, pitch, yaw)
    for k in range(n):
        want = _euler_zyx(s @ _rot_zyx(roll[k], pitch[k], yaw[k]) @ d)
        got = (out_roll[k], out_pitch[k], out_yaw[k])
        np.testing.assert_allclose(_wrapped_diff(np.array(got), np.array(want)), 0.0, atol=1e-9, err_msg=f"attitude {k}")
    # its own inverse
    back = fr.attitude_enu_to_ned_rad(out_roll, out_pitch, out_yaw)
    np.testing.assert_array_equal(back[0], roll)
    np.testing.assert_allclose(back[1], pitch, atol=0)
    np.testing.assert_allclose(_wrapped_diff(back[2], yaw), 0.0, atol=1e-12)


# --- geodetic <-> ECEF ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("lla", "xyz"),
    [
        ((0.0, 0.0, 0.0), (A, 0.0, 0.0)),
        ((0.0, 90.0, 0.0), (0.0, A, 0.0)),
        ((0.0, 180.0, 0.0), (-A, 0.0, 0.0)),
        ((0.0, -90.0, 100.0), (0.0, -(A + 100.0), 0.0)),
        ((90.0, 0.0, 0.0), (0.0, 0.0, 6356752.314245)),
        ((-90.0, 0.0, 0.0), (0.0, 0.0, -6356752.314245)),
        ((90.0, 0.0, 1000.0), (0.0, 0.0, 6357752.314245)),
    ],
)
def test_geodetic_to_ecef_on_the_axes(lla: tuple[float, float, float], xyz: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(fr.geodetic_to_ecef_m(*lla), xyz, rtol=0, atol=1e-6)


def test_geodetic_to_ecef_on_the_epsg_example_point() -> None:
    """EPSG Guidance Note 7-2 (geographic/geocentric conversions), WGS 84: 53 48 33.820 N,
    2 07 46.380 E, h = 73.0 m is X = 3771793.968, Y = 140253.342, Z = 5124304.349 m (printed to mm)."""
    lat = 53.0 + 48.0 / 60.0 + 33.820 / 3600.0
    lon = 2.0 + 7.0 / 60.0 + 46.380 / 3600.0
    np.testing.assert_allclose(fr.geodetic_to_ecef_m(lat, lon, 73.0), [3771793.968, 140253.342, 5124304.349], rtol=0, atol=1e-3)


def test_geodetic_to_ecef_matches_the_reduced_latitude_form(rng: np.random.Generator) -> None:
    lat = rng.uniform(-90.0, 90.0, 300)
    lon = rng.uniform(-180.0, 180.0, 300)
    h = rng.uniform(-500.0, 20_000.0, 300)
    got = fr.geodetic_to_ecef_m(lat, lon, h)
    assert got.shape == (300, 3)
    want = np.array([_ecef_reduced_latitude(*p) for p in zip(lat, lon, h, strict=True)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # broadcasting: one latitude, many longitudes
    assert fr.geodetic_to_ecef_m(45.0, np.array([0.0, 90.0]), 0.0).shape == (2, 3)


def test_ecef_to_geodetic_round_trip_from_the_ground_to_20_km_and_near_the_poles(rng: np.random.Generator) -> None:
    n = 4000
    lat = np.concatenate(
        [
            rng.uniform(-90.0, 90.0, n),
            90.0 - rng.uniform(0.0, 1e-3, n // 4),  # within about 100 m of the north pole
            -90.0 + rng.uniform(0.0, 1e-3, n // 4),
            [90.0, -90.0, 0.0, 45.0, -45.0],
        ]
    )
    m = lat.size
    lon = rng.uniform(-180.0, 180.0, m)
    lon[-5:] = [0.0, 0.0, 180.0, -180.0 + 1e-9, 179.999999]
    h = rng.uniform(-500.0, 20_000.0, m)
    h[-5:] = [0.0, 20_000.0, -500.0, 1.0, 10_000.0]
    lat2, lon2, h2 = fr.ecef_to_geodetic(fr.geodetic_to_ecef_m(lat, lon, h))
    np.testing.assert_allclose(lat2, lat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(h2, h, rtol=0, atol=1e-6)
    not_pole = np.abs(lat) < 90.0
    dlon = np.degrees(_wrapped_diff(np.radians(lon2[not_pole]), np.radians(lon[not_pole])))
    np.testing.assert_allclose(dlon, 0.0, atol=1e-9)
    # and the other way: ECEF -> geodetic -> ECEF, to a micrometre
    ecef = fr.geodetic_to_ecef_m(lat, lon, h)
    np.testing.assert_allclose(fr.geodetic_to_ecef_m(*fr.ecef_to_geodetic(ecef)), ecef, rtol=0, atol=1e-6)


def test_ecef_to_geodetic_on_the_axes() -> None:
    lat, lon, h = fr.ecef_to_geodetic(np.array([[A, 0.0, 0.0], [0.0, A + 10.0, 0.0], [0.0, 0.0, B + 5.0], [0.0, 0.0, -B]]))
    np.testing.assert_allclose(lat, [0.0, 0.0, 90.0, -90.0], atol=1e-12)
    np.testing.assert_allclose(lon[:2], [0.0, 90.0], atol=1e-12)
    np.testing.assert_allclose(h, [0.0, 10.0, 5.0, 0.0], atol=1e-6)


# --- the local ENU frame -----------------------------------------------------------------------------------
@pytest.fixture
def frame() -> fr.LocalFrame:
    return fr.LocalFrame(REF_LAT, REF_LON, REF_ALT)


def test_local_frame_reference_is_the_origin(frame: fr.LocalFrame) -> None:
    np.testing.assert_allclose(frame.to_enu_m(REF_LAT, REF_LON, REF_ALT), [0.0, 0.0, 0.0], atol=1e-9)
    lat, lon, alt = frame.to_geodetic([0.0, 0.0, 0.0])
    assert (float(lat), float(lon), float(alt)) == pytest.approx((REF_LAT, REF_LON, REF_ALT), abs=1e-9)
    assert (frame.lat_deg, frame.lon_deg, frame.alt_m) == (REF_LAT, REF_LON, REF_ALT)


@pytest.mark.parametrize("offset", [(0.0, 1000.0, 0.0), (1000.0, 0.0, 0.0), (0.0, 0.0, 1000.0), (-1000.0, 1000.0, -200.0), (35_000.0, -20_000.0, 5_000.0)])
def test_local_frame_round_trips_to_a_micrometre(frame: fr.LocalFrame, offset: tuple[float, float, float]) -> None:
    geo = frame.to_geodetic(np.array(offset))
    np.testing.assert_allclose(frame.to_enu_m(*geo), offset, rtol=0, atol=1e-6)


def test_local_frame_axes_point_east_north_up(frame: fr.LocalFrame) -> None:
    m, n = _radii(REF_LAT)
    lat, lon, alt = frame.to_geodetic([0.0, 1000.0, 0.0])  # 1 km north on the tangent plane
    assert float(lon) == pytest.approx(REF_LON, abs=1e-12)
    assert float(lat) - REF_LAT == pytest.approx(math.degrees(1000.0 / (m + REF_ALT)), rel=1e-6)
    assert float(alt) - REF_ALT == pytest.approx(1000.0**2 / (2 * (m + REF_ALT)), abs=1e-5)  # the plane rises above the ellipsoid
    lat, lon, alt = frame.to_geodetic([1000.0, 0.0, 0.0])  # 1 km east: lon grows, lat drops a hair (a great circle)
    assert float(lon) - REF_LON == pytest.approx(math.degrees(1000.0 / ((n + REF_ALT) * math.cos(math.radians(REF_LAT)))), rel=1e-6)
    assert -1e-5 < float(lat) - REF_LAT < 0.0
    assert float(alt) - REF_ALT == pytest.approx(1000.0**2 / (2 * (n + REF_ALT)), abs=1e-5)


def test_local_frame_small_steps_match_the_radii_of_curvature(frame: fr.LocalFrame) -> None:
    """1e-7 degrees of latitude at 47 N is (M + h) dphi, about 0.0111 m north; of longitude
    (N + h) cos(phi) dlambda, about 0.0075 m east. M, N: meridian and prime vertical radii."""
    m, n = _radii(REF_LAT + 0.5e-7)
    d = math.radians(1e-7)
    north = frame.to_enu_m(REF_LAT + 1e-7, REF_LON, REF_ALT)
    assert north[1] == pytest.approx(0.0111, abs=5e-5)
    np.testing.assert_allclose(north, [0.0, (m + REF_ALT) * d, 0.0], rtol=0, atol=5e-9)
    east = frame.to_enu_m(REF_LAT, REF_LON + 1e-7, REF_ALT)
    np.testing.assert_allclose(east, [(n + REF_ALT) * math.cos(math.radians(REF_LAT)) * d, 0.0, 0.0], rtol=0, atol=5e-9)


def test_local_frame_up_is_the_ellipsoid_normal(frame: fr.LocalFrame) -> None:
    """Straight up keeps latitude and longitude; a geocentric 'up' would drift north by
    h sin(phi - phi_geocentric), over 3 m per km at 47 N."""
    np.testing.assert_allclose(frame.to_enu_m(REF_LAT, REF_LON, REF_ALT + 1000.0), [0.0, 0.0, 1000.0], rtol=0, atol=1e-6)
    lat, lon, alt = frame.to_geodetic([0.0, 0.0, 20_000.0])
    assert float(lat) == pytest.approx(REF_LAT, abs=1e-11) and float(lon) == pytest.approx(REF_LON, abs=1e-11)
    assert float(alt) == pytest.approx(REF_ALT + 20_000.0, abs=1e-6)
    rot = fr.enu_rotation(REF_LAT, REF_LON)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(np.cross(rot[0], rot[1]), rot[2], atol=1e-15)  # right-handed: east x north = up
    # the up row is the normal, the gradient of x^2/a^2 + y^2/a^2 + z^2/b^2 at the reference
    p = fr.geodetic_to_ecef_m(REF_LAT, REF_LON, 0.0)
    grad = np.array([p[0] / A**2, p[1] / A**2, p[2] / B**2])
    np.testing.assert_allclose(rot[2], grad / np.linalg.norm(grad), atol=1e-12)


def test_local_frames_elsewhere_round_trip(rng: np.random.Generator) -> None:
    for lat0, lon0, alt0 in [(0.0, 0.0, 0.0), (-33.9, 151.2, 40.0), (89.9, -179.5, 2_000.0), (-90.0, 180.0, 0.0)]:
        f = fr.LocalFrame(lat0, lon0, alt0)
        pts = rng.uniform(-5_000.0, 5_000.0, size=(50, 3))
        np.testing.assert_allclose(f.to_enu_m(*f.to_geodetic(pts)), pts, rtol=0, atol=1e-6, err_msg=repr(f))


@pytest.mark.parametrize(
    "ref", [(90.0001, 0.0, 0.0), (-91.0, 0.0, 0.0), (0.0, 180.5, 0.0), (0.0, -181.0, 0.0), (0.0, 0.0, math.nan), (0.0, 0.0, math.inf), (math.nan, 0.0, 0.0)]
)
def test_local_frame_rejects_an_invalid_reference(ref: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError, match="reference point"):
        fr.LocalFrame(*ref)


@pytest.mark.parametrize(
    ("lat", "lon", "alt", "why"),
    [
        (0.0, 0.0, 0.0, "before a GPS fix"),
        (float("nan"), 8.5, 400.0, "not finite"),
        (91.0, 8.5, 400.0, "out of the WGS-84 range"),
        (47.4, 181.0, 400.0, "out of the WGS-84 range"),
        (47.4, 8.5, -2.0e5, "not near the Earth's surface"),
    ],
)
def test_geodetic_problem_names_what_cannot_anchor_a_frame(lat: float, lon: float, alt: float, why: str) -> None:
    problem = fr.geodetic_problem(lat, lon, alt)
    assert problem is not None and why in problem


def test_geodetic_problem_accepts_real_positions_on_the_equator_and_meridian() -> None:
    assert fr.geodetic_problem(47.397742, 8.545594, 488.0) is None
    assert fr.geodetic_problem(0.0, 8.5, 0.0) is None  # on the equator, not 0/0
    assert fr.geodetic_problem(51.4779, 0.0, 45.0) is None  # Greenwich


# --- published values and the altitude references --------------------------------------------------

# EPSG Guidance Note 7-2, "Geographic/topocentric conversions" (EPSG method 9837), worked example on
# WGS 84: topocentric origin 55 N, 5 E, 200 m ellipsoidal; point 53 48' 33.82" N, 2 07' 46.38" E, 73 m.
EPSG_ORIGIN = (55.0, 5.0, 200.0)
EPSG_POINT = (53.0 + 48.0 / 60.0 + 33.82 / 3600.0, 2.0 + 7.0 / 60.0 + 46.38 / 3600.0, 73.0)
EPSG_ENU_M = (-189013.869, -128642.040, -4220.171)  # E, N, U as published, to the millimetre


def test_local_frame_matches_the_epsg_topocentric_example_to_a_centimetre() -> None:
    """A published value 230 km out (the 0.01 m asked for over 10 km, met over 23 times that)."""
    f = fr.LocalFrame(*EPSG_ORIGIN)
    np.testing.assert_allclose(f.to_enu_m(*EPSG_POINT), EPSG_ENU_M, rtol=0, atol=0.01)
    lat, lon, h = f.to_geodetic(np.array(EPSG_ENU_M))
    assert float(lat) == pytest.approx(EPSG_POINT[0], abs=1e-8) and float(lon) == pytest.approx(EPSG_POINT[1], abs=1e-8)
    assert float(h) == pytest.approx(EPSG_POINT[2], abs=0.01)


def test_geo_reference_places_ellipsoid_and_sea_level_heights_through_the_undulation() -> None:
    n_m = 47.3
    ref = fr.GeoReference(EPSG_ORIGIN[0], EPSG_ORIGIN[1], EPSG_ORIGIN[2] - n_m, n_m)  # the same point, its altitude AMSL
    assert ref.alt_wgs84_m == pytest.approx(200.0)
    np.testing.assert_allclose(ref.to_enu_m(*EPSG_POINT, reference=fr.AltitudeReference.WGS84), EPSG_ENU_M, rtol=0, atol=0.01)
    amsl = (EPSG_POINT[0], EPSG_POINT[1], EPSG_POINT[2] - n_m)
    np.testing.assert_allclose(ref.to_enu_m(*amsl), EPSG_ENU_M, rtol=0, atol=0.01)
    _, _, h_wgs84 = ref.to_geodetic(np.array(EPSG_ENU_M), fr.AltitudeReference.WGS84)
    _, _, h_amsl = ref.to_geodetic(np.array(EPSG_ENU_M))
    assert float(h_wgs84) == pytest.approx(73.0, abs=0.01) and float(h_amsl) == pytest.approx(73.0 - n_m, abs=0.01)


def test_geo_reference_refuses_ellipsoid_heights_until_it_knows_the_undulation() -> None:
    ref = fr.GeoReference(47.397742, 8.545594, 488.0)
    np.testing.assert_allclose(ref.to_enu_m(47.397742, 8.545594, 498.0), [0.0, 0.0, 10.0], atol=1e-6)
    with pytest.raises(fr.GeoReferenceError, match="geoid undulation"):
        ref.to_enu_m(47.397742, 8.545594, 498.0, reference=fr.AltitudeReference.WGS84)
    with pytest.raises(fr.GeoReferenceError, match="geoid undulation"):
        ref.to_geodetic([0.0, 0.0, 0.0], fr.AltitudeReference.WGS84)
    assert ref.learn(48.0, "test") and not ref.learn(10.0, "later")  # the first one stays
    assert ref.alt_wgs84_m == pytest.approx(536.0) and ref.geoid_source == "test"
    assert float(ref.to_geodetic([0.0, 0.0, 0.0], fr.AltitudeReference.WGS84)[2]) == pytest.approx(536.0)


@pytest.mark.parametrize("n_m", [math.nan, 150.0, -121.0])
def test_geo_reference_rejects_an_undulation_the_geoid_cannot_have(n_m: float) -> None:
    with pytest.raises(ValueError, match="undulation"):
        fr.GeoReference(47.0, 8.0, 400.0, n_m)
    assert not fr.GeoReference(47.0, 8.0, 400.0).learn(n_m, "x")


def test_local_frame_over_10_km_agrees_with_pymap3d_enu_and_round_trips(rng: np.random.Generator) -> None:
    import pymap3d

    f = fr.LocalFrame(*EPSG_ORIGIN)
    pts = rng.uniform(-10_000.0, 10_000.0, size=(200, 3)) * [1.0, 1.0, 0.2]
    lat, lon, h = f.to_geodetic(pts)
    e, n, u = pymap3d.geodetic2enu(lat, lon, h, *EPSG_ORIGIN)
    np.testing.assert_allclose(np.stack([e, n, u], -1), pts, rtol=0, atol=1e-6)
