"""The service's own 4-D volume, and where points at times stand with respect to a set of them.

A :class:`Volume` is a horizontal polygon in the shared ENU frame (metres east and north of the
service's reference), extruded between two ENU heights (``z_min_m`` .. ``z_max_m``, up), over a time
span on the service clock (``t_start_s`` .. ``t_end_s``, both included). Inside the service every
intent, declared or drawn from a forecast, is a list of them; :mod:`service.utm.f3548` converts them
to and from ASTM F3548-21's WGS-84 ``Volume4D``. Bounds may be infinite (a mission corridor holds at
every time; a landing column reaches the ground, whose height the service does not know).

Distances are those of the prism's exact signed distance field: outside, the Euclidean distance to
the prism (``hypot`` of the horizontal distance outside the polygon and the vertical distance
outside the height band); inside, minus the depth (the smaller of the distance to the polygon's edge
and to the nearer height bound). Of several volumes active at a time the smallest is taken: exact
outside the union; inside, a depth within one volume (the union may be deeper where volumes overlap).

Everything is batched in numpy over points, and over the edges of one polygon at a time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from trajcast.errors import TrajcastError

CHUNK_POINTS = 65_536  # points per batch of the (points x edges) distance arrays


class VolumeError(TrajcastError):
    """A volume that is not one (bounds reversed or not numbers, a polygon that is not simple)."""


def polygon_problem(vertices_xy: ArrayLike) -> str | None:
    """Why vertices (K, 2) do not make a simple polygon with an area (fewer than 3 distinct vertices,
    a vertex repeated, edges that cross, no area, a value not finite), or None when they do. The last
    vertex must not repeat the first (F3548's rule, kept inside too)."""
    v = np.asarray(vertices_xy, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2:
        return f"expected (K, 2) vertices, got shape {v.shape}"
    checks = (
        (not np.isfinite(v).all(), "a vertex is not finite"),
        (v.shape[0] < 3, f"a polygon needs at least 3 vertices, got {v.shape[0]}"),
        (v.shape[0] >= 3 and np.unique(v, axis=0).shape[0] != v.shape[0], "a vertex is repeated (the last must not repeat the first)"),
    )
    for failed, why in checks:
        if failed:
            return why
    ring = shapely.LinearRing(v)
    if shapely.MultiPoint(v).convex_hull.area <= 0.0:
        return "it has no area (its vertices are on one line)"
    if not ring.is_simple:
        return "its edges cross (the polygon intersects itself)"
    return None


def counter_clockwise(vertices_xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """The vertices in counter-clockwise order (the shoelace area positive)."""
    x, y = vertices_xy[:, 0], vertices_xy[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    return vertices_xy if area2 > 0 else vertices_xy[::-1].copy()


@dataclass(frozen=True)
class Volume:
    """A polygon (K, 2) in the shared ENU frame (m, counter-clockwise), between two ENU heights (m, up),
    over a span of the service clock (s). VolumeError when it is not one."""

    polygon_enu_m: NDArray[np.float64]
    z_min_m: float
    z_max_m: float
    t_start_s: float
    t_end_s: float

    def __post_init__(self) -> None:
        why = polygon_problem(self.polygon_enu_m)
        if why is not None:
            raise VolumeError(f"polygon: {why}")
        for name in ("z_min_m", "z_max_m", "t_start_s", "t_end_s"):
            if math.isnan(getattr(self, name)):
                raise VolumeError(f"{name}: not a number")
        if not self.z_min_m <= self.z_max_m:
            raise VolumeError(f"z_min_m {self.z_min_m:g} is above z_max_m {self.z_max_m:g}")
        if not self.t_start_s <= self.t_end_s:
            raise VolumeError(f"t_start_s {self.t_start_s:g} is after t_end_s {self.t_end_s:g}")
        poly = np.array(self.polygon_enu_m, dtype=float)
        poly.setflags(write=False)
        object.__setattr__(self, "polygon_enu_m", counter_clockwise(poly))

    @property
    def area_m2(self) -> float:
        return float(shapely.Polygon(self.polygon_enu_m).area)

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    def active(self, t_s: NDArray[np.float64]) -> NDArray[np.bool_]:
        return (t_s >= self.t_start_s) & (t_s <= self.t_end_s)

    def signed_distance_m(self, pos_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,) the prism's signed distance of points (N, 3), whatever the time (see the module)."""
        dh = polygon_signed_distance_m(self.polygon_enu_m, pos_m[:, :2])
        with np.errstate(invalid="ignore"):  # inf - inf where a bound is infinite and the point too
            dz = np.maximum(self.z_min_m - pos_m[:, 2], pos_m[:, 2] - self.z_max_m)
        outside = np.hypot(np.maximum(dh, 0.0), np.maximum(dz, 0.0))
        return np.where((dh > 0) | (dz > 0), outside, np.maximum(dh, dz))


def polygon_signed_distance_m(polygon_xy: NDArray[np.float64], points_xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N,) the distance of points (N, 2) to a simple polygon's boundary (K, 2): positive outside,
    negative inside (crossing-number test), batched over points and edges."""
    out = np.empty(points_xy.shape[0])
    a = polygon_xy
    b = np.roll(polygon_xy, -1, axis=0)
    ab = b - a  # (K, 2)
    ab2 = np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-300)
    for lo in range(0, points_xy.shape[0], CHUNK_POINTS):
        p = points_xy[lo : lo + CHUNK_POINTS]
        ap = p[:, None, :] - a[None]  # (N, K, 2)
        u = np.clip(np.einsum("nkd,kd->nk", ap, ab) / ab2, 0.0, 1.0)
        d = np.sqrt(np.min(np.sum((ap - u[..., None] * ab[None]) ** 2, axis=-1), axis=1))
        ay, by = a[None, :, 1], b[None, :, 1]
        py, px = p[:, 1:2], p[:, 0:1]
        straddles = (ay > py) != (by > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (py - ay) * ab[None, :, 0] / (by - ay)
        inside = (np.count_nonzero(straddles & (px < x_cross), axis=1) % 2) == 1
        out[lo : lo + CHUNK_POINTS] = np.where(inside, -d, d)
    return out


def signed_distance_m(volumes: Sequence[Volume], t_s: ArrayLike, pos_m: ArrayLike) -> NDArray[np.float64]:
    """(N,) the signed distance of points (N, 3) at times (N,) to the volumes active at their time:
    positive outside (m), negative inside, +inf where no volume is active at that time."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    p = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    if t.shape[0] != p.shape[0]:
        raise VolumeError(f"{t.shape[0]} times for {p.shape[0]} points")
    best = np.full(t.shape[0], np.inf)
    for vol in volumes:
        on = vol.active(t)
        if on.any():
            best[on] = np.minimum(best[on], vol.signed_distance_m(p[on]))
    return best


def contains(volumes: Sequence[Volume], t_s: ArrayLike, pos_m: ArrayLike) -> NDArray[np.bool_]:
    """(N,) whether each point (N, 3) is inside a volume active at its time (boundary included)."""
    return signed_distance_m(volumes, t_s, pos_m) <= 0.0


def distance_outside_m(volumes: Sequence[Volume], pos_m: ArrayLike) -> NDArray[np.float64]:
    """(N,) how far points (N, 3) are outside every volume in space, whatever the time (0 inside one)."""
    p = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    best = np.full(p.shape[0], np.inf)
    for vol in volumes:
        best = np.minimum(best, vol.signed_distance_m(p))
    return np.maximum(best, 0.0)


def space_time_m3s(volumes: Sequence[Volume]) -> float:
    """The sum of area x height x duration of the volumes (m^3 s): what an intent reserves."""
    return float(sum(v.area_m2 * (v.z_max_m - v.z_min_m) * v.duration_s for v in volumes))


def time_span_s(volumes: Sequence[Volume]) -> tuple[float, float]:
    """The earliest start and the latest end of the volumes."""
    return min(v.t_start_s for v in volumes), max(v.t_end_s for v in volumes)
