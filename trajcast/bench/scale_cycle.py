"""The live cycle at 1,000 and 5,000 vehicles, in one process and split between 1, 2 and 3 replicas
(the rows of ``trajcast bench scale`` fed "in-process").

This machine cannot fly that many simulated vehicles in real time (``trajcast bench fleet``: about 100
vehicles take a core at PX4's rates), so these rows do not run replica processes: the telemetry of a
smooth-turn fleet flown as fast as it goes is recorded (:func:`trajcast.bench.forecast_http.live_datagrams`:
groups of 250 vehicles 2.2 km apart, its last 2.5 s), one real :class:`~service.bridge.bridge.Bridge`
holds all of it for the embedded row, and k real :class:`~service.scale.node.ScaleNode` s share the
bench's redis-server, each with its own Redis client, leases, :class:`~service.live.cycle.LiveCycle` and,
once the leases are taken, a bridge of its own fed the frames of the vehicles of its cells and their
neighbours only (what ``scale_mirror=cells`` gives it): the steady state of a deployment. Their cycles
run one after another (each as it would on a machine of its own), timed one by one: wall time, process
CPU, the Redis part (``cycle_redis_s``) and the Redis commands and bytes of the cycle (INFO deltas).
Per vehicle-second figures count one cycle a second (the live period). Ingest is not in these rows:
:mod:`trajcast.bench.scale_mirror` measures the mirror, the replica-process rows all of it.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trajcast.bench.scale_probe import RedisProcess, per_vehicle_s

CELL_SIZE_M = 700.0  # as the replica-process rows (scale.SETTINGS)
FLEET_S = 4.5  # the fleet flown this long (taking off: 5,000 vehicles take minutes to fly here) ...
TELEMETRY_S = 2.5  # ... its last seconds ingested (the live history is 2 s)
PERIOD_S = 1.0
HORIZON_S, STEP_S = 60.0, 1.0  # the service's live defaults


def _row(setup: str, replicas: int, n: int, wall_s: list[float], cpu_s: list[list[float]], **extra: Any) -> dict[str, Any]:
    """A row of per-cycle figures: ``cpu_s[node]`` each node's cycles' CPU."""
    return {
        "setup": setup,
        "replicas": replicas,
        "vehicles": n,
        "fed_by": "in-process, cycles only",
        "cpu_ms_per_vs": [per_vehicle_s(1000.0 * float(np.mean(c)), n, PERIOD_S) for c in cpu_s],
        "cpu_ms_per_vs_total": per_vehicle_s(1000.0 * sum(float(np.mean(c)) for c in cpu_s), n, PERIOD_S),
        "cycle_mean_ms": 1000.0 * float(np.mean(wall_s)),
        "cycle_p95_bound_ms": 1000.0 * float(np.max(wall_s)),  # the slowest cycle: few cycles here
        **extra,
    }


def _embedded_row(engine: Any, bridge: Any, fleet: Any, n: int, repeats: int) -> dict[str, Any]:
    from service.live.cycle import LiveCycle
    from service.live.plans import PlanStore

    live = LiveCycle(bridge, engine, PlanStore(), HORIZON_S, STEP_S, clock=lambda: fleet.t_s)
    live.run_once()  # warm: the first cycle compiles and caches (for the deployment rows too: one engine)
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        result = live.run_once()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return _row("embedded", 1, n, wall, [cpu], forecast=len(result.snapshot.forecasts))


def _bridge_of(batches: Sequence[Any], uids: set[str], fleet: Any, n: int) -> Any:
    """A bridge fed the frames of ``uids`` only (what a replica mirrors), on the fleet's clock."""
    from service.bridge.bridge import Bridge
    from service.bridge.vehicles import parse_uid
    from service.scale.ingest import frame_sysid
    from trajcast.bench.forecast_http import bench_bridge_settings

    wanted = {(p[0], p[2]) for u in uids if (p := parse_uid(u)) is not None}
    bridge = Bridge(bench_bridge_settings(n), clock=lambda: fleet.t_s)
    for datagrams, addresses, t_s in batches:
        keep = [(d, a) for d, a in zip(datagrams, addresses, strict=True) if (frame_sysid(d), a) in wanted]
        if keep:
            bridge.ingest([d for d, _ in keep], [a for _, a in keep], now_s=t_s)
    return bridge


async def _deployment_row(engine: Any, bridge: Any, fleet: Any, redis: RedisProcess, n: int, k: int, repeats: int, batches: Sequence[Any]) -> dict[str, Any]:
    from service.live.cycle import LiveCycle
    from service.scale.config import ScaleConfig
    from service.scale.connection import make_client
    from service.scale.node import ScaleNode
    from service.scale.shared import SharedIntents, SharedPlans

    nodes, lives, node_plans = [], [], []
    for j in range(k):
        # leases longer than any cycle here: the nodes take turns, none keeps its leases from a task
        cfg = ScaleConfig(url=redis.url, key_prefix=f"cycle{n}x{k}", replica_id=f"c{j + 1}", cell_size_m=CELL_SIZE_M, lease_s=60.0, state_ttl_s=120.0)
        plans = SharedPlans()
        node_plans.append(plans)
        node = ScaleNode(cfg, make_client(cfg), bridge, plans, SharedIntents(), PERIOD_S)
        nodes.append(node)
        lives.append(LiveCycle(bridge, engine, plans, HORIZON_S, STEP_S, clock=lambda: fleet.t_s))
    try:
        for node in nodes:
            await node.leases.heartbeat()
        for node, live in zip(nodes, lives, strict=True):
            await node.cycle(live)  # the cell map placed (no cells owned yet)
        for _ in range(2):
            for node in nodes:
                await node.leases.cycle(node.active_cells())
        for j, node in enumerate(nodes):  # scale_mirror=cells: each bridge holds its cells' and their neighbours' vehicles
            await node.cycle(lives[j])  # the cell map read again, the leases now taken
            near = node.mirror_cells()
            node.bridge = _bridge_of(batches, {uid for uid, c in node.cell_map.items() if c in near}, fleet, n)
            lives[j] = LiveCycle(node.bridge, engine, node_plans[j], HORIZON_S, STEP_S, clock=lambda: fleet.t_s)
            await node.cycle(lives[j])  # warm: the new bridge's first cycle
        wall: list[float] = []
        cpu: list[list[float]] = [[] for _ in nodes]
        redis_s: list[float] = []
        ops = bytes_in = bytes_out = redis_cpu = 0.0
        for _ in range(repeats):
            for j, (node, live) in enumerate(zip(nodes, lives, strict=True)):
                before = redis.sample()
                c0, t0 = time.process_time(), time.perf_counter()
                result = await node.cycle(live)
                wall.append(time.perf_counter() - t0)
                cpu[j].append(time.process_time() - c0)
                d = redis.sample().minus(before)
                ops, bytes_in, bytes_out, redis_cpu = ops + d.commands, bytes_in + d.net_in_bytes, bytes_out + d.net_out_bytes, redis_cpu + d.cpu_s
                redis_s.append(node.status.cycle_redis_s)
        owned = [len(node.leases.owned) for node in nodes]
        held = [len(node.bridge.vehicles()) for node in nodes]
        own = [node.status.vehicles_own for node in nodes]
        halo = [node.status.vehicles_halo for node in nodes]
        forecast = len(result.snapshot.forecasts)
    finally:
        for node in nodes:
            await node.client.aclose()
    per = repeats  # cycles per node: every node cycles once a period
    return _row(
        "redis",
        k,
        n,
        wall,
        cpu,
        forecast=forecast,
        cells_owned=owned,
        vehicles_held=held,
        vehicles_own=own,
        vehicles_halo=halo,
        redis_ops_per_vs=per_vehicle_s(ops / per, n, PERIOD_S),
        redis_in_bytes_per_vs=per_vehicle_s(bytes_in / per, n, PERIOD_S),
        redis_out_bytes_per_vs=per_vehicle_s(bytes_out / per, n, PERIOD_S),
        redis_cpu_ms_per_vs=per_vehicle_s(1000.0 * redis_cpu / per, n, PERIOD_S),
        cycle_redis_mean_ms=1000.0 * float(np.mean(redis_s)),
    )


def _every(batches: Sequence[Any]) -> set[str]:
    """The ids of every vehicle heard in ``batches`` (compid 1, as the fleet's)."""
    from service.bridge.vehicles import vehicle_uid
    from service.scale.ingest import frame_sysid

    return {vehicle_uid(frame_sysid(d), 1, a) for datagrams, addresses, _t in batches for d, a in zip(datagrams, addresses, strict=True)}


def bench_cycle(redis: RedisProcess, sizes: Sequence[int], repeats: int) -> list[dict[str, Any]]:
    """For each size: the embedded cycle, then 1, 2 and 3 nodes' (see the module)."""
    if not sizes:
        return []
    from models.registry import open_registry
    from service.forecast import ForecastEngine
    from trajcast.bench.forecast_http import live_datagrams, quiet_sysid_reuse

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="trajcast-bench-cycle-") as tmp, quiet_sysid_reuse():
        engine = ForecastEngine(open_registry(Path(tmp) / "registry"))
        for n in sizes:
            t0 = time.monotonic()
            batches, fleet = live_datagrams(n, FLEET_S, TELEMETRY_S)
            bridge = _bridge_of(batches, _every(batches), fleet, n)
            fill_s = time.monotonic() - t0
            rows.append(_embedded_row(engine, bridge, fleet, n, repeats))
            for k in (1, 2, 3):
                rows.append(asyncio.run(_deployment_row(engine, bridge, fleet, redis, n, k, repeats, batches)))
            for r in rows[-4:]:
                r["fill_s"] = fill_s
                r["live"] = len(bridge.vehicles())
    return rows
