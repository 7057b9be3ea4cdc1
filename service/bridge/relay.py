"""What a bridge hands on, and what it lets a caller screen, when it is one of several (a Redis
deployment, :mod:`service.scale.ingest`): the frames it accepted, copied out of the receive buffer
with the vehicle each came from, and a screen that may drop frames before they are applied (the
duplicates that several ground links hear). Without hooks (the default) the bridge does neither."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.bridge.decode import META_FRAME_LEN, META_FRAME_OFFSET
from service.bridge.tracks import vehicle_keys
from service.bridge.vehicles import Track


@dataclass(frozen=True)
class AcceptedFrames:
    """Frames of one batch that a bridge accepted: valid MAVLink of a tracked vehicle whose values pass
    the bridge's checks (what a hostile sender can make of them stops here)."""

    data: bytes  # the frames, one after the other
    sizes: NDArray[np.int64]  # (n,) each frame's length
    vehicle: NDArray[np.int64]  # (n,) each frame's index into uids / addresses
    uids: list[str]  # the vehicles, SYSID:COMPID@HOST:PORT
    addresses: list[tuple[str, int]]  # where each vehicle is heard from
    t_s: float  # when they were received (the bridge's clock)

    @property
    def n(self) -> int:
        return int(self.sizes.size)


# buffer, the batch's meta rows, the receive time -> which rows to keep
FrameScreen = Callable[[NDArray[np.uint8], NDArray[np.int64], float], NDArray[np.bool_]]
FrameSink = Callable[[AcceptedFrames], None]


def accepted_frames(buf: NDArray[np.uint8], meta: NDArray[np.int64], by_key: Mapping[int, Track], t_s: float) -> AcceptedFrames:
    """The frames of ``meta``'s rows (all accepted), copied, grouped by the vehicles ``by_key`` holds."""
    keys = vehicle_keys(meta)
    uniq, inverse = np.unique(keys, return_inverse=True)
    tracks = [by_key[k] for k in uniq.tolist()]
    offs = meta[:, META_FRAME_OFFSET]
    sizes = meta[:, META_FRAME_LEN].astype(np.int64)
    raw = memoryview(buf)
    data = b"".join(raw[o : o + n] for o, n in zip(offs.tolist(), sizes.tolist(), strict=True))
    return AcceptedFrames(data, sizes, inverse.astype(np.int64), [t.uid for t in tracks], [t.address for t in tracks], t_s)
