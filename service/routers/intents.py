"""Operational intents (ASTM F3548-21 Volume4D): drawn from a live vehicle's forecast or from a submitted
history and plan, and declared for a live vehicle (what its conformance is checked against).

Drawn intents cover the forecast's interval tube at the asked confidence in as few volumes as the
over-approximation allows (:mod:`service.utm.intents`), in WGS-84 through the service's reference
(:mod:`service.utm.f3548`): 409 while the service has no reference or no geoid undulation (the
message says how to set them). With ``format=geojson`` (or ``Accept: application/geo+json``) the
same volumes come as an RFC 7946 FeatureCollection."""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Response
from implicitdict import ImplicitDict
from uas_standards.astm.f3548.v21.api import Volume4D

from service.deps import GeoJSONWanted, ReadPrincipal, ServicesDep, WritePrincipal
from service.forecast import Forecast, OverloadedError, validate_input
from service.routers.forecasts import forecast_limits, json_response, to_input
from service.routers.vehicles import find_vehicle, live_forecast
from service.schemas.geojson import GEOJSON_RESPONSES, geojson_response
from service.schemas.responses import AUTH_ERRORS, JSON_BODY_ERRORS, error_responses
from service.schemas.utm import OperationalIntentOut, OperationalIntentPut, OperationalIntentPutOut, OperationalIntentRequest
from service.utm.edge import forecast_request_to_enu
from service.utm.f3548 import from_volume4d, to_volume4d
from service.utm.geojson import feature_collection, volume_feature
from service.utm.intents import DEFAULT_MAX_ADDED_SHARE, MAX_CONFIDENCE, MIN_CONFIDENCE, Intent, confidence_scale, forecast_intent
from service.utm.reference import UtcClock, service_reference
from service.utm.volumes import time_span_s
from sim.frames import AltitudeReference

router = APIRouter(prefix="/v1", tags=["operational-intents"], responses=error_responses(*AUTH_ERRORS))
INTENT_ERRORS = error_responses(404, 409, 422)


class _UnixClock(UtcClock):
    """UNIX seconds as they are (POST's time_base "unix")."""

    def __init__(self) -> None:
        self.offset_s = 0.0


def intent_geojson(body: dict[str, Any], intent: Intent) -> dict[str, Any]:
    """An intent's volumes as an RFC 7946 FeatureCollection: one Polygon a volume, its W84 bounds, its
    times (``t_start_s``, ``t_end_s`` on the request's clock; ``time_start``, ``time_end`` UTC) and the
    intent's own fields in ``properties``."""
    meta = {k: v for k, v in body.items() if k != "volumes"}
    features = []
    for k, (v4, vol) in enumerate(zip(body["volumes"], intent.volumes, strict=True)):
        v3, ring = v4["volume"], v4["volume"]["outline_polygon"]["vertices"]
        props = {"time_start": v4["time_start"]["value"], "time_end": v4["time_end"]["value"], "volume": k, **meta}
        lat, lng = [p["lat"] for p in ring], [p["lng"] for p in ring]
        lo, hi = v3["altitude_lower"]["value"], v3["altitude_upper"]["value"]
        features.append(volume_feature(lat, lng, lo, hi, vol.t_start_s, vol.t_end_s, AltitudeReference.WGS84, props))
    return feature_collection(features)


def intent_body(
    fc: Forecast, t_now_s: float, pos_now: Any, confidence: float, max_added_share: float, clock: UtcClock, services: ServicesDep
) -> tuple[dict[str, Any], Intent]:
    """The OperationalIntentOut fields of a forecast's intent (IntentError 422, NoReferenceError and GeoidUnknownError 409)."""
    ref = service_reference(services)  # before the work: 409 without a reference
    intent: Intent = forecast_intent(t_now_s, pos_now, fc.t_s, fc.pos_m, fc.half_width_m, fc.level, confidence, max_added_share, fc.intent)
    volumes = to_volume4d(intent.volumes, ref, clock)
    return {
        "volumes": [json.loads(json.dumps(v)) for v in volumes],
        "confidence": confidence,
        "interval_level": fc.level,
        "scale": confidence_scale(confidence, float(fc.level or 0.0), fc.intent),
        "horizon_s": float(fc.t_s[-1] - t_now_s),
        "t_now_s": t_now_s,
        "model": fc.model,
        "intent": fc.intent.value,
        "status": fc.status.value,
        "slices": intent.slices,
        "tube_area_m2": intent.tube_area_m2,
        "added_area_m2": intent.added_area_m2,
        "tube_m3s": intent.tube_m3s,
        "added_m3s": intent.added_m3s,
        "added_m3s_share": intent.added_share,
        "max_added_share": intent.max_added_share,
    }, intent


@router.get(
    "/vehicles/{vehicle_id}/operational-intent",
    response_model=OperationalIntentOut,
    responses={**INTENT_ERRORS, **GEOJSON_RESPONSES},
    summary="an F3548 operational intent drawn from a live vehicle's forecast at a confidence",
)
async def vehicle_intent(
    vehicle_id: str,
    services: ServicesDep,
    _: ReadPrincipal,
    geojson: GeoJSONWanted,
    confidence: float = Query(0.95, ge=MIN_CONFIDENCE, le=MAX_CONFIDENCE, allow_inf_nan=False),
    horizon_s: float = Query(60.0, gt=0, allow_inf_nan=False),
    step_s: float = Query(1.0, gt=0, allow_inf_nan=False),
    max_added_share: float = Query(DEFAULT_MAX_ADDED_SHARE, ge=0.0, le=10.0, allow_inf_nan=False),
) -> Response:
    service_reference(services)  # 409 before a forecast is spent
    v, inp, fc = await live_forecast(services, vehicle_id, horizon_s, step_s)
    body, intent = intent_body(fc, float(inp.t_s[-1]), inp.pos_m[-1], confidence, max_added_share, UtcClock(services.clock), services)
    body["vehicle_id"] = v.uid
    return geojson_response(intent_geojson(body, intent)) if geojson else json_response(body)


@router.post(
    "/operational-intents",
    response_model=OperationalIntentOut,
    responses={**INTENT_ERRORS, **error_responses(*JSON_BODY_ERRORS), **GEOJSON_RESPONSES},
    summary="an F3548 operational intent drawn from a submitted history, plan and vehicle type",
)
async def post_intent(req: OperationalIntentRequest, services: ServicesDep, _: ReadPrincipal, geojson: GeoJSONWanted) -> Response:
    service_reference(services)
    forecast_limits([req], services.settings, "single")
    enu_req, _ = forecast_request_to_enu(services, req)  # a WGS-84 request (frame "wgs84") to the service's frame
    inp = to_input(enu_req)
    validate_input(inp, services.settings.max_horizon_s)
    spec = services.engine.resolve_spec(req.vehicle_type, req.version)
    try:
        [fc] = await services.batcher.submit(spec, [inp])
    except OverloadedError:
        services.metrics.rejected.labels("overload").inc()
        raise
    clock = _UnixClock() if req.time_base == "unix" else UtcClock(services.clock)
    body, intent = intent_body(fc, float(inp.t_s[-1]), inp.pos_m[-1], req.confidence, req.max_added_share, clock, services)
    body["vehicle_id"] = None
    return geojson_response(intent_geojson(body, intent)) if geojson else json_response(body)


@router.put(
    "/vehicles/{vehicle_id}/operational-intent",
    response_model=OperationalIntentPutOut,
    responses={**INTENT_ERRORS, **error_responses(*JSON_BODY_ERRORS)},
    summary="declare the volumes (F3548 Volume4D) a live vehicle will stay in: its conformance is checked against them",
)
async def put_intent(vehicle_id: str, req: OperationalIntentPut, services: ServicesDep, _: WritePrincipal) -> OperationalIntentPutOut:
    ref = service_reference(services)
    parsed = [ImplicitDict.parse(vol.model_dump(mode="json", exclude_none=True), Volume4D) for vol in req.volumes]
    volumes = from_volume4d(parsed, ref, UtcClock(services.clock))  # 422 naming the volume's field (the body first, as its schema is)
    v = find_vehicle(services, vehicle_id)
    declared = await services.intents.aput(v.uid, volumes, services.clock())
    t0, t1 = time_span_s(declared.volumes)
    return OperationalIntentPutOut(id=v.uid, volumes=len(volumes), t_start_s=t0, t_end_s=t1)


@router.delete("/vehicles/{vehicle_id}/operational-intent", status_code=204, responses=INTENT_ERRORS, summary="forget the vehicle's declared volumes")
async def delete_intent(vehicle_id: str, services: ServicesDep, _: WritePrincipal) -> None:
    v = find_vehicle(services, vehicle_id)
    if not await services.intents.adelete(v.uid):
        raise HTTPException(404, detail=f"vehicle {v.uid!r} has no declared operational intent")
