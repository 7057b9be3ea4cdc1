"""Model management: list the registry's vehicle types and versions, activate a version."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, Request

from models.finetune import Method
from models.registry import ArtifactInfo, parse_spec, validate_vehicle_type
from service.bridge.flightdb import list_flights, load_flight
from service.deps import AdminPrincipal, ReadPrincipal, ServicesDep
from service.forecast import UnknownModelError
from service.request_guards import UPLOAD_MEDIA_TYPES_KEY
from service.routers.jobs import job_out
from service.schemas.requests import ActivateRequest
from service.schemas.responses import AUTH_ERRORS, JSON_BODY_ERRORS, JobOut, ModelList, ModelVersionOut, error_responses
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import RegistryError, TrajcastError

router = APIRouter(prefix="/v1/models", tags=["models"], responses=error_responses(*AUTH_ERRORS))


def version_out(info: ArtifactInfo, active_spec: str | None) -> ModelVersionOut:
    meta = info.metadata or {}
    parent = meta.get("parent")
    return ModelVersionOut(
        vehicle_type=info.vehicle_type,
        version=info.version,
        family=str(meta.get("family", "?")),
        dt_s=float(meta.get("dt_s", 0.0)),
        active=info.spec == active_spec,
        created_utc=meta.get("created_utc"),
        parent=parent.get("spec") if isinstance(parent, dict) else (str(parent) if parent else None),
        metrics=meta.get("metrics") if isinstance(meta.get("metrics"), dict) else None,
        source=str(getattr(info, "source", "")),
    )


def _active(services: ServicesDep, vehicle_type: str) -> str | None:
    try:
        return services.engine.resolve_spec(vehicle_type)
    except UnknownModelError:
        return None


@router.get("", response_model=ModelList, summary="every vehicle type and version in the registry")
async def list_models(services: ServicesDep, _: ReadPrincipal) -> ModelList:
    infos = services.engine.registry.list()
    actives = {t: _active(services, t) for t in {i.vehicle_type for i in infos}}
    return ModelList(models=[version_out(i, actives[i.vehicle_type]) for i in infos], warnings=_warnings(services))


def _warnings(services: ServicesDep) -> list[str]:
    return [*services.engine.active.warnings, *services.jobs.warnings]


@router.get("/{vehicle_type}", response_model=ModelList, responses=error_responses(404, 422), summary="the versions of one vehicle type")
async def get_model(vehicle_type: str, services: ServicesDep, _: ReadPrincipal) -> ModelList:
    infos = services.engine.artifacts(vehicle_type)  # UnknownModelError: 404
    active = _active(services, vehicle_type)
    return ModelList(models=[version_out(i, active) for i in infos], warnings=_warnings(services))


@router.post(
    "/{vehicle_type}/activate",
    response_model=ModelVersionOut,
    responses=error_responses(*JSON_BODY_ERRORS, 404, 422),
    summary="serve forecasts of this type with this version",
)
async def activate(vehicle_type: str, req: ActivateRequest, services: ServicesDep, _: AdminPrincipal) -> ModelVersionOut:
    spec = services.engine.resolve_spec(vehicle_type, req.version)  # UnknownModelError: 404
    info = services.engine.model(spec).tm.info  # it must load before it serves (UnknownModelError: 404)
    assert info is not None  # loaded from the registry
    services.engine.active.set(info.vehicle_type, info.version)  # RegistryStorageError, 500: the disk, not the request; nothing changed
    return version_out(info, info.spec)


FORMATS = {"csv": ".csv", "ulg": ".ulg", "tlog": ".tlog", "bin": ".bin"}  # bin: ArduPilot DataFlash
UPLOAD_MEDIA_TYPES = ("application/octet-stream", "text/csv")  # not text/plain: a browser sends that cross-origin unasked


@router.post(
    "/{vehicle_type}/finetune",
    response_model=JobOut,
    status_code=202,
    responses=error_responses(404, 409, 413, 415, 422),
    summary="fine-tune a new version from a flight file or recorded flights",
    openapi_extra={UPLOAD_MEDIA_TYPES_KEY: list(UPLOAD_MEDIA_TYPES)},  # the body's Content-Type (service.request_guards)
)
async def finetune(
    vehicle_type: str,
    request: Request,
    services: ServicesDep,
    _: AdminPrincipal,
    base: str | None = Query(None, description="base model TYPE[@VERSION] (default: the active version of this type, else paper-quadrotor)"),
    format: str | None = Query(None, description="the uploaded body's format: csv, ulg, tlog or bin (ArduPilot DataFlash)"),
    flight_id: list[int] | None = Query(None, description="recorded flights to use instead of an upload (repeatable)"),
    activate: bool = Query(False, description="activate the new version once the job has succeeded (default: the served version stays)"),
    method: Method = Query(
        Method.CALIBRATED,
        description=(
            "calibrated (default): calibrate the physics on the flights and learn its correction; paper: fine-tune the base model. "
            "Either way the gate saves the best on held-out data"
        ),
    ),
) -> JobOut:
    try:
        validate_vehicle_type(vehicle_type)
    except RegistryError as err:  # 422
        err.in_field("vehicle_type")
        raise
    try:
        base_spec = services.engine.resolve_spec(*_split(base)) if base else _default_base(services, vehicle_type)
    except TrajcastError as err:  # UnknownModelError: 404
        err.in_field("base")
        raise
    if flight_id:
        db = services.settings.flights_db
        if db is None:
            raise HTTPException(409, detail="flight_id: this service records no flights (set flights_db)")
        try:
            known = {f.flight_id for f in list_flights(db)}
        except TrajcastError as err:  # FlightDatabaseError: 500
            err.in_field("flight_id")
            raise
        missing = [i for i in flight_id if i not in known]
        if missing:
            raise HTTPException(404, detail=f"flight_id: unknown recorded flight {missing[0]}")
        ids = list(flight_id)
        job = await services.jobs.submit_flights(vehicle_type, base_spec, lambda: [load_flight(db, i) for i in ids], activate=activate, method=method)
        return job_out(job)
    if format not in FORMATS:
        raise HTTPException(422, detail="format: give csv, ulg, tlog or bin for the uploaded body (or flight_id for recorded flights)")
    body = await request.body()
    if not body:
        raise HTTPException(422, detail="body: the flight file is empty")
    job = await services.jobs.submit_file(vehicle_type, base_spec, body, FORMATS[format], activate=activate, method=method)
    return job_out(job)


def _split(spec: str) -> tuple[str, int | None]:
    try:
        return parse_spec(spec)
    except RegistryError as err:
        raise UnknownModelError(str(err)) from err


def _default_base(services: ServicesDep, vehicle_type: str) -> str:
    try:
        return services.engine.resolve_spec(vehicle_type)
    except UnknownModelError:
        return services.engine.resolve_spec(DEFAULT_VEHICLE_TYPE)
