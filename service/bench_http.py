"""``trajcast bench forecast-http``: the forecast service under real HTTP load on loopback, beside the
in-process engine, and the live cycle of 1,000 vehicles.

Traffic (:func:`fleet_traffic`, seeded): smooth-turn flights of the paper's dataset (``sim``, the
paper-quadrotor profile, Dryden wind with static wind 0-9 m/s), each moved to its own place in a
square at 6.25 vehicles/km^2 (the conflict bench's density; the model is translation invariant).
Each vehicle's forecast request is what a client would send at t = 4 s of its flight: 2 s of history
at 10 Hz (times, positions, setpoints, wind, yaw setpoints; 21 samples, millimetres), a plan of six
time-stamped waypoints of its desired path (every 10 s up to 60 s ahead) and ``horizon_s`` 60 at
``step_s`` 1. The flown positions at the forecast times are kept as the truth.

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
  :meth:`LiveCycle.run_once` (histories from the bridge, forecast inputs, one forecast_many) and
  :class:`service.conflicts.live.LiveAlerts` (common grid, :func:`detect`, alert levels), against
  the 1 s budget of one cycle a second.
- ``accuracy``: the model's 60 s forecasts against the flown truth: RMSE over the 60 points and the
  mean error at 60 s, with the bench's six-waypoint plan and with a dense plan (a waypoint every
  0.5 s), beside the plain-tracking baseline (prediction = the planned setpoint).

Wall-clock figures on the shared 2-core machine vary by tens of percent between runs, and the load
generator competes with the server for the same two cores (its CPU is reported, and so is
everyone else's).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import multiprocessing as mp
import os
import signal
import socket
import statistics
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.defaults import DEFAULT_VEHICLE_TYPE

log = logging.getLogger(__name__)

TARGET_FORECASTS_PER_S = 1000.0
TARGET_P99_MS = 50.0
LIVE_BUDGET_S = 1.0
HISTORY_S = 2.0
HISTORY_HZ = 10.0
NOW_S = 4.0  # the request is made at this time of each simulated flight (airborne, turning)
HORIZON_S = 60.0
STEP_S = 1.0
PLAN_EVERY_S = 10.0  # the bench's plan: a waypoint every 10 s up to the horizon
DENSE_PLAN_EVERY_S = 0.5  # the accuracy rows' second plan
DENSITY_PER_KM2 = 6.25
SIM_CHUNK = 100  # flights simulated at once (64 s at 0.01 s: ~50 MB a chunk)
H_SEP_M, V_SEP_M = 50.0, 15.0
START_TIMEOUT_S = 120.0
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


# --- traffic ------------------------------------------------------------------------------------------


@dataclass
class Traffic:
    bodies: list[dict[str, Any]]  # POST /v1/forecasts bodies, one per vehicle
    truth_m: NDArray[np.float64]  # (N, M, 3) flown positions at the forecast times
    now_s: float


def fleet_traffic(n: int, seed: int = 0, plan_every_s: float = PLAN_EVERY_S, vehicle_type: str = DEFAULT_VEHICLE_TYPE) -> Traffic:
    """``n`` vehicles' forecast requests at t = NOW_S of simulated smooth-turn flights, and the truth."""
    from sim.dataset import generate
    from sim.params import load_profile

    profile = load_profile(DEFAULT_VEHICLE_TYPE)
    rng = np.random.default_rng(seed)
    side_m = math.sqrt(n / DENSITY_PER_KM2) * 1000.0
    offsets = np.zeros((n, 3))
    offsets[:, :2] = rng.uniform(-side_m / 2, side_m / 2, (n, 2))
    t_hist = NOW_S - HISTORY_S + np.arange(round(HISTORY_S * HISTORY_HZ) + 1) / HISTORY_HZ
    n_plan = math.floor(HORIZON_S / plan_every_s + 1e-9)
    t_plan = NOW_S + plan_every_s * np.arange(1, n_plan + 1)
    t_out = NOW_S + STEP_S * np.arange(1, math.floor(HORIZON_S / STEP_S + 1e-9) + 1)
    bodies: list[dict[str, Any]] = []
    truth = np.empty((n, t_out.size, 3))
    for c0 in range(0, n, SIM_CHUNK):
        k = min(SIM_CHUNK, n - c0)
        ds = generate(profile, k, duration_s=NOW_S + HORIZON_S + 0.02, seed=seed * 1_000_003 + c0 + 1)
        dt = float(ds.metadata["dt_s"])

        def at(t: NDArray[np.float64], dt: float = dt) -> NDArray[np.intp]:
            return np.rint(t / dt).astype(np.intp)

        ih, ip, io = at(t_hist), at(t_plan), at(t_out)
        for j in range(k):
            off = offsets[c0 + j]
            truth[c0 + j] = ds.pos_m[j, io] + off
            plan = ds.pos_d_m[j, ip] + off
            bodies.append(
                {
                    "vehicle_type": vehicle_type,
                    "history": {
                        "t_s": np.round(t_hist, 3).tolist(),
                        "positions_m": np.round(ds.pos_m[j, ih] + off, 3).tolist(),
                        "setpoints_m": np.round(ds.pos_d_m[j, ih] + off, 3).tolist(),
                        "wind_m_s": np.round(ds.wind_m_s[j, ih], 3).tolist(),
                        "yaw_setpoints_rad": np.round(ds.psi_d_rad[j, ih], 4).tolist(),
                    },
                    "plan": {
                        "waypoints": [
                            {"t_s": round(float(t), 3), "position_m": np.round(p, 3).tolist(), "yaw_rad": round(float(y), 4)}
                            for t, p, y in zip(t_plan, plan, ds.psi_d_rad[j, ip], strict=True)
                        ]
                    },
                    "horizon_s": HORIZON_S,
                    "step_s": STEP_S,
                }
            )
    return Traffic(bodies, truth, NOW_S)


def _inputs(bodies: Sequence[dict[str, Any]]) -> list[Any]:
    """The engine's inputs, parsed from the bodies exactly as the service does."""
    from service.routers.forecasts import to_input
    from service.schemas.requests import ForecastRequest

    return [to_input(ForecastRequest.model_validate(b)) for b in bodies]


def _encode(body: Any) -> bytes:
    return json.dumps(body, separators=(",", ":")).encode()


# --- CPU accounting -----------------------------------------------------------------------------------


def _proc_cpu_s(pid: int) -> float:
    """user + system CPU seconds of a process (all its threads), from /proc; NaN where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _machine_cpu_s() -> float:
    """Busy CPU seconds of the whole machine (all cores) since boot, from /proc/stat; NaN where unavailable."""
    try:
        first = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return math.nan
    v = [int(x) for x in first[1:9]]
    return (sum(v) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")  # all but idle and iowait


def _own_cpu_s() -> float:
    return time.process_time()  # this process, all its threads (nanosecond resolution)


def _percentiles_ms(seconds: Sequence[float]) -> dict[str, float]:
    if not seconds:
        return {"p50_ms": math.nan, "p90_ms": math.nan, "p99_ms": math.nan}
    p = np.percentile(np.asarray(seconds) * 1000.0, [50, 90, 99])
    return {"p50_ms": float(p[0]), "p90_ms": float(p[1]), "p99_ms": float(p[2])}


# --- the server process -------------------------------------------------------------------------------


def _server_stack() -> str:
    """What uvicorn's "auto" picks here: httptools and uvloop when installed, else h11 and asyncio."""
    import importlib.util

    http = "httptools" if importlib.util.find_spec("httptools") else "h11"
    loop = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"
    return f"uvicorn {http} {loop}"


def _server_main(conn: Any, settings: dict[str, Any]) -> None:
    """Child process: the service under uvicorn on a loopback socket bound here (its port sent back)."""
    import uvicorn

    from service.app import create_app
    from service.settings import ServiceSettings
    from trajcast.cli_models import configure_torch

    configure_torch()  # as `trajcast serve`
    # IPPROTO_TCP explicitly, as uvicorn's own sockets: asyncio sets TCP_NODELAY on the accepted
    # connections only then (with proto 0 every response body waited ~40 ms for a delayed ACK)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    conn.send({"port": int(sock.getsockname()[1]), "stack": _server_stack()})
    conn.close()
    app = create_app(ServiceSettings(**settings))
    uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on")).run(sockets=[sock])


class _Server:
    """The service in a child process, started and stopped (SIGTERM: uvicorn's graceful shutdown)."""

    def __init__(self, settings: dict[str, Any]) -> None:
        import httpx

        ctx = mp.get_context("spawn")  # no fork of a process that has torch and numba threads
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_server_main, args=(child, settings), daemon=True)
        self.proc.start()
        child.close()
        if not parent.poll(START_TIMEOUT_S):
            self.stop()
            raise RuntimeError("the benchmark server did not start")
        try:
            hello = parent.recv()
        except EOFError as err:
            self.stop()
            raise RuntimeError("the benchmark server failed at start-up") from err
        self.base = f"http://127.0.0.1:{hello['port']}"
        self.stack = str(hello["stack"])
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"{self.base}/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if not self.proc.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the benchmark server did not become ready")
            time.sleep(0.1)

    @property
    def pid(self) -> int:
        return int(self.proc.pid or 0)

    def stop(self) -> None:
        if self.proc.is_alive() and self.proc.pid is not None:
            os.kill(self.proc.pid, signal.SIGTERM)
        self.proc.join(timeout=20)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)


# --- the load generator process -----------------------------------------------------------------------


def _load_main(conn: Any, job: dict[str, Any]) -> None:
    conn.send(asyncio.run(_drive(**job)))
    conn.close()


class _RawConnection:
    """The lean client: one HTTP/1.1 keep-alive connection, each request written in one piece
    (prebuilt bytes), the response read by its Content-Length and not parsed further."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, request: bytes) -> str:
        try:
            if self.reader is None or self.writer is None:
                self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
                self.writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.writer.write(request)
            head = await self.reader.readuntil(b"\r\n\r\n")
            status = head[9:12].decode()
            lower = head.lower()
            at = lower.find(b"\r\ncontent-length:")
            if at < 0:
                raise ValueError("response without Content-Length")
            await self.reader.readexactly(int(lower[at + 17 : lower.index(b"\r\n", at + 2)]))
            if b"\r\nconnection: close" in lower:
                self.close()
            return status
        except (OSError, ValueError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as err:
            self.close()
            return type(err).__name__

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def _drive(
    base: str, path: str, bodies: list[bytes], concurrency: int, warmup_s: float, measure_s: float, server_pid: int, client: str
) -> dict[str, Any]:
    """Closed loop: ``concurrency`` keep-alive connections, one request in flight on each, with
    ``client`` "httpx" (httpx.AsyncClient) or "raw" (:class:`_RawConnection`)."""
    import httpx

    host, port = base.removeprefix("http://").rsplit(":", 1)
    latencies: list[float] = []
    statuses: Counter[str] = Counter()
    marks: dict[str, tuple[float, float, float, float]] = {}

    def mark(name: str) -> None:
        marks[name] = (time.perf_counter(), _own_cpu_s(), _proc_cpu_s(server_pid), _machine_cpu_s())

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    nodelay = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]  # as curl and browsers: no Nagle wait between headers and body
    transport = httpx.AsyncHTTPTransport(limits=limits, socket_options=nodelay)
    headers = {"content-type": "application/json"}
    head = f"POST {path} HTTP/1.1\r\nhost: {host}:{port}\r\ncontent-type: application/json\r\ncontent-length: "
    requests = [head.encode() + str(len(b)).encode() + b"\r\n\r\n" + b for b in bodies] if client == "raw" else []
    async with httpx.AsyncClient(base_url=base, transport=transport, timeout=httpx.Timeout(120.0)) as pool:

        async def post_httpx(k: int) -> str:
            try:
                return str((await pool.post(path, content=bodies[k], headers=headers)).status_code)
            except httpx.HTTPError as err:
                return type(err).__name__

        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        t0, t1 = start + warmup_s, start + warmup_s + measure_s
        loop.call_later(warmup_s, mark, "start")
        loop.call_later(warmup_s + measure_s, mark, "end")

        async def worker(k: int) -> None:
            raw = _RawConnection(host, int(port)) if client == "raw" else None
            i = k
            while time.perf_counter() < t1:
                j = i % len(bodies)
                i += concurrency
                a = time.perf_counter()
                status = await (raw.post(requests[j]) if raw is not None else post_httpx(j))
                b = time.perf_counter()
                if t0 <= b <= t1:
                    statuses[status] += 1
                    if status == "200":
                        latencies.append(b - a)
            if raw is not None:
                raw.close()

        await asyncio.gather(*(worker(k) for k in range(concurrency)))
    (w0, c0, s0, m0), (w1, c1, s1, m1) = marks["start"], marks["end"]
    wall = w1 - w0
    client_pct, server_pct, machine_pct = (100.0 * (b - a) / wall for a, b in ((c0, c1), (s0, s1), (m0, m1)))
    return {
        "window_s": measure_s,
        "ok": statuses.get("200", 0),
        "statuses": dict(statuses),
        "latencies": latencies,
        "client_cpu_pct": client_pct,
        "server_cpu_pct": server_pct,
        "other_cpu_pct": machine_pct - client_pct - server_pct,
    }


def _http_row(
    server: _Server, endpoint: str, bodies: list[bytes], per_request: int, concurrency: int, client: str, cfg: BenchConfig, model: str
) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    job = {
        "base": server.base,
        "path": endpoint,
        "bodies": bodies,
        "concurrency": concurrency,
        "warmup_s": cfg.warmup_s,
        "measure_s": cfg.measure_s,
        "server_pid": server.pid,
        "client": client,
    }
    proc = ctx.Process(target=_load_main, args=(child, job), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(START_TIMEOUT_S + cfg.warmup_s + cfg.measure_s + 120.0):
            raise RuntimeError("the load generator did not report")
        res = parent.recv()
    finally:
        proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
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
        **_percentiles_ms(res["latencies"]),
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


def _check_http(server: _Server, body: dict[str, Any], engine: Any, spec: str) -> float:
    """Largest difference (m) between the service's forecast and the engine's on the same input."""
    import httpx

    r = httpx.post(f"{server.base}/v1/forecasts", content=_encode(body), headers={"content-type": "application/json"}, timeout=60.0)
    r.raise_for_status()
    got = np.asarray(r.json()["positions_m"])
    want = engine.forecast_many(spec, _inputs([body]))[0].pos_m
    return float(np.max(np.abs(got - want)))


# --- in-process rows ----------------------------------------------------------------------------------


def _engine_row(engine: Any, spec: str, inputs: Sequence[Any], b: int, seconds: float, model: str) -> dict[str, Any]:
    n = len(inputs)
    engine.forecast_many(spec, [inputs[j % n] for j in range(b)])  # warm-up
    lat: list[float] = []
    done = 0
    cpu0, machine0, t_start = _own_cpu_s(), _machine_cpu_s(), time.perf_counter()
    k = 0
    while time.perf_counter() - t_start < seconds or len(lat) < 2:
        batch = [inputs[(k * b + j) % n] for j in range(b)]
        a = time.perf_counter()
        engine.forecast_many(spec, batch)
        lat.append(time.perf_counter() - a)
        done += b
        k += 1
    wall = time.perf_counter() - t_start
    own_pct = 100.0 * (_own_cpu_s() - cpu0) / wall
    return {
        "case": "in-process",
        "endpoint": "ForecastEngine.forecast_many",
        "model": model,
        "concurrency": 1,
        "vehicles_per_request": b,
        "seconds": wall,
        "requests_per_s": len(lat) / wall,
        "forecasts_per_s": done / wall,
        **_percentiles_ms(lat),
        "errors": 0,
        "server_cpu_pct": own_pct,
        "other_cpu_pct": 100.0 * (_machine_cpu_s() - machine0) / wall - own_pct,
    }


def _timed(fn: Callable[[], Any], seconds: float) -> tuple[float, float]:
    """Median wall and CPU seconds of one call of fn, over calls for about ``seconds`` (at least 3)."""
    fn()
    walls, cpus = [], []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(walls) < 3:
        c, a = _own_cpu_s(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - a)
        cpus.append(_own_cpu_s() - c)
    return statistics.median(walls), statistics.median(cpus)


def _breakdown(engine: Any, spec: str, bodies: Sequence[dict[str, Any]], seconds: float, model: str) -> list[dict[str, Any]]:
    """Per-forecast stages of the service's path, in-process, for the request shape of ``bodies``
    (one body: POST /v1/forecasts; several: one POST /v1/forecasts/batch)."""
    import torch
    from pydantic import TypeAdapter

    from models.base import Mode, predict_open_loop
    from service.forecast import _grid_rows, _output, validate_input
    from service.routers.forecasts import forecast_body, json_response, to_input
    from service.schemas.requests import BatchForecastRequest, ForecastRequest
    from service.settings import ServiceSettings

    single = len(bodies) == 1
    raw = _encode(bodies[0] if single else {"vehicles": list(bodies)})
    req_type: TypeAdapter[Any] = TypeAdapter(ForecastRequest if single else BatchForecastRequest)
    parsed = req_type.validate_python(json.loads(raw))
    reqs = [parsed] if single else list(parsed.vehicles)
    loaded = engine.model(spec)
    tm = loaded.tm
    history_rows = int(getattr(tm.model, "history", 1))
    inputs = [to_input(r) for r in reqs]
    rows = [_grid_rows(inp, tm.dt_s, history_rows) for inp in inputs]
    x = torch.from_numpy(np.stack([r[0] for r in rows])).float()
    n_known = rows[0][1]
    with torch.inference_mode():
        pred = predict_open_loop(tm.model, x, n_known).double().numpy()
    hw = tm.calibration.half_width_m(Mode.OPEN_LOOP, x.shape[1], n_known) if tm.calibration is not None else None
    fcs = [_output(inp, r, pred[k], hw, spec, tm) for k, (inp, r) in enumerate(zip(inputs, rows, strict=True))]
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
        ("model input grid", lambda: [_grid_rows(inp, tm.dt_s, history_rows) for inp in inputs]),
        ("model rollout", rollout),
        ("outputs resampled", lambda: [_output(inp, r, pred[k], hw, spec, tm) for k, (inp, r) in enumerate(zip(inputs, rows, strict=True))]),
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


def live_bridge(n_vehicles: int, fleet_s: float = LIVE_FLEET_S, telemetry_s: float = LIVE_TELEMETRY_S) -> tuple[Any, Any]:
    """A bridge holding ``n_vehicles`` simulated vehicles as the live loop finds it: a smooth-turn
    fleet (sim) flown for ``fleet_s``, its MAVLink datagrams of the last ``telemetry_s`` sent over
    loopback UDP and ingested (on the fleet's clock). Returns (bridge, fleet)."""
    from service.bridge.bench_ingest import _drain
    from service.bridge.bridge import Bridge
    from service.bridge.config import BridgeSettings
    from sim.fleet.link import FleetLink
    from sim.fleet.scenario import load_scenario
    from sim.fleet.stack import Fleet

    # MAVLink has 255 system ids: groups of up to 250 vehicles, each group's homes 2.2 km further
    # north; the bridge tells vehicles apart by (address, sysid), as it does real ones
    groups = -(-n_vehicles // 250)
    scenario = load_scenario("smooth-turn", -(-n_vehicles // groups), DEFAULT_VEHICLE_TYPE)
    per_group = len(scenario.vehicles)
    vehicles = [dataclasses.replace(v, home_lat_deg=v.home_lat_deg + 0.02 * g) for g in range(groups) for v in scenario.vehicles][:n_vehicles]
    fleet = Fleet(vehicles, scenario.wind.select(np.arange(len(vehicles)) % per_group))  # the same winds, group by group
    bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)], drop_after_s=600.0), clock=lambda: fleet.t_s)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    link = FleetLink(fleet, [rx.getsockname()] * n_vehicles, bind_host="127.0.0.1")
    # each group reuses system ids 1..250 from other addresses, by design: the bridge's warning for
    # that (one per vehicle) is not news here
    bridge_log = logging.getLogger("service.bridge.bridge")
    level = bridge_log.level
    bridge_log.setLevel(logging.ERROR)
    try:
        while fleet.t_s < fleet_s - telemetry_s - 1e-9:  # airborne first, nothing sent
            fleet.step()
        while fleet.t_s < fleet_s - 1e-9:
            fleet.step()
            link.send_due()
            got = _drain(rx)
            if got:
                bridge.ingest([d for d, _ in got], [a for _, a in got], now_s=fleet.t_s)
    finally:
        bridge_log.setLevel(level)
        link.close()
        rx.close()
    return bridge, fleet


def _live_row(engine: Any, n_vehicles: int, repeats: int, model: str) -> dict[str, Any]:
    """The service's live cycle as its loop runs it: LiveCycle.run_once (every live vehicle's history
    from the bridge, its forecast input, one forecast_many per model) then LiveAlerts.update."""
    from service.conflicts.live import LiveAlerts, Minima
    from service.live import LiveCycle, PlanStore

    bridge, fleet = live_bridge(n_vehicles)
    cycle = LiveCycle(bridge, engine, PlanStore(), HORIZON_S, STEP_S, clock=lambda: fleet.t_s)
    alerts = LiveAlerts()
    fc_s, cf_s, pairs, forecasts = [], [], 0, 0
    for _ in range(repeats):
        a = time.perf_counter()
        snap = cycle.run_once()
        b = time.perf_counter()
        pairs = len(alerts.update(snap, HORIZON_S, Minima(H_SEP_M, V_SEP_M)))
        fc_s.append(b - a)
        cf_s.append(time.perf_counter() - b)
        forecasts = len(snap.forecasts)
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
    fcs = engine.forecast_many(spec, _inputs(traffic.bodies))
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
        inputs = _inputs(traffic.bodies)
        single = [_encode(b) for b in traffic.bodies]
        batches = [_encode({"vehicles": traffic.bodies[k : k + cfg.batch_vehicles]}) for k in range(0, cfg.batch_vehicles * n_batch_bodies, cfg.batch_vehicles)]
        most_in_flight = max([*cfg.concurrency, *(c * cfg.batch_vehicles for c in cfg.batch_concurrency), 64])
        settings = {"auth": False, "registry": str(reg_path), "port": 0, "default_vehicle_type": vehicle_type, "max_concurrent_forecasts": most_in_flight}

        rows: list[dict[str, Any]] = []
        server = _Server(settings)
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
    header = (
        f"{'transport':<10} {'endpoint':<30} {'conn':>4} {'veh/req':>7} {'forecasts/s':>11} {'req/s':>8} {'p50 ms':>8} {'p90 ms':>8} "
        f"{'p99 ms':>8} {'errors':>6} {'server %':>8} {'client %':>8} {'other %':>7}"
    )
    print(header)
    print("-" * len(header))
    for r in load:
        cli = f"{r['client_cpu_pct']:>8.0f}" if "client_cpu_pct" in r else f"{'-':>8}"
        oth = f"{r['other_cpu_pct']:>7.0f}" if "other_cpu_pct" in r else f"{'-':>7}"
        print(
            f"{_transport(r):<10} {r['endpoint']:<30} {r['concurrency']:>4} {r['vehicles_per_request']:>7} {r['forecasts_per_s']:>11,.0f} "
            f"{r['requests_per_s']:>8,.1f} {r['p50_ms']:>8.1f} {r['p90_ms']:>8.1f} {r['p99_ms']:>8.1f} {r['errors']:>6} "
            f"{r['server_cpu_pct']:>8.0f} {cli} {oth}"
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
        head = f"{'where the time goes (in-process, ms per forecast)':<44}" + "".join(f"{f'B={b} wall':>11}{f'B={b} CPU':>11}" for b in sizes)
        print(head)
        print("-" * len(head))
        for stage in dict.fromkeys(r["stage"] for r in bd):
            cells = ""
            for b in sizes:
                r = next(x for x in bd if x["stage"] == stage and x["vehicles_per_request"] == b)
                cells += f"{r['wall_ms_per_forecast']:>11.3f}{r['cpu_ms_per_forecast']:>11.3f}"
            print(f"{stage:<44}{cells}")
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
        h = f"{'accuracy vs flown truth (60 s at 1 s)':<40} {'N':>5} {'RMSE m':>8} {'err@60s m':>10} {'p90@60s m':>10}"
        h += f" {'baseline RMSE m':>16} {'baseline @60s m':>16}"
        print(h)
        print("-" * len(h))
        for r in acc:
            print(
                f"{r['plan']:<40} {r['vehicles']:>5} {r['rmse_m']:>8.3f} {r['err_60s_m']:>10.3f} {r['err_60s_p90_m']:>10.3f} "
                f"{r['baseline_rmse_m']:>16.3f} {r['baseline_err_60s_m']:>16.3f}"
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
