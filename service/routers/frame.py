"""GET /v1/frame: the service's geodetic reference, and single-point conversions through it (the
web view's cursor read-out, a UTM client checking its own conversion)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from service.deps import AltReferenceQuery, ReadPrincipal, ServicesDep
from service.schemas.responses import AUTH_ERRORS, EnuPointOut, FrameOut, GeoPointOut, error_responses
from service.utm.reference import NoReferenceError, check_altitude_reference, service_reference
from sim.frames import AltitudeReference

router = APIRouter(prefix="/v1/frame", tags=["frame"], responses=error_responses(*AUTH_ERRORS))

Metres = Annotated[float, Query(allow_inf_nan=False, ge=-1e7, le=1e7)]


@router.get("", response_model=FrameOut, summary="the service's geodetic reference (the origin of its ENU frame)")
async def get_frame(services: ServicesDep, _: ReadPrincipal) -> FrameOut:
    try:
        ref = service_reference(services)
    except NoReferenceError as err:
        return FrameOut(known=False, reason=str(err), altitude_references=[])
    refs = [AltitudeReference.AMSL.value] + ([AltitudeReference.WGS84.value] if ref.geoid_undulation_m is not None else [])
    return FrameOut(
        known=True,
        lat_deg=ref.lat_deg,
        lng_deg=ref.lon_deg,
        alt_amsl_m=ref.alt_amsl_m,
        alt_wgs84_m=ref.alt_wgs84_m,
        geoid_undulation_m=ref.geoid_undulation_m,
        geoid_source=ref.geoid_source,
        altitude_references=refs,
    )


@router.get("/geodetic", response_model=GeoPointOut, responses=error_responses(409, 422), summary="one ENU point in WGS-84")
async def to_geodetic(
    services: ServicesDep, _: ReadPrincipal, east_m: Metres, north_m: Metres, up_m: Metres = 0.0, alt_reference: AltReferenceQuery = AltitudeReference.WGS84
) -> GeoPointOut:
    ref = service_reference(services)  # 409 without one
    check_altitude_reference(ref, alt_reference, "alt_reference")
    lat, lon, alt = ref.to_geodetic([east_m, north_m, up_m], alt_reference)
    return GeoPointOut(lat_deg=float(lat), lng_deg=float(lon), alt_m=float(alt), alt_reference=alt_reference.value)


@router.get("/enu", response_model=EnuPointOut, responses=error_responses(409, 422), summary="one WGS-84 point in the ENU frame")
async def to_enu(
    services: ServicesDep,
    _: ReadPrincipal,
    lat_deg: Annotated[float, Query(allow_inf_nan=False, ge=-90, le=90)],
    lng_deg: Annotated[float, Query(allow_inf_nan=False, ge=-180, le=180)],
    alt_m: Annotated[float, Query(allow_inf_nan=False, ge=-1e4, le=1e5)] = 0.0,
    alt_reference: AltReferenceQuery = AltitudeReference.WGS84,
) -> EnuPointOut:
    ref = service_reference(services)
    check_altitude_reference(ref, alt_reference, "alt_reference")
    return EnuPointOut(position_enu_m=[float(c) for c in ref.to_enu_m(lat_deg, lng_deg, alt_m, alt_reference)])
