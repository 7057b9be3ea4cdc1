"""The live cycle at 1,000 and 5,000 vehicles, in one process and split between 1, 2 and 3 replicas
(the rows of ``trajcast bench scale`` fed "in-process").

This machine cannot fly that many simulated vehicles in real time (``trajcast bench fleet``: about 100
vehicles take a core at PX4's rates), so these rows do not run replica processes: one real
:class:`~service.bridge.bridge.Bridge` is filled with the telemetry of a smooth-turn fleet flown as
fast as it goes (:func:`trajcast.bench.forecast_http.live_bridge`: groups of 250 vehicles 2.2 km
apart, the last 3 s of telemetry ingested on the fleet's clock), and k real
:class:`~service.scale.node.ScaleNode` s share it, each with its own Redis client to the bench's
redis-server, its own leases and its own :class:`~service.live.cycle.LiveCycle`: the steady state of a
deployment whose full mirror gives every replica the same bridge. Their cycles run one after another
(each as it would on a machine of its own), timed one by one: wall time, process CPU, the Redis part
(``cycle_redis_s``) and the Redis commands and bytes of the cycle (INFO deltas). Per vehicle-second
figures count one cycle a second (the live period). Ingest is not in these rows: the replica-process
rows measure it.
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


async def _deployment_row(engine: Any, bridge: Any, fleet: Any, redis: RedisProcess, n: int, k: int, repeats: int) -> dict[str, Any]:
    from service.live.cycle import LiveCycle
    from service.scale.config import ScaleConfig
    from service.scale.connection import make_client
    from service.scale.node import ScaleNode
    from service.scale.shared import SharedIntents, SharedPlans

    nodes, lives = [], []
    for j in range(k):
        # leases longer than any cycle here: the nodes take turns, none keeps its leases from a task
        cfg = ScaleConfig(url=redis.url, key_prefix=f"cycle{n}x{k}", replica_id=f"c{j + 1}", cell_size_m=CELL_SIZE_M, lease_s=60.0, state_ttl_s=120.0)
        plans = SharedPlans()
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
        vehicles_own=own,
        vehicles_halo=halo,
        redis_ops_per_vs=per_vehicle_s(ops / per, n, PERIOD_S),
        redis_in_bytes_per_vs=per_vehicle_s(bytes_in / per, n, PERIOD_S),
        redis_out_bytes_per_vs=per_vehicle_s(bytes_out / per, n, PERIOD_S),
        redis_cpu_ms_per_vs=per_vehicle_s(1000.0 * redis_cpu / per, n, PERIOD_S),
        cycle_redis_mean_ms=1000.0 * float(np.mean(redis_s)),
    )


def bench_cycle(redis: RedisProcess, sizes: Sequence[int], repeats: int) -> list[dict[str, Any]]:
    """For each size: the embedded cycle, then 1, 2 and 3 nodes' (see the module)."""
    if not sizes:
        return []
    from models.registry import open_registry
    from service.forecast import ForecastEngine
    from trajcast.bench.forecast_http import live_bridge

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="trajcast-bench-cycle-") as tmp:
        engine = ForecastEngine(open_registry(Path(tmp) / "registry"))
        for n in sizes:
            t0 = time.monotonic()
            bridge, fleet = live_bridge(n, FLEET_S, TELEMETRY_S)
            fill_s = time.monotonic() - t0
            rows.append(_embedded_row(engine, bridge, fleet, n, repeats))
            for k in (1, 2, 3):
                rows.append(asyncio.run(_deployment_row(engine, bridge, fleet, redis, n, k, repeats)))
            for r in rows[-4:]:
                r["fill_s"] = fill_s
                r["live"] = len(bridge.vehicles())
    return rows
