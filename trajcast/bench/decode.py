"""Decoder throughput: :class:`service.bridge.decode.FrameDecoder` beside pymavlink's ``parse_buffer``.

Both decode the same bytes in this process, one after the other: a PX4-like mix per vehicle and
second (ATTITUDE 100 Hz, GLOBAL_POSITION_INT 50, LOCAL_POSITION_NED 30, POSITION_TARGET_LOCAL_NED 10,
SYS_STATUS 5, EXTENDED_SYS_STATE 5, HEARTBEAT 1), MAVLink 2, 10 to 20 frames per UDP datagram,
the vehicles' datagrams interleaved in time. pymavlink gets one parser per vehicle (as a bridge
would); the decoder gets the whole capture as one batch, and again in batches of 256 datagrams
(what one ``recvmmsg`` loop might hand it). The numba kernel is compiled (or loaded from its
cache) and warmed before timing.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from service.bridge.decode import FrameDecoder, pack_datagrams
from trajcast.bench.common import best_of

logger = logging.getLogger(__name__)

# (message name, rate per vehicle in Hz)
MIX: tuple[tuple[str, float], ...] = (
    ("ATTITUDE", 100.0),
    ("GLOBAL_POSITION_INT", 50.0),
    ("LOCAL_POSITION_NED", 30.0),
    ("POSITION_TARGET_LOCAL_NED", 10.0),
    ("SYS_STATUS", 5.0),
    ("EXTENDED_SYS_STATE", 5.0),
    ("HEARTBEAT", 1.0),
)
N_VEHICLES = 50
FRAMES_PER_DATAGRAM = (10, 20)  # inclusive range
SMALL_BATCH_DATAGRAMS = 256
REPEATS = 3

_INT_RANGE = {f"{sign}int{bits}_t": (-(2 ** (bits - 1)), 2 ** (bits - 1)) if sign == "" else (0, 2**bits) for sign in ("", "u") for bits in (8, 16, 32)}


def _random_args(cls: type[mavlink2.MAVLink_message], rng: np.random.Generator) -> list[object]:
    """Random constructor arguments (fieldnames order) for the scalar-only messages of MIX."""
    args: list[object] = []
    for ctype in cls.fieldtypes:
        if ctype in ("float", "double"):
            args.append(float(np.float32(rng.normal(0.0, 50.0))))
        else:
            lo, hi = _INT_RANGE[ctype]
            args.append(int(rng.integers(lo, hi)))
    return args


def realistic_capture(n_messages: int, seed: int = 0) -> tuple[list[bytes], list[int]]:
    """About n_messages frames of the MIX from N_VEHICLES vehicles: (datagrams, source of each)."""
    rng = np.random.default_rng(seed)
    classes = {cls.msgname: cls for cls in mavlink2.mavlink_map.values()}
    per_vehicle_s = sum(rate for _, rate in MIX)
    duration_s = max(n_messages / (per_vehicle_s * N_VEHICLES), 1.0)
    timed: list[tuple[float, int, bytes]] = []  # (time of its last frame, vehicle, datagram)
    for vehicle in range(N_VEHICLES):
        mav = mavlink2.MAVLink(None, srcSystem=vehicle + 1, srcComponent=1)
        schedule: list[tuple[float, str]] = []
        for name, rate in MIX:
            phase_s = rng.uniform(0.0, 1.0 / rate)
            schedule += [(k / rate + phase_s, name) for k in range(int(duration_s * rate))]
        schedule.sort()
        frames: list[tuple[float, bytes]] = []
        for t_s, name in schedule:
            cls = classes[name]
            frames.append((t_s, cls(*_random_args(cls, rng)).pack(mav)))
            mav.seq = (mav.seq + 1) % 256
        start = 0
        while start < len(frames):
            stop = min(start + int(rng.integers(FRAMES_PER_DATAGRAM[0], FRAMES_PER_DATAGRAM[1] + 1)), len(frames))
            timed.append((frames[stop - 1][0], vehicle, b"".join(f for _, f in frames[start:stop])))
            start = stop
    timed.sort(key=lambda item: item[0])
    return [d for _, _, d in timed], [v for _, v, _ in timed]


def bench_decode(n_messages: int = 200_000) -> list[dict[str, object]]:
    """Messages/s of FrameDecoder (whole capture, and batches of 256 datagrams) and of pymavlink."""
    datagrams, sources = realistic_capture(n_messages)
    buf, offsets, sizes = pack_datagrams(datagrams)
    src = np.asarray(sources, np.int32)
    n_frames = int(FrameDecoder().decode(buf, offsets, sizes, src).n)  # compile / load cache, warm up
    rows: list[dict[str, object]] = []

    def whole() -> None:
        FrameDecoder().decode(buf, offsets, sizes, src)

    def small_batches() -> None:
        dec = FrameDecoder()
        for s in range(0, len(datagrams), SMALL_BATCH_DATAGRAMS):
            sl = slice(s, s + SMALL_BATCH_DATAGRAMS)
            dec.decode(buf, offsets[sl], sizes[sl], src[sl])

    for case, fn, batch in (("FrameDecoder, one batch", whole, len(datagrams)), ("FrameDecoder, batches", small_batches, SMALL_BATCH_DATAGRAMS)):
        seconds = best_of(fn, REPEATS)
        rows.append({"decoder": case, "batch_datagrams": batch, "messages": n_frames, "seconds": seconds, "msg_per_s": n_frames / seconds})

    parsers = {v: mavlink2.MAVLink(None) for v in set(sources)}
    t0 = time.perf_counter()
    n_pymavlink = 0
    for d, v in zip(datagrams, sources, strict=True):
        n_pymavlink += len(parsers[v].parse_buffer(d) or ())
    seconds = time.perf_counter() - t0
    rows.append({"decoder": "pymavlink parse_buffer", "batch_datagrams": 1, "messages": n_pymavlink, "seconds": seconds, "msg_per_s": n_pymavlink / seconds})
    if n_pymavlink != n_frames:
        logger.warning("pymavlink decoded %d messages, FrameDecoder %d", n_pymavlink, n_frames)
    logger.info("decoder bench: %d datagrams, %d bytes, %d messages", len(datagrams), buf.shape[0], n_frames)
    return rows
