"""Live vehicles from the MAVLink bridge: list, one, declared plan, live forecast.

Every vehicle has a ``state``: ``invalid`` (with ``invalid_reason``) when its data cannot be
forecast (:func:`service.live.checks.check_vehicle`, or the last live cycle said so); its live forecast is
then 409 with the reason, as is a forecast whose input or output is not plausible."""

from __future__ import annotations

import logging
import math

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from numpy.typing import NDArray

from service.bridge.components import enum_name
from service.bridge.missions import AMSL_FRAMES, RELATIVE_ALT_FRAMES, VehicleMission
from service.bridge.view import VehicleInfo
from service.deps import AltReferenceQuery, FrameQuery, GeoJSONWanted, ReadPrincipal, ServicesDep, WritePrincipal
from service.forecast import Forecast, ForecastInput, OverloadedError, validate_input
from service.live.checks import VehicleState, check_forecast, check_input, check_vehicle
from service.live.forecasts import forecast_input
from service.live.plans import DeclaredPlan
from service.schemas.geojson import GEOJSON_RESPONSES, geojson_response
from service.schemas.requests import PlanRequest
from service.schemas.responses import (
    AUTH_ERRORS,
    JSON_BODY_ERRORS,
    ForecastOut,
    GeoPointOut,
    MissionItemOut,
    MissionOut,
    PlanOut,
    VehicleList,
    VehicleOut,
    error_responses,
)
from service.utm.edge import edge_frame, forecast_body_to_geo, plan_request_to_enu
from service.utm.geojson_views import forecasts_geojson, vehicles_geojson
from service.utm.reference import Frame
from sim.frames import AltitudeReference
from trajcast.errors import UnknownVehicleError

log = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/vehicles", tags=["vehicles"], responses=error_responses(*AUTH_ERRORS))
ONE_VEHICLE_ERRORS = error_responses(404, 409, 422)  # find_vehicle


def invalid_reason(services: ServicesDep, v: VehicleInfo) -> str | None:
    """Why a vehicle cannot be forecast (its current state, or the last live cycle's verdict), or None."""
    why = check_vehicle(v, services.settings.live_limits())
    if why is None and services.live is not None:
        why = services.last_cycle.snapshot.errors.get(v.uid)
    return why


def conformance_of(services: ServicesDep, v: VehicleInfo) -> str | None:
    """The vehicle's conformance state in the last live cycle (None: no declared intent)."""
    status = services.last_cycle.conformance.get(v.uid)
    return None if status is None else status.state.value


def vehicle_out(v: VehicleInfo, has_plan: bool, reason: str | None = None, conformance: str | None = None) -> VehicleOut:
    def vec(x: tuple[float, float, float] | None) -> list[float] | None:
        return None if x is None or not all(np.isfinite(x)) else [float(c) for c in x]

    return VehicleOut(
        id=v.uid,
        sysid=v.sysid,
        compid=v.compid,
        address=v.address,
        vehicle_type=v.vehicle_type,
        link_state=v.link_state.value,
        armed=v.armed,
        mode=v.mode,
        landed_state=v.landed_state.name.lower(),
        position_enu_m=vec(v.position_enu_m),
        velocity_enu_m_s=vec(v.velocity_enu_m_s),
        setpoint_enu_m=vec(v.setpoint_enu_m) if v.setpoint_enu_m is not None and np.all(np.isfinite(v.setpoint_enu_m)) else None,
        wind_enu_m_s=vec(v.wind_enu_m_s),
        data_age_s=v.data_age_s,
        last_heartbeat_age_s=v.last_heartbeat_age_s,
        has_plan=has_plan,
        state=(VehicleState.INVALID if reason is not None else VehicleState.NO_POSITION if v.position_enu_m is None else VehicleState.OK).value,
        invalid_reason=reason,
        no_position_reason=v.position_reason,
        rejected=dict(v.rejected),
        conformance=conformance,
    )


def mission_out(uid: str, m: VehicleMission, enu: NDArray[np.float64]) -> MissionOut:
    def num(x: float) -> float | None:
        return None if not math.isfinite(x) else float(x)

    items = []
    for it, p in zip(m.items, enu, strict=True):
        ref = "above_home" if it.frame in RELATIVE_ALT_FRAMES else "amsl" if it.frame in AMSL_FRAMES else "above_terrain" if it.is_global else "local_down"
        items.append(
            MissionItemOut(
                seq=it.seq,
                command=enum_name("MAV_CMD", it.command),
                frame=enum_name("MAV_FRAME", it.frame),
                lat_deg=it.x if it.is_global else None,
                lng_deg=it.y if it.is_global else None,
                alt_m=num(it.z),
                alt_reference=ref,
                position_enu_m=[float(c) for c in p] if np.all(np.isfinite(p)) else None,
                params=[num(it.param1), num(it.param2), num(it.param3), num(it.param4)],
            )
        )
    return MissionOut(id=uid, state=m.state.value, reason=m.reason, current_seq=m.current_seq, items=items)


def find_vehicle(services: ServicesDep, vehicle_id: str) -> VehicleInfo:
    """By id ("sysid:compid@host:port"), or by a bare system id when it names one vehicle."""
    if services.bridge is None:
        raise HTTPException(404, detail=f"vehicle {vehicle_id!r}: no MAVLink bridge is running")
    try:
        return services.vehicle(vehicle_id)
    except UnknownVehicleError:
        if not vehicle_id.isdigit():
            raise
    matches = [v for v in services.vehicles() if v.sysid == int(vehicle_id)]
    if len(matches) > 1:
        raise HTTPException(409, detail=f"system id {vehicle_id} names {len(matches)} vehicles; use the full id")
    if not matches:
        raise UnknownVehicleError(f"unknown vehicle {vehicle_id!r}")
    return matches[0]


def in_frame(services: ServicesDep, out: list[VehicleOut], frame: Frame, alt_reference: AltitudeReference) -> list[VehicleOut]:
    """The vehicles with their positions and setpoints in ``frame`` (one conversion for all)."""
    if frame is Frame.ENU or not out:
        return out
    edge = edge_frame(services, alt_reference)  # NoReferenceError 409, AltitudeReferenceError 422
    nan3 = [math.nan] * 3
    enu = np.array([[*(o.position_enu_m or nan3), *(o.setpoint_enu_m or nan3)] for o in out], dtype=float).reshape(-1, 3)
    geo = edge.to_geo(enu).reshape(len(out), 2, 3)

    def point(g: NDArray[np.float64]) -> GeoPointOut | None:
        ok = bool(np.isfinite(g).all())
        return GeoPointOut(lat_deg=float(g[0]), lng_deg=float(g[1]), alt_m=float(g[2]), alt_reference=alt_reference.value) if ok else None

    return [
        o.model_copy(update={"position_geo": point(g[0]), "setpoint_geo": point(g[1]), "position_enu_m": None, "setpoint_enu_m": None})
        for o, g in zip(out, geo, strict=True)
    ]


@router.get("", response_model=VehicleList, responses={**error_responses(409, 422), **GEOJSON_RESPONSES}, summary="live vehicles from the bridge")
async def list_vehicles(
    services: ServicesDep,
    _: ReadPrincipal,
    geojson: GeoJSONWanted,
    frame: FrameQuery = Frame.ENU,
    alt_reference: AltReferenceQuery = AltitudeReference.WGS84,
) -> VehicleList | Response:
    vehicles = services.vehicles()
    if geojson:  # where each is now, and its track
        return geojson_response(vehicles_geojson(services, vehicles))
    out = [vehicle_out(v, services.plans.get(v.uid) is not None, invalid_reason(services, v), conformance_of(services, v)) for v in vehicles]
    return VehicleList(vehicles=in_frame(services, out, frame, alt_reference))


@router.get("/{vehicle_id}", response_model=VehicleOut, responses=ONE_VEHICLE_ERRORS, summary="one live vehicle")
async def get_vehicle(
    vehicle_id: str, services: ServicesDep, _: ReadPrincipal, frame: FrameQuery = Frame.ENU, alt_reference: AltReferenceQuery = AltitudeReference.WGS84
) -> VehicleOut:
    v = find_vehicle(services, vehicle_id)
    out = vehicle_out(v, services.plans.get(v.uid) is not None, invalid_reason(services, v), conformance_of(services, v))
    return in_frame(services, [out], frame, alt_reference)[0]


@router.get("/{vehicle_id}/mission", response_model=MissionOut, responses=ONE_VEHICLE_ERRORS, summary="the vehicle's mission, as the bridge downloaded it")
async def get_mission(vehicle_id: str, services: ServicesDep, _: ReadPrincipal) -> MissionOut:
    v = find_vehicle(services, vehicle_id)
    if services.bridge is None:
        raise HTTPException(404, detail="no MAVLink bridge is running")
    await services.track_in_bridge(v.uid)
    m, enu = services.bridge.mission_enu(v.uid)
    return mission_out(v.uid, m, enu)


@router.put(
    "/{vehicle_id}/plan",
    response_model=PlanOut,
    responses={**ONE_VEHICLE_ERRORS, **error_responses(*JSON_BODY_ERRORS)},
    summary="declare the vehicle's plan (time-stamped 4-D waypoints, service clock)",
)
async def put_plan(vehicle_id: str, req: PlanRequest, services: ServicesDep, _: WritePrincipal) -> PlanOut:
    v = find_vehicle(services, vehicle_id)
    req = plan_request_to_enu(services, req)  # frame wgs84: through the service's reference (409 without one)
    t = np.array([w.t_s for w in req.waypoints])
    pos = np.array([w.position_m for w in req.waypoints], dtype=float).reshape(-1, 3)
    yaw = np.array([w.yaw_rad for w in req.waypoints], dtype=float) if all(w.yaw_rad is not None for w in req.waypoints) else None
    await services.plans.aput(v.uid, DeclaredPlan(t, pos, yaw))  # shared: in Redis before the answer (503 when it cannot be)
    return PlanOut(id=v.uid, waypoints=len(req.waypoints), t_first_s=float(t[0]), t_last_s=float(t[-1]))


@router.delete("/{vehicle_id}/plan", status_code=204, responses=ONE_VEHICLE_ERRORS, summary="forget the vehicle's plan")
async def delete_plan(vehicle_id: str, services: ServicesDep, _: WritePrincipal) -> None:
    v = find_vehicle(services, vehicle_id)
    if not await services.plans.adelete(v.uid):
        raise HTTPException(404, detail=f"vehicle {v.uid!r} has no plan")


@router.get("/{vehicle_id}/forecast", response_model=ForecastOut, responses={**ONE_VEHICLE_ERRORS, **GEOJSON_RESPONSES}, summary="live forecast of one vehicle")
async def vehicle_forecast(
    vehicle_id: str,
    services: ServicesDep,
    _: ReadPrincipal,
    geojson: GeoJSONWanted,
    horizon_s: float = Query(60.0, gt=0, allow_inf_nan=False),
    step_s: float = Query(1.0, gt=0, allow_inf_nan=False),
    frame: FrameQuery = Frame.ENU,
    alt_reference: AltReferenceQuery = AltitudeReference.WGS84,
) -> Response:
    from service.routers.forecasts import forecast_body, json_response

    v, _, fc = await live_forecast(services, vehicle_id, horizon_s, step_s)
    body = forecast_body(v.vehicle_type, fc, 0.0)
    if frame is Frame.WGS84:
        body = forecast_body_to_geo(body, edge_frame(services, alt_reference))
    return geojson_response(forecasts_geojson(services, [body], live=True)) if geojson else json_response(body)


async def live_forecast(services: ServicesDep, vehicle_id: str, horizon_s: float, step_s: float) -> tuple[VehicleInfo, ForecastInput, Forecast]:
    """A live vehicle's forecast now, as GET /v1/vehicles/{id}/forecast makes it (HTTP 404, 409, 422, 503 as it says)."""
    v = find_vehicle(services, vehicle_id)
    if services.bridge is None:
        raise HTTPException(404, detail="no MAVLink bridge is running")
    await services.track_in_bridge(v.uid)  # a vehicle of a cell this replica does not mirror: its track read in
    try:
        v = services.bridge.vehicle(v.uid)
    except UnknownVehicleError as err:
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast here: Redis keeps none of its track") from err
    limits = services.settings.live_limits()
    why = invalid_reason(services, v)
    if why is not None:
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast: {why}")
    if v.position_enu_m is None:
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast: no position ({v.position_reason})")
    spec = services.engine.resolve_spec(v.vehicle_type)  # UnknownModelError: 404
    dt = services.engine.model(spec).tm.dt_s
    inp = forecast_input(services.bridge, v, services.plans.get(v.uid), horizon_s, step_s, dt)  # VehicleDataError: 409
    validate_input(inp, services.settings.max_horizon_s)  # ForecastError: 422
    why = check_input(inp, limits)
    if why is not None:
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast: {why}")
    try:
        [fc] = await services.batcher.submit(spec, [inp])
    except OverloadedError:  # 503 with Retry-After
        raise
    except Exception as err:  # one vehicle's data that breaks the model is that vehicle's problem: 409, never 500
        log.warning("vehicle %s: forecast failed: %r", v.uid, err)
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast: {type(err).__name__}: {err}") from err
    why = check_forecast(fc, inp, limits)
    if why is not None:
        raise HTTPException(409, detail=f"vehicle {v.uid!r} cannot be forecast: {why}")
    return v, inp, fc
