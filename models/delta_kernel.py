"""The compiled inner loop of the delta model's open-loop rollout (numba, parallel over vehicles).

Why compiled: at B = 1,000 one step of the rollout is about ten small torch ops, and each costs 10 to
60 us on these 2-core machines whatever its size, so a torch loop cannot go below about 0.5 ms a
step, i.e. 3 s for 60 s of flight at 100 Hz; the target is 1 s (``trajcast bench rollout`` prints
both). What remains per vehicle and step after :meth:`models.delta.DeltaMLP.rollout_fast` has
folded the known future into ``e`` is small dense arithmetic, which the loop below does in float32
with the vehicle's history in cache.

Everything of a step is fused here, the known future (setpoints, wind, yaw) included, so nothing of
size B x N x H is ever materialised: at B = 1,000 such torch intermediates are tens of MB per block,
and on these machines their memory traffic alone costs more than the arithmetic.

Shapes (R = L-1+N rows, K history points, H hidden units, D = 3 + H)::

    pos   (B, R, 3)  positions relative to p(0), vehicle-major; rows r0+1 .. R-1 are written
    spd   (B, R, 3)  setpoints relative to p(0)
    exo   (B, R, 5)  wind (3), sin psi_d, cos psi_d
    w_sp, wp (3K, D) first-layer weights (linear part and hidden layer stacked) on the setpoints and
                     on the positions [p(t), p(t-s), ..., p(t-(K-1)s)]
    w_exo (5, D), b (D,), pre_lo, pre_hi (H,) the clamp of the hidden pre-activations, w_out (3, H), b_out (3,), out_std (3,), out_mean (3,), lags (K,)
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

LOG2E = np.float32(1.4426950408889634)
LN2 = np.float32(0.6931471805599453)
C2, C3, C4, C5, C6 = (np.float32(1.0 / math.factorial(k)) for k in range(2, 7))  # exp(f) = sum f^k / k!


@numba.njit(cache=True, parallel=True, error_model="numpy", fastmath={"contract", "arcp", "afn", "reassoc"})
def delta_rollout(
    pos: NDArray[np.float32],
    spd: NDArray[np.float32],
    exo: NDArray[np.float32],
    r0: int,
    w_sp: NDArray[np.float32],
    wp: NDArray[np.float32],
    w_exo: NDArray[np.float32],
    b: NDArray[np.float32],
    pre_lo: NDArray[np.float32],
    pre_hi: NDArray[np.float32],
    w_out: NDArray[np.float32],
    b_out: NDArray[np.float32],
    out_std: NDArray[np.float32],
    out_mean: NDArray[np.float32],
    lags: NDArray[np.int64],
    stride: int,
) -> None:
    """Open loop from row r0 (the last known position) to the end: writes pos[:, r0+1:]."""
    n_veh, n_rows, _ = pos.shape
    width = b.shape[0]
    n_hidden = width - 3
    n_lags = lags.shape[0]
    n_exo = exo.shape[2]
    inv_s = np.float32(1.0 / stride)
    for v in numba.prange(n_veh):
        z = np.empty(width, np.float32)
        h = np.empty(n_hidden, np.float32)
        xs = np.empty(n_hidden, np.float32)
        scale_bits = np.empty(n_hidden, np.int32)
        scale = scale_bits.view(np.float32)  # 2^n, built from its exponent bits
        for r in range(r0, n_rows - 1):
            for o in range(width):
                z[o] = b[o]
            for i in range(n_exo):
                xv = exo[v, r, i]
                for o in range(width):
                    z[o] += xv * w_exo[i, o]
            for j in range(n_lags):
                rr = r - lags[j]
                for c in range(3):
                    pv = pos[v, rr, c]
                    sv = spd[v, rr, c]
                    row = 3 * j + c
                    for o in range(width):
                        z[o] += pv * wp[row, o] + sv * w_sp[row, o]
            # SiLU x / (1 + exp(-x)), exp in two loops the compiler vectorises (math.exp is a call per
            # element): exp(-x) = 2^y, y = n + f with n integer and |f| <= 1/2, 2^f by its Taylor
            # polynomial of degree 6 (relative error < 2e-7, below float32's), 2^n from exponent bits.
            for o in range(n_hidden):
                x = min(max(z[3 + o], pre_lo[o]), pre_hi[o])
                xs[o] = x
                y = min(max(-x * LOG2E, np.float32(-126.0)), np.float32(126.0))
                nf = math.floor(y + np.float32(0.5))
                f = (y - nf) * LN2
                h[o] = np.float32(1.0) + f * (np.float32(1.0) + f * (C2 + f * (C3 + f * (C4 + f * (C5 + f * C6)))))
                scale_bits[o] = (np.int32(nf) + np.int32(127)) << np.int32(23)
            for o in range(n_hidden):
                h[o] = xs[o] / (np.float32(1.0) + h[o] * scale[o])
            for c in range(3):
                acc = z[c] + b_out[c]
                for o in range(n_hidden):
                    acc += w_out[c, o] * h[o]
                p_now = pos[v, r, c]
                pos[v, r + 1, c] = p_now + (p_now - pos[v, r - stride, c]) * inv_s + acc * out_std[c] + out_mean[c]
