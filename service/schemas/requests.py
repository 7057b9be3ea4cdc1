"""Request bodies. Every number is finite and bounded, every list length-limited; a violation is a
422 naming the field (FastAPI's validation error, reshaped in :mod:`service.app`).

The OpenAPI schema says every rule JSON Schema can say (bounds, lengths, distinct times, one kind of
plan, the settings' limits through :func:`schema_with_settings`); the cross-field rules it cannot say
(equal lengths, increasing times, step within horizon) are in the descriptions."""

from __future__ import annotations

from itertools import pairwise
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1e7, le=1e7)]
Time = Annotated[float, Field(allow_inf_nan=False, ge=-1e10, le=1e10)]
Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
HalfWidth3 = Annotated[list[Annotated[float, Field(allow_inf_nan=False, ge=0, le=1e7)]], Field(min_length=3, max_length=3)]
MAX_POINTS = 20_000
MAX_OUTPUT_POINTS = 10_000  # horizon_s / step_s (service.forecast.validate_input)
DISTINCT = {"uniqueItems": True}  # times increase, so they are distinct: the part of "increasing" JSON Schema can say


MIN_STEP_S = 1e-3  # time stamps closer than this (1 kHz) are not telemetry: rejected, not divided by


def _increasing(values: list[float]) -> bool:
    """Strictly increasing by at least MIN_STEP_S a step."""
    return all(b - a >= MIN_STEP_S for a, b in pairwise(values))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class History(_Strict):
    """The vehicle's recent past: times (s, increasing), positions and setpoints (ENU m), optional
    wind (ENU m/s) and yaw setpoints (rad, ENU). Every list has one entry per time; ``t_s`` increases
    by at least 0.001 s a step."""

    t_s: Annotated[list[Time], Field(min_length=1, max_length=MAX_POINTS, json_schema_extra=DISTINCT, description="increasing by at least 0.001 s a step")]
    positions_m: Annotated[list[Vec3], Field(min_length=1, max_length=MAX_POINTS)]
    setpoints_m: Annotated[list[Vec3], Field(min_length=1, max_length=MAX_POINTS)]
    wind_m_s: Annotated[list[Vec3], Field(max_length=MAX_POINTS)] | None = None
    yaw_setpoints_rad: Annotated[list[Annotated[float, Field(allow_inf_nan=False, ge=-10, le=10)]], Field(max_length=MAX_POINTS)] | None = None

    @model_validator(mode="after")
    def _lengths(self) -> History:
        n = len(self.t_s)
        for name in ("positions_m", "setpoints_m", "wind_m_s", "yaw_setpoints_rad"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} has {len(value)} entries, t_s has {n}")
        if not _increasing(self.t_s):
            raise ValueError(f"t_s must increase by at least {MIN_STEP_S:g} s a step")
        return self


class Waypoint(_Strict):
    """A 4-D waypoint: where (ENU m) and when (s, same clock as the history)."""

    t_s: Time
    position_m: Vec3
    yaw_rad: Annotated[float, Field(allow_inf_nan=False, ge=-10, le=10)] | None = None


class SpeedWaypoint(_Strict):
    """A waypoint reached at a speed: the service times it along the path."""

    position_m: Vec3
    speed_m_s: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100)]


class Plan(_Strict):
    """Setpoints ahead: time-stamped waypoints, or waypoints with speeds (times derived); exactly one
    of the two. Waypoint times increase and start after the history's last time."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "oneOf": [
                {"required": ["waypoints"], "properties": {"waypoints": {"type": "array"}}},
                {"required": ["speed_waypoints"], "properties": {"speed_waypoints": {"type": "array"}}},
            ]
        },
    )

    waypoints: Annotated[list[Waypoint], Field(max_length=MAX_POINTS)] | None = None
    speed_waypoints: Annotated[list[SpeedWaypoint], Field(max_length=MAX_POINTS)] | None = None

    @model_validator(mode="after")
    def _one(self) -> Plan:
        if (self.waypoints is None) == (self.speed_waypoints is None):
            raise ValueError("give exactly one of waypoints and speed_waypoints")
        return self


class ForecastRequest(_Strict):
    """One vehicle's forecast: ``step_s`` at most ``horizon_s``, and at most 10,000 output points
    (``horizon_s / step_s``); ``horizon_s`` at most the service's ``max_horizon_s``."""

    vehicle_type: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")]
    version: Annotated[int, Field(ge=1, le=1_000_000)] | None = None
    history: History
    plan: Plan | None = None
    horizon_s: Annotated[float, Field(allow_inf_nan=False, gt=0)] = 60.0
    step_s: Annotated[float, Field(allow_inf_nan=False, gt=0)] = 1.0


class BatchForecastRequest(_Strict):
    vehicles: Annotated[list[ForecastRequest], Field(min_length=1, max_length=1000)]


class PlanRequest(_Strict):
    """PUT /v1/vehicles/{id}/plan: time-stamped 4-D waypoints on the service clock."""

    waypoints: Annotated[list[Waypoint], Field(min_length=1, max_length=MAX_POINTS, description="t_s increasing by at least 0.001 s a step")]

    @model_validator(mode="after")
    def _times_increase(self) -> PlanRequest:
        t = [w.t_s for w in self.waypoints]
        if not _increasing(t):
            raise ValueError(f"waypoints: t_s must increase by at least {MIN_STEP_S:g} s a step")
        return self


class TrajectoryIn(_Strict):
    """A submitted trajectory for POST /v1/conflicts/check: positions at common times (one per
    ``t_s`` of the request, and so the half-widths); ids unique within the request."""

    id: Annotated[str, Field(min_length=1, max_length=128)]
    positions_m: Annotated[list[Vec3], Field(min_length=2, max_length=MAX_POINTS)]
    half_width_m: Annotated[list[HalfWidth3], Field(max_length=MAX_POINTS)] | None = None
    vehicle_type: str | None = None


class ConflictCheckRequest(_Strict):
    """Trajectories at common times: ``t_s`` increasing, every trajectory one position per time,
    trajectory ids unique."""

    t_s: Annotated[list[Time], Field(min_length=2, max_length=MAX_POINTS, json_schema_extra=DISTINCT, description="increasing by at least 0.001 s a step")]
    trajectories: Annotated[list[TrajectoryIn], Field(min_length=2, max_length=10_000)]
    h_sep_m: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100_000)] = 50.0
    v_sep_m: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100_000)] = 15.0
    uncertainty: bool = False

    @model_validator(mode="after")
    def _shapes(self) -> ConflictCheckRequest:
        n = len(self.t_s)
        if not _increasing(self.t_s):
            raise ValueError(f"t_s must increase by at least {MIN_STEP_S:g} s a step")
        for tr in self.trajectories:
            if len(tr.positions_m) != n:
                raise ValueError(f"trajectory {tr.id!r}: {len(tr.positions_m)} positions, t_s has {n}")
            if tr.half_width_m is not None and len(tr.half_width_m) != n:
                raise ValueError(f"trajectory {tr.id!r}: {len(tr.half_width_m)} half-widths, t_s has {n}")
        if len({tr.id for tr in self.trajectories}) != len(self.trajectories):
            raise ValueError("trajectory ids must be unique")
        return self


class ActivateRequest(_Strict):
    version: Annotated[int, Field(ge=1, le=1_000_000)]


def schema_with_settings(spec: dict[str, Any], max_horizon_s: float, max_vehicles_per_request: int) -> dict[str, Any]:
    """The OpenAPI spec with the limits that are settings (the routes enforce them) in its schemas."""
    schemas = spec.get("components", {}).get("schemas", {})
    horizon = schemas.get("ForecastRequest", {}).get("properties", {}).get("horizon_s")
    if horizon is not None:
        horizon["maximum"] = max_horizon_s
    step = schemas.get("ForecastRequest", {}).get("properties", {}).get("step_s")
    if step is not None:  # step_s <= horizon_s <= max_horizon_s
        step["maximum"] = max_horizon_s
    vehicles = schemas.get("BatchForecastRequest", {}).get("properties", {}).get("vehicles")
    if vehicles is not None:
        vehicles["maxItems"] = min(int(vehicles.get("maxItems", max_vehicles_per_request)), max_vehicles_per_request)
    return spec
