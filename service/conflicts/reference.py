"""The references of conflict detection: plain all-pairs numpy with N x N matrices, as BlueSky's
state-based detection does. :func:`detect_brute_force` checks :func:`service.conflicts.engine.detect`
(it shares the per-segment solver, so results are bit-identical when the broad phase misses nothing);
:func:`all_pairs_state_based` is an independent implementation of the classic closed form that checks
:func:`service.conflicts.engine.detect_state_based`. Used by the tests and ``trajcast bench conflicts``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from service.conflicts.engine import DEFAULT_H_SEP_M, DEFAULT_V_SEP_M, Conflict
from service.conflicts.segments import closest, forecast_segments, loss_interval, state_segments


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
    seg = forecast_segments(t_s, pos_m, h_sep_m, v_sep_m, widen_h_m, widen_v_m)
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
        mask, t_in, t_out = loss_interval(dx, dy, dz, dvx, dvy, dvz, dt, h_pair + w_h, v_pair + w_v)
        new = mask & np.isinf(first)
        first[new] = t0 + t_in[new]
        w_h_first[new] = w_h[new]
        w_v_first[new] = w_v[new]
        last[mask] = t0 + t_out[mask]
        tc, d2 = closest(dx, dy, dvx, dvy, dt)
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
    seg = state_segments(pos_m, vel_m_s, horizon_s, h_sep_m, v_sep_m)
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
