"""The Remote ID view: the live vehicles in an area as ASTM F3411-22a flights (service.utm.rid)."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Query

from service.deps import ReadPrincipal, ServicesDep
from service.schemas.responses import AUTH_ERRORS, error_responses
from service.schemas.rid import GetFlightsOut
from service.utm.area import MAX_DIAMETER_M, MAX_TEXT_CHARS, MAX_VERTICES, Area, AreaError, parse_polygon, parse_view
from service.utm.rid import MAX_RECENT_S, search_flights

router = APIRouter(prefix="/v1/rid", tags=["remote-id"], responses=error_responses(*AUTH_ERRORS))

AREA_LIMITS = f"at most {MAX_DIAMETER_M / 1000.0:g} km between two corners (413 beyond)"
NUMBERS = r"^[-+0-9.,eE ]*$"  # comma-separated decimal numbers


def requested_area(view: str | None, area: str | None) -> Area:
    """The one area of a request: ``view`` or ``area`` (AreaError naming the field otherwise)."""
    if view is not None and area is not None:
        raise AreaError("give view or area, not both", field="area")
    if view is not None:
        return parse_view(view)
    if area is not None:
        return parse_polygon(area)
    raise AreaError("required: a view (lat1,lng1,lat2,lng2) or an area (lat1,lng1,lat2,lng2,lat3,lng3,...)", field="view")


@router.get(
    "/flights",
    response_model=GetFlightsOut,
    response_model_exclude_unset=True,
    responses=error_responses(409, 413, 422),
    summary="the vehicles in flight in an area, as F3411-22a Remote ID flights (GetFlightsResponse)",
)
async def get_flights(
    services: ServicesDep,
    _: ReadPrincipal,
    view: str | None = Query(
        None,
        max_length=MAX_TEXT_CHARS,
        pattern=NUMBERS,
        description=f"F3411-22a's view: lat1,lng1,lat2,lng2, two opposite corners of a latitude/longitude box; {AREA_LIMITS}",
        examples=["47.3950,8.5420,47.4000,8.5500"],
    ),
    area: str | None = Query(
        None,
        max_length=MAX_TEXT_CHARS,
        pattern=NUMBERS,
        description=f"instead of view, F3411's polygon: lat1,lng1,lat2,lng2,lat3,lng3,... {MAX_VERTICES} vertices at most, "
        f"at least 3, not closed, edges not crossing; {AREA_LIMITS}",
    ),
    recent_positions_duration: float = Query(
        0.0, ge=0, le=MAX_RECENT_S, allow_inf_nan=False, description="seconds of recent positions to add to each flight (F3411: at most 60)"
    ),
) -> Any:
    where = requested_area(view, area)
    return await asyncio.to_thread(search_flights, services, where, recent_positions_duration)
