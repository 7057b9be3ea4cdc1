"""Response bodies."""

from __future__ import annotations

from pydantic import BaseModel


class ForecastOut(BaseModel):
    vehicle_type: str
    model: str  # vehicle_type@version
    t_s: list[float]
    positions_m: list[list[float]]
    interval_level: float | None
    lower_m: list[list[float]] | None  # the interval's bounds, per time
    upper_m: list[list[float]] | None
    baseline_tracking_m: list[list[float]]  # the plain-tracking baseline: prediction = setpoint
    latency_ms: float


class BatchForecastOut(BaseModel):
    forecasts: list[ForecastOut]


class VehicleOut(BaseModel):
    id: str
    sysid: int
    compid: int
    address: str
    vehicle_type: str
    link_state: str
    armed: bool
    mode: str
    landed_state: str
    position_enu_m: list[float] | None
    velocity_enu_m_s: list[float] | None
    setpoint_enu_m: list[float] | None
    wind_enu_m_s: list[float] | None
    data_age_s: float
    last_heartbeat_age_s: float | None
    has_plan: bool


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
    conflicts: list[ConflictOut]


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


class HealthOut(BaseModel):
    status: str
    auth: str
    version: str
    vehicles: int


class ErrorOut(BaseModel):
    detail: str


class JobOut(BaseModel):
    id: str
    vehicle_type: str
    base: str
    state: str
    stage: str
    progress: float
    message: str | None
    result: str | None
    created_s: float
    started_s: float | None
    finished_s: float | None
