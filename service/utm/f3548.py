"""The service's volumes as ASTM F3548-21 ``Volume4D`` (the ``uas-standards`` package's v21 types) and back.

Out (:func:`to_volume4d`): each polygon vertex to latitude and longitude through the service's
:class:`~sim.frames.GeoReference` (pymap3d, the exact ellipsoid), altitudes as WGS-84 ellipsoid heights
(``reference "W84"``, ``units "M"``) and times as RFC 3339 UTC through :class:`~service.utm.reference.UtcClock`.
An ENU height is not an ellipsoid height away from the frame's origin (the ellipsoid falls away
below the tangent plane, ``d^2 / 2R``: 0.08 m at 1 km, 2 m at 5 km), so the bounds are taken to
hold the whole prism: the lower one is the ellipsoid height of the bottom face at the polygon's
point nearest the origin, the upper one the highest of its vertices' at the top face.

In (:func:`from_volume4d`): vertices (or a circle, as the 32-gon around it) to the ENU frame at the
volume's mid altitude, and each altitude bound to the ENU height it has at the polygon's centroid
(the prism keeps flat bounds: off by the variation of ``d^2 / 2R`` across the polygon, 0.03 m for a
200 m polygon 1 km from the reference). WGS-84 heights need the geoid undulation: until the service
knows it, out is a 409 (:class:`GeoidUnknownError`) and in a 422 naming the altitude's field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime

import numpy as np
import shapely
from implicitdict import StringBasedDateTime
from numpy.typing import NDArray
from uas_standards.astm.f3548.v21.api import Altitude, AltitudeReference, AltitudeUnits, Circle, LatLngPoint, Polygon, Time, TimeFormat, Volume3D, Volume4D

from service.utm.reference import UtcClock, check_altitude_reference
from service.utm.volumes import Volume, VolumeError, polygon_problem
from sim.frames import AltitudeReference as Ref
from sim.frames import GeoReference
from trajcast.errors import StateError, TrajcastError

CIRCLE_VERTICES = 32


class GeoidUnknownError(StateError):
    """WGS-84 heights asked for before the service knows its geoid undulation (409)."""


def _height(ref: GeoReference, pos_enu_m: NDArray[np.float64]) -> NDArray[np.float64]:
    return ref.to_geodetic(pos_enu_m, Ref.WGS84)[2]


def _time(clock: UtcClock, t_s: float) -> Time:
    return Time(value=StringBasedDateTime(clock.utc(t_s)), format=TimeFormat.RFC3339)


def to_volume4d(volumes: Sequence[Volume], ref: GeoReference, clock: UtcClock) -> list[Volume4D]:
    """The volumes as F3548 Volume4D (see the module); GeoidUnknownError without the geoid undulation."""
    if ref.geoid_undulation_m is None:
        raise GeoidUnknownError(
            "operational intents give WGS-84 ellipsoid heights, which need the geoid undulation, not known yet: set the service's "
            "geoid_undulation_m (TRAJCAST_GEOID_UNDULATION_M), or let a vehicle send GPS_RAW_INT with alt_ellipsoid"
        )
    out = []
    for v in volumes:
        bounds = (v.z_min_m, v.z_max_m, v.t_start_s, v.t_end_s)
        if not all(math.isfinite(b) for b in bounds):
            raise TrajcastError(f"a volume with an unbounded height or time ({bounds}) has no F3548 form")
        poly = v.polygon_enu_m
        k = poly.shape[0]
        lat, lng, _ = ref.to_geodetic(np.column_stack([poly, np.full(k, 0.5 * (v.z_min_m + v.z_max_m))]), Ref.WGS84)
        near = shapely.Point(0.0, 0.0)
        shape = shapely.Polygon(poly)
        nearest = (0.0, 0.0) if shape.covers(near) else shapely.get_coordinates(shapely.shortest_line(shape, near))[0]
        lower = float(_height(ref, np.array([nearest[0], nearest[1], v.z_min_m])))
        upper = float(_height(ref, np.column_stack([poly, np.full(k, v.z_max_m)])).max())
        out.append(
            Volume4D(
                volume=Volume3D(
                    outline_polygon=Polygon(vertices=[LatLngPoint(lat=float(a), lng=float(b)) for a, b in zip(lat, lng, strict=True)]),
                    altitude_lower=Altitude(value=lower, reference=AltitudeReference.W84, units=AltitudeUnits.M),
                    altitude_upper=Altitude(value=upper, reference=AltitudeReference.W84, units=AltitudeUnits.M),
                ),
                time_start=_time(clock, v.t_start_s),
                time_end=_time(clock, v.t_end_s),
            )
        )
    return out


def _circle_xy(ref: GeoReference, circle: Circle, alt_m: float) -> NDArray[np.float64]:
    c = ref.to_enu_m(circle.center.lat, circle.center.lng, alt_m, Ref.WGS84)
    r = float(circle.radius.value) / math.cos(math.pi / CIRCLE_VERTICES)  # the polygon holds the circle
    a = 2.0 * math.pi * np.arange(CIRCLE_VERTICES) / CIRCLE_VERTICES
    return np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)])


def _service_s(clock: UtcClock, t: Time) -> float:
    when = t.value.datetime if isinstance(t.value, StringBasedDateTime) else datetime.fromisoformat(str(t.value))
    return clock.service_s(when)


def from_volume4d(volumes: Sequence[Volume4D], ref: GeoReference, clock: UtcClock, field: str = "volumes") -> list[Volume]:
    """F3548 Volume4D (validated: W84 metres, both times, both altitudes) -> the service's volumes;
    TrajcastError naming ``field[i]...`` for one that does not convert."""
    out = []
    for i, v4 in enumerate(volumes):
        where = f"{field}[{i}].volume"
        v3 = v4.volume
        check_altitude_reference(ref, Ref.WGS84, f"{where}.altitude_lower")
        lo, hi = float(v3.altitude_lower.value), float(v3.altitude_upper.value)
        mid = 0.5 * (lo + hi)
        if v3.get("outline_polygon") is not None:
            pts = v3.outline_polygon.vertices
            lat = np.array([p.lat for p in pts], dtype=float)
            lng = np.array([p.lng for p in pts], dtype=float)
            xy = ref.to_enu_m(lat, lng, np.full(lat.size, mid), Ref.WGS84)[:, :2]
            shape_field = f"{where}.outline_polygon"
        else:
            xy = _circle_xy(ref, v3.outline_circle, mid)
            shape_field = f"{where}.outline_circle"
        why = polygon_problem(xy)
        if why is not None:
            raise TrajcastError(f"{shape_field}: {why}", field=shape_field)
        cx, cy = shapely.Polygon(xy).centroid.coords[0]
        c_lat, c_lng, _ = ref.to_geodetic(np.array([cx, cy, 0.0]), Ref.WGS84)
        z = ref.to_enu_m(np.array([c_lat, c_lat]), np.array([c_lng, c_lng]), np.array([lo, hi]), Ref.WGS84)[:, 2]
        try:
            out.append(Volume(xy, float(z[0]), float(z[1]), _service_s(clock, v4.time_start), _service_s(clock, v4.time_end)))
        except VolumeError as err:
            raise TrajcastError(f"{field}[{i}]: {err}", field=f"{field}[{i}]") from err
    return out
