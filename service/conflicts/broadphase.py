"""Conflict detection's broad phase: per-chunk bounding boxes of every vehicle, expanded by its share
of the separation minima and its widening, and the pairs whose boxes overlap (a uniform grid, or a
``cKDTree`` when vehicles are spread too thinly for one), in bounded blocks. A superset of the pairs
in loss, by construction; the narrow phase in :mod:`service.conflicts.engine` solves them exactly.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator

import numpy as np
from scipy.spatial import cKDTree

from service.conflicts.segments import FloatArray, IntArray, Segments

GRID_CELLS_PER_POINT = 8  # the broad phase's uniform grid is used while it has at most this many cells per vehicle


def grid_pairs(xy: FloatArray, cell: float, block: int) -> Iterator[tuple[IntArray, IntArray]] | None:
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


def overlapping_pairs(centre: FloatArray, half: FloatArray, block: int = 1 << 62) -> Iterator[tuple[IntArray, IntArray]]:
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
    grid = grid_pairs(np.column_stack([centre[0, small], centre[1, small]]), cell, block)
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


def chunk_boxes(seg: Segments, s0: int, s1: int, w_h: FloatArray | None, w_v: FloatArray | None) -> tuple[FloatArray, FloatArray]:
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
