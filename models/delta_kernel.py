"""The compiled inner loop of the delta model's open-loop rollout (numba, parallel over vehicles).

Why compiled: at B = 1,000 one step of the rollout is about ten small torch ops, and each costs 10 to
60 us on these 2-core machines whatever its size, so a torch loop cannot go below about 0.5 ms a
step, i.e. 3 s for 60 s of flight at 100 Hz; the target is 1 s (``trajcast bench rollout`` prints
both).

Both kernels release the GIL (the service runs them in a worker thread beside its event loop).

How: vehicles go in blocks of up to ``CHUNK``, the blocks in parallel (prange). A block keeps its last
``RING`` rows of positions and setpoints (relative to each vehicle's p(0), so float32 keeps
millimetres anywhere) in a small ring, laid out (row, channel, vehicle). Each step gathers the rows
the features use into one input matrix and multiplies it by the first layer (linear part and hidden
layer stacked, feature scaling and bias folded in) with one BLAS sgemm; SiLU and the step update run
over the block's vehicles with unit stride. Measured on these machines: sgemm does this product
4 to 6 times faster than hand-written loops compiled by numba, which do not get past the loop
overhead of such short rows. The raw flights are read in place, row by row: nothing of size B x N
is copied, padded or transposed (those copies alone took over a second at B = 1,000, N = 6,000).

Shapes (B vehicles, N rows, K history points, s stride, H hidden units, D = 3 + H, F = 6K + 6)::

    x        (B, N, 10)  raw rows in models.base's column order (read only)
    sin_psi, cos_psi (B, N)
    origin   (B, 3)      p(0) of each vehicle
    out      (B, N, 3)   positions: rows < n_known copied from x, the rest predicted
    w_t      (D, F)      first layer on [p(t - j s) (3K), pos_d(t - j s) (3K), wind (3), sin, cos, 1]
    pre_lo, pre_hi (H,)  the clamp of the hidden pre-activations
    w_out (3, H), b_out, out_std, out_mean (3,), lags (K,) = 0, s, ..., (K-1)s
Rows before the flight's first are its first row repeated (models.base.pad_front).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

CHUNK = 256  # at most this many vehicles step together (measured at B = 1,000: 256 best, 64 to 512 within 2x)
SMALL = 4  # fewer vehicles go one by one (delta_rollout_each): per step, a BLAS call and the block's
# short loops cost more than the product itself (measured, 1 vehicle x 60 s: 16 ms in a block, 5 ms alone)
RING = 64  # rows of history kept per block: a power of two > the window (K-1)s + 1
COL_POS_D, COL_POS, COL_WIND = 0, 3, 6  # models.base: POS_D, POS, WIND
LOG2E = np.float32(1.4426950408889634)
LN2 = np.float32(0.6931471805599453)
C2, C3, C4, C5, C6 = (np.float32(1.0 / math.factorial(k)) for k in range(2, 7))  # exp(f) = sum f^k / k!


@numba.njit(cache=True, inline="always", nogil=True, error_model="numpy", fastmath={"contract", "arcp", "afn", "reassoc", "nsz"})
def _silu_in_place(x: NDArray[np.float32], n: int, e: NDArray[np.float32], scale_bits: NDArray[np.int32], scale: NDArray[np.float32]) -> None:
    """x[:n] <- x / (1 + exp(-x)), vectorised: exp(-x) = 2^y, y = n + f with n integer and |f| <= 1/2;
    2^f by its Taylor polynomial of degree 6 (relative error < 2e-7, below float32's), 2^n from
    exponent bits (``scale`` is ``scale_bits`` viewed as float32; e, scale_bits scratch of >= n)."""
    for i in range(n):
        y = min(max(-x[i] * LOG2E, np.float32(-126.0)), np.float32(126.0))
        nf = math.floor(y + np.float32(0.5))
        f = (y - nf) * LN2
        e[i] = np.float32(1.0) + f * (np.float32(1.0) + f * (C2 + f * (C3 + f * (C4 + f * (C5 + f * C6)))))
        scale_bits[i] = (np.int32(nf) + np.int32(127)) << np.int32(23)
    for i in range(n):
        x[i] = x[i] / (np.float32(1.0) + e[i] * scale[i])


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath={"contract", "arcp", "afn", "reassoc", "nsz"})
def delta_rollout_blocks(
    x: NDArray[np.float32],
    sin_psi: NDArray[np.float32],
    cos_psi: NDArray[np.float32],
    origin: NDArray[np.float32],
    out: NDArray[np.float32],
    n_known: int,
    w_t: NDArray[np.float32],
    pre_lo: NDArray[np.float32],
    pre_hi: NDArray[np.float32],
    w_out: NDArray[np.float32],
    b_out: NDArray[np.float32],
    out_std: NDArray[np.float32],
    out_mean: NDArray[np.float32],
    lags: NDArray[np.int64],
    stride: int,
    n_threads: int,
) -> None:
    n_veh, n, _ = x.shape
    width, n_in = w_t.shape
    n_hidden = width - 3
    n_lags = lags.shape[0]
    mask = RING - 1
    inv_s = np.float32(1.0 / stride)
    chunk = min(CHUNK, (n_veh + n_threads - 1) // n_threads)  # a block per thread at least
    n_blocks = (n_veh + chunk - 1) // chunk
    for blk in numba.prange(n_blocks):
        v0 = blk * chunk
        nv = min(chunk, n_veh - v0)
        pos = np.empty((RING, 3, nv), np.float32)  # row t at t & mask, relative to p(0)
        spd = np.empty((RING, 3, nv), np.float32)
        inp = np.empty((n_in, nv), np.float32)
        z = np.empty((width, nv), np.float32)
        hid = np.empty((max(n_hidden, 1), nv), np.float32)
        res = np.empty((3, nv), np.float32)
        e = np.empty(nv, np.float32)
        scale_bits = np.empty(nv, np.int32)
        scale = scale_bits.view(np.float32)  # 2^n, built from its exponent bits
        inp[n_in - 1] = np.float32(1.0)  # the bias input
        # known rows: copied out, and the history the first step needs into the ring
        for v in range(nv):
            for t in range(n_known):
                for c in range(3):
                    out[v0 + v, t, c] = x[v0 + v, t, COL_POS + c]
        t_first = max(n_known - 1 - (RING - 1), -(RING - 1))
        for t in range(t_first, n_known):
            tt = max(t, 0)
            for c in range(3):
                for v in range(nv):
                    pos[t & mask, c, v] = x[v0 + v, tt, COL_POS + c] - origin[v0 + v, c]
                    spd[t & mask, c, v] = x[v0 + v, tt, COL_POS_D + c] - origin[v0 + v, c]
        for t in range(n_known - 1, n - 1):
            # inputs of step t -> t + 1: the strided history, then the exogenous row
            for j in range(n_lags):
                rr = (t - lags[j]) & mask  # rows before 0 hold row 0 (filled above)
                for c in range(3):
                    pj = pos[rr, c]
                    sj = spd[rr, c]
                    ip = inp[3 * j + c]
                    isp = inp[3 * n_lags + 3 * j + c]
                    for v in range(nv):
                        ip[v] = pj[v]
                        isp[v] = sj[v]
            k = 6 * n_lags
            for v in range(nv):
                for c in range(3):
                    inp[k + c, v] = x[v0 + v, t, COL_WIND + c]
                inp[k + 3, v] = sin_psi[v0 + v, t]
                inp[k + 4, v] = cos_psi[v0 + v, t]
            np.dot(w_t, inp, z)  # (D, F) @ (F, nv): linear part and hidden pre-activations
            if n_hidden > 0:
                for o in range(n_hidden):  # SiLU of the clamped pre-activations, over the block
                    zo = z[3 + o]
                    ho = hid[o]
                    lo = pre_lo[o]
                    hi = pre_hi[o]
                    for v in range(nv):
                        ho[v] = min(max(zo[v], lo), hi)
                    _silu_in_place(ho, nv, e, scale_bits, scale)
                np.dot(w_out, hid, res)  # (3, H) @ (H, nv)
            else:
                res[:] = np.float32(0.0)
            nxt = (t + 1) & mask
            cur = t & mask
            old = (t - stride) & mask
            tn = t + 1
            for c in range(3):
                zc = z[c]
                rc = res[c]
                pc = pos[cur, c]
                po = pos[old, c]
                pn = pos[nxt, c]
                bc = b_out[c]
                sd = out_std[c]
                mn = out_mean[c]
                for v in range(nv):
                    pn[v] = pc[v] + (pc[v] - po[v]) * inv_s + (zc[v] + rc[v] + bc) * sd + mn
            for v in range(nv):
                for c in range(3):
                    spd[nxt, c, v] = x[v0 + v, tn, COL_POS_D + c] - origin[v0 + v, c]
                    out[v0 + v, tn, c] = pos[nxt, c, v] + origin[v0 + v, c]


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "arcp", "afn", "reassoc", "nsz"})
def delta_rollout_each(
    x: NDArray[np.float32],
    sin_psi: NDArray[np.float32],
    cos_psi: NDArray[np.float32],
    origin: NDArray[np.float32],
    out: NDArray[np.float32],
    n_known: int,
    w_t: NDArray[np.float32],
    pre_lo: NDArray[np.float32],
    pre_hi: NDArray[np.float32],
    w_out: NDArray[np.float32],
    b_out: NDArray[np.float32],
    out_std: NDArray[np.float32],
    out_mean: NDArray[np.float32],
    lags: NDArray[np.int64],
    stride: int,
) -> None:
    """The same rollout as delta_rollout_blocks, one vehicle after the other on the calling thread
    (for a few vehicles: a parallel region's start-up and its idle spinning cost more CPU than one
    vehicle's 60 s): the first layer as D dot products over contiguous rows of w_t, SiLU vectorised
    over the units."""
    n_veh, n, _ = x.shape
    width, n_in = w_t.shape
    n_hidden = width - 3
    n_lags = lags.shape[0]
    mask = RING - 1
    inv_s = np.float32(1.0 / stride)
    for v in range(n_veh):
        pos = np.empty((RING, 3), np.float32)  # row t at t & mask, relative to p(0)
        spd = np.empty((RING, 3), np.float32)
        inp = np.empty(n_in, np.float32)
        z = np.empty(width, np.float32)
        hid = np.empty(n_hidden, np.float32)
        e = np.empty(n_hidden, np.float32)
        scale_bits = np.empty(n_hidden, np.int32)
        scale = scale_bits.view(np.float32)
        inp[n_in - 1] = np.float32(1.0)
        for t in range(n_known):
            for c in range(3):
                out[v, t, c] = x[v, t, COL_POS + c]
        for t in range(max(n_known - 1 - (RING - 1), -(RING - 1)), n_known):
            tt = max(t, 0)
            for c in range(3):
                pos[t & mask, c] = x[v, tt, COL_POS + c] - origin[v, c]
                spd[t & mask, c] = x[v, tt, COL_POS_D + c] - origin[v, c]
        k = 6 * n_lags
        for t in range(n_known - 1, n - 1):
            for j in range(n_lags):
                rr = (t - lags[j]) & mask
                for c in range(3):
                    inp[3 * j + c] = pos[rr, c]
                    inp[3 * n_lags + 3 * j + c] = spd[rr, c]
            for c in range(3):
                inp[k + c] = x[v, t, COL_WIND + c]
            inp[k + 3] = sin_psi[v, t]
            inp[k + 4] = cos_psi[v, t]
            for o in range(width):
                wo = w_t[o]
                acc = np.float32(0.0)
                for i in range(n_in):
                    acc += wo[i] * inp[i]
                z[o] = acc
            for o in range(n_hidden):  # SiLU of the clamped pre-activations, over the units
                hid[o] = min(max(z[3 + o], pre_lo[o]), pre_hi[o])
            _silu_in_place(hid, n_hidden, e, scale_bits, scale)
            nxt = (t + 1) & mask
            cur = t & mask
            old = (t - stride) & mask
            for c in range(3):
                acc = z[c] + b_out[c]
                wc = w_out[c]
                for o in range(n_hidden):
                    acc += wc[o] * hid[o]
                pc = pos[cur, c]
                pos[nxt, c] = pc + (pc - pos[old, c]) * inv_s + acc * out_std[c] + out_mean[c]
                spd[nxt, c] = x[v, t + 1, COL_POS_D + c] - origin[v, c]
                out[v, t + 1, c] = pos[nxt, c] + origin[v, c]


def delta_rollout(
    x: NDArray[np.float32],
    sin_psi: NDArray[np.float32],
    cos_psi: NDArray[np.float32],
    origin: NDArray[np.float32],
    out: NDArray[np.float32],
    n_known: int,
    *weights: NDArray[np.float32] | NDArray[np.int64] | int,
) -> None:
    """The rollout (arguments as delta_rollout_blocks): in blocks for many vehicles, one by one for a few."""
    if x.shape[0] < SMALL:
        delta_rollout_each(x, sin_psi, cos_psi, origin, out, n_known, *weights)
    else:
        delta_rollout_blocks(x, sin_psi, cos_psi, origin, out, n_known, *weights, numba.get_num_threads())
