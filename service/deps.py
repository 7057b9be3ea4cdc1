"""FastAPI dependencies as ``Annotated`` aliases: the routes declare what they need, nothing more."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Query, Request

from service.auth import Principal, Scope, require
from service.state import Services
from service.utm.geojson import OutputFormat, wants_geojson
from service.utm.reference import Frame
from sim.frames import AltitudeReference


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]
ReadPrincipal = Annotated[Principal, Depends(require(Scope.READ))]
WritePrincipal = Annotated[Principal, Depends(require(Scope.WRITE))]
AdminPrincipal = Annotated[Principal, Depends(require(Scope.ADMIN))]

# Where a route answers with positions: the frame, and with frame wgs84 the altitude reference.
FrameQuery = Annotated[Frame, Query(description="enu: metres of the service's ENU frame; wgs84: [lat_deg, lng_deg, alt_m]")]
AltReferenceQuery = Annotated[
    AltitudeReference, Query(description="with frame wgs84: what altitudes are measured from (wgs84: the ellipsoid, as F3548; amsl: mean sea level)")
]


def geojson_wanted(
    accept: Annotated[str | None, Header(include_in_schema=False)] = None,
    fmt: Annotated[
        OutputFormat | None,
        Query(alias="format", description="json (the default) or geojson: RFC 7946 (application/geo+json), as Accept: application/geo+json asks"),
    ] = None,
) -> bool:
    """Whether the route answers in GeoJSON: ``format`` decides, else the Accept header (service.utm.geojson.wants_geojson)."""
    return wants_geojson(accept, None if fmt is None else fmt.value)


GeoJSONWanted = Annotated[bool, Depends(geojson_wanted)]
