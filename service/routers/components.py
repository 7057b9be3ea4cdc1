"""MAVLink components that are not vehicles: ground stations, companion computers, gimbals, cameras.

They are heard and counted, never listed as vehicles or forecast (service.bridge.components)."""

from __future__ import annotations

from fastapi import APIRouter

from service.bridge.components import ComponentInfo
from service.deps import ReadPrincipal, ServicesDep
from service.schemas.responses import AUTH_ERRORS, ComponentList, ComponentOut, error_responses

router = APIRouter(prefix="/v1/components", tags=["components"], responses=error_responses(*AUTH_ERRORS))


def component_out(c: ComponentInfo) -> ComponentOut:
    return ComponentOut(
        id=c.uid,
        sysid=c.sysid,
        compid=c.compid,
        address=c.address,
        kind=c.kind.value,
        mav_type=c.mav_type,
        autopilot=c.autopilot,
        last_heartbeat_age_s=c.last_heartbeat_age_s,
        messages=c.messages,
    )


@router.get("", response_model=ComponentList, summary="MAVLink components heard that are not vehicles")
async def list_components(services: ServicesDep, _: ReadPrincipal) -> ComponentList:
    if services.bridge is None:
        return ComponentList(components=[])
    return ComponentList(components=[component_out(c) for c in services.bridge.components()])
