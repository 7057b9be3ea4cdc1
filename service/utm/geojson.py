"""RFC 7946 GeoJSON of trajcast's objects, built from geodetic arrays (:class:`GeoPath`; the caller
converts from the ENU frame with :class:`sim.frames.GeoReference`, :meth:`GeoPath.from_enu`).

- :func:`path_feature`: a path as a LineString, its per-point times in ``properties`` (``t_s`` on
  the service clock, ``times`` in RFC 3339 UTC when a clock is given).
- :func:`tube_feature`: an interval tube's horizontal footprint: the per-time boxes (half widths east
  and north) or discs, and their sweep from one time to the next (the convex hull of each
  consecutive pair), unioned; altitude and time bounds in ``properties``.
- :func:`volume_feature`: a 4-D volume, its outline as a Polygon, altitude and time bounds in
  ``properties``. :func:`point_feature`: a position now. :func:`conflict_feature`: both vehicles'
  paths to their closest point of approach and the two CPA points, as a GeometryCollection.
- :func:`feature_collection`; :data:`GEOJSON_MEDIA_TYPE`; :func:`wants_geojson`, which decides
  from ``format=`` and ``Accept`` whether a route answers in GeoJSON.

Positions are ``[longitude, latitude, altitude]``, degrees rounded to 1e-7 (1 cm) and metres to 1 mm.
RFC 7946 (3.1.1) measures altitude above the WGS-84 ellipsoid; where only AMSL is known (no geoid
undulation yet) the altitudes are AMSL and every Feature says which in ``properties.altitude_reference``
("wgs84" or "amsl"). Rings are closed, exteriors anticlockwise and holes clockwise (the right-hand
rule, 3.1.6). Lines and polygons that cross the antimeridian are cut there (3.1.9: MultiLineString,
MultiPolygon; a cut path's ``t_s`` and ``times`` are then one list per part, with the crossing times
interpolated). A polygon around a pole has no faithful longitude/latitude ring: refused
(:class:`GeoJSONError`, 409). Footprints are built in the tangent plane at their centre
(:func:`service.utm.area.tangent_frame`) and their edges drawn straight in longitude/latitude, as RFC
7946 draws them: a centimetre apart over a kilometre.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from shapely import affinity
from shapely.geometry.polygon import orient

from service.utm.area import tangent_frame
from service.utm.reference import UtcClock
from sim.frames import AltitudeReference, GeoReference
from trajcast.errors import StateError, TrajcastError

GEOJSON_MEDIA_TYPE = "application/geo+json"
DEG_DECIMALS = 7
ALT_DECIMALS = 3
DISC_QUAD_SEGMENTS = 8  # a disc as a 32-gon (inside the circle by at most 0.5 % of its radius)
SIMPLIFY_M = 0.01  # footprint vertices closer to a straight edge than this are dropped

Feature = dict[str, Any]


class OutputFormat(enum.StrEnum):
    JSON = "json"
    GEOJSON = "geojson"


class GeoJSONError(StateError):
    """A shape GeoJSON cannot carry faithfully (a polygon around a pole): 409."""


class FormatError(TrajcastError):
    """An output format trajcast does not write (422, naming the field)."""


def wants_geojson(accept: str | None, fmt: str | None) -> bool:
    """Whether to answer in GeoJSON: ``format`` (``json`` or ``geojson``) decides when given; else
    an ``Accept`` header that prefers ``application/geo+json`` to ``application/json`` (by q-value,
    the earlier on ties). FormatError naming ``format`` for any other format."""
    if fmt is not None:
        try:
            return OutputFormat(fmt.strip().lower()) is OutputFormat.GEOJSON
        except ValueError:
            raise FormatError(f"{fmt[:40]!r} is not a format trajcast writes: json or geojson", field="format") from None
    if not accept:
        return False
    best: dict[str, tuple[float, int]] = {}
    for k, item in enumerate(accept.split(",")):
        media, *params = (p.strip() for p in item.split(";"))
        q = 1.0
        for p in params:
            name, _, value = p.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        best.setdefault(media.lower(), (q, -k))
    geo = best.get(GEOJSON_MEDIA_TYPE, (0.0, 0))
    return geo[0] > 0.0 and geo > best.get("application/json", (0.0, 0))


@dataclass(frozen=True)
class GeoPath:
    """Positions in time: service-clock seconds, WGS-84 degrees, altitudes per ``alt_reference``."""

    t_s: NDArray[np.float64]
    lat_deg: NDArray[np.float64]
    lng_deg: NDArray[np.float64]
    alt_m: NDArray[np.float64]
    alt_reference: AltitudeReference

    @classmethod
    def from_enu(cls, ref: GeoReference, t_s: ArrayLike, pos_enu_m: ArrayLike, alt_reference: AltitudeReference | None = None) -> GeoPath:
        """Shared-ENU positions as geodetic ones; altitudes above the ellipsoid when the reference
        knows the geoid undulation, else AMSL (unless ``alt_reference`` says which)."""
        if alt_reference is None:
            alt_reference = AltitudeReference.WGS84 if ref.geoid_undulation_m is not None else AltitudeReference.AMSL
        lat, lng, alt = ref.to_geodetic(np.asarray(pos_enu_m, dtype=float).reshape(-1, 3), alt_reference)
        return cls(np.asarray(t_s, dtype=float).reshape(-1), np.atleast_1d(lat), np.atleast_1d(lng), np.atleast_1d(alt), alt_reference)

    def until(self, t_end_s: float) -> GeoPath:
        """The path up to ``t_end_s``, its last point interpolated there (longitudes unwrapped)."""
        keep = self.t_s < t_end_s
        if not keep.any() or t_end_s > self.t_s[-1]:
            return self
        lng_u = np.unwrap(self.lng_deg, period=360.0)
        end = [np.interp(t_end_s, self.t_s, a) for a in (self.lat_deg, lng_u, self.alt_m)]
        lng_end = (end[1] + 180.0) % 360.0 - 180.0
        return GeoPath(
            np.append(self.t_s[keep], t_end_s),
            np.append(self.lat_deg[keep], end[0]),
            np.append(self.lng_deg[keep], lng_end),
            np.append(self.alt_m[keep], end[2]),
            self.alt_reference,
        )


def _position(lng: float, lat: float, alt: float | None = None) -> list[float]:
    p = [round(float(lng), DEG_DECIMALS), round(float(lat), DEG_DECIMALS)]
    return p if alt is None else [*p, round(float(alt), ALT_DECIMALS)]


def rfc3339(clock: UtcClock, t_s: float) -> str:
    """A service-clock time as RFC 3339 UTC ("...Z")."""
    return clock.utc(float(t_s)).isoformat().replace("+00:00", "Z")


def _times(t_s: NDArray[np.float64], clock: UtcClock | None) -> dict[str, Any]:
    out: dict[str, Any] = {"t_s": [float(t) for t in t_s]}
    if clock is not None:
        out["times"] = [rfc3339(clock, t) for t in t_s]
    return out


def _feature(geometry: dict[str, Any], properties: dict[str, Any], feature_id: str | None = None) -> Feature:
    f: Feature = {"type": "Feature", "geometry": geometry, "properties": properties}
    if feature_id is not None:
        f["id"] = feature_id
    return f


def _line_parts(path: GeoPath) -> list[GeoPath]:
    """The path cut where it crosses the antimeridian, the crossing point ending one part (at +-180)
    and starting the next (at -+180)."""
    u = np.unwrap(path.lng_deg, period=360.0)
    band = np.floor((u + 180.0) / 360.0)  # 0: [-180, 180) as unwrapped from the first point
    parts: list[GeoPath] = []
    start = 0
    head: tuple[float, float, float, float] | None = None  # the crossing point opening the current part

    def part(stop: int, b: float, tail: tuple[float, float, float, float] | None) -> GeoPath:
        cols = [path.t_s[start:stop], path.lat_deg[start:stop], u[start:stop] - 360.0 * b, path.alt_m[start:stop]]
        for extra, at_end in ((head, False), (tail, True)):
            if extra is not None:
                t, la, lo, al = extra
                lo_local = lo - 360.0 * b
                cols = [np.append(c, x) if at_end else np.insert(c, 0, x) for c, x in zip(cols, (t, la, lo_local, al), strict=True)]
        return GeoPath(cols[0], cols[1], cols[2], cols[3], path.alt_reference)

    for k in np.nonzero(np.diff(band))[0]:
        edge = 180.0 + 360.0 * min(band[k], band[k + 1])
        f = (edge - u[k]) / (u[k + 1] - u[k])
        cross = tuple(float(a[k] + f * (a[k + 1] - a[k])) for a in (path.t_s, path.lat_deg, u, path.alt_m))
        crossing = (cross[0], cross[1], edge, cross[3])
        parts.append(part(k + 1, band[k], crossing))
        start, head = k + 1, crossing
    parts.append(part(path.t_s.size, band[-1], None))
    return parts


def path_feature(path: GeoPath, properties: dict[str, Any] | None = None, clock: UtcClock | None = None, feature_id: str | None = None) -> Feature:
    """A path as a LineString (a MultiLineString when it crosses the antimeridian) with its times."""
    if path.t_s.size < 2:
        raise GeoJSONError("a path needs at least 2 positions")
    parts = _line_parts(path)
    lines = [[_position(lo, la, al) for lo, la, al in zip(p.lng_deg, p.lat_deg, p.alt_m, strict=True)] for p in parts]
    props = {"altitude_reference": path.alt_reference.value, **(properties or {})}
    if len(parts) == 1:
        props |= _times(path.t_s, clock)
        return _feature({"type": "LineString", "coordinates": lines[0]}, props, feature_id)
    per_part = [_times(p.t_s, clock) for p in parts]
    props |= {key: [pt[key] for pt in per_part] for key in per_part[0]}
    return _feature({"type": "MultiLineString", "coordinates": lines}, props, feature_id)


def point_feature(
    lat_deg: float,
    lng_deg: float,
    alt_m: float | None,
    alt_reference: AltitudeReference,
    properties: dict[str, Any] | None = None,
    feature_id: str | None = None,
) -> Feature:
    return _feature(
        {"type": "Point", "coordinates": _position(lng_deg, lat_deg, alt_m)}, {"altitude_reference": alt_reference.value, **(properties or {})}, feature_id
    )


def _polygons_lng_lat(rings: Sequence[tuple[NDArray[np.float64], NDArray[np.float64]]]) -> list[list[list[list[float]]]]:
    """(lng, lat) rings, the exterior first, as RFC 7946 polygon coordinates: closed, exterior
    anticlockwise, holes clockwise, cut at the antimeridian. GeoJSONError around a pole."""
    lng0 = float(rings[0][0][0])
    unwrapped = []
    for lng, lat in rings:
        closed = np.append(lng, lng[0])
        u = np.unwrap(closed, period=360.0)
        if abs(u[-1] - u[0]) > 180.0:  # the ring winds once around the Earth's axis: it holds a pole
            raise GeoJSONError("a polygon around a pole cannot be drawn as a longitude/latitude ring")
        u = u[:-1] + 360.0 * round((lng0 - u[0]) / 360.0)  # near the exterior's longitudes
        unwrapped.append(np.column_stack([u, lat]))
    poly = shapely.Polygon(unwrapped[0], unwrapped[1:])
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    min_x, _, max_x, _ = poly.bounds
    out = []
    for b in range(math.floor((min_x + 180.0) / 360.0), math.floor((max_x + 180.0) / 360.0) + 1):
        piece = affinity.translate(shapely.clip_by_rect(poly, -180.0 + 360.0 * b, -90.0, 180.0 + 360.0 * b, 90.0), -360.0 * b)
        for g in getattr(piece, "geoms", [piece]):
            if isinstance(g, shapely.Polygon) and g.area > 0.0:
                right = orient(g, sign=1.0)  # exterior anticlockwise, holes clockwise
                out.append([[_position(x, y) for x, y in ring.coords] for ring in (right.exterior, *right.interiors)])
    return out


def _polygon_geometry(polygons: list[list[list[list[float]]]]) -> dict[str, Any]:
    if len(polygons) == 1:
        return {"type": "Polygon", "coordinates": polygons[0]}
    return {"type": "MultiPolygon", "coordinates": polygons}


def volume_feature(
    ring_lat_deg: ArrayLike,
    ring_lng_deg: ArrayLike,
    alt_lower_m: float,
    alt_upper_m: float,
    t_start_s: float,
    t_end_s: float,
    alt_reference: AltitudeReference,
    properties: dict[str, Any] | None = None,
    clock: UtcClock | None = None,
    feature_id: str | None = None,
) -> Feature:
    """A 4-D volume: its outline (vertices in either winding, closed or not) as a Polygon."""
    lat, lng = np.asarray(ring_lat_deg, dtype=float), np.asarray(ring_lng_deg, dtype=float)
    if lat.size > 1 and lat[0] == lat[-1] and lng[0] == lng[-1]:
        lat, lng = lat[:-1], lng[:-1]
    if lat.size < 3:
        raise GeoJSONError(f"a volume's outline needs at least 3 vertices, got {lat.size}")
    polygons = _polygons_lng_lat([(lng, lat)])
    props = {"altitude_reference": alt_reference.value, "alt_lower_m": float(alt_lower_m), "alt_upper_m": float(alt_upper_m)}
    props |= _bounds(t_start_s, t_end_s, clock) | (properties or {})
    return _feature(_polygon_geometry(polygons), props, feature_id)


def _bounds(t_start_s: float, t_end_s: float, clock: UtcClock | None) -> dict[str, Any]:
    t = _times(np.array([t_start_s, t_end_s]), clock)
    out: dict[str, Any] = {"t_start_s": t["t_s"][0], "t_end_s": t["t_s"][1]}
    if clock is not None:
        out |= {"time_start": t["times"][0], "time_end": t["times"][1]}
    return out


def tube_feature(
    centre: GeoPath,
    half_width_east_m: ArrayLike | None = None,
    half_width_north_m: ArrayLike | None = None,
    half_width_up_m: ArrayLike = 0.0,
    radius_m: ArrayLike | None = None,
    properties: dict[str, Any] | None = None,
    clock: UtcClock | None = None,
    feature_id: str | None = None,
) -> Feature:
    """An interval tube's footprint (boxes of half widths east and north, or discs of ``radius_m``,
    per time, swept from each time to the next), altitude bounds (centre +- ``half_width_up_m``) and
    time bounds in ``properties``."""
    n = centre.t_s.size
    frame = tangent_frame(centre.lat_deg, centre.lng_deg)
    en = frame.to_enu_m(centre.lat_deg, centre.lng_deg, np.zeros(n))[:, :2]
    if radius_m is not None:
        r = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,))
        shapes = shapely.buffer(shapely.points(en), r, quad_segs=DISC_QUAD_SEGMENTS)
    else:
        if half_width_east_m is None or half_width_north_m is None:
            raise ValueError("a tube needs radius_m, or half_width_east_m and half_width_north_m")
        hw_e = np.broadcast_to(np.asarray(half_width_east_m, dtype=float), (n,))
        hw_n = np.broadcast_to(np.asarray(half_width_north_m, dtype=float), (n,))
        shapes = shapely.box(en[:, 0] - hw_e, en[:, 1] - hw_n, en[:, 0] + hw_e, en[:, 1] + hw_n)
    swept = shapely.convex_hull(shapely.union(shapes[:-1], shapes[1:])) if n > 1 else shapes
    footprint = shapely.simplify(shapely.union_all(swept), SIMPLIFY_M)
    polygons = []
    for g in getattr(footprint, "geoms", [footprint]):
        rings = []
        for ring in (g.exterior, *g.interiors):
            xy = np.asarray(ring.coords)[:-1]
            lat, lng, _ = frame.to_geodetic(np.column_stack([xy, np.zeros(len(xy))]))
            rings.append((np.atleast_1d(lng), np.atleast_1d(lat)))
        polygons += _polygons_lng_lat(rings)
    up = np.broadcast_to(np.asarray(half_width_up_m, dtype=float), (n,))
    props = {
        "altitude_reference": centre.alt_reference.value,
        "alt_lower_m": float(np.min(centre.alt_m - up)),
        "alt_upper_m": float(np.max(centre.alt_m + up)),
    }
    props |= _bounds(float(centre.t_s[0]), float(centre.t_s[-1]), clock) | (properties or {})
    return _feature(_polygon_geometry(polygons), props, feature_id)


def conflict_feature(
    a: GeoPath, b: GeoPath, t_cpa_s: float, properties: dict[str, Any] | None = None, clock: UtcClock | None = None, feature_id: str | None = None
) -> Feature:
    """A conflict: both paths up to the closest point of approach (LineStrings) and the two CPA
    points, in a GeometryCollection (``properties.geometries`` names its members in order)."""
    if a.alt_reference is not b.alt_reference:
        raise ValueError("both paths of a conflict need the same altitude reference")
    members = []
    for p in (a.until(t_cpa_s), b.until(t_cpa_s)):
        members.append(path_feature(p)["geometry"] if p.t_s.size > 1 else {"type": "Point", "coordinates": _position(p.lng_deg[0], p.lat_deg[0], p.alt_m[0])})
    for p in (a.until(t_cpa_s), b.until(t_cpa_s)):
        members.append({"type": "Point", "coordinates": _position(p.lng_deg[-1], p.lat_deg[-1], p.alt_m[-1])})
    props = {"altitude_reference": a.alt_reference.value, "geometries": ["path_a", "path_b", "cpa_a", "cpa_b"], "t_cpa_s": float(t_cpa_s)}
    if clock is not None:
        props["time_cpa"] = _times(np.array([t_cpa_s]), clock)["times"][0]
    return _feature({"type": "GeometryCollection", "geometries": members}, props | (properties or {}), feature_id)


def feature_collection(features: Sequence[Feature]) -> dict[str, Any]:
    return {"type": "FeatureCollection", "features": list(features)}
