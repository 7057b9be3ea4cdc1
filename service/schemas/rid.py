"""The Remote ID view's response, ASTM F3411-22a's GetFlightsResponse, as its OpenAPI document
defines the fields (names, enums from ``uas-standards``, bounds and special values); the service
builds the objects with the ``uas-standards`` types (:mod:`service.utm.rid`) and these check and
document them."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field
from uas_standards.astm.f3411.v22a.api import (
    HorizontalAccuracy,
    RIDHeightReference,
    RIDOperationalStatus,
    SpeedAccuracy,
    UAType,
    VerticalAccuracy,
)


class TimeOut(BaseModel):
    value: str = Field(description="RFC 3339 date and time, UTC ('Z')")
    format: Literal["RFC3339"] = "RFC3339"


class RIDHeightOut(BaseModel):
    distance: float = Field(description="metres above the reference; -1000: unknown")
    reference: RIDHeightReference


class RIDAircraftPositionOut(BaseModel):
    lat: float = Field(ge=-90, le=90, description="degrees, WGS-84")
    lng: float = Field(ge=-180, le=180, description="degrees, WGS-84")
    alt: float = Field(ge=-1000, le=31767.5, description="metres above the WGS-84 ellipsoid; -1000: unknown (so while the geoid undulation is unknown)")
    accuracy_h: HorizontalAccuracy
    accuracy_v: VerticalAccuracy
    extrapolated: bool = False
    pressure_altitude: float = Field(-1000, ge=-1000, le=31767.5, description="metres; -1000: unknown")
    height: RIDHeightOut | None = None


class RIDAircraftStateOut(BaseModel):
    timestamp: TimeOut
    timestamp_accuracy: float = Field(ge=0, description="seconds, a 95 % bound")
    operational_status: RIDOperationalStatus | None = None
    position: RIDAircraftPositionOut
    track: float = Field(ge=0, le=361, description="degrees clockwise from true north, [0, 360); 361: unknown or not moving")
    speed: float = Field(ge=0, le=255, description="horizontal ground speed, m/s; 255: unknown")
    speed_accuracy: SpeedAccuracy
    vertical_speed: float = Field(ge=-62, le=63, description="m/s up; 63: unknown")


class RIDRecentAircraftPositionOut(BaseModel):
    time: TimeOut
    position: RIDAircraftPositionOut


class RIDFlightOut(BaseModel):
    id: str = Field(pattern=r"^[^\x00\t\r\n#%/:?@\[\\\]]+$", description="the vehicle's id, F3411's forbidden characters escaped as ~XX")
    aircraft_type: UAType
    current_state: RIDAircraftStateOut | None = None
    simulated: bool | None = None
    recent_positions: list[RIDRecentAircraftPositionOut] = Field(default_factory=list)


class GetFlightsOut(BaseModel):
    timestamp: TimeOut
    flights: list[RIDFlightOut] = Field(default_factory=list)
