"""Liveness, readiness and Prometheus metrics (no auth: probes and scrapers)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import PlainTextResponse

from service.deps import ServicesDep
from service.schemas.responses import HealthOut, error_responses
from trajcast import __version__

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthOut, summary="the process is up")
async def healthz(services: ServicesDep) -> HealthOut:
    auth = "on" if services.settings.auth else "OFF: every request is allowed (local demo only)"
    n = services.bridge.vehicle_count() if services.bridge is not None else 0  # a count, not every vehicle read
    if services.scale is not None:  # a replica's bridge holds its cells' vehicles: the picture's count (as of the last cycle)
        n = max(n, len(services.last_cycle.snapshot.vehicles))
    m = services.bridge.component_count() if services.bridge is not None else 0
    return HealthOut(status="ok", auth=auth, version=__version__, vehicles=n, components=m)


@router.get("/readyz", response_model=HealthOut, responses=error_responses(503), summary="ready to serve forecasts")
async def readyz(services: ServicesDep) -> HealthOut:
    if not services.ready:
        raise HTTPException(503, detail="starting: models loading")
    return await healthz(services)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
async def metrics(services: ServicesDep) -> Response:
    m = services.metrics
    if services.bridge is not None:
        m.update_bridge(services.bridge)
        for k, v in services.bridge.signing_counters().items():
            m.signing.labels(k).set(v)
        for state, n in services.bridge.link_state_counts().items():
            m.vehicles.labels(state.value).set(n)
    for state, n in (await services.jobs.counts()).items():
        m.jobs.labels(state).set(n)
    return Response(m.render(), media_type="text/plain; version=0.0.4")
