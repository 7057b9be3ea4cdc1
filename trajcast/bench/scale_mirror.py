"""What a replica pays to hold the live picture: the mirror of the cell streams into its bridge, with
``scale_mirror=all`` (every cell's) and ``cells`` (its cells' and their neighbours'), side by side
(the rows of ``trajcast bench scale`` "mirror").

This machine cannot fly 1,000 vehicles in real time, so the telemetry is recorded first: a smooth-turn
fleet flown as fast as it goes, its datagrams of a few seconds received over loopback UDP
(:func:`trajcast.bench.forecast_http.live_datagrams`; groups of 50 around homes on a square grid 2.2 km
apart, a city's spread rather than one field's). One real bridge hears them all and relays what
it accepted to the per-cell streams of the bench's redis-server (:class:`~service.scale.ingest.Relay`,
cells by where each vehicle is). Then replicas read the streams, each into a bridge of its own, as
fast as they can, each timed alone (process CPU and Redis's bytes out): one with ``all``; then three
with ``cells``, the active cells split into three blocks as the leases split territory (a block of
adjacent cells each), each reading its block and the cells around it. Per vehicle-second figures
divide by the vehicles and the seconds of telemetry recorded.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from trajcast.bench.scale_probe import RedisProcess, per_vehicle_s

CELL_SIZE_M = 700.0  # as the other rows
FLEET_S = 4.5  # flown this long, its last TELEMETRY_S recorded (as scale_cycle)
TELEMETRY_S = 2.5
SPLIT = 3  # replicas of the cells rows
GROUP = 50  # vehicles flying around one home, the groups' homes on a square grid 2.2 km apart (a city's spread)


def _blocks(cells: Sequence[Any], k: int) -> list[set[Any]]:
    """The cells in k blocks of adjacent cells (sorted west to east, then south to north)."""
    ordered = sorted(cells, key=lambda c: (c.ix, c.iy))
    return [set(part) for part in np.array_split(np.array(ordered, dtype=object), k) if len(part)]


async def _read_all(mirror: Any) -> int:
    """Read until a read finds nothing; returns the frames applied."""
    total = 0
    while True:
        got = await mirror.read_once()
        total += got
        if not got:
            # an empty read also happens while a stream is joined: one more to be sure
            got = await mirror.read_once()
            total += got
            if not got:
                return total


async def _mirror_row(redis: RedisProcess, prefix: str, n: int, name: str, cells: set[Any] | None, settings: Any) -> dict[str, Any]:
    from service.bridge.bridge import Bridge
    from service.scale.config import MirrorScope, ScaleConfig
    from service.scale.connection import make_client
    from service.scale.ingest import IngestCounters, Mirror
    from service.scale.keys import Keys

    cfg = ScaleConfig(url=redis.url, key_prefix=prefix, replica_id=name, mirror=MirrorScope.ALL if cells is None else MirrorScope.CELLS)
    client = make_client(cfg)
    bridge = Bridge(settings, clock=time.time)
    near = None if cells is None else {nb for c in cells for nb in c.neighbourhood()}
    mirror = Mirror(client, Keys(prefix), cfg, bridge, IngestCounters(), None if near is None else (lambda: near))
    try:
        before = redis.sample()
        c0, t0 = time.process_time(), time.perf_counter()
        frames = await _read_all(mirror)
        wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
        d = redis.sample().minus(before)
    finally:
        await client.aclose()
    vs = n * TELEMETRY_S
    return {
        "mirror": cfg.mirror.value,
        "replica": name,
        "cells_read": len(mirror._reading) - 1,  # without the lobby
        "vehicles_held": len(bridge.vehicles()),
        "frames": frames,
        "cpu_ms_per_vs": per_vehicle_s(1000.0 * cpu_s, n, TELEMETRY_S),
        "wall_s": wall_s,
        "redis_out_bytes_per_vs": d.net_out_bytes / vs,
        "redis_cpu_ms_per_vs": 1000.0 * d.cpu_s / vs,
    }


async def _relay_all(redis: RedisProcess, prefix: str, batches: Sequence[Any], settings: Any) -> tuple[list[Any], dict[str, Any]]:
    """The hearing replica: every batch into its bridge, relayed by cell; returns the active cells."""
    from service.bridge.bridge import Bridge
    from service.scale.cells import cell_of
    from service.scale.config import ScaleConfig
    from service.scale.connection import make_client
    from service.scale.ingest import FLUSH_S, IngestCounters, Relay
    from service.scale.keys import Keys

    cfg = ScaleConfig(url=redis.url, key_prefix=prefix, replica_id="hear", track_keep_s=600.0, state_ttl_s=600.0)
    client = make_client(cfg)
    scratch = Bridge(settings, clock=time.time)  # where each vehicle is: its cell, as the cell map gives it
    for datagrams, addresses, _t in batches:
        scratch.ingest(datagrams, addresses)
    cell_map = {v.uid: cell_of(np.asarray(v.position_enu_m), CELL_SIZE_M) for v in scratch.vehicles() if v.position_enu_m is not None}
    bridge = Bridge(settings, clock=time.time)
    relay = Relay(client, Keys(prefix), cfg, cell_map.get, IngestCounters())
    bridge.relay = relay
    ingest_s = flush_s = 0.0
    flushed_t = -math.inf
    try:
        for k, (datagrams, addresses, t_s) in enumerate(batches):
            c0 = time.process_time()
            bridge.ingest(datagrams, addresses)
            c1 = time.process_time()
            if t_s - flushed_t >= FLUSH_S - 1e-9 or k == len(batches) - 1:  # as often as the relay's task flushes
                await relay.flush()
                flushed_t = t_s
            ingest_s, flush_s = ingest_s + c1 - c0, flush_s + time.process_time() - c1
    finally:
        await client.aclose()
    cells = sorted(set(cell_map.values()), key=lambda c: (c.ix, c.iy))
    return cells, {"frames": relay.counters.relayed_frames, "ingest_s": ingest_s, "flush_s": flush_s}


def bench_mirror(redis: RedisProcess, sizes: Sequence[int]) -> list[dict[str, Any]]:
    """For each size: the hearing replica's relay, then the mirror rows (see the module)."""
    from trajcast.bench.forecast_http import bench_bridge_settings, live_datagrams, quiet_sysid_reuse

    rows: list[dict[str, Any]] = []
    for n in sizes:
        groups = -(-n // GROUP)
        batches, _fleet = live_datagrams(n, FLEET_S, TELEMETRY_S, group_size=GROUP, columns=math.ceil(math.sqrt(groups)))
        settings = bench_bridge_settings(n)
        prefix = f"mirror{n}"
        with quiet_sysid_reuse():
            cells, heard = asyncio.run(_relay_all(redis, prefix, batches, settings))
            asyncio.run(_mirror_row(redis, prefix, n, "warm-up", None, settings))  # the first read of all pays the imports and caches
            found = [asyncio.run(_mirror_row(redis, prefix, n, "all", None, settings))]
            for j, block in enumerate(_blocks(cells, SPLIT)):
                found.append(asyncio.run(_mirror_row(redis, prefix, n, f"cells-{j + 1}", block, settings)))
        ingest_ms, relay_ms = (per_vehicle_s(1000.0 * heard[k], n, TELEMETRY_S) for k in ("ingest_s", "flush_s"))
        for r in found:
            r |= {
                "vehicles": n,
                "cells_active": len(cells),
                "relayed_frames": heard["frames"],
                "ingest_cpu_ms_per_vs": ingest_ms,
                "relay_cpu_ms_per_vs": relay_ms,
            }
        rows += found
        redis.client.flushall()
    return rows


MIRROR_COLUMNS = (  # header, format spec, how a row gives it
    ("vehicles", ">,", lambda r: r["vehicles"]),
    ("mirror", "<", lambda r: r["mirror"] if r["mirror"] == "all" else f"{r['replica']} of {SPLIT}"),
    ("cells read / active", "<", lambda r: f"{r['cells_read']} / {r['cells_active']}"),
    ("vehicles held", ">,", lambda r: r["vehicles_held"]),
    ("frames read", ">,", lambda r: r["frames"]),
    ("CPU ms/veh-s", ">.3f", lambda r: r["cpu_ms_per_vs"]),
    ("Redis out B/veh-s", ">,.0f", lambda r: r["redis_out_bytes_per_vs"]),
    ("Redis CPU ms/veh-s", ">.3f", lambda r: r["redis_cpu_ms_per_vs"]),
    ("heard: ingest CPU ms/veh-s", ">.3f", lambda r: r["ingest_cpu_ms_per_vs"]),
    ("relay CPU ms/veh-s", ">.3f", lambda r: r["relay_cpu_ms_per_vs"]),
)
