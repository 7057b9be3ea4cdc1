"""GET /v1/conformance: every live vehicle with a declared intent, conforming to it or not, as the
last live cycle found it (:mod:`service.utm.conformance`)."""

from __future__ import annotations

import math

from fastapi import APIRouter

from service.deps import ReadPrincipal, ServicesDep
from service.schemas.responses import AUTH_ERRORS, error_responses
from service.schemas.utm import ConformanceList, conformance_out
from service.utm.conformance import ConformancePolicy

router = APIRouter(prefix="/v1/conformance", tags=["conformance"], responses=error_responses(*AUTH_ERRORS))


@router.get("", response_model=ConformanceList, summary="live vehicles' conformance to their declared intents")
async def list_conformance(services: ServicesDep, _: ReadPrincipal) -> ConformanceList:
    cycle = services.last_cycle
    monitor = services.live.conformance if services.live is not None else None
    policy = monitor.policy if monitor is not None else ConformancePolicy()
    t = cycle.snapshot.t_s
    statuses = sorted(cycle.conformance.values(), key=lambda s: s.uid)
    return ConformanceList(t_s=t if math.isfinite(t) else None, lookahead_s=policy.lookahead_s, vehicles=[conformance_out(s.as_dict()) for s in statuses])
