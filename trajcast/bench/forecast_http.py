"""``trajcast bench forecast-http``: the forecast service under real HTTP load on loopback, beside the
in-process engine, and the live cycle of 1,000 vehicles.

Traffic (:func:`~trajcast.bench.forecast_traffic.fleet_traffic`, seeded): each vehicle's request
at t = 4 s of a simulated smooth-turn flight, 2 s of history at 10 Hz and a plan of six waypoints,
60 s ahead at 1 s; the flown positions are the truth. The server and the load generator are
:mod:`trajcast.bench.http_load`.

Rows, one after the other on the same machine:

- ``http``: ``uvicorn`` serving :func:`service.app.create_app` (auth off, one worker, its defaults
  otherwise, micro-batching 2 ms) in its own process on 127.0.0.1, an ephemeral port; the load
  generator in another process: ``httpx.AsyncClient`` over HTTP/1.1 keep-alive, a fixed number of
  connections each with one request in flight (closed loop), ``POST /v1/forecasts`` (one vehicle)
  and ``POST /v1/forecasts/batch`` (``batch_vehicles`` per request). The same rows again with a
  lean client (``raw``: asyncio streams, each request written as one prebuilt buffer, the response
  read by its Content-Length): httpx costs milliseconds of CPU per request, on the same two cores
  as the server, so with it alone the bench measures httpx as much as the service. After
  ``warmup_s``, for ``measure_s``: the requests completed in that window give requests/s, forecasts/s (of 200
  responses), latency percentiles (client side: send to full response read) and errors (any other
  status, or a transport error). CPU % (100 = one core) of the server process, of the load
  generator, and of everything else on the machine (``/proc/stat`` minus both) over the window.
  The server's ``max_concurrent_forecasts`` is raised to the most forecasts the load can have in
  flight (its default 64 sheds a second concurrent 50-vehicle batch with 503). uvicorn's HTTP
  parser and event loop are its "auto" choice: httptools and uvloop when installed (the project
  depends on both), else h11 and asyncio; the table says which.
- ``in-process``: :meth:`ForecastEngine.forecast_many` on the same inputs (parsed from the same
  bodies), ``B`` vehicles a call, back to back: the ceiling without HTTP, JSON and pydantic.
- ``breakdown``: where a forecast's time goes, in-process, per forecast (wall and CPU ms), for one
  vehicle a request and for a batch: request JSON + pydantic validation, conversion and checks,
  the model's input grid, the rollout itself, resampling the outputs, the response JSON. What
  the server spends beyond their sum (its CPU per forecast in the ``http`` rows) is uvicorn,
  starlette, FastAPI's dependencies, asyncio and the micro-batcher.
- ``live cycle``: ``live_vehicles`` simulated vehicles (a smooth-turn fleet, its MAVLink telemetry
  ingested by a real :class:`Bridge`, :func:`live_bridge`) re-forecast (60 s at 1 s, the live
  defaults) and checked for conflicts as the service's live loop does it:
  :meth:`service.live.cycle.LiveCycle.run_once`, its forecasts (histories from the bridge, forecast
  inputs, one forecast_many) and its conflicts (common grid, :func:`detect`, alert levels) timed
  apart, against the 1 s budget of one cycle a second.
- ``accuracy``: the model's 60 s forecasts against the flown truth: RMSE over the 60 points and the
  mean error at 60 s, with the bench's six-waypoint plan and with a dense plan (a waypoint every
  0.5 s), beside the plain-tracking baseline (prediction = the planned setpoint).

Wall-clock figures on the shared 2-core machine vary by tens of percent between runs, and the load
generator competes with the server for the same two cores (its CPU is reported, and so is
everyone else's).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import socket
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajcast.bench.common import print_table
from trajcast.bench.forecast_traffic import HORIZON_S, PLAN_EVERY_S, STEP_S, Traffic, encode, fleet_traffic, request_inputs
from trajcast.bench.http_load import Server, drive_load, machine_cpu_s, own_cpu_s, percentiles_ms
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

log = logging.getLogger(__name__)

TARGET_FORECASTS_PER_S = 1000.0
TARGET_P99_MS = 50.0
LIVE_BUDGET_S = 1.0
DENSE_PLAN_EVERY_S = 0.5  # the accuracy rows' second plan
H_SEP_M, V_SEP_M = 50.0, 15.0
LIVE_FLEET_S = 30.0  # the live rows' fleet: airborne (take-off and climb done) ...
LIVE_TELEMETRY_S = 4.0  # ... and its last seconds of telemetry ingested (the live history is 2 s)


@dataclass(frozen=True)
class BenchConfig:
    warmup_s: float = 2.0
    measure_s: float = 10.0
    concurrency: tuple[int, ...] = (8, 32, 64)  # connections of the single-vehicle rows
    batch_vehicles: int = 20
    batch_concurrency: tuple[int, ...] = (1, 2, 4)  # connections of the batch rows
    clients: tuple[str, ...] = ("httpx", "raw")  # load generators: httpx.AsyncClient, and the lean raw-asyncio one
    live_vehicles: int = 1000
    live_repeats: int = 3
    engine_s: float = 3.0  # seconds of back-to-back calls per in-process row
    breakdown_s: float = 1.0  # seconds per breakdown stage
    accuracy_vehicles: int = 200


QUICK = BenchConfig(
    warmup_s=0.3,
    measure_s=1.0,
    concurrency=(4,),
    batch_vehicles=5,
    batch_concurrency=(1,),
    live_vehicles=40,
    live_repeats=1,
    engine_s=0.2,
    breakdown_s=0.05,
    accuracy_vehicles=10,
)


def _http_row(
    server: Server, endpoint: str, bodies: list[bytes], per_request: int, concurrency: int, client: str, cfg: BenchConfig, model: str
) -> dict[str, Any]:
    res = drive_load(server, endpoint, bodies, concurrency, client, cfg.warmup_s, cfg.measure_s)
    window = res["window_s"]
    errors = {k: v for k, v in res["statuses"].items() if k != "200"}
    n_req = sum(res["statuses"].values())
    row = {
        "case": "http",
        "endpoint": f"POST {endpoint}",
        "model": model,
        "server": server.stack,
        "client": client,
        "concurrency": concurrency,
        "vehicles_per_request": per_request,
        "seconds": window,
        "requests_per_s": n_req / window,
        "forecasts_per_s": res["ok"] * per_request / window,
        **percentiles_ms(res["latencies"]),
        "errors": sum(errors.values()),
        "error_kinds": errors,
        "server_cpu_pct": res["server_cpu_pct"],
        "client_cpu_pct": res["client_cpu_pct"],
        "other_cpu_pct": res["other_cpu_pct"],
    }
    srv_cpu_s = res["server_cpu_pct"] / 100.0 * window
    row["server_cpu_ms_per_forecast"] = 1000.0 * srv_cpu_s / (res["ok"] * per_request) if res["ok"] else math.nan
    row["client_cpu_ms_per_request"] = 10.0 * res["client_cpu_pct"] * window / n_req if n_req else math.nan
    log.info("%s c=%d %s: %.0f forecasts/s, p99 %.1f ms", endpoint, concurrency, client, row["forecasts_per_s"], row["p99_ms"])
    return row


def _check_http(server: Server, body: dict[str, Any], engine: Any, spec: str) -> float:
    """Largest difference (m) between the service's forecast and the engine's on the same input."""
    import httpx

    r = httpx.post(f"{server.base}/v1/forecasts", content=encode(body), headers={"content-type": "application/json"}, timeout=60.0)
    r.raise_for_status()
    got = np.asarray(r.json()["positions_m"])
    want = engine.forecast_many(spec, request_inputs([body]))[0].pos_m
    return float(np.max(np.abs(got - want)))


# --- in-process rows ----------------------------------------------------------------------------------


def _engine_row(engine: Any, spec: str, inputs: Sequence[Any], b: int, seconds: float, model: str) -> dict[str, Any]:
    n = len(inputs)
    engine.forecast_many(spec, [inputs[j % n] for j in range(b)])  # warm-up
    lat: list[float] = []
    done = 0
    cpu0, machine0, t_start = own_cpu_s(), machine_cpu_s(), time.perf_counter()
    k = 0
    while time.perf_counter() - t_start < seconds or len(lat) < 2:
        batch = [inputs[(k * b + j) % n] for j in range(b)]
        a = time.perf_counter()
        engine.forecast_many(spec, batch)
        lat.append(time.perf_counter() - a)
        done += b
        k += 1
    wall = time.perf_counter() - t_start
    own_pct = 100.0 * (own_cpu_s() - cpu0) / wall
    return {
        "case": "in-process",
        "endpoint": "ForecastEngine.forecast_many",
        "model": model,
        "concurrency": 1,
        "vehicles_per_request": b,
        "seconds": wall,
        "requests_per_s": len(lat) / wall,
        "forecasts_per_s": done / wall,
        **percentiles_ms(lat),
        "errors": 0,
        "server_cpu_pct": own_pct,
        "other_cpu_pct": 100.0 * (machine_cpu_s() - machine0) / wall - own_pct,
    }


def _timed(fn: Callable[[], Any], seconds: float) -> tuple[float, float]:
    """Median wall and CPU seconds of one call of fn, over calls for about ``seconds`` (at least 3)."""
    fn()
    walls, cpus = [], []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(walls) < 3:
        c, a = own_cpu_s(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - a)
        cpus.append(own_cpu_s() - c)
    return statistics.median(walls), statistics.median(cpus)


def _breakdown(engine: Any, spec: str, bodies: Sequence[dict[str, Any]], seconds: float, model: str) -> list[dict[str, Any]]:
    """Per-forecast stages of the service's path, in-process, for the request shape of ``bodies``
    (one body: POST /v1/forecasts; several: one POST /v1/forecasts/batch)."""
    import torch
    from pydantic import TypeAdapter

    from models.base import Mode, predict_open_loop
    from models.envelope import guard
    from service.forecast import ForecastStatus, _grid_rows, _output, validate_input
    from service.routers.forecasts import forecast_body, json_response, to_input
    from service.schemas.requests import BatchForecastRequest, ForecastRequest
    from service.settings import ServiceSettings

    single = len(bodies) == 1
    raw = encode(bodies[0] if single else {"vehicles": list(bodies)})
    req_type: TypeAdapter[Any] = TypeAdapter(ForecastRequest if single else BatchForecastRequest)
    parsed = req_type.validate_python(json.loads(raw))
    reqs = [parsed] if single else list(parsed.vehicles)
    loaded = engine.model(spec)
    tm = loaded.tm
    history_rows = int(getattr(tm.model, "history", 1))
    inputs = [to_input(r) for r in reqs]
    relative = bool(getattr(tm.model, "TRANSLATION_INVARIANT", False))
    rows = [_grid_rows(inp, tm.dt_s, history_rows, relative) for inp in inputs]
    x = torch.from_numpy(np.stack([r[0] for r in rows])).float()
    n_known = rows[0][1]
    with torch.inference_mode():
        pred = predict_open_loop(tm.model, x, n_known).double().numpy()
    hw = tm.calibration.half_width_m(Mode.OPEN_LOOP, x.shape[1], n_known) if tm.calibration is not None else None
    xd = x.double().numpy()

    def guarded() -> Any:
        return guard(loaded.envelope, xd, pred, hw, n_known, tm.dt_s)

    g = guarded()

    def outputs() -> list[Any]:
        half = g.half_width_m
        return [
            _output(inp, r, g.pos_m[k], None if half is None else half[k], spec, tm, ForecastStatus.MODEL, engine.intent_spread)
            for k, (inp, r) in enumerate(zip(inputs, rows, strict=True))
        ]

    fcs = outputs()
    max_horizon_s = float(ServiceSettings.model_fields["max_horizon_s"].default)

    def convert() -> None:
        for r in reqs:
            validate_input(to_input(r), max_horizon_s)

    def rollout() -> None:
        with torch.inference_mode():
            predict_open_loop(tm.model, x, n_known)

    def respond() -> None:
        bodies = [forecast_body(r.vehicle_type, fc, 1.0) for r, fc in zip(reqs, fcs, strict=True)]
        json_response(bodies[0] if single else {"forecasts": bodies})

    stages: list[tuple[str, Callable[[], Any]]] = [
        ("request JSON + pydantic", lambda: req_type.validate_python(json.loads(raw))),
        ("to_input + validate_input", convert),
        ("model input grid", lambda: [_grid_rows(inp, tm.dt_s, history_rows, relative) for inp in inputs]),
        ("model rollout", rollout),
        ("envelope guard", guarded),
        ("outputs resampled", outputs),
        ("response JSON", respond),
        ("forecast_many (grid + rollout + outputs)", lambda: engine.forecast_many(spec, inputs)),
    ]
    out = []
    for name, fn in stages:
        wall, cpu = _timed(fn, seconds)
        out.append(
            {
                "case": "breakdown",
                "model": model,
                "vehicles_per_request": len(bodies),
                "stage": name,
                "wall_ms_per_forecast": 1000.0 * wall / len(bodies),
                "cpu_ms_per_forecast": 1000.0 * cpu / len(bodies),
            }
        )
    return out


def live_datagrams(
    n_vehicles: int, fleet_s: float = LIVE_FLEET_S, telemetry_s: float = LIVE_TELEMETRY_S, group_size: int = 250, columns: int = 1
) -> tuple[list[Batch], Any]:
    """The MAVLink datagrams of ``n_vehicles`` simulated vehicles, as a ground link hears them: a
    smooth-turn fleet (sim) flown for ``fleet_s``, its datagrams of the last ``telemetry_s`` sent over
    loopback UDP and received, batch by batch with the fleet's clock. The vehicles fly in groups of
    ``group_size`` (at most 250), the groups' homes on a grid of ``columns`` columns 2.2 km apart.
    Returns (batches, fleet)."""
    from sim.fleet.link import FleetLink
    from sim.fleet.scenario import load_scenario
    from sim.fleet.stack import Fleet
    from trajcast.bench.ingest import drain

    # MAVLink has 255 system ids: groups of up to 250 vehicles, each group's homes 2.2 km further
    # north; the bridge tells vehicles apart by (address, sysid), as it does real ones
    groups = -(-n_vehicles // min(group_size, 250))
    scenario = load_scenario("smooth-turn", -(-n_vehicles // groups), DEFAULT_VEHICLE_TYPE)
    per_group = len(scenario.vehicles)
    vehicles = [
        dataclasses.replace(v, home_lat_deg=v.home_lat_deg + 0.02 * (g // columns), home_lon_deg=v.home_lon_deg + 0.03 * (g % columns))
        for g in range(groups)
        for v in scenario.vehicles
    ][:n_vehicles]
    fleet = Fleet(vehicles, scenario.wind.select(np.arange(len(vehicles)) % per_group))  # the same winds, group by group
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    link = FleetLink(fleet, [rx.getsockname()] * n_vehicles, bind_host="127.0.0.1")
    batches: list[Batch] = []
    try:
        while fleet.t_s < fleet_s - telemetry_s - 1e-9:  # airborne first, nothing sent
            fleet.step()
        while fleet.t_s < fleet_s - 1e-9:
            fleet.step()
            link.send_due()
            got = drain(rx)
            if got:
                batches.append(([d for d, _ in got], [a for _, a in got], fleet.t_s))
    finally:
        link.close()
        rx.close()
    return batches, fleet


def live_bridge(n_vehicles: int, fleet_s: float = LIVE_FLEET_S, telemetry_s: float = LIVE_TELEMETRY_S) -> tuple[Any, Any]:
    """A bridge holding ``n_vehicles`` simulated vehicles as the live loop finds it: the datagrams of
    :func:`live_datagrams` ingested on the fleet's clock. Returns (bridge, fleet)."""
    from service.bridge.bridge import Bridge

    batches, fleet = live_datagrams(n_vehicles, fleet_s, telemetry_s)
    bridge = Bridge(bench_bridge_settings(n_vehicles), clock=lambda: fleet.t_s)
    with quiet_sysid_reuse():
        for datagrams, addresses, t_s in batches:
            bridge.ingest(datagrams, addresses, now_s=t_s)
    return bridge, fleet


Batch = tuple[list[bytes], list[tuple[str, int]], float]  # datagrams, their senders, the fleet's time


def bench_bridge_settings(n_vehicles: int) -> Any:
    """A bridge's settings for the bench's fleets (vehicles kept for the whole bench)."""
    from service.bridge.config import BridgeSettings

    return BridgeSettings(listen=[("127.0.0.1", 0)], drop_after_s=600.0, max_vehicles=max(2000, n_vehicles))


@contextlib.contextmanager
def quiet_sysid_reuse() -> Iterator[None]:
    """Each group of the fleet reuses system ids 1..250 from other addresses, by design: the bridge's
    warning for that (one per vehicle) is not news here."""
    bridge_log = logging.getLogger("service.bridge.bridge")
    level = bridge_log.level
    bridge_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        bridge_log.setLevel(level)


def _live_row(engine: Any, n_vehicles: int, repeats: int, model: str) -> dict[str, Any]:
    """The service's live cycle as its loop runs it: LiveCycle.run_once, its forecasts (every live
    vehicle's history from the bridge, its forecast input, one forecast_many per model) then its
    conflicts and alert levels, each stage timed by the cycle."""
    from service.live.conflicts import Minima
    from service.live.cycle import LiveCycle
    from service.live.plans import PlanStore

    bridge, fleet = live_bridge(n_vehicles)
    cycle = LiveCycle(bridge, engine, PlanStore(), HORIZON_S, STEP_S, clock=lambda: fleet.t_s, minima=Minima(H_SEP_M, V_SEP_M))
    fc_s, cf_s, pairs, forecasts = [], [], 0, 0
    for _ in range(repeats):
        result = cycle.run_once()
        pairs = len(result.conflicts.conflicts)
        fc_s.append(result.snapshot.duration_s)
        cf_s.append(result.conflicts_s)
        forecasts = len(result.snapshot.forecasts)
    total = [f + c for f, c in zip(fc_s, cf_s, strict=True)]
    k = int(np.argsort(total)[len(total) // 2])  # the median cycle
    return {
        "case": "live cycle",
        "model": model,
        "vehicles": n_vehicles,
        "forecasts": forecasts,
        "repeats": repeats,
        "forecast_s": fc_s[k],
        "conflicts_s": cf_s[k],
        "cycle_s": total[k],
        "best_cycle_s": min(total),
        "budget_s": LIVE_BUDGET_S,
        "meets_budget": total[k] <= LIVE_BUDGET_S and forecasts == n_vehicles,
        "pairs": pairs,
    }


def _accuracy_row(engine: Any, spec: str, traffic: Traffic, plan: str, model: str) -> dict[str, Any]:
    fcs = engine.forecast_many(spec, request_inputs(traffic.bodies))
    pred = np.stack([fc.pos_m for fc in fcs])
    base = np.stack([fc.setpoint_m for fc in fcs])
    err = np.linalg.norm(pred - traffic.truth_m, axis=2)  # (N, M)
    err_b = np.linalg.norm(base - traffic.truth_m, axis=2)
    return {
        "case": "accuracy",
        "model": model,
        "plan": plan,
        "vehicles": len(fcs),
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "err_60s_m": float(np.mean(err[:, -1])),
        "err_60s_p90_m": float(np.percentile(err[:, -1], 90)),
        "baseline_rmse_m": float(np.sqrt(np.mean(err_b**2))),
        "baseline_err_60s_m": float(np.mean(err_b[:, -1])),
    }


# --- the benchmark ------------------------------------------------------------------------------------


def bench_forecast_http(
    quick: bool = False,
    registry: str | Path | None = None,
    vehicle_type: str = DEFAULT_VEHICLE_TYPE,
    config: BenchConfig | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """The rows described in the module docstring. ``registry`` None: a fresh temporary registry
    (the built-in models only), so a user's own versions do not change what is measured."""
    from models.registry import open_registry
    from service.forecast import ForecastEngine

    cfg = config or (QUICK if quick else BenchConfig())
    with tempfile.TemporaryDirectory(prefix="trajcast-bench-http-") as tmp:
        reg_path = Path(registry) if registry is not None else Path(tmp) / "registry"
        engine = ForecastEngine(open_registry(reg_path))
        spec = engine.resolve_spec(vehicle_type)
        model = f"{spec} (step {engine.model(spec).tm.dt_s:g} s)"
        n_batch_bodies = max(4, -(-cfg.live_vehicles // cfg.batch_vehicles))
        n = max(cfg.live_vehicles, cfg.batch_vehicles * n_batch_bodies)
        traffic = fleet_traffic(n, seed, vehicle_type=vehicle_type)
        inputs = request_inputs(traffic.bodies)
        single = [encode(b) for b in traffic.bodies]
        batches = [encode({"vehicles": traffic.bodies[k : k + cfg.batch_vehicles]}) for k in range(0, cfg.batch_vehicles * n_batch_bodies, cfg.batch_vehicles)]
        most_in_flight = max([*cfg.concurrency, *(c * cfg.batch_vehicles for c in cfg.batch_concurrency), 64])
        settings = {"auth": False, "registry": str(reg_path), "port": 0, "default_vehicle_type": vehicle_type, "max_concurrent_forecasts": most_in_flight}

        rows: list[dict[str, Any]] = []
        server = Server(settings)
        try:
            diff = _check_http(server, traffic.bodies[0], engine, spec)
            for client in cfg.clients:
                for c in cfg.concurrency:
                    rows.append(_http_row(server, "/v1/forecasts", single, 1, c, client, cfg, model))
                for c in cfg.batch_concurrency:
                    rows.append(_http_row(server, "/v1/forecasts/batch", batches, cfg.batch_vehicles, c, client, cfg, model))
        finally:
            server.stop()
        for r in rows:
            r["max_diff_vs_engine_m"] = diff
        for b in sorted({1, *cfg.concurrency, cfg.batch_vehicles, *(c * cfg.batch_vehicles for c in cfg.batch_concurrency)}):
            rows.append(_engine_row(engine, spec, inputs, b, cfg.engine_s, model))
        rows += _breakdown(engine, spec, traffic.bodies[:1], cfg.breakdown_s, model)
        rows += _breakdown(engine, spec, traffic.bodies[: cfg.batch_vehicles], cfg.breakdown_s, model)
        rows.append(_live_row(engine, cfg.live_vehicles, cfg.live_repeats, model))
        n_acc = min(cfg.accuracy_vehicles, n)
        sparse = Traffic(traffic.bodies[:n_acc], traffic.truth_m[:n_acc], traffic.now_s)
        rows.append(_accuracy_row(engine, spec, sparse, f"waypoint every {PLAN_EVERY_S:g} s", model))
        dense = fleet_traffic(n_acc, seed, plan_every_s=DENSE_PLAN_EVERY_S, vehicle_type=vehicle_type)
        rows.append(_accuracy_row(engine, spec, dense, f"waypoint every {DENSE_PLAN_EVERY_S:g} s", model))
    for r in rows:
        r["load_avg_1min"] = os.getloadavg()[0]
    return rows


def targets(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Whether the issue's targets are met by any HTTP row, and the live cycle's."""
    http = [r for r in rows if r["case"] == "http"]
    ok = [r for r in http if r["forecasts_per_s"] >= TARGET_FORECASTS_PER_S and r["p99_ms"] <= TARGET_P99_MS and r["errors"] == 0]
    within = [r for r in http if r["p99_ms"] <= TARGET_P99_MS and r["errors"] == 0]
    best = max(within, key=lambda r: r["forecasts_per_s"]) if within else None
    live = next((r for r in rows if r["case"] == "live cycle"), None)
    return {
        "http_met": bool(ok),
        "best_within_p99": None if best is None else {k: best[k] for k in ("endpoint", "concurrency", "forecasts_per_s", "p99_ms")},
        "live_met": bool(live and live["meets_budget"]),
    }


def _transport(row: dict[str, Any]) -> str:
    return f"http {row['client']}" if row["case"] == "http" else str(row["case"])


def print_rows(rows: Sequence[dict[str, Any]]) -> None:
    """The tables of :func:`bench_forecast_http` (CLI output)."""
    if rows:
        print(f"model {rows[0]['model']}; 60 s horizon at 1 s, 2 s of history at 10 Hz, 6 planned waypoints")
    load = [r for r in rows if r["case"] in ("http", "in-process")]
    print_table(
        ("transport", "endpoint", "conn", "veh/req", "forecasts/s", "req/s", "p50 ms", "p90 ms", "p99 ms", "errors", "server %", "client %", "other %"),
        [
            (
                _transport(r),
                r["endpoint"],
                r["concurrency"],
                r["vehicles_per_request"],
                r["forecasts_per_s"],
                r["requests_per_s"],
                r["p50_ms"],
                r["p90_ms"],
                r["p99_ms"],
                r["errors"],
                r["server_cpu_pct"],
                r.get("client_cpu_pct"),
                r.get("other_cpu_pct"),
            )
            for r in load
        ],
        ("<", "<", ">", ">", ">,.0f", ">,.1f", ">.1f", ">.1f", ">.1f", ">", ">.0f", ">.0f", ">.0f"),
    )
    http = [r for r in load if r["case"] == "http"]
    if http:
        print(f"service vs engine on the same input: max difference {http[0]['max_diff_vs_engine_m']:.2e} m")
        print(f"server: {http[0]['server']}, one worker; CPU ms per forecast (server) and per request (load generator):")
        for r in http:
            cpu = f"server {r['server_cpu_ms_per_forecast']:6.2f}  client {r['client_cpu_ms_per_request']:6.2f}"
            print(f"  {r['endpoint']:<28} c={r['concurrency']:<3} {r['client']:<6} {cpu}")
    bd = [r for r in rows if r["case"] == "breakdown"]
    if bd:
        sizes = sorted({r["vehicles_per_request"] for r in bd})
        print()
        table = []
        for stage in dict.fromkeys(r["stage"] for r in bd):
            cells: list[object] = [stage]
            for b in sizes:
                r = next(x for x in bd if x["stage"] == stage and x["vehicles_per_request"] == b)
                cells += [r["wall_ms_per_forecast"], r["cpu_ms_per_forecast"]]
            table.append(cells)
        headers = ["where the time goes (in-process, ms per forecast)", *(h for b in sizes for h in (f"B={b} wall", f"B={b} CPU"))]
        print_table(headers, table, ["<", *([">.3f"] * (2 * len(sizes)))])
    for r in rows:
        if r["case"] == "live cycle":
            print()
            verdict = "met" if r["meets_budget"] else "NOT met"
            print(
                f"live cycle, {r['vehicles']} vehicles through the bridge, {r['forecasts']} forecast (median of {r['repeats']}): "
                f"bridge + forecasts {r['forecast_s']:.3f} s + conflicts "
                f"{r['conflicts_s']:.3f} s = {r['cycle_s']:.3f} s (best {r['best_cycle_s']:.3f} s) vs budget {r['budget_s']:g} s: {verdict}; {r['pairs']} pairs"
            )
    acc = [r for r in rows if r["case"] == "accuracy"]
    if acc:
        print()
        print_table(
            ("accuracy vs flown truth (60 s at 1 s)", "N", "RMSE m", "err@60s m", "p90@60s m", "baseline RMSE m", "baseline @60s m"),
            [(r["plan"], r["vehicles"], r["rmse_m"], r["err_60s_m"], r["err_60s_p90_m"], r["baseline_rmse_m"], r["baseline_err_60s_m"]) for r in acc],
            ("<", ">", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f"),
        )
    t = targets(rows)
    print()
    best = t["best_within_p99"]
    best_text = (
        "none"
        if best is None
        else f"{best['forecasts_per_s']:,.0f} forecasts/s ({best['endpoint']}, {best['concurrency']} connections, p99 {best['p99_ms']:.1f} ms)"
    )
    verdict = "met" if t["http_met"] else "NOT met"
    print(f"target >= {TARGET_FORECASTS_PER_S:,.0f} forecasts/s at p99 <= {TARGET_P99_MS:g} ms: {verdict}; best within the p99 bound: {best_text}")
    if rows:
        print(f"load average (1 min) at the end: {rows[-1]['load_avg_1min']:.2f} on {os.cpu_count()} cores")
