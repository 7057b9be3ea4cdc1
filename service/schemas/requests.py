"""Request bodies. Every number is finite and bounded, every list length-limited; a violation is a
422 naming the field (FastAPI's validation error, reshaped in :mod:`service.app`).

The OpenAPI schema says every rule JSON Schema can say (bounds, lengths, distinct times, one kind of
plan, the settings' limits through :func:`schema_with_settings`); the cross-field rules it cannot say
(equal lengths, increasing times, step within horizon) are in the descriptions."""

from __future__ import annotations

from itertools import pairwise
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.utm.reference import Frame
from sim.frames import AltitudeReference

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1e7, le=1e7)]
Time = Annotated[float, Field(allow_inf_nan=False, ge=-1e10, le=1e10)]
Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
# WGS-84 positions at the edge: [lat_deg, lng_deg, alt_m], the altitude per the request's alt_reference
Lat = Annotated[float, Field(allow_inf_nan=False, ge=-90, le=90, description="latitude, degrees (WGS-84)")]
Lng = Annotated[float, Field(allow_inf_nan=False, ge=-180, le=180, description="longitude, degrees (WGS-84)")]
Alt = Annotated[float, Field(allow_inf_nan=False, ge=-1e4, le=1e5, description="altitude, m, per alt_reference")]
GeoPosition = tuple[Lat, Lng, Alt]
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
    """The vehicle's recent past: times (s, increasing), positions and setpoints (ENU m, or with
    ``frame: wgs84`` the ``*_geo`` fields: [lat_deg, lng_deg, alt_m]), optional wind (ENU components,
    m/s) and yaw setpoints (rad, ENU). Every list has one entry per time; ``t_s`` increases by at least
    0.001 s a step."""

    t_s: Annotated[list[Time], Field(min_length=1, max_length=MAX_POINTS, json_schema_extra=DISTINCT, description="increasing by at least 0.001 s a step")]
    positions_m: Annotated[list[Vec3], Field(min_length=1, max_length=MAX_POINTS)] | None = None
    setpoints_m: Annotated[list[Vec3], Field(min_length=1, max_length=MAX_POINTS)] | None = None
    positions_geo: Annotated[list[GeoPosition], Field(min_length=1, max_length=MAX_POINTS)] | None = None
    setpoints_geo: Annotated[list[GeoPosition], Field(min_length=1, max_length=MAX_POINTS)] | None = None
    wind_m_s: Annotated[list[Vec3], Field(max_length=MAX_POINTS)] | None = None
    yaw_setpoints_rad: Annotated[list[Annotated[float, Field(allow_inf_nan=False, ge=-10, le=10)]], Field(max_length=MAX_POINTS)] | None = None

    @model_validator(mode="after")
    def _lengths(self) -> History:
        n = len(self.t_s)
        for enu, geo in (("positions_m", "positions_geo"), ("setpoints_m", "setpoints_geo")):
            if (getattr(self, enu) is None) == (getattr(self, geo) is None):
                raise ValueError(f"give exactly one of {enu} (frame enu) and {geo} (frame wgs84)")
        for name in ("positions_m", "setpoints_m", "positions_geo", "setpoints_geo", "wind_m_s", "yaw_setpoints_rad"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} has {len(value)} entries, t_s has {n}")
        if not _increasing(self.t_s):
            raise ValueError(f"t_s must increase by at least {MIN_STEP_S:g} s a step")
        return self


class _Placed(_Strict):
    """Where: ``position_m`` (ENU m) or, with ``frame: wgs84``, ``position_geo`` ([lat_deg, lng_deg, alt_m])."""

    position_m: Vec3 | None = None
    position_geo: GeoPosition | None = None

    @model_validator(mode="after")
    def _one_position(self) -> _Placed:
        if (self.position_m is None) == (self.position_geo is None):
            raise ValueError("give exactly one of position_m (frame enu) and position_geo (frame wgs84)")
        return self


class Waypoint(_Placed):
    """A 4-D waypoint: where and when (s, same clock as the history)."""

    t_s: Time
    yaw_rad: Annotated[float, Field(allow_inf_nan=False, ge=-10, le=10)] | None = None


class SpeedWaypoint(_Placed):
    """A waypoint reached at a speed: the service times it along the path."""

    speed_m_s: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100)]


class _InFrame(_Strict):
    """Positions in the service's ENU frame (``frame: enu``, the default) or in WGS-84 (``frame: wgs84``,
    altitudes per ``alt_reference``): the request's positions and its answer's."""

    frame: Frame = Field(Frame.ENU, description="enu: the *_m fields, metres of the service's ENU frame; wgs84: the *_geo fields")
    alt_reference: AltitudeReference = Field(
        AltitudeReference.WGS84, description="with frame wgs84: what alt_m is measured from (wgs84: the ellipsoid, as F3548; amsl: mean sea level)"
    )

    def _check_frame(self, fields: dict[str, object]) -> None:
        """ValueError naming the first position field (its path in ``fields``) given in the other frame."""
        for path, value in fields.items():
            geo = path.endswith("_geo")
            if value is not None and geo != (self.frame is Frame.WGS84):
                other = path.removesuffix("_geo") + "_m" if geo else path.removesuffix("_m") + "_geo"
                raise ValueError(f"{path} is given, but this request's frame is {self.frame.value}: give {other}")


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


class ForecastRequest(_InFrame):
    """One vehicle's forecast: ``step_s`` at most ``horizon_s``, and at most 10,000 output points
    (``horizon_s / step_s``); ``horizon_s`` at most the service's ``max_horizon_s``. Positions in the
    request's ``frame``, and so the answer's."""

    vehicle_type: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")]
    version: Annotated[int, Field(ge=1, le=1_000_000)] | None = None
    history: History
    plan: Plan | None = None
    horizon_s: Annotated[float, Field(allow_inf_nan=False, gt=0)] = 60.0
    step_s: Annotated[float, Field(allow_inf_nan=False, gt=0)] = 1.0

    @model_validator(mode="after")
    def _frame_fields(self) -> ForecastRequest:
        h = self.history
        fields: dict[str, object] = {f"history.{n}": getattr(h, n) for n in ("positions_m", "setpoints_m", "positions_geo", "setpoints_geo")}
        if self.plan is not None:
            for kind in ("waypoints", "speed_waypoints"):
                for k, w in enumerate(getattr(self.plan, kind) or ()):
                    fields[f"plan.{kind}[{k}].position_m"] = w.position_m
                    fields[f"plan.{kind}[{k}].position_geo"] = w.position_geo
        self._check_frame(fields)
        return self


class BatchForecastRequest(_Strict):
    vehicles: Annotated[list[ForecastRequest], Field(min_length=1, max_length=1000)]


class PlanRequest(_InFrame):
    """PUT /v1/vehicles/{id}/plan: time-stamped 4-D waypoints on the service clock, in the request's frame."""

    waypoints: Annotated[list[Waypoint], Field(min_length=1, max_length=MAX_POINTS, description="t_s increasing by at least 0.001 s a step")]

    @model_validator(mode="after")
    def _times_increase(self) -> PlanRequest:
        t = [w.t_s for w in self.waypoints]
        if not _increasing(t):
            raise ValueError(f"waypoints: t_s must increase by at least {MIN_STEP_S:g} s a step")
        fields: dict[str, object] = {}
        for k, w in enumerate(self.waypoints):
            fields[f"waypoints[{k}].position_m"], fields[f"waypoints[{k}].position_geo"] = w.position_m, w.position_geo
        self._check_frame(fields)
        return self


class TrajectoryIn(_Strict):
    """A submitted trajectory for POST /v1/conflicts/check: positions at common times (one per
    ``t_s`` of the request, and so the half-widths); ids unique within the request."""

    id: Annotated[str, Field(min_length=1, max_length=128)]
    positions_m: Annotated[list[Vec3], Field(min_length=2, max_length=MAX_POINTS)] | None = None
    positions_geo: Annotated[list[GeoPosition], Field(min_length=2, max_length=MAX_POINTS)] | None = None
    half_width_m: Annotated[list[HalfWidth3], Field(max_length=MAX_POINTS)] | None = None
    vehicle_type: str | None = None


class ConflictCheckRequest(_InFrame):
    """Trajectories at common times: ``t_s`` increasing, every trajectory one position per time
    (``positions_m``, or ``positions_geo`` with ``frame: wgs84``), trajectory ids unique."""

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
        for k, tr in enumerate(self.trajectories):
            self._check_frame({f"trajectories[{k}].positions_m": tr.positions_m, f"trajectories[{k}].positions_geo": tr.positions_geo})
            positions = tr.positions_m if tr.positions_m is not None else tr.positions_geo
            if positions is None:
                raise ValueError(f"trajectories[{k}]: give positions_m (frame enu) or positions_geo (frame wgs84)")
            if len(positions) != n:
                raise ValueError(f"trajectory {tr.id!r}: {len(positions)} positions, t_s has {n}")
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
