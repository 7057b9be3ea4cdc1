"""Frames heard twice: a vehicle in range of two ground links reaches two replicas, and each hands its
frames on, so every replica's bridge would apply them twice. A frame's bytes (its sequence number, its
time stamp, its CRC) make it unique among the frames its vehicle sends within a second, so a frame
whose bytes and vehicle were seen in the last :data:`WINDOW_S` is dropped before it is applied.

Its sequence number wraps every 256 frames: a vehicle sending over 256 frames a second could repeat
a frame without a time stamp of its own (a HEARTBEAT with the same content) within the window, and
that repeat would be dropped too, which costs nothing (it says what the first said)."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from service.bridge.decode import META_FRAME_LEN, META_FRAME_OFFSET
from service.bridge.tracks import vehicle_keys

WINDOW_S = 1.0  # a frame seen within this long before is a duplicate (two generations of half of it)

_FNV_OFFSET = np.uint64(0xCBF29CE484222325)
_FNV_PRIME = np.uint64(0x100000001B3)


@numba.njit(cache=True)
def frame_hashes(
    buf: NDArray[np.uint8], offsets: NDArray[np.int64], sizes: NDArray[np.int64], keys: NDArray[np.int64]
) -> NDArray[np.uint64]:  # pragma: no cover - compiled
    """(n,) FNV-1a of each frame's bytes, seeded with its vehicle key."""
    out = np.empty(offsets.size, dtype=np.uint64)
    for j in range(offsets.size):
        h = _FNV_OFFSET ^ np.uint64(keys[j])
        for i in range(offsets[j], offsets[j] + sizes[j]):
            h = (h ^ np.uint64(buf[i])) * _FNV_PRIME
        out[j] = h
    return out


class FrameDedup:
    """The bridge's frame screen (:attr:`service.bridge.bridge.Bridge.screen`): keeps the rows whose
    frame it has not seen within :data:`WINDOW_S`. Called under the bridge's lock."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.half_s = window_s / 2.0
        self._current: set[int] = set()
        self._previous: set[int] = set()
        self._since_s = -np.inf
        self.dropped = 0

    def __call__(self, buf: NDArray[np.uint8], meta: NDArray[np.int64], now_s: float) -> NDArray[np.bool_]:
        if now_s - self._since_s >= self.half_s:  # a new generation; after a whole window, both are old
            self._previous = self._current if now_s - self._since_s < 2.0 * self.half_s else set()
            self._current = set()
            self._since_s = now_s
        hashes = frame_hashes(buf, meta[:, META_FRAME_OFFSET], meta[:, META_FRAME_LEN], vehicle_keys(meta)).tolist()
        keep = np.ones(len(hashes), dtype=bool)
        cur, prev = self._current, self._previous
        for j, h in enumerate(hashes):
            if h in cur or h in prev:
                keep[j] = False
            else:
                cur.add(h)
        self.dropped += int(keep.size - np.count_nonzero(keep))
        return keep
