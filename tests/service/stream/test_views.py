"""What a client's view takes from a stream frame and the deltas between frames: the zoom's quantum
and decimation, details for small views and for the selected vehicles, clients that skip frames or
change their view converging to what a new client gets, and one message shared by the clients that
see the same thing. Fed by the synthetic fleet (trajcast.bench.stream_feed), through the real hub."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import numpy as np
import pytest

from service.schemas.stream import StreamFilter
from service.stream.encode import decimate, quantise, quantum
from service.stream.frames import StreamFrame
from service.stream.hub import StreamClient, StreamHub
from service.stream.mirror import StreamMirror
from service.stream.views import message_for
from trajcast.bench.stream_feed import SyntheticFleet


def fresh(frame: StreamFrame, view: StreamFilter) -> StreamMirror:
    """What a new client with this view holds after this frame."""
    mirror = StreamMirror()
    mirror.apply(json.loads(message_for(frame, view, None, 0)[0]))
    return mirror


def build(hub: StreamHub, fleet: SyntheticFleet, t_s: float) -> StreamFrame:
    cycle = fleet.cycle(t_s)
    frame = hub.build(cycle.snapshot, cycle.alerts(), None, None, force=True)
    assert frame is not None
    return frame


def test_the_quantum_is_a_power_of_two_not_above_a_pixel() -> None:
    assert quantum(None) is None
    assert [quantum(m) for m in (2.5, 2.0, 0.3, 40.0)] == [2.0, 2.0, 0.25, 32.0]
    assert quantum(1e-6) == 2.0**-10 and quantum(1e9) == 4096.0  # clamped
    assert quantise([[1234.567, -3.2, math.nan]], 4.0) == [[1236, -4, None]]
    assert quantise([1.3, 2.9], 0.25) == [1.25, 3.0]
    assert quantise([1.23456, 1e38], None) == [1.235, 1e38]  # mm
    assert quantise([1e38], 1.0) == [None]  # beyond what the map can hold


def test_decimation_keeps_every_point_within_the_tolerance() -> None:
    line = np.column_stack([np.linspace(0, 600, 61), np.linspace(0, 300, 61)])
    assert decimate(line, 1.0).tolist() == [0, 60]  # a straight line: its ends
    t = np.linspace(0, 2 * math.pi, 200)
    curve = np.column_stack([300 * np.cos(t), 200 * np.sin(3 * t)])
    curve[17] = np.nan
    for tol in (0.5, 4.0, 32.0):
        kept = decimate(curve, tol)
        assert kept[0] == 0 and kept[-1] == 199 and 17 not in kept
        assert len(kept) < len(curve) and (tol > 1 or len(kept) > 20)
        # every point left out is within tol of the polyline of those kept
        poly = curve[kept]
        for i in np.flatnonzero(np.isfinite(curve).all(axis=1)):
            a, b = poly[:-1], poly[1:]
            ab = b - a
            s = np.clip(np.einsum("ij,ij->i", curve[i] - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
            assert np.min(np.linalg.norm(a + s[:, None] * ab - curve[i], axis=1)) <= tol + 1e-9


def test_a_zoomed_out_view_of_many_vehicles_gets_points_and_only_the_selected_in_full() -> None:
    fleet = SyntheticFleet(1000, seed=3)
    frame = build(StreamHub(), fleet, 1000.0)
    chosen = fleet.uids[7]
    view = StreamFilter(m_per_px=20.0, max_detail=50, selected=frozenset({chosen}))
    mirror = fresh(frame, view)
    assert mirror.q_m == 16.0 and len(mirror.vehicles) == 1000
    assert all(c is None or c % 16 == 0 for v in mirror.vehicles.values() for c in v["position_enu_m"] or ())
    [detail] = [v["detail"] for v in mirror.vehicles.values() if v["detail"] is not None]
    assert detail["id"] == chosen and len(detail["forecast"]["positions_m"]) == 60  # in full, not decimated
    assert detail["position_enu_m"] == [round(c, 3) for c in frame.pos_enu_m[7]]
    assert len(mirror.alerts) == fleet.alerts
    # an area with a few vehicles: their details, decimated to the zoom
    x, y = frame.pos_enu_m[100, :2]
    near = StreamFilter(area_enu_m=(x - 400, y - 400, x + 400, y + 400), m_per_px=2.0, max_detail=50)
    mirror = fresh(frame, near)
    assert 1 <= len(mirror.vehicles) <= 50
    details = [v["detail"] for v in mirror.vehicles.values()]
    assert all(d is not None for d in details)
    with_forecast = [d for d in details if d["forecast"] is not None]
    assert with_forecast and all(2 <= len(d["forecast"]["positions_m"]) < 60 for d in with_forecast)
    assert all(c % 2 == 0 for d in with_forecast for p in d["forecast"]["positions_m"] for c in p)
    # the same area with max_detail below its count: points only
    assert all(v["detail"] is None for v in fresh(frame, StreamFilter(near.area_enu_m, None, 2.0, 0)).vehicles.values())


async def _drain(client: StreamClient, mirror: StreamMirror) -> dict[str, Any] | None:
    """Everything the client has to send, applied to its mirror; the last frame message."""
    last = None
    while client.pending_control or client.pending_snapshots:
        text = await client.next_message()
        assert text is not None
        msg = json.loads(text)
        mirror.apply(msg)
        last = msg if msg["type"] == "frame" else last
    return last


def test_clients_that_skip_frames_or_change_their_view_converge_to_what_a_new_client_gets() -> None:
    """Vehicles come and go, move, alerts change; clients read every frame, every third, or at random,
    and some pan, zoom and select on the way: after each frame they read, each holds exactly what a
    new client with its view would get from that frame."""
    fleet = SyntheticFleet(400, seed=5, alerts=6, invalid_every=37, churn=0.05)
    rng = np.random.default_rng(1)
    views = [
        StreamFilter(),
        StreamFilter(m_per_px=8.0),
        StreamFilter(area_enu_m=(-1500.0, -1500.0, 1500.0, 1500.0), m_per_px=1.0),
        StreamFilter(vehicles=frozenset({"3", "9", fleet.uids[40]}), m_per_px=0.5),
    ]

    async def run() -> None:
        hub = StreamHub(max_clients=20)
        clients = [(hub.register(view), StreamMirror(), reads) for view in views for reads in ("every", "third", "random")]
        sizes: dict[str, list[int]] = {"full": [], "delta": []}
        for k in range(30):
            hub.publish(build(hub, fleet, 1000.0 + k))
            if k == 12:  # pan, zoom and select
                for client, _, _ in clients[3:6]:
                    client.filter = StreamFilter(area_enu_m=(0.0, 0.0, 2500.0, 2500.0), m_per_px=3.0, selected=frozenset({fleet.uids[2]}))
            for client, mirror, reads in clients:
                if (reads == "third" and k % 3) or (reads == "random" and rng.random() < 0.5):
                    continue
                msg = await _drain(client, mirror)
                assert msg is not None and msg["seq"] == hub.latest.seq  # type: ignore[union-attr]
                expected = fresh(hub.latest, client.filter)  # type: ignore[arg-type]
                assert mirror.state() == expected.state(), (reads, client.filter, k)
                sizes["full" if msg["full"] else "delta"].append(len(json.dumps(msg)))
        assert len(sizes["full"]) == len(clients)  # each client's first frame only
        assert sum(c.skipped for c, _, reads in clients if reads != "every") > 0

    asyncio.run(run())


def test_clients_that_see_the_same_thing_share_one_message() -> None:
    fleet = SyntheticFleet(300, seed=2)
    view = StreamFilter(m_per_px=4.0)

    async def run() -> None:
        hub = StreamHub(max_clients=30)
        clients = [hub.register(view) for _ in range(20)] + [hub.register(StreamFilter(m_per_px=4.0, selected=frozenset({fleet.uids[0]})))]
        for k in range(3):
            hub.publish(build(hub, fleet, 1000.0 + k))
            texts = [await c.next_message() for c in clients]
            assert all(t is texts[0] for t in texts[:20])  # built once, in the build (worker) thread
            assert texts[20] is not texts[0] and texts[20] != texts[0]
            assert sum(1 for key in hub.latest.cache if key[0] == "message") == 2  # type: ignore[union-attr]

    asyncio.run(run())


@pytest.mark.parametrize("n", [200, 2000])
def test_a_delta_is_much_smaller_than_a_full_frame(n: int) -> None:
    """Sizes, not speed: a zoomed-out client's delta beside its full frame and beside the full detail
    of every vehicle (the old snapshot)."""
    fleet = SyntheticFleet(n, seed=4)
    hub = StreamHub()
    view = StreamFilter(m_per_px=fleet.side_m / 1000.0)
    first = build(hub, fleet, 1000.0)
    full, have = message_for(first, view, None, 0)
    second = build(hub, fleet, 1001.0)
    delta, _ = message_for(second, view, have, 0)
    everything, _ = message_for(second, StreamFilter(max_detail=n), None, 0)
    assert len(delta) < len(full) / 2 < len(everything) / 10, (len(delta), len(full), len(everything))
