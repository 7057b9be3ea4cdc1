"""Operational intents drawn from forecasts: the forecast's interval tube at a confidence, as few
4-D volumes as a stated over-approximation allows.

**The tube.** A forecast gives positions and per-axis interval half-widths at its times
(:class:`service.forecast.Forecast`), at one level: the model's split-conformal interval with the
intent spread of :mod:`service.intent` added, fitted so that all three axes are inside together for
``level`` (0.9) of flown positions. Between two consecutive times the tube is the convex hull of the
two boxes (position +- half-width), which holds the straight path between them; from now to the
first forecast time, the hull of the vehicle's position (+- ``now_half_width_m``) and the first box.

**Other confidences.** The interval exists at its calibrated level only, so it is scaled. Where the
intent spread table (:mod:`service.intent`) has them, the factors are measured per intent source: the
factor on the 90 % box that holds each confidence's share of the flown positions, on smooth turns and
on missions each, the larger of the two (for 0.95 and 0.99: 1.26 and 2.43 with nothing known, 1.33
and 2.17 along a mission; 2026-12-18). Else each axis
is taken equally likely to be outside (``q^3 = level`` for the box, ``q`` per axis) and its error
Laplace-distributed, whose quantile of ``|e|`` at ``q`` is ``-b ln(1 - q)``: the box at confidence
``p`` is the calibrated box times ``ln(1 - p^(1/3)) / ln(1 - level^(1/3))`` (1.21 for 0.95, 1.69 for
0.99 from 0.9). Why Laplace and not a normal: a forecast's error pools forecasts whose spread differs
(turns, wind, speed), a scale mixture of normals whose tails are heavier than one normal's, and the
Laplace is the mixture with an exponential variance. A normal's ratio (1.13, 1.39) covered 0.96 of
flown positions at 0.99 on mission traffic; this is an assumption all the same, not a calibration:
``trajcast bench intents`` measures the coverage it gives, on flights of seeds not looked at before.

**Fewer volumes.** Consecutive slices are merged greedily into one volume (the convex hull of their
boxes, their height band, their time span) while what the volume reserves (area x height band x
duration, m^3 s) exceeds the slices' own by at most ``max_added_share`` (25 %). The measure is in
space-time, not in area alone: a tube that widens ahead has a last slice holding nearly all the
others, so by area alone the whole horizon would merge into one volume reserving the widest area
for the whole minute (measured: 17 to 29 times the space-time of a fixed buffer of the same coverage).
:class:`Intent` reports what merging added, in space-time and as area (hull minus the union of the
slices it replaces, m^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from service.intent import IntentSource, spread_table
from service.utm.volumes import Volume, space_time_m3s
from trajcast.errors import TrajcastError

DEFAULT_MAX_ADDED_SHARE = 0.25
MIN_CONFIDENCE, MAX_CONFIDENCE = 0.5, 0.999
MIN_HALF_WIDTH_M = 0.5  # no box is thinner than this on any axis (a position is never known better)
_CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


class IntentError(TrajcastError):
    """An intent cannot be drawn from this forecast (no interval, confidence out of range)."""


def confidence_scale(confidence: float, level: float, source: IntentSource | None = None) -> float:
    """The factor on a box calibrated at ``level`` for a box at ``confidence``: measured for the
    forecast's intent ``source`` where the intent spread table has it, else the Laplace assumption
    (see the module)."""
    if not MIN_CONFIDENCE <= confidence <= MAX_CONFIDENCE:
        raise IntentError(f"confidence must be in [{MIN_CONFIDENCE}, {MAX_CONFIDENCE}], got {confidence}", field="confidence")
    if not 0.0 < level < 1.0:
        raise IntentError(f"the forecast's interval level {level} is not in (0, 1)")
    table = spread_table() if source is not None else None
    if table is not None and source is not None:
        at, of_level = table.confidence_scale(source, confidence), table.confidence_scale(source, level)
        if at is not None and of_level is not None:
            return at / of_level

    def tail(p: float) -> float:
        return -math.log1p(-(p ** (1.0 / 3.0)))

    return tail(confidence) / tail(level)


@dataclass(frozen=True)
class Intent:
    """Volumes covering a tube, and what merging them added (in space, and in space-time)."""

    volumes: list[Volume]
    tube_area_m2: float  # the sum over volumes of the union of the slices each one replaces
    added_area_m2: float  # the sum of hull area - that union: the area the over-approximation adds
    tube_m3s: float  # the tube's own space-time: the sum over slices of area x height band x duration
    added_m3s: float  # what the volumes reserve beyond it
    max_added_share: float
    slices: int  # the tube's slices before merging

    @property
    def added_share(self) -> float:
        """The space-time added, as a share of the tube's (at most max_added_share)."""
        return self.added_m3s / self.tube_m3s if self.tube_m3s > 0 else 0.0

    @property
    def space_time_m3s(self) -> float:
        return space_time_m3s(self.volumes)


def _boxes(pos_m: NDArray[np.float64], hw_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 4, 2) the horizontal corners of each box."""
    return pos_m[:, None, :2] + _CORNERS[None] * hw_m[:, None, :2]


def tube_volumes(
    t_s: ArrayLike,
    pos_m: ArrayLike,
    half_width_m: ArrayLike,
    max_added_share: float = DEFAULT_MAX_ADDED_SHARE,
    max_duration_s: float = math.inf,
) -> Intent:
    """Volumes over a tube given at times (M + 1,) by positions (M + 1, 3) and half-widths (M + 1, 3):
    slice k is the hull of boxes k and k + 1 over [t_k, t_k+1]; slices merged as the module says,
    and never into a volume longer than ``max_duration_s``."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    h = np.maximum(np.asarray(half_width_m, dtype=float).reshape(-1, 3), MIN_HALF_WIDTH_M)
    if t.size < 2 or p.shape[0] != t.size or h.shape[0] != t.size:
        raise IntentError(f"a tube needs at least 2 times with one position and half-width each (got {t.size}, {p.shape[0]}, {h.shape[0]})")
    if not (np.isfinite(t).all() and np.isfinite(p).all() and np.isfinite(h).all()) or np.any(np.diff(t) <= 0):
        raise IntentError("a tube's times must increase and its positions and half-widths be finite")
    if not 0.0 <= max_added_share <= 10.0:
        raise IntentError(f"max_added_share must be in [0, 10], got {max_added_share}", field="max_added_share")
    corners = _boxes(p, h)
    z_lo, z_hi = p[:, 2] - h[:, 2], p[:, 2] + h[:, 2]
    pairs = np.concatenate([corners[:-1], corners[1:]], axis=1).reshape(-1, 2)  # (M * 8, 2): slice k's two boxes
    slices = list(shapely.convex_hull(shapely.multipoints(pairs, indices=np.repeat(np.arange(t.size - 1), 8))))
    band = np.maximum(z_hi[:-1], z_hi[1:]) - np.minimum(z_lo[:-1], z_lo[1:])
    own = shapely.area(np.array(slices)) * band * np.diff(t)  # (M,) each slice's space-time, m^3 s
    volumes: list[Volume] = []
    tube_area = added_area = added_m3s = 0.0
    k = 0
    while k < len(slices):
        union, hull, j = slices[k], slices[k], k + 1
        while j < len(slices) and t[j + 1] - t[k] <= max_duration_s:
            grown = shapely.convex_hull(shapely.MultiPoint(corners[k : j + 2].reshape(-1, 2)))
            reserved = grown.area * (z_hi[k : j + 2].max() - z_lo[k : j + 2].min()) * (t[j + 1] - t[k])
            if reserved > (1.0 + max_added_share) * own[k : j + 1].sum():
                break
            hull, union, j = grown, shapely.union(union, slices[j]), j + 1
        ring = np.asarray(hull.exterior.coords)[:-1]
        vol = Volume(ring, float(z_lo[k : j + 1].min()), float(z_hi[k : j + 1].max()), float(t[k]), float(t[j]))
        volumes.append(vol)
        tube_area += union.area
        added_area += hull.area - union.area
        added_m3s += hull.area * (vol.z_max_m - vol.z_min_m) * vol.duration_s - float(own[k:j].sum())
        k = j
    return Intent(volumes, tube_area, added_area, float(own.sum()), added_m3s, max_added_share, len(slices))


def forecast_tube(
    t_now_s: float,
    pos_now_m: ArrayLike,
    t_s: ArrayLike,
    pos_m: ArrayLike,
    half_width_m: ArrayLike,
    scale: float,
    now_half_width_m: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The tube of a forecast made at ``t_now_s`` from ``pos_now_m``: its times, positions and scaled
    half-widths with now first (now's half-width: ``now_half_width_m``, else the first forecast one's)."""
    hw = np.asarray(half_width_m, dtype=float).reshape(-1, 3) * scale
    now_hw = hw[0] if now_half_width_m is None else np.asarray(now_half_width_m, dtype=float).reshape(3)
    t = np.concatenate([[float(t_now_s)], np.asarray(t_s, dtype=float)])
    p = np.vstack([np.asarray(pos_now_m, dtype=float).reshape(1, 3), np.asarray(pos_m, dtype=float).reshape(-1, 3)])
    return t, p, np.vstack([now_hw, hw])


def forecast_intent(
    t_now_s: float,
    pos_now_m: ArrayLike,
    t_s: ArrayLike,
    pos_m: ArrayLike,
    half_width_m: ArrayLike | None,
    level: float | None,
    confidence: float,
    max_added_share: float = DEFAULT_MAX_ADDED_SHARE,
    source: IntentSource | None = None,
) -> Intent:
    """The intent of a forecast at ``confidence``, its scale measured for the forecast's intent
    ``source`` where known (IntentError when it has no interval)."""
    if half_width_m is None or level is None or not np.isfinite(np.asarray(half_width_m, dtype=float)).all():
        raise IntentError("the forecast has no finite interval (its model is not calibrated), so it has no intent at a confidence")
    scale = confidence_scale(confidence, level, source)
    return tube_volumes(*forecast_tube(t_now_s, pos_now_m, t_s, pos_m, half_width_m, scale), max_added_share)


def buffered_intent(
    t_s: ArrayLike,
    pos_m: ArrayLike,
    h_buffer_m: float,
    v_buffer_m: float,
    max_added_share: float = DEFAULT_MAX_ADDED_SHARE,
) -> Intent:
    """A fixed-buffer intent: a path at times (M,) with a constant horizontal and vertical buffer (m)."""
    p = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    hw = np.tile([h_buffer_m, h_buffer_m, v_buffer_m], (p.shape[0], 1))
    return tube_volumes(t_s, p, hw, max_added_share)
