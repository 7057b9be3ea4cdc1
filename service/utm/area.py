"""Geographic areas a request names, in the forms ASTM F3411 uses, and which points lie inside them.

- :class:`LatLngBox`, F3411 v22a's ``view`` of ``GET /uss/flights``: ``lat1,lng1,lat2,lng2``, two
  opposite corners; the area is the smallest latitude/longitude box holding both (edges along
  parallels and meridians), so across the antimeridian when that is the shorter way round.
- :class:`GeoPolygon`, F3411's ``GeoPolygonString`` (``area`` of its DSS searches):
  ``lat1,lng1,lat2,lng2,lat3,lng3,...``, at least 3 vertices, not closed (the last vertex is not the
  first again), no vertex repeated, edges that do not cross; each edge is the shortest path between
  its vertices, and the inside is the smaller of the two areas the ring bounds.

An area may span at most :data:`MAX_DIAMETER_M` (F3411's largest display area diagonal, 7 km): the
longest distance between two of its corners. Distances are straight ECEF chords, shorter than the
geodesic by under a millimetre at 7 km. Polygons are tested in the local tangent plane at the
vertices' centroid (:class:`sim.frames.LocalFrame`, exact ellipsoid): with every point within a few
kilometres of the tangent point the projected geodesic edges are straight to millimetres, and the
plane has no antimeridian and no pole, so areas across either need nothing special. Boxes are
tested in latitude and longitude, as F3411 defines them.

Bad input is a :class:`AreaError` (422) naming the field; an area over the size limit an
:class:`AreaTooLargeError` (413, F3411's status for a view too large).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from shapely.validation import explain_validity
from uas_standards.astm.f3411.v22a.constants import NetMaxDisplayAreaDiagonalKm

from sim.frames import LocalFrame, ecef_to_geodetic, geodetic_to_ecef_m
from trajcast.errors import TooLargeError, TrajcastError

MAX_DIAMETER_M = NetMaxDisplayAreaDiagonalKm * 1000.0  # 7 km
MAX_VERTICES = 200  # a polygon in a query string
MAX_TEXT_CHARS = MAX_VERTICES * 2 * 16  # room for 200 pairs of full-precision numbers
SAME_POINT_M = 0.01  # vertices closer than this are one point (F3411's 1e-7 degree resolution is ~1.1 cm)


class AreaError(TrajcastError):
    """An area parameter that is not one (422, naming the field)."""


class AreaTooLargeError(TooLargeError, AreaError):
    """An area wider than :data:`MAX_DIAMETER_M` (413, naming the field)."""


def parse_lat_lng(text: str, field: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``lat,lng,lat,lng,...`` -> (lat_deg, lng_deg) arrays; AreaError naming ``field`` for anything
    else: an odd count, a value that is not a finite number, a latitude past +-90 or a longitude past
    +-180."""
    if len(text) > MAX_TEXT_CHARS:
        raise AreaError(f"longer than {MAX_TEXT_CHARS} characters", field=field)
    parts = [p.strip() for p in text.split(",")]
    values: list[float] = []
    for k, p in enumerate(parts):
        try:
            x = float(p)
        except ValueError:
            raise AreaError(f"value {k + 1} ({p[:20]!r}) is not a number", field=field) from None
        if not math.isfinite(x):
            raise AreaError(f"value {k + 1} ({p[:20]!r}) is not finite", field=field)
        values.append(x)
    if len(values) % 2:
        raise AreaError(f"{len(values)} values: give latitude,longitude pairs (an even count)", field=field)
    lat, lng = np.array(values[0::2]), np.array(values[1::2])
    for k, (la, ln) in enumerate(zip(lat, lng, strict=True)):
        if not -90.0 <= la <= 90.0:
            raise AreaError(f"point {k + 1}: latitude {la:g} is outside [-90, 90] degrees", field=field)
        if not -180.0 <= ln <= 180.0:
            raise AreaError(f"point {k + 1}: longitude {ln:g} is outside [-180, 180] degrees", field=field)
    return lat, lng


def _diameter_m(lat_deg: NDArray[np.float64], lng_deg: NDArray[np.float64]) -> float:
    """The longest straight distance between two of the points (ECEF chords at the ellipsoid)."""
    ecef = geodetic_to_ecef_m(lat_deg, lng_deg, np.zeros_like(lat_deg))
    return float(np.max(np.linalg.norm(ecef[:, None, :] - ecef[None, :, :], axis=-1)))


def _check_size(diameter_m: float, what: str, field: str) -> None:
    if diameter_m > MAX_DIAMETER_M:
        raise AreaTooLargeError(f"{what} spans {diameter_m / 1000.0:.3f} km, more than the {MAX_DIAMETER_M / 1000.0:g} km allowed", field=field)


def _norm_lng(lng_deg: NDArray[np.float64]) -> NDArray[np.float64]:
    """Longitudes of [-180, 180] into [-180, 180): 180 and -180 are one meridian."""
    lng = np.asarray(lng_deg, dtype=float)
    return np.where(lng >= 180.0, lng - 360.0, lng)


@dataclass(frozen=True)
class LatLngBox:
    """A latitude/longitude box; ``lng_east_deg < lng_west_deg`` when it crosses the antimeridian."""

    lat_south_deg: float
    lat_north_deg: float
    lng_west_deg: float
    lng_east_deg: float
    diameter_m: float

    @classmethod
    def from_corners(cls, lat1: float, lng1: float, lat2: float, lng2: float) -> LatLngBox:
        """The smallest box holding both corners: its longitude span is the shorter way round."""
        w, e = sorted((float(_norm_lng(np.array(lng1))), float(_norm_lng(np.array(lng2)))))
        if e - w > 180.0:  # the shorter way is across the antimeridian
            w, e = e, w
        d = _diameter_m(np.array([lat1, lat2]), np.array([lng1, lng2]))
        return cls(min(lat1, lat2), max(lat1, lat2), w, e, d)

    def contains(self, lat_deg: ArrayLike, lng_deg: ArrayLike) -> NDArray[np.bool_]:
        lat, lng = np.asarray(lat_deg, dtype=float), _norm_lng(lng_deg)
        in_lat = (lat >= self.lat_south_deg) & (lat <= self.lat_north_deg)
        if self.lng_west_deg <= self.lng_east_deg:
            in_lng = (lng >= self.lng_west_deg) & (lng <= self.lng_east_deg)
        else:
            in_lng = (lng >= self.lng_west_deg) | (lng <= self.lng_east_deg)
        return in_lat & in_lng

    def corners(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lat_deg, lng_deg) of its four corners, south-west first, anticlockwise."""
        s, n, w, e = self.lat_south_deg, self.lat_north_deg, self.lng_west_deg, self.lng_east_deg
        return np.array([s, s, n, n]), np.array([w, e, e, w])


@dataclass(frozen=True)
class GeoPolygon:
    """A simple polygon on the ellipsoid, held in the tangent plane at its vertices' centroid."""

    lat_deg: NDArray[np.float64]
    lng_deg: NDArray[np.float64]
    frame: LocalFrame
    plane: shapely.Polygon = field(repr=False)  # east, north (m) in ``frame``
    diameter_m: float
    reach_m: float  # no vertex is farther from the frame's origin (the plane also holds the far side of the Earth)

    def contains(self, lat_deg: ArrayLike, lng_deg: ArrayLike) -> NDArray[np.bool_]:
        """Which points are inside or on the boundary (heights ignored: the footprint)."""
        lat = np.asarray(lat_deg, dtype=float)
        enu = self.frame.to_enu_m(lat, lng_deg, np.zeros_like(lat))
        near = np.linalg.norm(enu, axis=-1) <= self.reach_m
        return near & np.asarray(shapely.intersects_xy(self.plane, enu[..., 0], enu[..., 1]), dtype=bool)


def tangent_frame(lat_deg: NDArray[np.float64], lng_deg: NDArray[np.float64]) -> LocalFrame:
    """The tangent frame at the point of the ellipsoid under the points' ECEF centroid."""
    c = geodetic_to_ecef_m(lat_deg, lng_deg, np.zeros_like(lat_deg)).mean(axis=0)
    lat0, lng0, _ = ecef_to_geodetic(c)
    return LocalFrame(float(lat0), float(lng0), 0.0)


def polygon_from_vertices(lat_deg: ArrayLike, lng_deg: ArrayLike, field: str) -> GeoPolygon:
    """A GeoPolygon of these vertices (in either winding); AreaError naming ``field`` when they do not
    make one: fewer than 3, a repeated vertex (a closing one included), no area, crossing edges;
    AreaTooLargeError over :data:`MAX_DIAMETER_M`."""
    lat, lng = np.asarray(lat_deg, dtype=float), np.asarray(lng_deg, dtype=float)
    n = lat.size
    if n < 3:
        raise AreaError(f"{n} vertices: a polygon needs at least 3", field=field)
    if n > MAX_VERTICES:
        raise AreaError(f"{n} vertices: at most {MAX_VERTICES}", field=field)
    diameter_m = _diameter_m(lat, lng)
    _check_size(diameter_m, "the polygon", field)
    frame = tangent_frame(lat, lng)
    enu = frame.to_enu_m(lat, lng, np.zeros(n))
    en = enu[:, :2]
    gap = np.linalg.norm(en[:, None, :] - en[None, :, :], axis=-1)
    i, j = np.nonzero(np.triu(gap < SAME_POINT_M, k=1))
    if i.size:
        closing = " (F3411 polygons are not closed: leave the last vertex out)" if (i[0], j[0]) == (0, n - 1) else ""
        raise AreaError(f"vertex {j[0] + 1} repeats vertex {i[0] + 1}{closing}", field=field)
    plane = shapely.Polygon(en)
    if not plane.is_valid:
        raise AreaError(f"not a simple polygon, its edges cross: {explain_validity(plane)} (east, north metres from its centre)", field=field)
    if plane.area <= SAME_POINT_M * plane.length:  # narrower than a strip SAME_POINT_M wide along its boundary
        raise AreaError("the vertices enclose no area", field=field)
    shapely.prepare(plane)
    return GeoPolygon(lat, lng, frame, plane, diameter_m, float(np.max(np.linalg.norm(enu, axis=-1))) + 1.0)


def parse_polygon(text: str, field: str = "area") -> GeoPolygon:
    """F3411's GeoPolygonString -> GeoPolygon."""
    lat, lng = parse_lat_lng(text, field)
    return polygon_from_vertices(lat, lng, field)


def parse_view(text: str, field: str = "view") -> LatLngBox:
    """F3411 v22a's view (``lat1,lng1,lat2,lng2``, two opposite corners) -> LatLngBox."""
    lat, lng = parse_lat_lng(text, field)
    if lat.size != 2:
        raise AreaError(f"{lat.size} points: a view is two opposite corners, lat1,lng1,lat2,lng2", field=field)
    if lat[0] == lat[1] or _norm_lng(lng[0]) == _norm_lng(lng[1]):
        raise AreaError("the two corners share a latitude or a longitude: the view has no area", field=field)
    box = LatLngBox.from_corners(float(lat[0]), float(lng[0]), float(lat[1]), float(lng[1]))
    _check_size(box.diameter_m, "the view's diagonal", field)
    return box


Area = LatLngBox | GeoPolygon
