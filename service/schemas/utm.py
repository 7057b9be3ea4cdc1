"""Request and response bodies of the operational intent and conformance routes.

The F3548-21 volumes a client submits are validated here into pydantic models of the same shape as
the standard's ``Volume4D`` (``uas_standards.astm.f3548.v21.api``): latitudes and longitudes in range,
polygons of 3 or more vertices that do not cross themselves, altitudes in metres above the WGS-84
ellipsoid (``"W84"``, the only reference F3548 allows), both times in RFC 3339 with a time zone and
the end after the start. A violation is a 422 naming the field."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, model_validator

from service.schemas.requests import ForecastRequest
from service.utm.volumes import polygon_problem

MAX_VOLUMES = 1000
MAX_VERTICES = 1000
Confidence = Annotated[float, Field(allow_inf_nan=False, ge=0.5, le=0.999, description="the share of the forecast tube's positions inside, per time")]
AddedShare = Annotated[
    float,
    Field(allow_inf_nan=False, ge=0.0, le=10.0, description="merge time slices while the volume reserves at most this much more space-time than they do"),
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LatLngPoint(_Strict):
    lat: Annotated[float, Field(allow_inf_nan=False, ge=-90.0, le=90.0, description="WGS-84 latitude, degrees")]
    lng: Annotated[float, Field(allow_inf_nan=False, ge=-180.0, le=180.0, description="WGS-84 longitude, degrees")]


class Polygon(_Strict):
    """At least 3 vertices, none repeated (the last is not the first again), edges that do not cross."""

    vertices: Annotated[list[LatLngPoint], Field(min_length=3, max_length=MAX_VERTICES)]

    @model_validator(mode="after")
    def _simple(self) -> Polygon:
        why = polygon_problem(np.array([[p.lng, p.lat] for p in self.vertices]))
        if why is not None:
            raise ValueError(f"vertices: {why}")
        return self


class Radius(_Strict):
    value: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1e6)]
    units: Literal["M"] = "M"


class Circle(_Strict):
    center: LatLngPoint
    radius: Radius


class Altitude(_Strict):
    value: Annotated[float, Field(allow_inf_nan=False, ge=-8000.0, le=100_000.0)]
    reference: Literal["W84"] = Field("W84", description="height above the WGS-84 ellipsoid: the only reference F3548 allows, and the one trajcast converts")
    units: Literal["M"] = "M"


class Time(_Strict):
    value: AwareDatetime = Field(description="RFC 3339 with a time zone (F3548: Z)")
    format: Literal["RFC3339"] = "RFC3339"


class Volume3D(_Strict):
    """Exactly one outline (a polygon or a circle), between two altitudes (both required: an
    operational intent's volumes have them)."""

    outline_polygon: Polygon | None = None
    outline_circle: Circle | None = None
    altitude_lower: Altitude
    altitude_upper: Altitude

    @model_validator(mode="after")
    def _shape(self) -> Volume3D:
        if (self.outline_polygon is None) == (self.outline_circle is None):
            raise ValueError("give exactly one of outline_polygon and outline_circle")
        if self.altitude_lower.value > self.altitude_upper.value:
            raise ValueError(f"altitude_lower ({self.altitude_lower.value:g} m) is above altitude_upper ({self.altitude_upper.value:g} m)")
        return self


class Volume4D(_Strict):
    """A Volume3D over a time span: both times required, the end after the start."""

    volume: Volume3D
    time_start: Time
    time_end: Time

    @model_validator(mode="after")
    def _times(self) -> Volume4D:
        if self.time_end.value <= self.time_start.value:
            raise ValueError(f"time_end ({self.time_end.value.isoformat()}) is not after time_start ({self.time_start.value.isoformat()})")
        return self


class OperationalIntentPut(_Strict):
    """PUT /v1/vehicles/{id}/operational-intent: the volumes the vehicle will stay in (F3548 Volume4D)."""

    volumes: Annotated[list[Volume4D], Field(min_length=1, max_length=MAX_VOLUMES)]


class OperationalIntentRequest(ForecastRequest):
    """POST /v1/operational-intents: a forecast request (history, plan, vehicle type, horizon, step;
    positions in its ``frame``, as POST /v1/forecasts takes them) with the intent's confidence.
    ``time_base`` says what the times are: UNIX seconds (UTC) or the service clock."""

    confidence: Confidence = 0.95
    max_added_share: AddedShare = 0.25
    time_base: Literal["unix", "service"] = Field("unix", description="unix: history and plan times are UNIX epoch seconds (UTC); service: the service clock")


# ---------------------------------------------------------------------------------------- responses


class OperationalIntentOut(BaseModel):
    """An operational intent drawn from a forecast: F3548-21 Volume4D and what trajcast knows of them."""

    volumes: list[Volume4D] = Field(description="F3548-21 Volume4D (uas-standards v21), WGS-84 ellipsoid heights, RFC 3339 UTC times")
    vehicle_id: str | None = Field(None, description="the live vehicle (GET), null for a submitted history (POST)")
    confidence: float
    interval_level: float = Field(description="the level the forecast's interval is calibrated at")
    scale: float = Field(description="the factor on the calibrated interval that gives the confidence")
    horizon_s: float
    t_now_s: float = Field(description="the forecast's now, on the request's clock")
    model: str
    intent: str = Field(description="where the forecast's setpoints came from (declared_plan, mission, setpoints, none)")
    status: str = Field(description="the forecast's status (model, outside_envelope, fallback)")
    slices: int = Field(description="time slices of the tube before merging")
    tube_area_m2: float
    added_area_m2: float = Field(description="the area the merged volumes add beyond the union of the slices they replace")
    tube_m3s: float = Field(description="the tube's own space-time (area x height x duration of its slices)")
    added_m3s: float = Field(description="what the volumes reserve beyond it")
    added_m3s_share: float
    max_added_share: float


class OperationalIntentPutOut(BaseModel):
    id: str
    volumes: int
    t_start_s: float = Field(description="service clock")
    t_end_s: float


class ConformanceOut(BaseModel):
    id: str
    source: Literal["operational_intent", "plan", "mission"] = Field(description="what the vehicle declared: submitted volumes, its REST plan, or its mission")
    state: Literal["conforming", "predicted_nonconforming", "nonconforming"]
    since_s: float | None = Field(description="when the current state was entered (service clock)")
    distance_m: float | None = Field(description="signed distance to the volumes active now: > 0 outside, < 0 inside; null: none is active")
    distance_outside_m: float | None = Field(description="how far outside every volume in space, whatever the time")
    outside_since_s: float | None
    predicted_exit_s: float | None = Field(description="the first forecast time outside the volumes, within the look-ahead")
    warned_s: float | None = Field(description="when this episode's predicted_nonconforming was raised")
    warning_lead_s: float | None = Field(description="nonconforming after a warning: how long before it left it was warned")
    volumes: int
    reason: str


class ConformanceList(BaseModel):
    t_s: float | None = Field(description="the live cycle's time (service clock); null before the first")
    lookahead_s: float
    vehicles: list[ConformanceOut]


def conformance_out(d: dict[str, Any]) -> ConformanceOut:
    return ConformanceOut(id=d["uid"], **{k: v for k, v in d.items() if k != "uid"})


def utc_text(when: datetime) -> str:
    return when.isoformat().replace("+00:00", "Z")
