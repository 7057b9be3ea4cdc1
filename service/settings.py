"""The service's settings: one pydantic-settings class, from the environment (``TRAJCAST_*``) or a
``.env``-style file, validated at start-up so that a bad value stops the service with a message
naming it instead of failing on the first request."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

if TYPE_CHECKING:
    from service.conflicts.live import Minima


class SeparationMinima(BaseModel):
    """One vehicle type's separation minima, metres."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    h_sep_m: float = Field(gt=0.0, le=100_000, allow_inf_nan=False)
    v_sep_m: float = Field(gt=0.0, le=100_000, allow_inf_nan=False)


class ServiceSettings(BaseSettings):
    """Every setting of ``trajcast serve``; the environment variable is ``TRAJCAST_`` + the name."""

    model_config = SettingsConfigDict(env_prefix="TRAJCAST_", env_file=None, extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    mavlink: list[str] = Field(default_factory=list, description="bridge listen addresses, udpin:HOST:PORT")
    reference: tuple[float, float, float] | None = Field(None, description="lat_deg, lon_deg, alt_m of the shared ENU frame")
    registry: Path | None = Field(None, description="model registry (default: $TRAJCAST_REGISTRY or the user data dir)")
    flights_db: Path | None = Field(None, description="SQLite file of recorded flights (None: no recording)")
    default_vehicle_type: str = "paper-quadrotor"
    vehicle_types: dict[int, str] = Field(default_factory=dict, description="MAVLink sysid -> vehicle type")
    vehicle_type_rules: list[str] = Field(
        default_factory=list,
        description='after vehicle_types, first match wins: "FIELD:VALUE[,FIELD:VALUE]=TYPE", FIELD one of sysid, mav_type, autopilot, vendor_id, product_id',
    )
    vehicle_drop_after_s: float = Field(60.0, gt=3.0, le=86_400.0, description="a vehicle silent this long is forgotten (stale after 3 s)")
    request_streams: bool = False
    # MAVLink edge: plausibility bounds of decoded values and limits per source (docs/mavlink.md)
    mavlink_alt_min_m: float = Field(-500.0, ge=-11_000.0, le=100_000.0, allow_inf_nan=False, description="lowest plausible altitude AMSL")
    mavlink_alt_max_m: float = Field(10_000.0, ge=-11_000.0, le=100_000.0, allow_inf_nan=False, description="highest plausible altitude AMSL")
    mavlink_local_max_m: float = Field(100_000.0, gt=0.0, le=1e7, allow_inf_nan=False, description="largest |x|, |y| of local positions and setpoints")
    mavlink_speed_max_m_s: float = Field(100.0, gt=0.0, le=10_000.0, allow_inf_nan=False, description="largest plausible speed")
    mavlink_wind_max_m_s: float = Field(60.0, gt=0.0, le=1000.0, allow_inf_nan=False, description="largest plausible wind")
    mavlink_max_vehicles: int = Field(2000, ge=1, le=100_000, description="vehicles tracked at once; more new ones are refused and counted")
    mavlink_max_vehicles_per_source: int = Field(256, ge=1, le=100_000, description="vehicles per source address (ip, port)")
    mavlink_max_sources: int = Field(8192, ge=1, le=1_000_000, description="source addresses known at once")
    mavlink_rate_per_source_msg_s: float = Field(20_000.0, gt=0.0, allow_inf_nan=False, description="messages per second per source address; more are dropped")
    mavlink_burst_per_source_msgs: float = Field(20_000.0, ge=1.0, allow_inf_nan=False, description="what a source may send at once beyond its rate")

    auth: bool = True  # False only explicitly (the local demo): every request is then allowed
    jwks_file: Path | None = None
    jwks_url: str | None = None
    jwt_audience: str | None = None
    jwt_issuer: str | None = None
    api_keys: dict[str, str] = Field(default_factory=dict, description="API key -> space-separated scopes (development)")

    max_horizon_s: float = Field(300.0, gt=0, le=3600)
    max_history_points: int = Field(20_000, ge=2)
    max_vehicles_per_request: int = Field(1000, ge=1)
    max_request_bytes: int = Field(8 << 20, ge=1024)
    max_concurrent_forecasts: int = Field(64, ge=1, description="forecasts in flight before 503")
    batch_wait_s: float = Field(0.002, ge=0.0, le=0.1, description="micro-batching: how long a forecast waits for company")
    live_period_s: float = Field(1.0, gt=0.0, le=60.0)
    live_horizon_s: float = Field(60.0, gt=0.0, le=600.0)
    live_step_s: float = Field(1.0, gt=0.0, le=60.0)
    stream_max_clients: int = Field(100, ge=1, le=10_000, description="WebSocket stream clients at once (GET /v1/stream); more are closed with 1013")
    h_sep_m: float = Field(50.0, gt=0.0, description="horizontal separation minimum of vehicle types not in separation_by_type")
    v_sep_m: float = Field(15.0, gt=0.0, description="vertical separation minimum of vehicle types not in separation_by_type")
    separation_by_type: dict[str, SeparationMinima] = Field(
        default_factory=dict, description='vehicle type -> minima, e.g. {"bebop-like": {"h_sep_m": 30, "v_sep_m": 10}}'
    )

    @field_validator("mavlink", "vehicle_type_rules")
    @classmethod
    def _bridge_strings(cls, value: list[str], info: ValidationInfo) -> list[str]:
        """Listen addresses and vehicle type rules, parsed as the bridge will parse them."""
        from service.bridge.bridge import parse_listen, parse_type_rule
        from trajcast.errors import BridgeError

        parse = parse_listen if info.field_name == "mavlink" else parse_type_rule
        for item in value:
            try:
                parse(item)
            except BridgeError as err:
                raise ValueError(str(err)) from err
        return value

    @field_validator("vehicle_types")
    @classmethod
    def _vehicle_types(cls, value: dict[int, str]) -> dict[int, str]:
        from models.registry import validate_vehicle_type
        from trajcast.errors import RegistryError

        for sysid, vehicle_type in value.items():
            if not 1 <= sysid <= 255:
                raise ValueError(f"system id must be in 1..255, got {sysid}")
            try:
                validate_vehicle_type(vehicle_type)
            except RegistryError as err:
                raise ValueError(str(err)) from err
        return value

    @field_validator("reference")
    @classmethod
    def _reference(cls, value: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if value is not None and not (-90 <= value[0] <= 90 and -180 <= value[1] <= 180):
            raise ValueError(f"latitude/longitude out of range: {value}")
        return value

    @model_validator(mode="after")
    def _auth_sources(self) -> ServiceSettings:
        if self.auth:
            jwt_source = self.jwks_file is not None or self.jwks_url is not None
            if not jwt_source and not self.api_keys:
                raise ValueError("auth is on but no JWKS (jwks_file / jwks_url) and no api_keys are set; set one, or turn auth off explicitly")
            if jwt_source and not self.jwt_audience:
                raise ValueError("jwt_audience is required with a JWKS")
        if self.live_step_s > self.live_horizon_s:
            raise ValueError("live_step_s must not exceed live_horizon_s")
        if self.mavlink_alt_min_m >= self.mavlink_alt_max_m:
            raise ValueError("mavlink_alt_min_m must be below mavlink_alt_max_m")
        if self.mavlink_max_vehicles_per_source > self.mavlink_max_vehicles:
            raise ValueError("mavlink_max_vehicles_per_source must not exceed mavlink_max_vehicles")
        return self

    def minima(self) -> Minima:
        """The live conflict minima these settings declare."""
        from service.conflicts.live import Minima

        return Minima(self.h_sep_m, self.v_sep_m, {t: (m.h_sep_m, m.v_sep_m) for t, m in self.separation_by_type.items()})
