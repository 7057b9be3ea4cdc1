"""Conflict detection along sampled forecasts, and from current states, with all-pairs references.

Frame and units: local ENU (x east, y north, z up), metres, seconds (see :mod:`sim.frames`).

Definitions (what every function here computes exactly, up to floating-point rounding):

- **Loss of separation** between vehicles i and j at time t: horizontal distance < H and
  |vertical distance| < V, both strict (exactly H or V apart is not a loss; two paths that only
  touch the boundary at one instant are not in conflict). The pair's minima are the larger of the two
  vehicles' own: H = max(h_sep_i, h_sep_j), V = max(v_sep_i, v_sep_j) (drone defaults 50 m / 15 m).
- **Forecasts** are sampled at times t_s (T,), strictly increasing but not necessarily uniform;
  between samples every position is linear in t. Segment k is [t_k, t_k+1]. Within a segment the
  relative horizontal distance squared is a quadratic in t and the vertical distance is linear, so the
  set of loss times within a segment is one interval (the intersection of two intervals), computed
  exactly from the roots. Loss between two samples is found even when no sample is in loss.
- **First loss** is the start of the earliest loss interval over the horizon (t_s[0] if the pair is
  already in loss at the first sample), **last loss** the end of the latest one. A pair is reported
  if and only if it loses separation somewhere in [t_s[0], t_s[-1]].
- **Closest approach (CPA)** is the time of minimum *horizontal* distance over the whole horizon
  (not only while in loss), ties broken by the earliest time; the horizontal distance and the
  absolute vertical distance are reported at that time.
- **Uncertainty-aware** (``widen_h_m``, ``widen_v_m``: per-vehicle per-sample half-widths (N, T) of
  the forecast intervals, e.g. 90 %): in segment k the pair's minima become
  H + W_i,k + W_j,k and V + U_i,k + U_j,k, where W_i,k = max(widen_h_m[i, k], widen_h_m[i, k+1])
  (the larger end of the segment, per vehicle; U likewise vertically). This is conservative: it is
  >= the linearly interpolated widening hw_i(t) + hw_j(t) everywhere in the segment, and equals the
  larger end of the pair's sum whenever both vehicles' widths grow (or both shrink) within the
  segment (the usual case: intervals grow with lead time). The widened minima are constant within a
  segment, so the loss interval is still exact for them; a loss can therefore start up to one
  sample step earlier than with interpolated widths, never later. The reported ``h_sep_m``, ``v_sep_m`` are the pair's base
  minima; ``widen_h_m``, ``widen_v_m`` the widening in the first-loss segment.
- **State-based** (:func:`detect_state_based`): straight lines from the current state, p(t) = p + v t
  for t in [0, horizon_s], exact (not sampled; the same definitions with one linear segment); t_cpa
  is the classic -dp.dv / |dv|^2 on the horizontal components, clipped to [0, horizon_s] (0 when
  |dv| = 0). As BlueSky's state-based detection, without widening.

The engine (:func:`detect`, :func:`detect_state_based`):

- broad phase: the horizon is cut into chunks of ``chunk_segments`` segments (15; the state-based
  line into STATE_PIECES time pieces); in each chunk every vehicle's bounding box (over its samples
  in the chunk) is expanded by its share of the minima (h_sep_i - min(h_sep)/2, so that
  e_i + e_j >= max(h_sep_i, h_sep_j); likewise vertically) plus its largest widening in the chunk.
  Boxes up to twice the median size are hashed by centre into a uniform grid of cells twice that
  size (overlapping boxes then sit in the same or adjacent cells: 5 of the 9 neighbour offsets are
  scanned), or, when the vehicles are spread too thinly for a dense grid, a ``scipy.spatial.cKDTree``
  of the centres answers ``query_pairs``; larger boxes are queried one by one against a
  ``cKDTree`` with their own radius. The exact box-overlap test filters every candidate. This is a
  superset of the (pair, segment) elements in loss, by construction.
- narrow phase: every (candidate pair, segment of the chunk) element is solved exactly, vectorised
  over the elements (no Python loop per pair); then the closest approach of each conflicting pair is
  found over all segments (for the state-based mode, on the whole line).

The bounded engine (:func:`detect_worst`, :func:`detect_state_based_worst`; what the service runs):
the same broad and narrow phases, the candidate pairs in blocks (the uniform grid yields about one
narrow-phase block of pairs at a time), keeping only the worst ``limit`` pairs: earliest first loss,
then smallest horizontal distance at the closest approach, then (i, j). Time chunks are processed in
order, so once ``limit`` pairs are kept no later pair can enter; memory is bounded by ``limit`` and
BLOCK_ELEMENTS, not by the number of conflicting pairs (N vehicles at one spot: N (N - 1) / 2), except
on the cKDTree fallbacks of the broad phase, which list a chunk's candidate pairs at once (vehicles
spread too thinly for the grid, or boxes far larger than the median). The values of the pairs kept
are bit-identical to :func:`detect`'s.

The references (:func:`detect_brute_force`, :func:`all_pairs_state_based`) are plain all-pairs numpy,
N x N matrices as BlueSky's state-based detection does: the first shares the per-segment solver with
the engine (so its results are bit-identical when the broad phase misses nothing); the second is an
independent implementation of the classic closed form (t_cpa, d_cpa, then the intrusion times).
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from trajcast.errors import ConflictError

log = logging.getLogger(__name__)

DEFAULT_H_SEP_M = 50.0
DEFAULT_V_SEP_M = 15.0
CHUNK_SEGMENTS = 15  # segments per broad-phase chunk, measured on the bench traffic (see bench.py)
STATE_PIECES = 4  # state-based: the line cut into this many time pieces for the broad phase, measured
GRID_CELLS_PER_POINT = 8  # the broad phase's uniform grid is used while it has at most this many cells per vehicle
BLOCK_ELEMENTS = 1 << 16  # narrow-phase elements per block: bounded temporaries

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Conflict:
    """One pair that loses separation within the horizon (times in the forecasts' time base)."""

    i: int  # index into the input, i < j
    j: int
    t_first_loss_s: float
    t_last_loss_s: float
    t_cpa_s: float  # time of minimum horizontal distance over the horizon, earliest on ties
    h_dist_cpa_m: float  # horizontal distance at t_cpa_s
    v_dist_cpa_m: float  # |vertical distance| at t_cpa_s
    h_sep_m: float  # the pair's base minima: max of the two vehicles' own
    v_sep_m: float
    widen_h_m: float = 0.0  # uncertainty widening added to the minima in the first-loss segment
    widen_v_m: float = 0.0

    @property
    def pair(self) -> tuple[int, int]:
        return (self.i, self.j)


@dataclass(frozen=True)
class _Segments:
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


# ----------------------------------------------------------------------------------------------
# input checks


def _array(name: str, value: object) -> FloatArray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConflictError(f"{name}: not an array of numbers ({exc})") from None


def _float_array(name: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    arr = _array(name, value)
    if arr.shape != shape:
        raise ConflictError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ConflictError(f"{name}: contains non-finite values")
    return arr


def _minima(name: str, value: float | ArrayLike, n: int) -> FloatArray:
    arr = _array(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    arr = _float_array(name, arr, (n,))
    if np.any(arr <= 0.0):
        raise ConflictError(f"{name}: separation minima must be > 0 m (got min {arr.min():g})")
    return arr


def _widening(name: str, value: ArrayLike | None, n: int, t: int) -> FloatArray | None:
    if value is None:
        return None
    arr = _float_array(name, value, (n, t))
    if np.any(arr < 0.0):
        raise ConflictError(f"{name}: half-widths must be >= 0 m (got min {arr.min():g})")
    return np.maximum(arr[:, :-1], arr[:, 1:])


def _forecast_segments(
    t_s: ArrayLike, pos_m: ArrayLike, h_sep_m: float | ArrayLike, v_sep_m: float | ArrayLike, widen_h_m: ArrayLike | None, widen_v_m: ArrayLike | None
) -> _Segments:
    t = _array("t_s", t_s)
    if t.ndim != 1 or len(t) < 2:
        raise ConflictError(f"t_s: shape {t.shape}, expected (T,) with T >= 2")
    t = _float_array("t_s", t, t.shape)
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        raise ConflictError("t_s: sample times must be strictly increasing")
    p = _array("pos_m", pos_m)
    if p.ndim != 3 or p.shape[1:] != (len(t), 3):
        raise ConflictError(f"pos_m: shape {p.shape}, expected (N, {len(t)}, 3)")
    p = _float_array("pos_m", p, p.shape)
    n = p.shape[0]
    h = _minima("h_sep_m", h_sep_m, n)
    v = _minima("v_sep_m", v_sep_m, n)
    wh = _widening("widen_h_m", widen_h_m, n, len(t))
    wv = _widening("widen_v_m", widen_v_m, n, len(t))
    p = np.ascontiguousarray(p)
    pos = np.ascontiguousarray(p.transpose(2, 1, 0))  # (3, T, N)
    return _Segments(t[:-1].copy(), dt, pos, p, None, wh, wv, h, v)


def _state_segments(
    pos_m: ArrayLike, vel_m_s: ArrayLike, horizon_s: float, h_sep_m: float | ArrayLike, v_sep_m: float | ArrayLike, pieces: int = 1
) -> _Segments:
    """Straight lines from t = 0, cut into ``pieces`` equal time pieces (the same line; smaller broad-phase boxes)."""
    p = _array("pos_m", pos_m)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ConflictError(f"pos_m: shape {p.shape}, expected (N, 3)")
    p = _float_array("pos_m", p, p.shape)
    n = p.shape[0]
    vel = np.ascontiguousarray(_float_array("vel_m_s", vel_m_s, (n, 3)))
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
    return _Segments(t[:-1], np.diff(t), pos, pos_vm, vel, None, None, h, v)


# ----------------------------------------------------------------------------------------------
# the exact per-segment solution (shared by the engine and the forecast reference)


def _loss_interval(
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


def _closest(dx: FloatArray, dy: FloatArray, dvx: FloatArray, dvy: FloatArray, dt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Time in [0, dt] of minimum horizontal distance of d + dv t (0 where it is constant), and that distance squared."""
    a = dvx * dvx + dvy * dvy
    b = dx * dvx + dy * dvy
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0.0, np.clip(-b / a, 0.0, dt), 0.0)
    ex = dx + dvx * t
    ey = dy + dvy * t
    return t, ex * ex + ey * ey


# ----------------------------------------------------------------------------------------------
# the engine


def _grid_pairs(xy: FloatArray, cell: float, block: int) -> Iterator[tuple[IntArray, IntArray]] | None:
    """Pairs (in no order) of points (M, 2) in the same or adjacent cells of a uniform grid, in blocks
    of about ``block`` pairs (never the whole O(M^2) list at once); None if the grid is too large."""
    m = len(xy)
    lo = xy.min(axis=0)
    extent = xy.max(axis=0) - lo
    nx, ny = int(extent[0] // cell) + 3, int(extent[1] // cell) + 3  # a margin cell on every side: no wrap-around
    if nx * ny > GRID_CELLS_PER_POINT * m + 1024:
        return None
    cx = ((xy[:, 0] - lo[0]) // cell).astype(np.intp) + 1
    cy = ((xy[:, 1] - lo[1]) // cell).astype(np.intp) + 1
    key = cx * ny + cy
    order = np.argsort(key, kind="stable")
    counts = np.bincount(key, minlength=nx * ny)
    starts = np.cumsum(counts) - counts  # first sorted position of each cell
    return _grid_blocks(order, key[order], counts, starts, ny, max(1, block))


def _grid_blocks(order: IntArray, key_sorted: IntArray, counts: IntArray, starts: IntArray, ny: int, block: int) -> Iterator[tuple[IntArray, IntArray]]:
    m = len(order)
    rank = np.arange(m)
    for off in (0, 1, ny - 1, ny, ny + 1):  # the cell itself (later points only) and 4 of its 8 neighbours
        q = key_sorted + off
        a = rank + 1 if off == 0 else starts[q]
        cnt = starts[q] + counts[q] - a
        cum = np.cumsum(cnt)
        r0 = 0
        while r0 < m:  # ranks r0..r1-1 hold about ``block`` pairs (at least one rank)
            done = int(cum[r0 - 1]) if r0 else 0
            r1 = max(r0 + 1, int(np.searchsorted(cum, done + block, side="right")))
            c = cnt[r0:r1]
            total = int(c.sum())
            if total:
                src = np.repeat(rank[r0:r1], c)
                dst = np.arange(total) + np.repeat(a[r0:r1] - (np.cumsum(c) - c), c)
                yield order[src], order[dst]
            r0 = r1


def _overlapping_pairs(centre: FloatArray, half: FloatArray, block: int = 1 << 62) -> Iterator[tuple[IntArray, IntArray]]:
    """Pairs (i < j) whose closed axis-aligned boxes overlap: centre (3, N), half-extent (3, N); each
    pair once, in blocks (of about ``block`` candidates on the grid path: bounded memory however many
    boxes overlap; the cKDTree paths give theirs in one block).

    Boxes up to a cut (twice the median half-extent, per axis) go through a uniform grid of cells of
    twice the cut (overlapping boxes have centres in the same or adjacent cells), or a ``cKDTree`` when
    the grid would be too sparse (vehicles spread over a large area); larger boxes are queried one by
    one against a ``cKDTree`` of every centre with their own radius. The exact box test filters all.
    """
    if centre.shape[1] < 2:
        return
    typical = np.median(half, axis=1)
    hmax = half.max(axis=1)
    cut_h = min(2.0 * max(typical[0], typical[1]), max(hmax[0], hmax[1]))
    cut_v = min(2.0 * typical[2], hmax[2])
    large = (half[0] > cut_h) | (half[1] > cut_h) | (half[2] > cut_v)
    small = np.flatnonzero(~large)
    cell = 2.0 * cut_h * (1.0 + 1e-9)
    grid = _grid_pairs(np.column_stack([centre[0, small], centre[1, small]]), cell, block)
    scale_z = cut_h / cut_v  # |dz| <= 2 cut_v  <=>  |dz| scale_z <= 2 cut_h
    big = np.flatnonzero(large)
    pts = np.column_stack([centre[0], centre[1], centre[2] * scale_z]) if grid is None or len(big) else centre.T
    blocks: Iterable[tuple[IntArray, IntArray]]
    if grid is not None:
        blocks = ((small[gi], small[gj]) for gi, gj in grid)
    else:  # every axis within 2 cut_h (z scaled): within 2 sqrt(3) cut_h (query_pairs is several times faster with p = 2 than p = inf)
        ij = cKDTree(pts[small], balanced_tree=False, compact_nodes=False).query_pairs(np.sqrt(3.0) * cell, output_type="ndarray")
        blocks = [(small[ij[:, 0]], small[ij[:, 1]])]
    if len(big):
        # boxes above the cut: each one queried with its own radius against every vehicle
        reach = np.stack([half[0, big] + hmax[0], half[1, big] + hmax[1], (half[2, big] + hmax[2]) * scale_z], axis=1)
        hits = cKDTree(pts).query_ball_point(pts[big], np.sqrt((reach * reach).sum(axis=1)) * (1.0 + 1e-9))
        counts = np.fromiter((len(h) for h in hits), dtype=np.intp, count=len(big))
        other = np.concatenate([np.asarray(h, dtype=np.intp) for h in hits])
        me = np.repeat(big, counts)
        keep = (other != me) & (~large[other] | (other > me))  # large-large pairs once
        blocks = itertools.chain(blocks, [(me[keep], other[keep])])
    for bi, bj in blocks:
        i, j = bi, bj
        for a in range(3):  # the exact test, one axis at a time on the survivors
            ok = np.abs(centre[a].take(i) - centre[a].take(j)) <= half[a].take(i) + half[a].take(j)
            i, j = i[ok], j[ok]
        if len(i):
            yield np.minimum(i, j), np.maximum(i, j)


def _chunk_boxes(seg: _Segments, s0: int, s1: int, w_h: FloatArray | None, w_v: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """Boxes of segments s0..s1-1 per vehicle, expanded for the minima and widening: centre, half (3, N)."""
    window = seg.pos[:, s0 : s1 + 1]
    lo = window.min(axis=1)  # (3, N)
    hi = window.max(axis=1)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    slack = 1e-7 * max(1.0, float(np.abs(lo).max()), float(np.abs(hi).max()))  # p0 + v dt against the narrow phase's rounding
    e_h = seg.h - 0.5 * seg.h.min() + slack  # e_i + e_j >= max(h_i, h_j)
    e_v = seg.v - 0.5 * seg.v.min() + slack
    if w_h is not None:  # the largest widening of each vehicle in the chunk
        e_h = e_h + w_h
    if w_v is not None:
        e_v = e_v + w_v
    half[0] += e_h
    half[1] += e_h
    half[2] += e_v
    return centre, half


def _relative(seg: _Segments, i: IntArray, j: IntArray, k: IntArray, dt: FloatArray) -> tuple[FloatArray, ...]:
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


def _narrow(seg: _Segments, k: IntArray, i: IntArray, j: IntArray) -> tuple[BoolArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Loss in segment k of pair (i, j), per element: mask, first and last loss time, widening."""
    dt = np.take(seg.dt_s, k)
    dx, dy, dz, dvx, dvy, dvz = _relative(seg, i, j, k, dt)
    zero = np.zeros(len(k))
    vi, vj = i * seg.s + k, j * seg.s + k  # (N, S) vehicle-major: a pair's segments are adjacent
    w_h = np.take(seg.wh, vi) + np.take(seg.wh, vj) if seg.wh is not None else zero
    w_v = np.take(seg.wv, vi) + np.take(seg.wv, vj) if seg.wv is not None else zero
    H = np.maximum(np.take(seg.h, i), np.take(seg.h, j)) + w_h
    V = np.maximum(np.take(seg.v, i), np.take(seg.v, j)) + w_v
    mask, t_in, t_out = _loss_interval(dx, dy, dz, dvx, dvy, dvz, dt, H, V)
    t0 = np.take(seg.t0_s, k)
    return mask, t0 + t_in, t0 + t_out, w_h, w_v


@dataclass(frozen=True)
class _Found:
    """Conflicting pairs as arrays (P,), sorted by (i, j)."""

    i: IntArray
    j: IntArray
    t_first: FloatArray
    t_last: FloatArray
    w_h: FloatArray
    w_v: FloatArray


def _engine(seg: _Segments, chunk_segments: int) -> _Found:
    s = seg.s
    parts: list[tuple[NDArray[np.generic], ...]] = []
    if seg.n < 2:
        return _aggregate(seg.n, parts)
    n_pairs = n_elements = 0
    starts = np.arange(0, s, chunk_segments)
    chunk_wh = np.maximum.reduceat(seg.wh, starts, axis=1) if seg.wh is not None else None  # (N, C)
    chunk_wv = np.maximum.reduceat(seg.wv, starts, axis=1) if seg.wv is not None else None
    for c, s0 in enumerate(starts.tolist()):
        s1 = min(s0 + chunk_segments, s)
        boxes = _chunk_boxes(seg, s0, s1, None if chunk_wh is None else chunk_wh[:, c], None if chunk_wv is None else chunk_wv[:, c])
        found = list(_overlapping_pairs(*boxes))
        i = np.concatenate([b[0] for b in found]) if found else np.zeros(0, dtype=np.intp)
        j = np.concatenate([b[1] for b in found]) if found else np.zeros(0, dtype=np.intp)
        n_pairs += len(i)
        ks = np.arange(s0, s1)
        k = np.tile(ks, len(i))
        i, j = np.repeat(i, len(ks)), np.repeat(j, len(ks))
        n_elements += len(k)
        for b0 in range(0, len(k), BLOCK_ELEMENTS):
            b = slice(b0, b0 + BLOCK_ELEMENTS)
            mask, t_in, t_out, w_h, w_v = _narrow(seg, k[b], i[b], j[b])
            if mask.any():
                parts.append(tuple(x[mask] for x in (i[b], j[b], t_in, t_out, w_h, w_v)))
    log.debug("broad phase: %d (pair, chunk) candidates, %d narrow-phase elements", n_pairs, n_elements)
    return _aggregate(seg.n, parts)


def _aggregate(n: int, parts: list[tuple[NDArray[np.generic], ...]]) -> _Found:
    """Loss elements (i, j, t_in, t_out, w_h, w_v) -> one row per pair: first and last loss, sorted by (i, j)."""
    if not parts:
        zi, zf = np.zeros(0, dtype=np.intp), np.zeros(0)
        return _Found(zi, zi, zf, zf, zf, zf)
    i, j, t_in, t_out, w_h, w_v = (np.concatenate(col) for col in zip(*parts, strict=True))
    key = i.astype(np.int64) * n + j
    order = np.lexsort((t_in, key))
    key_sorted = key[order]
    first = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    t_last = np.maximum.reduceat(t_out[order], first)
    f = order[first]
    return _Found(i[f], j[f], t_in[f], t_last, w_h[f], w_v[f])


def _cpa(seg: _Segments, i: IntArray, j: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Closest horizontal approach over all segments for pairs (P,): time, horizontal and |vertical| distance."""
    if not len(i):
        z = np.zeros(0)
        return z, z, z
    k = np.arange(seg.s)
    dx, dy, dz, dvx, dvy, dvz = _relative(seg, i[:, None], j[:, None], k, seg.dt_s)  # (P, S)
    t, d2 = _closest(dx, dy, dvx, dvy, seg.dt_s)
    k = np.argmin(d2, axis=1)  # the first minimum: the earliest on ties
    rows = np.arange(len(i))
    tk = t[rows, k]
    v = np.abs(dz[rows, k] + dvz[rows, k] * tk)
    return seg.t0_s[k] + tk, np.sqrt(d2[rows, k]), v


def _conflicts(seg: _Segments, found: _Found) -> list[Conflict]:
    t_cpa, h_cpa, v_cpa = _cpa(seg, found.i, found.j)
    h_pair = np.maximum(seg.h[found.i], seg.h[found.j])
    v_pair = np.maximum(seg.v[found.i], seg.v[found.j])
    cols = (found.t_first, found.t_last, t_cpa, h_cpa, v_cpa, h_pair, v_pair, found.w_h, found.w_v)
    return [Conflict(a, b, *rest) for a, b, *rest in zip(found.i.tolist(), found.j.tolist(), *(x.tolist() for x in cols), strict=True)]


def detect(
    t_s: ArrayLike,
    pos_m: ArrayLike,
    h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M,
    v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M,
    widen_h_m: ArrayLike | None = None,
    widen_v_m: ArrayLike | None = None,
    *,
    chunk_segments: int = CHUNK_SEGMENTS,
) -> list[Conflict]:
    """Every pair whose forecasts lose separation within the horizon, sorted by (i, j).

    t_s (T,) sample times, strictly increasing, T >= 2; pos_m (N, T, 3) ENU positions; h_sep_m,
    v_sep_m a number or (N,) per-vehicle minima (> 0); widen_h_m, widen_v_m (N, T) half-widths
    (>= 0) of the forecast intervals, or None. Raises :class:`ConflictError` naming the argument.
    """
    if not isinstance(chunk_segments, int) or chunk_segments < 1:
        raise ConflictError(f"chunk_segments: must be an integer >= 1 (got {chunk_segments!r})")
    seg = _forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
    return _conflicts(seg, _engine(seg, chunk_segments))


# ----------------------------------------------------------------------------------------------
# the bounded engine: the worst K pairs, in memory bounded by the block size


@dataclass(frozen=True)
class Detection:
    """The worst conflicts of a detection (worst first, see :func:`worst_first_order`) and how many there were.

    ``truncated``: more pairs lose separation than ``conflicts`` holds; ``total_at_least`` is then a lower
    bound on their number (pairs beyond the limit are not all kept, so not all told apart), otherwise
    the exact number (= ``len(conflicts)``)."""

    conflicts: list[Conflict]
    total_at_least: int
    truncated: bool


def worst_first_order(t_first: FloatArray, h_cpa: FloatArray, i: IntArray, j: IntArray) -> IntArray:
    """The order of the bounded engine: earliest first loss, then smallest horizontal distance at the
    closest approach, then by (i, j) (a total order: the same input gives the same K pairs)."""
    return np.lexsort((j, i, h_cpa, t_first))


@dataclass(frozen=True)
class _Kept:
    """The pairs the bounded engine keeps, arrays (R,); ``key`` = i * N + j."""

    key: NDArray[np.int64]
    i: IntArray
    j: IntArray
    t_first: FloatArray
    t_last: FloatArray
    w_h: FloatArray
    w_v: FloatArray
    t_cpa: FloatArray
    h_cpa: FloatArray
    v_cpa: FloatArray

    def __len__(self) -> int:
        return len(self.key)

    def take(self, sel: IntArray | BoolArray) -> _Kept:
        return _Kept(*(getattr(self, f)[sel] for f in _KEPT_FIELDS))

    def join(self, other: _Kept) -> _Kept:
        return _Kept(*(np.concatenate([getattr(self, f), getattr(other, f)]) for f in _KEPT_FIELDS))


_KEPT_FIELDS = ("key", "i", "j", "t_first", "t_last", "w_h", "w_v", "t_cpa", "h_cpa", "v_cpa")


def _empty_kept() -> _Kept:
    zi, zf = np.zeros(0, dtype=np.intp), np.zeros(0)
    return _Kept(np.zeros(0, dtype=np.int64), zi, zi, zf, zf, zf, zf, zf, zf, zf)


def _cpa_blocked(seg: _Segments, i: IntArray, j: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_cpa` in blocks of about BLOCK_ELEMENTS (pair, segment) elements."""
    per = max(1, BLOCK_ELEMENTS // max(1, seg.s))
    parts = [_cpa(seg, i[b : b + per], j[b : b + per]) for b in range(0, len(i), per)]
    if not parts:
        z = np.zeros(0)
        return z, z, z
    return tuple(np.concatenate(col) for col in zip(*parts, strict=True))  # type: ignore[return-value]


def _engine_worst(seg: _Segments, chunk_segments: int, limit: int | None, cpa_seg: _Segments, involving: BoolArray | None = None) -> tuple[_Kept, int, bool]:
    """The worst ``limit`` conflicting pairs (all with None), their count (a lower bound when truncated), truncated.
    With ``involving`` (N,), only pairs with at least one of those vehicles count.

    Time chunks are processed in order, and a pair's first loss lies in the first chunk where it loses
    separation: once ``limit`` pairs are kept at the end of a chunk, every pair first found later has a
    later first loss than all of them, so it cannot enter; later chunks only extend the kept pairs'
    last loss. Within a chunk, candidate pairs come in blocks (each pair once per chunk); a block's new
    conflicting pairs get their closest approach and join the kept ones, which are cut back to the worst
    ``limit`` (:func:`worst_first_order`). Memory: the kept pairs plus one block, whatever the pair count
    (the cKDTree fallbacks of the broad phase excepted: they list a chunk's candidates at once).
    """
    n = seg.n
    kept = _empty_kept()
    if n < 2:
        return kept, 0, False
    count = 0  # distinct conflicting pairs met while new ones were accepted
    best_chunk = 0  # the most conflicting pairs of one chunk (each pair once per chunk)
    accepting, truncated = True, False
    starts = np.arange(0, seg.s, chunk_segments)
    chunk_wh = np.maximum.reduceat(seg.wh, starts, axis=1) if seg.wh is not None else None
    chunk_wv = np.maximum.reduceat(seg.wv, starts, axis=1) if seg.wv is not None else None
    for c, s0 in enumerate(starts.tolist()):
        s1 = min(s0 + chunk_segments, seg.s)
        ks = np.arange(s0, s1)
        per = max(1, BLOCK_ELEMENTS // len(ks))  # pairs per narrow-phase block
        boxes = _chunk_boxes(seg, s0, s1, None if chunk_wh is None else chunk_wh[:, c], None if chunk_wv is None else chunk_wv[:, c])
        order = np.argsort(kept.key)
        sorted_keys = kept.key[order]
        in_chunk = 0
        for bi, bj in _overlapping_pairs(*boxes, block=per):
            for b0 in range(0, len(bi), per):
                i, j = bi[b0 : b0 + per], bj[b0 : b0 + per]
                if involving is not None:
                    sel = involving[i] | involving[j]
                    i, j = i[sel], j[sel]
                    if not len(i):
                        continue
                key = i.astype(np.int64) * n + j
                if truncated and not accepting:  # only the kept pairs can still matter: their last loss
                    pos = np.minimum(np.searchsorted(sorted_keys, key), max(len(sorted_keys) - 1, 0))
                    member = (sorted_keys[pos] == key) if len(sorted_keys) else np.zeros(len(key), dtype=bool)
                    i, j, key = i[member], j[member], key[member]
                    if not len(i):
                        continue
                k = np.tile(ks, len(i))
                ie, je, keye = np.repeat(i, len(ks)), np.repeat(j, len(ks)), np.repeat(key, len(ks))
                mask, t_in, t_out, w_h, w_v = _narrow(seg, k, ie, je)
                if not mask.any():
                    continue
                ie, je, keye, t_in, t_out, w_h, w_v = (x[mask] for x in (ie, je, keye, t_in, t_out, w_h, w_v))
                # a pair's elements are adjacent and in time order: its first element has the first loss, its last the last
                first = np.flatnonzero(np.r_[True, keye[1:] != keye[:-1]])
                last = np.r_[first[1:] - 1, len(keye) - 1]
                pk, pi, pj = keye[first], ie[first], je[first]
                tf, tl, wh, wv = t_in[first], t_out[last], w_h[first], w_v[first]
                in_chunk += len(pk)
                pos = np.minimum(np.searchsorted(sorted_keys, pk), max(len(sorted_keys) - 1, 0))
                member = (sorted_keys[pos] == pk) if len(sorted_keys) else np.zeros(len(pk), dtype=bool)
                if member.any():
                    rows = order[pos[member]]
                    kept.t_last[rows] = np.maximum(kept.t_last[rows], tl[member])
                new = ~member
                if not new.any():
                    continue
                if not accepting:
                    truncated = True
                    continue
                count += int(new.sum())
                pi, pj = pi[new], pj[new]
                t_cpa, h_cpa, v_cpa = _cpa_blocked(cpa_seg, pi, pj)
                kept = kept.join(_Kept(pk[new], pi, pj, tf[new], tl[new], wh[new], wv[new], t_cpa, h_cpa, v_cpa))
                if limit is not None and len(kept) > limit:
                    kept = kept.take(worst_first_order(kept.t_first, kept.h_cpa, kept.i, kept.j)[:limit])
                    truncated = True
                order = np.argsort(kept.key)
                sorted_keys = kept.key[order]
        best_chunk = max(best_chunk, in_chunk)
        if limit is not None and len(kept) >= limit:
            accepting = False
    log.debug("bounded engine: %d pairs kept of at least %d", len(kept), max(count, best_chunk))
    return kept, (max(count, best_chunk) if truncated else len(kept)), truncated


def _detection(kept: _Kept, total: int, truncated: bool, seg: _Segments) -> Detection:
    """The kept pairs as conflicts, worst first, with the pair minima of ``seg``."""
    kept = kept.take(worst_first_order(kept.t_first, kept.h_cpa, kept.i, kept.j))
    h_pair = np.maximum(seg.h[kept.i], seg.h[kept.j])
    v_pair = np.maximum(seg.v[kept.i], seg.v[kept.j])
    cols = (kept.t_first, kept.t_last, kept.t_cpa, kept.h_cpa, kept.v_cpa, h_pair, v_pair, kept.w_h, kept.w_v)
    found = [Conflict(a, b, *rest) for a, b, *rest in zip(kept.i.tolist(), kept.j.tolist(), *(x.tolist() for x in cols), strict=True)]
    return Detection(found, total, truncated)


def _involving(involving: ArrayLike | None, n: int) -> BoolArray | None:
    if involving is None:
        return None
    mask = np.asarray(involving)
    if mask.dtype != bool or mask.shape != (n,):
        raise ConflictError(f"involving: must be a boolean array of shape ({n},), got {mask.dtype} {mask.shape}")
    return mask


def _limit(limit: int | None) -> int | None:
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int | np.integer) or limit < 1):
        raise ConflictError(f"limit: must be an integer >= 1 or None (got {limit!r})")
    return None if limit is None else int(limit)


def detect_worst(
    t_s: ArrayLike,
    pos_m: ArrayLike,
    h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M,
    v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M,
    widen_h_m: ArrayLike | None = None,
    widen_v_m: ArrayLike | None = None,
    *,
    limit: int | None,
    chunk_segments: int = CHUNK_SEGMENTS,
    involving: ArrayLike | None = None,
) -> Detection:
    """:func:`detect`'s conflicts, the worst ``limit`` of them, worst first (:func:`worst_first_order`),
    in memory bounded by the block size and ``limit``, not by the number of conflicting pairs (N
    vehicles at one spot are N (N - 1) / 2 pairs). The same values as :func:`detect` for the pairs kept.
    ``involving`` (N,) bool: only pairs with at least one of these vehicles (None: every pair)."""
    limit = _limit(limit)
    if not isinstance(chunk_segments, int) or chunk_segments < 1:
        raise ConflictError(f"chunk_segments: must be an integer >= 1 (got {chunk_segments!r})")
    seg = _forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
    return _detection(*_engine_worst(seg, chunk_segments, limit, seg, _involving(involving, seg.n)), seg)


def detect_state_based_worst(
    pos_m: ArrayLike,
    vel_m_s: ArrayLike,
    horizon_s: float,
    h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M,
    v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M,
    *,
    limit: int | None,
    involving: ArrayLike | None = None,
) -> Detection:
    """:func:`detect_state_based`'s conflicts, the worst ``limit`` of them, worst first, in bounded memory
    (``involving`` as in :func:`detect_worst`)."""
    limit = _limit(limit)
    whole = _state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
    pieces = _state_segments(whole.pos_vm[:, 0], whole.vel, float(whole.dt_s[0]), whole.h, whole.v, STATE_PIECES)
    return _detection(*_engine_worst(pieces, 1, limit, whole, _involving(involving, whole.n)), whole)


def detect_state_based(
    pos_m: ArrayLike, vel_m_s: ArrayLike, horizon_s: float, h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M, v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M
) -> list[Conflict]:
    """Pairs that lose separation flying straight from now: pos_m (N, 3), vel_m_s (N, 3), t in [0, horizon_s].

    Exact (straight lines, not sampled): the same engine and definitions as :func:`detect`, the line
    cut into STATE_PIECES time pieces for the broad phase; the CPA is the closed form on the whole line.
    """
    whole = _state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
    pieces = _state_segments(whole.pos_vm[:, 0], whole.vel, float(whole.dt_s[0]), whole.h, whole.v, STATE_PIECES)
    # loss from the pieces (smaller boxes), the closest approach from the whole line (the classic closed form)
    return _conflicts(whole, _engine(pieces, 1))


# ----------------------------------------------------------------------------------------------
# references: plain all-pairs numpy, N x N matrices


def detect_brute_force(
    t_s: ArrayLike,
    pos_m: ArrayLike,
    h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M,
    v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M,
    widen_h_m: ArrayLike | None = None,
    widen_v_m: ArrayLike | None = None,
) -> list[Conflict]:
    """The reference for :func:`detect`: every pair, segment by segment, with N x N matrices.

    O(N^2 T) time and O(N^2) memory (a few dozen N x N float64 temporaries); for N up to a few thousand.
    """
    seg = _forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
    n = seg.n
    first = np.full((n, n), np.inf)
    last = np.full((n, n), -np.inf)
    w_h_first = np.zeros((n, n))
    w_v_first = np.zeros((n, n))
    best_d2 = np.full((n, n), np.inf)
    t_cpa = np.zeros((n, n))
    v_cpa = np.zeros((n, n))
    h_pair = np.maximum(seg.h[:, None], seg.h[None, :])
    v_pair = np.maximum(seg.v[:, None], seg.v[None, :])
    zero = np.zeros(n)
    for k in range(seg.s):
        dt, t0 = seg.dt_s[k], seg.t0_s[k]
        p = seg.pos_vm[:, k].T  # (3, N)
        vel = (seg.pos_vm[:, k + 1].T - p) / dt  # as the engine computes them
        dx, dy, dz = (p[c][None, :] - p[c][:, None] for c in range(3))  # [i, j]: vehicle j minus vehicle i
        dvx, dvy, dvz = (vel[c][None, :] - vel[c][:, None] for c in range(3))
        wh = seg.wh[:, k] if seg.wh is not None else zero
        wv = seg.wv[:, k] if seg.wv is not None else zero
        w_h = wh[:, None] + wh[None, :]
        w_v = wv[:, None] + wv[None, :]
        mask, t_in, t_out = _loss_interval(dx, dy, dz, dvx, dvy, dvz, dt, h_pair + w_h, v_pair + w_v)
        new = mask & np.isinf(first)
        first[new] = t0 + t_in[new]
        w_h_first[new] = w_h[new]
        w_v_first[new] = w_v[new]
        last[mask] = t0 + t_out[mask]
        tc, d2 = _closest(dx, dy, dvx, dvy, dt)
        better = d2 < best_d2  # strict: the earliest minimum wins ties
        best_d2[better] = d2[better]
        t_cpa[better] = t0 + tc[better]
        v_cpa[better] = np.abs(dz[better] + dvz[better] * tc[better])
    i, j = np.nonzero(np.triu(np.isfinite(first), 1))
    cols = (first, last, t_cpa, np.sqrt(best_d2), v_cpa, h_pair, v_pair, w_h_first, w_v_first)
    return [Conflict(a, b, *rest) for a, b, *rest in zip(i.tolist(), j.tolist(), *(x[i, j].tolist() for x in cols), strict=True)]


def all_pairs_state_based(
    pos_m: ArrayLike, vel_m_s: ArrayLike, horizon_s: float, h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M, v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M
) -> list[Conflict]:
    """The reference for :func:`detect_state_based`, the BlueSky way: N x N matrices of the closed form.

    t_cpa = -dp.dv / |dv|^2, d_cpa^2 = |dp|^2 - t_cpa^2 |dv|^2; horizontal intrusion during
    t_cpa -+ sqrt(H^2 - d_cpa^2) / |dv| where d_cpa < H; vertical intrusion between (-+V - dz) / dvz;
    a conflict where their intersection meets [0, horizon_s]. O(N^2) memory.
    """
    seg = _state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
    horizon = float(seg.dt_s[0])
    assert seg.vel is not None
    p, vel = seg.pos_vm[:, 0].T, seg.vel.T  # (3, N)
    dx, dy, dz = (p[c][None, :] - p[c][:, None] for c in range(3))
    dvx, dvy, dvz = (vel[c][None, :] - vel[c][:, None] for c in range(3))
    H = np.maximum(seg.h[:, None], seg.h[None, :])
    V = np.maximum(seg.v[:, None], seg.v[None, :])
    dist2 = dx * dx + dy * dy
    dv2 = dvx * dvx + dvy * dvy
    moving = dv2 > 0.0
    dv2_safe = np.where(moving, dv2, 1.0)
    tcpa = np.where(moving, -(dx * dvx + dy * dvy) / dv2_safe, 0.0)
    dcpa2 = dist2 - tcpa * tcpa * dv2
    H2 = H * H
    crossing = moving & (dcpa2 < H2)
    dtin = np.sqrt(np.maximum(H2 - dcpa2, 0.0) / dv2_safe)
    inside = ~moving & (dist2 < H2)
    tin_h = np.where(crossing, tcpa - dtin, np.where(inside, -np.inf, np.inf))
    tout_h = np.where(crossing, tcpa + dtin, np.where(inside, np.inf, -np.inf))
    del dtin, dcpa2, dist2, H2, crossing, inside, dv2_safe
    climbing = dvz != 0.0
    dvz_safe = np.where(climbing, dvz, 1.0)
    ta = (-V - dz) / dvz_safe
    tb = (V - dz) / dvz_safe
    inside_v = np.abs(dz) < V
    tin = np.maximum(tin_h, np.where(climbing, np.minimum(ta, tb), np.where(inside_v, -np.inf, np.inf)))
    tout = np.minimum(tout_h, np.where(climbing, np.maximum(ta, tb), np.where(inside_v, np.inf, -np.inf)))
    del ta, tb, tin_h, tout_h, dvz_safe, inside_v, climbing
    conflict = (tin < tout) & (tin < horizon) & (tout > 0.0)
    i, j = np.nonzero(np.triu(conflict, 1))
    tc = np.clip(tcpa[i, j], 0.0, horizon)
    hx = dx[i, j] + dvx[i, j] * tc
    hy = dy[i, j] + dvy[i, j] * tc
    vz = np.abs(dz[i, j] + dvz[i, j] * tc)
    cols = (np.maximum(tin[i, j], 0.0), np.minimum(tout[i, j], horizon), tc, np.sqrt(hx * hx + hy * hy), vz, H[i, j], V[i, j])
    return [Conflict(a, b, *rest) for a, b, *rest in zip(i.tolist(), j.tolist(), *(x.tolist() for x in cols), strict=True)]
