"""``trajcast bench scale``: what a vehicle costs in one process and in a Redis deployment of 1, 2 and 3
replicas on this machine (docs/scale.md).

Every row runs real processes on loopback: ``trajcast serve`` (the embedded default, or replicas sharing
one redis-server the bench starts on a free port) fed by ``trajcast fleet`` processes of smooth-turn
vehicles (PX4's default stream rates), each fleet around an origin of its own (1.1 km apart, so that
the cells split the work). In a deployment every vehicle sends to replicas r1 and r2 (two ground links:
the duplicate path), so r3 holds the picture from the Redis streams only. The deployment is measured
with 3 replicas, then r3 is stopped (2), then r2 (1); the fleets fly on throughout.

Over a window of each setup: CPU seconds of each service process (/proc) per vehicle-second, Redis
commands and bytes in and out (INFO total_commands_processed, total_net_input/output_bytes) and
redis-server's own CPU per vehicle-second, and the live cycle's wall time (the
``trajcast_live_cycle_seconds`` histogram of /metrics: mean, and the bucket that holds the 95th
percentile; the Redis part from GET /v1/deployment's ``cycle_redis_ms``). The fleets' own real-time
factor says whether they kept up: a fleet that could not means fewer vehicle-seconds than counted.

:mod:`trajcast.bench.scale_cycle` adds the live cycle of 1,000 and 5,000 vehicles, which this machine
cannot simulate in real time (see there), and :mod:`trajcast.bench.scale_mirror` the cost of the mirror
at those sizes, ``scale_mirror=all`` beside ``cells``.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajcast.bench.common import print_table
from trajcast.bench.scale_probe import (
    CYCLE_METRIC,
    REFERENCE,
    FleetProcess,
    RedisProcess,
    RedisSample,
    ServiceProcess,
    fleet_groups,
    parse_histogram,
    per_vehicle_s,
)
from trajcast.errors import ConfigError

FLEET_SPACING_DEG = 0.01  # fleets' origins this far apart in latitude (1.1 km)
WARM_TIMEOUT_S = 300.0
SKIP_S = 25.0  # each fleet's first seconds flown at once: airborne when it starts sending
SETTINGS = {  # every service process's, beyond the bench's defaults (scale_probe.ServiceProcess)
    "TRAJCAST_SCALE_CELL_SIZE_M": "700",  # the narrowest the live horizon (60 s) allows at ...
    "TRAJCAST_SCALE_MAX_SPEED_M_S": "5",  # ... the smooth-turn vehicles' 4 m/s
}


@dataclass(frozen=True)
class BenchConfig:
    vehicles: int = 50
    per_fleet: int = 25
    warm_s: float = 10.0  # fleets started until measured (then :func:`warm_up`): interpreters, the live history, the cells taken
    settle_s: float = 8.0  # a replica stopped until measured: its cells taken by the others
    window_s: float = 20.0
    cycle_sizes: tuple[int, ...] = (1000, 5000)  # scale_cycle's
    cycle_repeats: int = 2


QUICK = BenchConfig(vehicles=20, per_fleet=10, warm_s=5.0, settle_s=5.0, window_s=8.0, cycle_sizes=(300,), cycle_repeats=1)


@dataclass
class Sample:
    t_s: float
    cpu_s: list[float]
    cycles: list[Any]  # each service's cycle histogram
    counters: list[dict[str, int]]
    redis: RedisSample | None
    fleet_cpu_s: float


def _sample(services: Sequence[ServiceProcess], fleets: Sequence[FleetProcess], redis: RedisProcess | None, deployment: bool) -> Sample:
    t = time.monotonic()
    cpu = [s.cpu_s() for s in services]
    hist = [parse_histogram(s.get("/metrics"), CYCLE_METRIC) for s in services]
    counters = [s.get("/v1/deployment")["counters"] if deployment else {} for s in services]
    return Sample(t, cpu, hist, counters, redis.sample() if redis is not None else None, sum(f.cpu_s() for f in fleets))


def _live_vehicles(service: ServiceProcess) -> int:
    return sum(1 for v in service.get("/v1/vehicles")["vehicles"] if v["link_state"] == "live")


def _forecast_vehicles(service: ServiceProcess) -> int:
    return sum(1 for v in service.get("/v1/deployment")["vehicles"] if v["forecast"])


def _cycles(service: ServiceProcess) -> float:
    return parse_histogram(service.get("/metrics"), CYCLE_METRIC).count


def warm_up(services: Sequence[ServiceProcess], n: int, timeout_s: float, cycles: int = 3) -> None:
    """Until every service tracks the ``n`` vehicles live and has run ``cycles`` cycles since (the first
    cycles compile and load the models: not what a steady state costs); ConfigError after ``timeout_s``."""
    import httpx

    deadline = time.monotonic() + timeout_s

    def until(what: str, done: Callable[[], bool]) -> None:
        while True:
            with contextlib.suppress(httpx.TimeoutException):  # busy compiling: ask again
                if done():
                    return
            if time.monotonic() > deadline:
                raise ConfigError(f"the services did not {what} within {timeout_s:g} s")
            time.sleep(1.0)

    until(f"hear the fleets' {n} vehicles", lambda: min(_live_vehicles(s) for s in services) >= n)
    start: list[float] = []
    until("answer /metrics", lambda: start.extend([_cycles(s) for s in services]) is None)
    until(f"run {cycles} live cycles", lambda: all(_cycles(s) >= c0 + cycles for s, c0 in zip(services, start, strict=True)))


def measure(setup: str, services: Sequence[ServiceProcess], fleets: Sequence[FleetProcess], redis: RedisProcess | None, window_s: float) -> dict[str, Any]:
    """One row: the figures of ``services`` over ``window_s`` (see the module)."""
    deployment = redis is not None
    n = sum(f.n for f in fleets)
    a = _sample(services, fleets, redis, deployment)
    time.sleep(window_s)
    b = _sample(services, fleets, redis, deployment)
    live = _live_vehicles(services[0])
    forecast = min(_forecast_vehicles(s) for s in services) if deployment else None
    dt = b.t_s - a.t_s
    cpu = [y - x for x, y in zip(a.cpu_s, b.cpu_s, strict=True)]
    cyc = [y.minus(x) for x, y in zip(a.cycles, b.cycles, strict=True)]
    n_cycles = sum(h.count for h in cyc)
    worst_p95 = max((h.quantile_bound(0.95) or 0.0) for h in cyc)

    def counter(name: str) -> list[int]:
        return [y.get(name, 0) - x.get(name, 0) for x, y in zip(a.counters, b.counters, strict=True)]

    redis_d = b.redis.minus(a.redis) if b.redis is not None and a.redis is not None else None
    row: dict[str, Any] = {
        "setup": setup,
        "replicas": len(services),
        "vehicles": n,
        "live": live,
        "forecast": forecast,
        "window_s": dt,
        "cpu_ms_per_vs": [per_vehicle_s(1000.0 * c, n, dt) for c in cpu],
        "cpu_ms_per_vs_total": per_vehicle_s(1000.0 * sum(cpu), n, dt),
        "fleet_cpu_ms_per_vs": per_vehicle_s(1000.0 * (b.fleet_cpu_s - a.fleet_cpu_s), n, dt),
        "cycle_mean_ms": 1000.0 * sum(h.sum for h in cyc) / n_cycles if n_cycles else None,
        "cycle_p95_bound_ms": 1000.0 * worst_p95 if n_cycles else None,
        "cycles_per_s": n_cycles / dt / len(services),
        "load_avg_1min": os.getloadavg()[0],
    }
    if redis_d is not None:
        cycles = sum(counter("cycles"))
        row |= {
            "redis_ops_per_vs": per_vehicle_s(redis_d.commands, n, dt),
            "redis_in_bytes_per_vs": per_vehicle_s(redis_d.net_in_bytes, n, dt),
            "redis_out_bytes_per_vs": per_vehicle_s(redis_d.net_out_bytes, n, dt),
            "redis_cpu_ms_per_vs": per_vehicle_s(1000.0 * redis_d.cpu_s, n, dt),
            "cycle_redis_mean_ms": sum(counter("cycle_redis_ms")) / cycles if cycles else None,
            "relayed_frames_per_s": sum(counter("relayed_frames")) / dt,
            "mirrored_frames_per_s": sum(counter("mirrored_frames")) / dt,
            "duplicates_dropped_per_s": sum(counter("duplicates_dropped")) / dt,
        }
    return row


def _fleets(cfg: BenchConfig, ports: Sequence[int], workdir: Path) -> list[FleetProcess]:
    lat, lon, alt = REFERENCE
    return [FleetProcess(n, (lat + FLEET_SPACING_DEG * g, lon, alt), ports, workdir, SKIP_S) for g, n in enumerate(fleet_groups(cfg.vehicles, cfg.per_fleet))]


def _stop_all(fleets: Sequence[FleetProcess], services: Sequence[ServiceProcess]) -> float | None:
    """Everything stopped; the slowest fleet's real-time factor."""
    paces = [f.stop() for f in fleets]
    for s in services:
        s.stop()
    known = [p for p in paces if p is not None]
    return min(known) if known else None


def run_embedded(cfg: BenchConfig, workdir: Path) -> dict[str, Any]:
    svc = ServiceProcess("embedded", dict(SETTINGS)).start(workdir / "registry-embedded")
    fleets: list[FleetProcess] = []
    try:
        svc.wait_ready(time.monotonic() + 180.0)
        fleets = _fleets(cfg, [svc.udp_port], workdir)
        time.sleep(cfg.warm_s)
        warm_up([svc], cfg.vehicles, WARM_TIMEOUT_S)
        row = measure("embedded", [svc], fleets, None, cfg.window_s)
    finally:
        pace = _stop_all(fleets, [svc])
    row["fleet_pace"] = pace
    return row


def run_deployment(cfg: BenchConfig, workdir: Path, redis: RedisProcess) -> list[dict[str, Any]]:
    """3 replicas, then 2, then 1 (the last started stopped each time), under the same fleets."""
    settings = dict(SETTINGS, TRAJCAST_REDIS_URL=redis.url, TRAJCAST_REDIS_KEY_PREFIX="bench")
    replicas = [ServiceProcess(f"r{k}", settings | {"TRAJCAST_REPLICA_ID": f"r{k}"}) for k in (1, 2, 3)]
    fleets: list[FleetProcess] = []
    rows: list[dict[str, Any]] = []
    try:
        for r in replicas:
            r.start(workdir / "registry")
        deadline = time.monotonic() + 240.0
        for r in replicas:
            r.wait_ready(deadline)
        fleets = _fleets(cfg, [replicas[0].udp_port, replicas[1].udp_port], workdir)
        time.sleep(cfg.warm_s)
        warm_up(replicas, cfg.vehicles, WARM_TIMEOUT_S)
        for k in (3, 2, 1):
            if k < 3:
                replicas[k].stop()
                time.sleep(cfg.settle_s)
            rows.append(measure("redis", replicas[:k], fleets, redis, cfg.window_s))
    finally:
        pace = _stop_all(fleets, replicas)
    for row in rows:
        row["fleet_pace"] = pace
    return rows


def bench_scale(quick: bool = False, vehicles: int | None = None, cycle_sizes: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """The rows of the module's table: the embedded process, 3, 2 and 1 replicas, then scale_cycle's."""
    from trajcast.bench.scale_cycle import bench_cycle
    from trajcast.bench.scale_mirror import bench_mirror

    cfg = QUICK if quick else BenchConfig()
    if vehicles is not None:
        cfg = BenchConfig(**{**cfg.__dict__, "vehicles": vehicles})
    sizes = tuple(cycle_sizes) if cycle_sizes is not None else cfg.cycle_sizes
    with tempfile.TemporaryDirectory(prefix="trajcast-bench-scale-") as tmp:
        workdir = Path(tmp)
        (workdir / "redis").mkdir()
        redis = RedisProcess(workdir / "redis")
        try:
            rows = [run_embedded(cfg, workdir), *run_deployment(cfg, workdir, redis)]
            with contextlib.suppress(Exception):
                redis.client.flushall()
            rows += bench_cycle(redis, sizes, cfg.cycle_repeats)
            with contextlib.suppress(Exception):
                redis.client.flushall()
            rows += bench_mirror(redis, sizes)
        finally:
            redis.stop()
    return rows


def _spread(values: Sequence[float | None]) -> str | None:
    got = [v for v in values if v is not None and math.isfinite(v)]
    if not got:
        return None
    return f"{min(got):.2f}" if len(got) == 1 else f"{min(got):.2f}-{max(got):.2f}"


COLUMNS = (  # header, format spec, how a row gives it
    ("setup", "<", lambda r: r["setup"] if r["setup"] == "embedded" else f"{r['setup']} x{r['replicas']}"),
    ("vehicles", ">,", lambda r: r["vehicles"]),
    ("fed by", "<", lambda r: r.get("fed_by") or (f"fleet, real-time {r['fleet_pace']:.2f}" if r.get("fleet_pace") is not None else "fleet")),
    ("CPU ms/veh-s each", ">", lambda r: _spread(r["cpu_ms_per_vs"])),
    ("CPU ms/veh-s all", ">.2f", lambda r: r["cpu_ms_per_vs_total"]),
    ("Redis ops/veh-s", ">.1f", lambda r: r.get("redis_ops_per_vs")),
    ("Redis in B/veh-s", ">,.0f", lambda r: r.get("redis_in_bytes_per_vs")),
    ("Redis out B/veh-s", ">,.0f", lambda r: r.get("redis_out_bytes_per_vs")),
    ("Redis CPU ms/veh-s", ">.3f", lambda r: r.get("redis_cpu_ms_per_vs")),
    ("cycle ms mean", ">,.0f", lambda r: r["cycle_mean_ms"]),
    ("cycle ms p95 <=", ">,.0f", lambda r: r["cycle_p95_bound_ms"]),
    ("of it Redis ms", ">,.1f", lambda r: r.get("cycle_redis_mean_ms")),
)


def print_rows(rows: Sequence[dict[str, Any]]) -> None:
    """The tables of :func:`bench_scale` (CLI output): the cycles, then the mirror's cost."""
    from trajcast.bench.scale_mirror import MIRROR_COLUMNS

    cycles = [r for r in rows if "mirror" not in r]
    mirrors = [r for r in rows if "mirror" in r]
    print_table([c[0] for c in COLUMNS], [[c[2](r) for c in COLUMNS] for r in cycles], [c[1] for c in COLUMNS])
    if mirrors:
        print("\nthe mirror: cell streams read into a replica's bridge, every cell's (all) or its cells' and their neighbours' (cells)")
        print_table([c[0] for c in MIRROR_COLUMNS], [[c[2](r) for c in MIRROR_COLUMNS] for r in mirrors], [c[1] for c in MIRROR_COLUMNS])
