"""Conflict detection's input and its exact per-segment solution: N vehicles' motion as linear
segments (from sampled forecasts or from current states), the checks that every input is finite and
of the right shape (a :class:`ConflictError` naming the field), and the closed-form loss interval and
closest approach of one pair within one segment. Shared by the engine and its all-pairs reference;
the definitions are in :mod:`service.conflicts.engine`.

Frame and units: local ENU (x east, y north, z up), metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trajcast.errors import ConflictError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Segments:
    """N vehicles' motion as S linear segments; segment k starts at t0_s[k] and lasts dt_s[k].

    Positions are kept twice: time-major per axis (per-chunk boxes reduce over contiguous rows) and
    vehicle-major (the narrow phase's gathers: one pair's consecutive segments are adjacent in memory).
    """

    t0_s: FloatArray  # (S,)
    dt_s: FloatArray  # (S,)
    pos: FloatArray  # (3, S + 1, N) ENU positions at the segment ends, time-major (the broad phase's boxes)
    pos_vm: FloatArray  # (N, S + 1, 3) the same, vehicle-major (the narrow phase's gathers: a pair's segments are adjacent)
    vel: FloatArray | None  # (N, 3) the state-based velocity (one segment); None: from the ends (forecasts)
    wh: FloatArray | None  # (N, S) horizontal widening per vehicle and segment (max of its ends)
    wv: FloatArray | None  # (N, S) vertical
    h: FloatArray  # (N,) own minima
    v: FloatArray  # (N,)

    @property
    def n(self) -> int:
        return len(self.h)

    @property
    def s(self) -> int:
        return len(self.t0_s)


def as_float_array(name: str, value: object) -> FloatArray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConflictError(f"{name}: not an array of numbers ({exc})") from None


def finite_array(name: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    arr = as_float_array(name, value)
    if arr.shape != shape:
        raise ConflictError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ConflictError(f"{name}: contains non-finite values")
    return arr


def _minima(name: str, value: float | ArrayLike, n: int) -> FloatArray:
    arr = as_float_array(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    arr = finite_array(name, arr, (n,))
    if np.any(arr <= 0.0):
        raise ConflictError(f"{name}: separation minima must be > 0 m (got min {arr.min():g})")
    return arr


def _widening(name: str, value: ArrayLike | None, n: int, t: int) -> FloatArray | None:
    if value is None:
        return None
    arr = finite_array(name, value, (n, t))
    if np.any(arr < 0.0):
        raise ConflictError(f"{name}: half-widths must be >= 0 m (got min {arr.min():g})")
    return np.maximum(arr[:, :-1], arr[:, 1:])


def forecast_segments(
    t_s: ArrayLike, pos_m: ArrayLike, h_sep_m: float | ArrayLike, v_sep_m: float | ArrayLike, widen_h_m: ArrayLike | None, widen_v_m: ArrayLike | None
) -> Segments:
    t = as_float_array("t_s", t_s)
    if t.ndim != 1 or len(t) < 2:
        raise ConflictError(f"t_s: shape {t.shape}, expected (T,) with T >= 2")
    t = finite_array("t_s", t, t.shape)
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        raise ConflictError("t_s: sample times must be strictly increasing")
    p = as_float_array("pos_m", pos_m)
    if p.ndim != 3 or p.shape[1:] != (len(t), 3):
        raise ConflictError(f"pos_m: shape {p.shape}, expected (N, {len(t)}, 3)")
    p = finite_array("pos_m", p, p.shape)
    n = p.shape[0]
    h = _minima("h_sep_m", h_sep_m, n)
    v = _minima("v_sep_m", v_sep_m, n)
    wh = _widening("widen_h_m", widen_h_m, n, len(t))
    wv = _widening("widen_v_m", widen_v_m, n, len(t))
    p = np.ascontiguousarray(p)
    pos = np.ascontiguousarray(p.transpose(2, 1, 0))  # (3, T, N)
    return Segments(t[:-1].copy(), dt, pos, p, None, wh, wv, h, v)


def state_segments(pos_m: ArrayLike, vel_m_s: ArrayLike, horizon_s: float, h_sep_m: float | ArrayLike, v_sep_m: float | ArrayLike, pieces: int = 1) -> Segments:
    """Straight lines from t = 0, cut into ``pieces`` equal time pieces (the same line; smaller broad-phase boxes)."""
    p = as_float_array("pos_m", pos_m)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ConflictError(f"pos_m: shape {p.shape}, expected (N, 3)")
    p = finite_array("pos_m", p, p.shape)
    n = p.shape[0]
    vel = np.ascontiguousarray(finite_array("vel_m_s", vel_m_s, (n, 3)))
    try:
        horizon = float(horizon_s)
    except (TypeError, ValueError):
        raise ConflictError(f"horizon_s: not a number ({horizon_s!r})") from None
    if not np.isfinite(horizon) or horizon <= 0.0:
        raise ConflictError(f"horizon_s: must be finite and > 0 s (got {horizon_s!r})")
    h = _minima("h_sep_m", h_sep_m, n)
    v = _minima("v_sep_m", v_sep_m, n)
    t = horizon * np.arange(pieces + 1) / pieces
    pos_vm = p[:, None, :] + vel[:, None, :] * t[None, :, None]  # (N, pieces + 1, 3); t[0] = 0: exactly p
    pos = np.ascontiguousarray(pos_vm.transpose(2, 1, 0))
    return Segments(t[:-1], np.diff(t), pos, pos_vm, vel, None, None, h, v)


def loss_interval(
    dx: FloatArray, dy: FloatArray, dz: FloatArray, dvx: FloatArray, dvy: FloatArray, dvz: FloatArray, dt: FloatArray, H: FloatArray, V: FloatArray
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """Loss within one segment of relative motion d + dv t, t in [0, dt]: (mask, t_in, t_out).

    Horizontal: |d_h + dv_h t|^2 < H^2, the open interval between the roots of a t^2 + 2 b t + c
    (none when the discriminant is <= 0: tangent paths do not lose separation). Vertical:
    |dz + dvz t| < V, an open interval. The loss set in the segment is their intersection with
    [0, dt]; when non-empty it has positive length, and [t_in, t_out] is its closure. Broadcasts.
    """
    a = dvx * dvx + dvy * dvy
    b = dx * dvx + dy * dvy
    c = dx * dx + dy * dy - H * H
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        q = -(b + np.copysign(np.sqrt(disc), b))  # the numerically stable pair of roots: q / a, c / q
        r1 = q / a
        r2 = c / q
        u1 = (-V - dz) / dvz
        u2 = (V - dz) / dvz
    crossing = (a > 0.0) & (disc > 0.0)
    still_inside = (a == 0.0) & (c < 0.0)  # where a == 0 the horizontal distance is constant
    h_lo = np.where(crossing, np.minimum(r1, r2), np.where(still_inside, -np.inf, np.inf))
    h_hi = np.where(crossing, np.maximum(r1, r2), np.where(still_inside, np.inf, -np.inf))
    level = dvz == 0.0
    inside_v = np.abs(dz) < V
    v_lo = np.where(level, np.where(inside_v, -np.inf, np.inf), np.minimum(u1, u2))
    v_hi = np.where(level, np.where(inside_v, np.inf, -np.inf), np.maximum(u1, u2))
    lo = np.maximum(h_lo, v_lo)
    hi = np.minimum(h_hi, v_hi)
    mask = (lo < hi) & (lo < dt) & (hi > 0.0)
    return mask, np.maximum(lo, 0.0), np.minimum(hi, dt)


def closest(dx: FloatArray, dy: FloatArray, dvx: FloatArray, dvy: FloatArray, dt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Time in [0, dt] of minimum horizontal distance of d + dv t (0 where it is constant), and that distance squared."""
    a = dvx * dvx + dvy * dvy
    b = dx * dvx + dy * dvy
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0.0, np.clip(-b / a, 0.0, dt), 0.0)
    ex = dx + dvx * t
    ey = dy + dvy * t
    return t, ex * ex + ey * ey


def relative(seg: Segments, i: IntArray, j: IntArray, k: IntArray, dt: FloatArray) -> tuple[FloatArray, ...]:
    """Relative motion of vehicle j from vehicle i in segment k, per element: dx, dy, dz, dvx, dvy, dvz."""
    flat = seg.pos_vm.reshape(-1)
    t = seg.s + 1
    ei, ej = (i * t + k) * 3, (j * t + k) * 3  # flat index of the segment's start; its end is 3 further
    out = [np.take(flat, ej + c) - np.take(flat, ei + c) for c in range(3)]
    for c in range(3):
        if seg.vel is not None:
            dv = np.take(seg.vel[:, c], j) - np.take(seg.vel[:, c], i)
        else:  # each vehicle's velocity from its segment's ends, then relative
            vi = (np.take(flat, ei + (c + 3)) - np.take(flat, ei + c)) / dt
            vj = (np.take(flat, ej + (c + 3)) - np.take(flat, ej + c)) / dt
            dv = vj - vi
        out.append(dv)
    return tuple(out)
