"""POST /v1/forecasts (one vehicle) and /v1/forecasts/batch (many), stateless.

A batch is bounded (TooLargeError, 413, naming the field): max_vehicles_per_request vehicles, max_batch_history_points
history points and max_batch_output_points forecast points in all; every answer's size is estimated
from its points (FORECAST_POINT_BYTES each) and refused beyond max_response_bytes before it is built.
The rollouts run in worker threads (:class:`service.forecast.MicroBatcher`), off the event loop."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, Response

from service.deps import GeoJSONWanted, ReadPrincipal, ServicesDep
from service.forecast import Forecast, ForecastInput, OverloadedError, validate_input
from service.intent import IntentSource
from service.schemas.geojson import GEOJSON_RESPONSES, geojson_response
from service.schemas.requests import BatchForecastRequest, ForecastRequest
from service.schemas.responses import AUTH_ERRORS, JSON_BODY_ERRORS, BatchForecastOut, ForecastOut, error_responses
from service.settings import ServiceSettings
from service.utm.edge import EdgeFrame, forecast_body_to_geo, forecast_request_to_enu
from service.utm.geojson_views import forecasts_geojson
from trajcast.errors import TooLargeError, TrajcastError

router = APIRouter(prefix="/v1/forecasts", tags=["forecasts"], responses=error_responses(*AUTH_ERRORS, *JSON_BODY_ERRORS, 404, 422))


def to_input(req: ForecastRequest) -> ForecastInput:
    """An ENU request (service.utm.edge.forecast_request_to_enu converts a WGS-84 one) as the engine's input."""
    h = req.history
    assert h.positions_m is not None and h.setpoints_m is not None
    inp = ForecastInput(
        t_s=np.asarray(h.t_s, dtype=float),
        pos_m=np.asarray(h.positions_m, dtype=float),
        setpoint_m=np.asarray(h.setpoints_m, dtype=float),
        wind_m_s=None if h.wind_m_s is None else np.asarray(h.wind_m_s, dtype=float),
        yaw_sp_rad=None if h.yaw_setpoints_rad is None else np.asarray(h.yaw_setpoints_rad, dtype=float),
        horizon_s=req.horizon_s,
        step_s=req.step_s,
    )
    now = h.t_s[-1]
    if req.plan is not None and req.plan.waypoints is not None:
        inp.intent = IntentSource.DECLARED_PLAN
        inp.plan_t_s = np.array([w.t_s for w in req.plan.waypoints])
        inp.plan_m = np.array([w.position_m for w in req.plan.waypoints], dtype=float).reshape(-1, 3)
        if req.plan.waypoints and all(w.yaw_rad is not None for w in req.plan.waypoints):
            inp.plan_yaw_rad = np.array([w.yaw_rad for w in req.plan.waypoints])
    elif req.plan is not None and req.plan.speed_waypoints is not None:
        t, prev = now, np.asarray(h.setpoints_m[-1], dtype=float)
        times, points = [], []
        for w in req.plan.speed_waypoints:  # sampled by the service: each leg flown at its speed
            p = np.asarray(w.position_m, dtype=float)
            t += max(float(np.linalg.norm(p - prev)) / w.speed_m_s, 1e-3)
            times.append(t)
            points.append(p)
            prev = p
        inp.plan_t_s, inp.plan_m = np.array(times), np.array(points).reshape(-1, 3)
        inp.intent = IntentSource.DECLARED_PLAN
    return inp


def forecast_body(vehicle_type: str, fc: Forecast, latency_ms: float) -> dict[str, Any]:
    """A forecast as the ForecastOut schema's fields, its arrays left as numpy: :func:`json_response`
    writes them straight to JSON (converting each (M, 3) array to lists for pydantic cost more than
    the rest of the response; measured on batches of 20: 1.65 ms -> 0.62 ms, the same bytes parsed)."""
    hw = fc.half_width_m
    with_interval = hw is not None and bool(np.isfinite(hw).all())
    return {
        "vehicle_type": vehicle_type,
        "model": fc.model,
        "frame": "enu",
        "t_s": fc.t_s,
        "positions_m": fc.pos_m,
        "interval_level": fc.level if with_interval else None,
        "lower_m": fc.pos_m - hw if with_interval else None,
        "upper_m": fc.pos_m + hw if with_interval else None,
        "baseline_tracking_m": fc.setpoint_m,
        "status": fc.status.value,
        "intent": fc.intent.value,
        "latency_ms": latency_ms,
        "positions_geo": None,  # frame wgs84: service.utm.edge.forecast_body_to_geo
        "baseline_tracking_geo": None,
        "half_width_m": None,
        "alt_reference": None,
    }


def json_response(content: dict[str, Any]) -> Response:
    """JSON of values the service computed itself (numpy arrays included; NaN as null, as pydantic
    writes it), serialised once: FastAPI would validate and serialise a returned model again."""
    return Response(orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")


FORECAST_POINT_BYTES = 280  # one output point of a forecast in JSON: its time, position, interval bounds and baseline (~22 characters a number)


def forecast_limits(reqs: list[ForecastRequest], settings: ServiceSettings, kind: str) -> None:
    """TooLargeError naming the field when forecasts ask for more points (in or out) than the settings
    allow; the answer's size is estimated from its points before anything is computed."""
    if kind == "batch":
        history = sum(len(r.history.t_s) for r in reqs)
        if history > settings.max_batch_history_points:
            raise TooLargeError(f"vehicles: {history} history points in all, at most {settings.max_batch_history_points} per request")
    points = sum(min(math.floor(r.horizon_s / r.step_s + 1e-9), 10**9) for r in reqs)
    if kind == "batch" and points > settings.max_batch_output_points:
        raise TooLargeError(f"vehicles: {points} forecast points (horizon_s / step_s) in all, at most {settings.max_batch_output_points} per request")
    if points * FORECAST_POINT_BYTES > settings.max_response_bytes:
        where = "vehicles" if kind == "batch" else "horizon_s"
        raise TooLargeError(
            f"{where}: the answer would be about {points * FORECAST_POINT_BYTES:,} bytes, over max_response_bytes ({settings.max_response_bytes:,})"
        )


async def run_forecasts(services: ServicesDep, reqs: list[ForecastRequest], kind: str) -> list[dict[str, Any]]:
    t0 = time.perf_counter()
    settings = services.settings
    forecast_limits(reqs, settings, kind)
    prepared = []
    specs: dict[tuple[str, int | None], str] = {}  # resolved once per request and type (it lists the registry)
    frames: list[EdgeFrame | None] = []
    for k, req in enumerate(reqs):
        try:
            enu_req, frame = forecast_request_to_enu(services, req)
            frames.append(frame)
            inp = to_input(enu_req)
            validate_input(inp, settings.max_horizon_s)
            key = (req.vehicle_type, req.version)
            spec = specs.get(key) or specs.setdefault(key, services.engine.resolve_spec(req.vehicle_type, req.version))
        except TrajcastError as err:  # ForecastError 422, UnknownModelError 404: in a batch, naming the vehicle
            if kind == "batch":
                err.in_field(f"vehicles[{k}].{err.field}" if err.field else f"vehicles[{k}]")
            raise
        prepared.append((spec, inp))
    by_spec: dict[str, list[int]] = {}
    for k, (spec, _) in enumerate(prepared):
        by_spec.setdefault(spec, []).append(k)
    results: list[Forecast | None] = [None] * len(prepared)
    try:
        for spec, members in by_spec.items():
            got = await services.batcher.submit(spec, [prepared[k][1] for k in members])
            for k, fc in zip(members, got, strict=True):
                results[k] = fc
    except OverloadedError:  # 503 with Retry-After
        services.metrics.rejected.labels("overload").inc()
        raise
    latency_ms = (time.perf_counter() - t0) * 1000.0
    services.metrics.forecast_latency.labels(kind).observe(latency_ms / 1000.0)
    services.metrics.forecasts.labels(kind).inc(len(reqs))
    bodies = []
    for req, fc, frame in zip(reqs, results, frames, strict=True):
        if fc is not None:
            body = forecast_body(req.vehicle_type, fc, latency_ms)
            bodies.append(body if frame is None else forecast_body_to_geo(body, frame))
    return bodies


@router.post("", response_model=ForecastOut, responses=GEOJSON_RESPONSES, summary="forecast one vehicle from its history and plan")
async def forecast(req: ForecastRequest, services: ServicesDep, _: ReadPrincipal, geojson: GeoJSONWanted) -> Response:
    bodies = await run_forecasts(services, [req], "single")
    return geojson_response(forecasts_geojson(services, bodies)) if geojson else json_response(bodies[0])


@router.post("/batch", response_model=BatchForecastOut, responses=GEOJSON_RESPONSES, summary="forecast many vehicles in one call")
async def forecast_batch(req: BatchForecastRequest, services: ServicesDep, _: ReadPrincipal, geojson: GeoJSONWanted) -> Response:
    if len(req.vehicles) > services.settings.max_vehicles_per_request:
        raise TooLargeError(f"vehicles: at most {services.settings.max_vehicles_per_request} per request")
    bodies = await run_forecasts(services, req.vehicles, "batch")
    return geojson_response(forecasts_geojson(services, bodies)) if geojson else json_response({"forecasts": bodies})
