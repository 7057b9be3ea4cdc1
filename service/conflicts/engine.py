"""Conflict detection along sampled forecasts, and from current states: the definitions, the engine and its bounded form.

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

The input checks, segments and the exact per-segment solution are in :mod:`service.conflicts.segments`,
the broad phase in :mod:`service.conflicts.broadphase`, and the all-pairs references the engine is
tested against in :mod:`service.conflicts.reference`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.conflicts.broadphase import chunk_boxes, overlapping_pairs
from service.conflicts.segments import (
    BoolArray,
    FloatArray,
    IntArray,
    Segments,
    closest,
    forecast_segments,
    loss_interval,
    relative,
    state_segments,
)
from trajcast.errors import ConflictError

log = logging.getLogger(__name__)

DEFAULT_H_SEP_M = 50.0
DEFAULT_V_SEP_M = 15.0
CHUNK_SEGMENTS = 15  # segments per broad-phase chunk, measured on the bench traffic (see bench.py)
STATE_PIECES = 4  # state-based: the line cut into this many time pieces for the broad phase, measured
BLOCK_ELEMENTS = 1 << 16  # narrow-phase elements per block: bounded temporaries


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


# ----------------------------------------------------------------------------------------------
# the engine


def _narrow(seg: Segments, k: IntArray, i: IntArray, j: IntArray) -> tuple[BoolArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Loss in segment k of pair (i, j), per element: mask, first and last loss time, widening."""
    dt = np.take(seg.dt_s, k)
    dx, dy, dz, dvx, dvy, dvz = relative(seg, i, j, k, dt)
    zero = np.zeros(len(k))
    vi, vj = i * seg.s + k, j * seg.s + k  # (N, S) vehicle-major: a pair's segments are adjacent
    w_h = np.take(seg.wh, vi) + np.take(seg.wh, vj) if seg.wh is not None else zero
    w_v = np.take(seg.wv, vi) + np.take(seg.wv, vj) if seg.wv is not None else zero
    H = np.maximum(np.take(seg.h, i), np.take(seg.h, j)) + w_h
    V = np.maximum(np.take(seg.v, i), np.take(seg.v, j)) + w_v
    mask, t_in, t_out = loss_interval(dx, dy, dz, dvx, dvy, dvz, dt, H, V)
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


def _engine(seg: Segments, chunk_segments: int) -> _Found:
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
        boxes = chunk_boxes(seg, s0, s1, None if chunk_wh is None else chunk_wh[:, c], None if chunk_wv is None else chunk_wv[:, c])
        found = list(overlapping_pairs(*boxes))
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


def _cpa(seg: Segments, i: IntArray, j: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Closest horizontal approach over all segments for pairs (P,): time, horizontal and |vertical| distance."""
    if not len(i):
        z = np.zeros(0)
        return z, z, z
    k = np.arange(seg.s)
    dx, dy, dz, dvx, dvy, dvz = relative(seg, i[:, None], j[:, None], k, seg.dt_s)  # (P, S)
    t, d2 = closest(dx, dy, dvx, dvy, seg.dt_s)
    k = np.argmin(d2, axis=1)  # the first minimum: the earliest on ties
    rows = np.arange(len(i))
    tk = t[rows, k]
    v = np.abs(dz[rows, k] + dvz[rows, k] * tk)
    return seg.t0_s[k] + tk, np.sqrt(d2[rows, k]), v


def _conflicts(seg: Segments, found: _Found) -> list[Conflict]:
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
    seg = forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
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


def _cpa_blocked(seg: Segments, i: IntArray, j: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_cpa` in blocks of about BLOCK_ELEMENTS (pair, segment) elements."""
    per = max(1, BLOCK_ELEMENTS // max(1, seg.s))
    parts = [_cpa(seg, i[b : b + per], j[b : b + per]) for b in range(0, len(i), per)]
    if not parts:
        z = np.zeros(0)
        return z, z, z
    return tuple(np.concatenate(col) for col in zip(*parts, strict=True))  # type: ignore[return-value]


def _engine_worst(seg: Segments, chunk_segments: int, limit: int | None, cpa_seg: Segments, involving: BoolArray | None = None) -> tuple[_Kept, int, bool]:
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
        boxes = chunk_boxes(seg, s0, s1, None if chunk_wh is None else chunk_wh[:, c], None if chunk_wv is None else chunk_wv[:, c])
        order = np.argsort(kept.key)
        sorted_keys = kept.key[order]
        in_chunk = 0
        for bi, bj in overlapping_pairs(*boxes, block=per):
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


def _detection(kept: _Kept, total: int, truncated: bool, seg: Segments) -> Detection:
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
    seg = forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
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
    whole = state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
    pieces = state_segments(whole.pos_vm[:, 0], whole.vel, float(whole.dt_s[0]), whole.h, whole.v, STATE_PIECES)
    return _detection(*_engine_worst(pieces, 1, limit, whole, _involving(involving, whole.n)), whole)


def detect_state_based(
    pos_m: ArrayLike, vel_m_s: ArrayLike, horizon_s: float, h_sep_m: float | ArrayLike = DEFAULT_H_SEP_M, v_sep_m: float | ArrayLike = DEFAULT_V_SEP_M
) -> list[Conflict]:
    """Pairs that lose separation flying straight from now: pos_m (N, 3), vel_m_s (N, 3), t in [0, horizon_s].

    Exact (straight lines, not sampled): the same engine and definitions as :func:`detect`, the line
    cut into STATE_PIECES time pieces for the broad phase; the CPA is the closed form on the whole line.
    """
    whole = state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
    pieces = state_segments(whole.pos_vm[:, 0], whole.vel, float(whole.dt_s[0]), whole.h, whole.v, STATE_PIECES)
    # loss from the pieces (smaller boxes), the closest approach from the whole line (the classic closed form)
    return _conflicts(whole, _engine(pieces, 1))
