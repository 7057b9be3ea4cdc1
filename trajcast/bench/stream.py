"""``trajcast bench stream``: what one client of the live stream receives per second, and what building
it costs per cycle, at 200, 1,000 and 10,000 vehicles (the synthetic fleet of
:mod:`trajcast.bench.stream_feed`, one cycle a second, through the real hub and views).

"old": every vehicle in full detail in every cycle, as the snapshot message did before the stream
sent deltas (computed as the full frame a new client without a zoom gets, with every vehicle's
detail); "new": a client whose map fits the whole fleet into 1,000 pixels, after its first frame
(only what changed each cycle; no details, as the view holds more than ``max_detail`` vehicles);
"zoomed in": a client whose map shows 1 km around a vehicle at 1 m a pixel (the details of the
vehicles there, decimated). CPU: process time in this process, the frame's build (tracks, pieces;
shared by all clients) and each client's message."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

from service.schemas.stream import StreamFilter
from service.stream.frames import StreamFrame
from service.stream.hub import StreamHub
from service.stream.views import Picture, message_for
from trajcast.bench.common import print_table
from trajcast.bench.stream_feed import SyntheticFleet

SIZES = (200, 1000, 10_000)
QUICK_SIZES = (200, 1000)
PERIOD_S = 1.0
MAP_PX = 1000.0


@dataclass
class StreamRow:
    vehicles: int
    cycles: int
    old_bytes_s: float
    new_bytes_s: float
    new_first_bytes: int
    zoomed_bytes_s: float
    build_ms: float  # the frame, per cycle
    old_ms: float  # the old message, per cycle
    new_ms: float  # the zoomed-out client's delta, per cycle
    zoomed_ms: float


def _timed(fn: Any) -> tuple[Any, float]:
    t0 = time.process_time()
    out = fn()
    return out, (time.process_time() - t0) * 1e3


def bench_size(n: int, cycles: int) -> StreamRow:
    fleet = SyntheticFleet(n, seed=1)
    hub = StreamHub()
    t0 = 10_000.0
    x, y = (float(c) for c in fleet.positions(t0)[0][0, :2])
    views = {
        "old": StreamFilter(max_detail=n),
        "new": StreamFilter(m_per_px=fleet.side_m / MAP_PX),
        "zoomed": StreamFilter(area_enu_m=(x - 500.0, y - 500.0, x + 500.0, y + 500.0), m_per_px=1.0),
    }
    have: dict[str, Picture | None] = dict.fromkeys(views)
    sent = {k: 0 for k in views}
    cpu = {k: 0.0 for k in (*views, "build")}
    first = 0
    for k in range(cycles + 1):  # cycle 0: the first frames, not counted
        cycle = fleet.cycle(t0 + k * PERIOD_S)
        frame: StreamFrame | None
        frame, ms = _timed(lambda c=cycle: hub.build(c.snapshot, c.alerts(), None, None, force=True))
        assert frame is not None
        for name, view in views.items():
            (text, pic), ms_view = _timed(lambda f=frame, v=view, h=(None if name == "old" else have[name]): message_for(f, v, h, 0))
            have[name] = pic
            if k == 0 and name == "new":
                first = len(text.encode())
            if k > 0:
                sent[name] += len(text.encode())
                cpu[name] += ms_view
        if k > 0:
            cpu["build"] += ms
    per_s = cycles * PERIOD_S
    return StreamRow(
        n,
        cycles,
        sent["old"] / per_s,
        sent["new"] / per_s,
        first,
        sent["zoomed"] / per_s,
        cpu["build"] / cycles,
        cpu["old"] / cycles,
        cpu["new"] / cycles,
        cpu["zoomed"] / cycles,
    )


def bench_stream(*, quick: bool = False, sizes: tuple[int, ...] | None = None) -> list[dict[str, Any]]:
    chosen = sizes or (QUICK_SIZES if quick else SIZES)
    return [asdict(bench_size(n, 3 if quick else 5)) for n in chosen]


def print_rows(rows: list[dict[str, Any]]) -> None:
    print(f"one client, one cycle every {PERIOD_S:g} s; bytes/s after its first frame; CPU per cycle (process time)")
    headers = ("vehicles", "old KB/s", "new KB/s", "new first frame KB", "zoomed in KB/s", "build ms", "old msg ms", "new msg ms", "zoomed msg ms")
    table = [
        (
            r["vehicles"],
            r["old_bytes_s"] / 1e3,
            r["new_bytes_s"] / 1e3,
            r["new_first_bytes"] / 1e3,
            r["zoomed_bytes_s"] / 1e3,
            r["build_ms"],
            r["old_ms"],
            r["new_ms"],
            r["zoomed_ms"],
        )
        for r in rows
    ]
    print_table(headers, table, (">,", ">,.0f", ">,.0f", ">,.0f", ">,.1f", ">,.0f", ">,.0f", ">,.1f", ">,.1f"))
