"""Response bodies, and the error responses each route declares in the OpenAPI spec."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field


class ForecastOut(BaseModel):
    """A forecast in the request's frame: ENU (``positions_m``, ``lower_m``, ``upper_m``,
    ``baseline_tracking_m``) or WGS-84 (``positions_geo``, ``baseline_tracking_geo`` as [lat_deg, lng_deg,
    alt_m] per ``alt_reference``, the interval as ``half_width_m``); the other frame's fields are null."""

    vehicle_type: str
    model: str  # vehicle_type@version
    frame: Literal["enu", "wgs84"] = "enu"
    t_s: list[float]
    positions_m: list[list[float]] | None
    interval_level: float | None
    lower_m: list[list[float]] | None  # the interval's bounds, per time
    upper_m: list[list[float]] | None
    baseline_tracking_m: list[list[float]] | None  # the plain-tracking baseline: prediction = setpoint
    positions_geo: list[list[float]] | None = None
    baseline_tracking_geo: list[list[float]] | None = None
    half_width_m: list[list[float]] | None = Field(None, description="with frame wgs84: the interval's half-widths along east, north, up (m)")
    alt_reference: Literal["wgs84", "amsl"] | None = Field(None, description="with frame wgs84: what the altitudes are measured from")
    status: Literal["model", "outside_envelope", "fallback"] = Field(
        description="model: the model's forecast; outside_envelope: inputs beyond what it was trained on, interval widened; "
        "fallback: the model diverged, the rest is the delayed setpoint"
    )
    intent: Literal["declared_plan", "mission", "setpoints", "none"] = Field(
        description="where its future setpoints came from: a declared plan, the vehicle's mission, the setpoints it streamed "
        "(the last one moved on), or none (guessed from its motion); the interval includes that source's spread"
    )
    latency_ms: float


class BatchForecastOut(BaseModel):
    forecasts: list[ForecastOut]


class GeoPointOut(BaseModel):
    lat_deg: float = Field(description="WGS-84")
    lng_deg: float
    alt_m: float = Field(description="per alt_reference")
    alt_reference: Literal["wgs84", "amsl"] = Field(description="wgs84: height above the WGS-84 ellipsoid (F3548's W84); amsl: above mean sea level")


class VehicleOut(BaseModel):
    id: str
    sysid: int
    compid: int
    address: str
    vehicle_type: str
    link_state: Literal["live", "stale", "no_heartbeat"] = Field(description="from HEARTBEATs: stale after 3 s without one")
    armed: bool
    mode: str = Field(description='PX4 or ArduPilot flight mode name (HOLD, MISSION, OFFBOARD, POSCTL, GUIDED, ...), "custom:<n>" or "unknown"')
    landed_state: Literal["undefined", "on_ground", "in_air", "takeoff", "landing"] = Field(description="EXTENDED_SYS_STATE's; undefined until one arrives")
    position_enu_m: list[float] | None = Field(description="null with frame wgs84 (see position_geo)")
    velocity_enu_m_s: list[float] | None = Field(description="east, north, up components in either frame")
    setpoint_enu_m: list[float] | None
    position_geo: GeoPointOut | None = Field(None, description="with frame wgs84")
    setpoint_geo: GeoPointOut | None = Field(None, description="with frame wgs84")
    wind_enu_m_s: list[float] | None
    data_age_s: float
    last_heartbeat_age_s: float | None
    has_plan: bool
    state: Literal["ok", "invalid", "no_position"] = Field(
        "ok",
        description="invalid: its data cannot be forecast (see invalid_reason); no_position: nothing trusted places it yet (see no_position_reason); "
        "either way it is left out of forecasts and conflicts",
    )
    invalid_reason: str | None = Field(None, description="why the vehicle is invalid (a non-finite or out-of-range value, a failed forecast)")
    no_position_reason: str | None = Field(
        None, description="why it has no position: no GPS 3-D fix, no HOME_POSITION or GPS_GLOBAL_ORIGIN, or a reboot that restarted its local frame"
    )
    rejected: dict[str, int] = Field(
        default_factory=dict,
        description="its MAVLink messages the bridge rejected, by reason (non_finite, out_of_range, zero_position, time); those never changed its state",
    )
    conformance: Literal["conforming", "predicted_nonconforming", "nonconforming"] | None = Field(
        None, description="to its declared intent (GET /v1/conformance says more); null: it declared none"
    )


class MissionItemOut(BaseModel):
    seq: int
    command: str = Field(description="pymavlink's MAV_CMD name")
    frame: str = Field(description="pymavlink's MAV_FRAME name")
    lat_deg: float | None = Field(description="WGS-84; null for local frames")
    lng_deg: float | None
    alt_m: float | None = Field(description="in the item's frame: see alt_reference")
    alt_reference: Literal["amsl", "above_home", "above_terrain", "local_down"] = Field(description="what alt_m is measured from")
    position_enu_m: list[float] | None = Field(description="in the service's shared ENU frame; null where the item has no place (DO items, 'here')")
    params: list[float | None] = Field(description="param1..param4 as sent (null: NaN, unused)")


class MissionOut(BaseModel):
    id: str
    state: Literal["unknown", "downloading", "known", "failed"] = Field(description="where the bridge's download of the vehicle's mission stands")
    reason: str | None = Field(description="why it failed (refused or unanswered)")
    current_seq: int | None = Field(description="MISSION_CURRENT's seq: the item being flown")
    items: list[MissionItemOut]


class VehicleList(BaseModel):
    vehicles: list[VehicleOut]


class PlanOut(BaseModel):
    id: str
    waypoints: int
    t_first_s: float
    t_last_s: float


class ConflictOut(BaseModel):
    a: str
    b: str
    t_first_loss_s: float
    time_to_loss_s: float
    t_cpa_s: float
    h_dist_cpa_m: float
    v_dist_cpa_m: float
    h_sep_m: float
    v_sep_m: float
    alert: str


class ConflictList(BaseModel):
    t_now_s: float
    horizon_s: float
    mode: str
    conflicts: list[ConflictOut] = Field(
        description="the worst first: earliest t_first_loss_s, then smallest h_dist_cpa_m; at most limit (capped at the service's max_conflicts)"
    )
    truncated: bool = Field(False, description="more pairs lose separation than conflicts lists")
    total_at_least: int = Field(0, description="pairs that lose separation: exact when truncated is false, otherwise a lower bound")


class AlertOut(BaseModel):
    a: str
    b: str
    level: str = Field(description="the tracked level: advisory, caution or warning (M of N cycles to raise, hysteresis to lower)")
    conflict: ConflictOut | None = Field(description="what this cycle found of the pair; null while the level is held by hysteresis")


class AlertList(BaseModel):
    t_now_s: float
    alerts: list[AlertOut] = Field(description="every pair whose tracked level is above none, the most urgent first")


class ModelVersionOut(BaseModel):
    vehicle_type: str
    version: int
    family: str
    dt_s: float
    active: bool
    created_utc: str | None
    parent: str | None
    metrics: dict[str, object] | None
    source: str


class ModelList(BaseModel):
    models: list[ModelVersionOut]
    warnings: list[str] = Field(
        default_factory=list, description="problems with the registry's state files (an unusable active.json, job records kept in memory only)"
    )


class HealthOut(BaseModel):
    status: str
    auth: str
    version: str
    vehicles: int
    components: int = Field(0, description="MAVLink components heard that are not vehicles (ground stations, companions, gimbals...): /v1/components")


class ComponentOut(BaseModel):
    id: str
    sysid: int
    compid: int
    address: str
    kind: Literal["ground_station", "companion", "gimbal", "camera", "adsb", "other"] = Field(description="from its HEARTBEAT's type and autopilot")
    mav_type: str = Field(description="HEARTBEAT type, pymavlink's MAV_TYPE name")
    autopilot: str = Field(description="HEARTBEAT autopilot, pymavlink's MAV_AUTOPILOT name")
    last_heartbeat_age_s: float | None
    messages: int


class ComponentList(BaseModel):
    components: list[ComponentOut]


class ErrorOut(BaseModel):
    detail: str


class FieldErrorOut(BaseModel):
    field: str  # dotted location in the request ("history.t_s", "horizon_s"), "body" for the whole body
    message: str


class ValidationErrorOut(BaseModel):
    """422: ``detail`` names the field(s); ``errors`` lists them one by one when the request failed
    validation of its schema (absent when a route found the values inconsistent)."""

    detail: str
    errors: list[FieldErrorOut] = Field(default_factory=list)


ERROR_DESCRIPTIONS = {
    400: "The request body cannot be decoded (not UTF-8)",
    401: "Credentials missing or invalid (WWW-Authenticate says why)",
    403: "The credentials lack the scope this operation needs, or a browser page of another origin sent it (allowed_origins)",
    404: "No such vehicle type, version, vehicle, plan or job",
    409: "Not possible in the service's state (no bridge or flight recording, ambiguous system id, a vehicle whose data cannot be forecast)",
    413: (
        "Request body larger than the service's limit, too many JSON keys or too deep (max_json_keys, max_json_depth), "
        "or too many vehicles, trajectories or points (the message names the field)"
    ),
    415: "The body's Content-Type is not the route's: application/json (the fine-tune upload: application/octet-stream or text/csv)",
    422: "Invalid request: the message names the field",
    503: "Overloaded, not ready, or the JWKS cannot be fetched: retry after Retry-After",
}
AUTH_ERRORS = (401, 403, 503)  # every route that needs credentials (503: the JWKS URL is unreachable)
JSON_BODY_ERRORS = (400, 413, 415)  # every route with a JSON body (400: FastAPI's answer to bytes that are not UTF-8; 415: not application/json)


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses`` of a route or router for these error statuses, with the bodies the service sends
    (the service's own 422 shape, not FastAPI's default)."""
    return {code: {"model": ValidationErrorOut if code == 422 else ErrorOut, "description": ERROR_DESCRIPTIONS[code]} for code in codes}


class JobOut(BaseModel):
    id: str
    vehicle_type: str
    base: str
    activate: bool = Field(description="the result is activated once the job has succeeded; otherwise the served version stays")
    state: Literal["queued", "running", "succeeded", "failed"]
    stage: str
    progress: float
    message: str | None
    result: str | None
    created_s: float
    started_s: float | None
    finished_s: float | None
    method: Literal["calibrated", "paper"] = Field(
        description="calibrated: physics calibrated on the flights plus a learned correction; paper: the base model fine-tuned"
    )
    gate: dict[str, Any] | None = Field(
        None,
        description="the gate's verdict once the job has trained: each candidate's open-loop RMSE on held-out real data and which one was saved (see message)",
    )


class JobList(BaseModel):
    jobs: list[JobOut]


class FrameOut(BaseModel):
    """The service's geodetic reference: the origin of its local ENU frame (x east, y north, z up,
    metres), and how its altitudes relate."""

    known: bool = Field(description="false until a reference is configured or a vehicle's home sets it (then the rest is null)")
    reason: str | None = Field(None, description="why it is not known yet")
    lat_deg: float | None = Field(None, description="WGS-84 latitude of the origin")
    lng_deg: float | None = None
    alt_amsl_m: float | None = Field(None, description="the origin's altitude above mean sea level: ENU z = 0")
    alt_wgs84_m: float | None = Field(None, description="the origin's height above the WGS-84 ellipsoid (null: geoid undulation unknown)")
    geoid_undulation_m: float | None = Field(None, description="ellipsoid height - AMSL, taken as constant over the area")
    geoid_source: str | None = Field(None, description="settings, or the vehicle whose GPS_RAW_INT gave it")
    axes: str = "x east, y north, z up; metres; a tangent frame of the WGS-84 ellipsoid (exact geodesy, pymap3d)"
    altitude_references: list[Literal["wgs84", "amsl"]] = Field(description="what frame=wgs84 requests can use as alt_reference now")


class EnuPointOut(BaseModel):
    position_enu_m: list[float]
