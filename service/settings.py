"""The service's settings: one pydantic-settings class, from the environment (``TRAJCAST_*``) or a
``.env``-style file, validated at start-up so that a bad value stops the service with a message
naming it instead of failing on the first request. The objects built from them (authentication,
signing, minima, live limits) come from its methods, checked when the settings are;
:func:`load_settings` is how the command line builds them."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationInfo, field_validator, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.bridge.signing import SigningMode
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

if TYPE_CHECKING:
    from service.auth import AuthConfig
    from service.bridge.config import BridgeSettings
    from service.live.checks import LiveLimits
    from service.live.conflicts import Minima
    from service.scale.config import ScaleConfig
    from service.utm.conformance import ConformancePolicy


# The setting behind each value of BridgeSettings.from_values: what a bridge error names.
BRIDGE_SETTING_NAMES = {
    "listen": "mavlink",
    "reference": "reference",
    "geoid_undulation_m": "geoid_undulation_m",
    "vehicle_types": "vehicle_types",
    "type_rules": "vehicle_type_rules",
    "drop_after_s": "vehicle_drop_after_s",
    **{
        name: f"mavlink_{name}"
        for name in (
            "signing_mode",
            "signing_keys",
            "alt_min_m",
            "alt_max_m",
            "local_max_m",
            "speed_max_m_s",
            "wind_max_m_s",
            "max_vehicles",
            "max_vehicles_per_source",
            "max_sources",
            "rate_per_source_msg_s",
            "burst_per_source_msgs",
        )
    },
}


class SeparationMinima(BaseModel):
    """One vehicle type's separation minima, metres."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    h_sep_m: float = Field(gt=0.0, le=100_000, allow_inf_nan=False)
    v_sep_m: float = Field(gt=0.0, le=100_000, allow_inf_nan=False)


class ServiceSettings(BaseSettings):
    """Every setting of ``trajcast serve``; the environment variable is ``TRAJCAST_`` + the name."""

    model_config = SettingsConfigDict(env_prefix="TRAJCAST_", env_file=None, extra="forbid", frozen=True, hide_input_in_errors=True)  # no secret in an error

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    mavlink: list[str] = Field(default_factory=list, description="bridge listen addresses, udpin:HOST:PORT")
    reference: tuple[float, float, float] | None = Field(None, description="lat_deg, lon_deg, alt_m (AMSL) of the shared ENU frame")
    geoid_undulation_m: float | None = Field(
        None,
        description="WGS-84 ellipsoid height minus AMSL over the service's area (EGM96's N, -107..86 m); None: taken from the first "
        "vehicle whose GPS_RAW_INT carries alt_ellipsoid. WGS-84 altitudes (F3548's W84) need it",
    )
    registry: Path | None = Field(None, description="model registry (default: $TRAJCAST_REGISTRY or the user data dir)")
    flights_db: Path | None = Field(None, description="SQLite file of recorded flights (None: no recording)")
    jobs_db: Path | None = Field(None, description="SQLite file of fine-tune job records (default: jobs.sqlite in the registry's root)")
    finetune_preset: Literal["fast", "paper", "quick"] = Field("fast", description="training preset of fine-tune jobs (quick: seconds, for tests)")
    default_vehicle_type: str = DEFAULT_VEHICLE_TYPE
    vehicle_types: dict[int, str] = Field(default_factory=dict, description="MAVLink sysid -> vehicle type")
    vehicle_type_rules: list[str] = Field(
        default_factory=list,
        description='after vehicle_types, first match wins: "FIELD:VALUE[,FIELD:VALUE]=TYPE", FIELD one of sysid, mav_type, autopilot, vendor_id, product_id',
    )
    vehicle_drop_after_s: float = Field(60.0, gt=3.0, le=86_400.0, description="a vehicle silent this long is forgotten (stale after 3 s)")
    request_streams: bool = False
    mavlink_signing_mode: SigningMode = Field(
        SigningMode.OFF, description="MAVLink 2 signing: off, verify (check signed frames that have a key), require (also drop unsigned ones from them)"
    )
    mavlink_signing_keys: dict[str, str] = Field(
        default_factory=dict,
        description='signing keys: "SYSID", "*" (any system) or "udpin:HOST:PORT" -> "hex:<64 hex digits>", "base64:<...>" or "passphrase:<text>"',
        repr=False,
    )
    # MAVLink edge: plausibility bounds of decoded values and limits per source (docs/mavlink.md)
    mavlink_alt_min_m: float = Field(-500.0, ge=-11_000.0, le=100_000.0, allow_inf_nan=False, description="lowest plausible altitude AMSL")
    mavlink_alt_max_m: float = Field(10_000.0, ge=-11_000.0, le=100_000.0, allow_inf_nan=False, description="highest plausible altitude AMSL")
    mavlink_local_max_m: float = Field(100_000.0, gt=0.0, le=1e7, allow_inf_nan=False, description="largest |x|, |y| of local positions and setpoints")
    mavlink_speed_max_m_s: float = Field(100.0, gt=0.0, le=10_000.0, allow_inf_nan=False, description="largest plausible speed")
    mavlink_wind_max_m_s: float = Field(60.0, gt=0.0, le=1000.0, allow_inf_nan=False, description="largest plausible wind")
    # limits per source: bounded by the bridge's own checks (bridge_settings)
    mavlink_max_vehicles: int = Field(2000, description="vehicles tracked at once (1..100000); more new ones are refused and counted")
    mavlink_max_vehicles_per_source: int = Field(256, description="vehicles per source address (ip, port), 1..mavlink_max_vehicles")
    mavlink_max_sources: int = Field(8192, description="source addresses known at once (1..1000000)")
    mavlink_rate_per_source_msg_s: float = Field(20_000.0, description="messages per second per source address (> 0); more are dropped")
    mavlink_burst_per_source_msgs: float = Field(20_000.0, description="what a source may send at once beyond its rate (>= 1)")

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
    max_json_keys: int = Field(100_000, ge=100, description="keys in one JSON request body, all objects together (413 past it)")
    max_json_depth: int = Field(32, ge=8, le=1000, description="nesting of arrays and objects in one JSON request body (413 past it)")
    allowed_hosts: list[str] = Field(
        default_factory=list,
        description='Host header names accepted besides localhost, 127.0.0.1, ::1 and host: "api.example.com", "*.example.com", or "*" for any',
    )
    allowed_origins: list[str] = Field(
        default_factory=list,
        description='browser origins, "https://ops.example.com", that may open the stream and POST/PUT/DELETE besides the service\'s own; "*" for any',
    )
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
    # bounds on what one vehicle or one request may cost
    max_conflicts: int = Field(1000, ge=1, le=1_000_000, description="conflicts per answer, the worst first; the live alerts track these")
    max_check_trajectories: int = Field(1000, ge=2, le=10_000, description="trajectories per POST /v1/conflicts/check")
    max_check_points_per_trajectory: int = Field(20_000, ge=2, le=20_000, description="points per trajectory of POST /v1/conflicts/check")
    max_check_points: int = Field(200_000, ge=4, description="points (trajectories x times) per POST /v1/conflicts/check")
    max_batch_output_points: int = Field(200_000, ge=1, description="forecast points (vehicles x horizon_s / step_s) per POST /v1/forecasts/batch")
    max_batch_history_points: int = Field(200_000, ge=1, description="history points, all vehicles together, per POST /v1/forecasts/batch")
    max_response_bytes: int = Field(64 << 20, ge=1 << 16, description="estimated from the points an answer would hold, before it is built: 413 beyond")
    heavy_timeout_s: float = Field(10.0, gt=0.0, le=600.0, description="conflict checks in a worker thread: 503 (Retry-After) after this long")
    heavy_max_concurrent: int = Field(2, ge=1, le=64, description="conflict checks running at once (threads included whose request timed out); 503 beyond")
    conformance_enter_out_m: float = Field(1.0, ge=0.0, le=1_000.0, description="a vehicle this far outside every active volume is nonconforming")
    conformance_leave_in_m: float = Field(1.0, ge=0.0, le=1_000.0, description="nonconforming until this deep inside again ...")
    conformance_leave_s: float = Field(3.0, ge=0.0, le=600.0, description="... for this long without a break (and predicted_nonconforming left after as long)")
    conformance_lookahead_s: float = Field(30.0, gt=0.0, le=600.0, description="predicted_nonconforming: its forecast leaves its volumes within this")
    conformance_confirm_cycles: int = Field(2, ge=1, le=100, description="... in this many live cycles in a row")
    live_max_range_m: float = Field(1_000_000.0, gt=0.0, description="a live vehicle farther from the reference (horizontally) is invalid")
    live_min_z_m: float = Field(-1_000.0, description="a live vehicle lower than this (ENU up, from the reference altitude) is invalid")
    live_max_z_m: float = Field(20_000.0, gt=0.0, description="a live vehicle higher than this is invalid")
    live_max_speed_m_s: float = Field(150.0, gt=0.0, description="a live vehicle, setpoint velocity, wind or forecast faster than this is invalid")

    # scale-out on Redis (docs/scale.md): without redis_url, one process as always
    redis_url: str | None = Field(
        None, description="redis://HOST:PORT[/DB], rediss://... (TLS) or unix:///PATH: replicas share the live picture through it", repr=False
    )
    redis_cluster: bool = Field(False, description="redis_url is a node of a Redis Cluster")
    redis_key_prefix: str = Field("trajcast", description="first part of every Redis key (A-Z a-z 0-9 _ . -): one deployment's namespace")
    redis_username: str | None = Field(None, description="Redis ACL user (default: the URL's, else Redis's default user)")
    redis_password: SecretStr | None = Field(None, description="Redis password (default: the URL's)", repr=False)
    redis_tls_ca_file: Path | None = Field(None, description="CA certificates that verify the Redis server (rediss:// only)")
    redis_tls_cert_file: Path | None = Field(None, description="client certificate for Redis (rediss:// only, with redis_tls_key_file)")
    redis_tls_key_file: Path | None = Field(None, description="its private key", repr=False)
    redis_timeout_s: float = Field(2.0, gt=0.0, le=60.0, description="every Redis command and connection attempt, at most")
    replica_id: str | None = Field(None, description="this replica's name among the others (default: HOST-PID)")
    scale_cell_size_m: float = Field(3000.0, ge=10.0, le=1e6, allow_inf_nan=False, description="side of the square cells that split the live work")
    scale_max_speed_m_s: float = Field(
        20.0, gt=0.0, le=1000.0, allow_inf_nan=False, description="the fastest vehicle the cells are sized for (scale_cell_size_m is checked against it)"
    )
    scale_lease_s: float = Field(2.0, ge=0.2, le=60.0, description="a cell's lease: a replica silent this long loses its cells")
    scale_state_ttl_s: float = Field(10.0, ge=1.0, le=3600.0, description="how long shared live state outlives its last writer (results, the cell map)")
    scale_track_keep_s: float = Field(10.0, ge=2.0, le=600.0, description="how much of each cell's sample stream Redis keeps")
    scale_mirror: Literal["cells", "all"] = Field(
        "cells", description="whose samples a replica feeds into its bridge: its cells' and their neighbours' (cells), or every vehicle's (all)"
    )

    @field_validator("allowed_hosts", "allowed_origins")
    @classmethod
    def _web_names(cls, value: list[str], info: ValidationInfo) -> list[str]:
        """Host names without scheme or path; origins as scheme://host[:port]."""
        from service.request_guards import normalize_origin

        for item in value:
            text = item.strip()
            if not text:
                raise ValueError("an empty entry")
            if info.field_name == "allowed_hosts" and text != "*" and ("/" in text or (text.startswith("*") and not text.startswith("*."))):
                raise ValueError(f"{item!r}: give a host name (api.example.com, *.example.com) or *, without scheme or path")
            if info.field_name == "allowed_origins" and text != "*" and normalize_origin(text) is None:
                raise ValueError(f"{item!r}: give an origin, scheme://host[:port] (http or https), or *")
        return value

    @model_validator(mode="after")
    def _auth_sources(self) -> ServiceSettings:
        if self.auth:  # the two rules of AuthConfig that a setting's name says better; auth_config() checks them all
            jwt_source = self.jwks_file is not None or self.jwks_url is not None
            if not jwt_source and not self.api_keys:
                raise ValueError("auth is on but no JWKS (jwks_file / jwks_url) and no api_keys are set; set one, or turn auth off explicitly")
            if jwt_source and not self.jwt_audience:
                raise ValueError("jwt_audience is required with a JWKS")
        from trajcast.errors import ConfigError

        try:
            self.auth_config()  # API keys and their scopes, the JWKS URL: found with the other settings, not when the app is built
        except ConfigError as err:
            raise ValueError(str(err)) from err
        if self.live_min_z_m >= self.live_max_z_m:
            raise ValueError("live_min_z_m must be below live_max_z_m")
        if self.live_step_s > self.live_horizon_s:
            raise ValueError("live_step_s must not exceed live_horizon_s")
        return self

    @model_validator(mode="after")
    def _scale(self) -> ServiceSettings:
        """The Redis settings, checked like the bridge's (the error names the setting)."""
        from service.scale.config import ScaleSettingError

        if self.redis_url is None:
            return self
        try:
            self.scale_config()
        except ScaleSettingError as err:
            reason = PydanticCustomError("value_error", "Value error, {reason}", {"reason": err.reason})
            line = InitErrorDetails(type=reason, loc=(err.name,), input=None)
            raise ValidationError.from_exception_data(type(self).__name__, [line], hide_input=True) from err
        return self

    def scale_config(self) -> ScaleConfig:
        """This replica's part in a Redis deployment (ScaleSettingError naming a bad setting)."""
        from service.scale.cells import min_cell_size_m
        from service.scale.config import MirrorScope, ScaleConfig, ScaleSettingError, check_scale_config, default_replica_id

        if self.redis_url is None:
            raise ScaleSettingError("redis_url", "not set: this service runs as one process")
        if not self.mavlink:
            raise ScaleSettingError("mavlink", "a replica needs a bridge (mavlink listen addresses): it takes part in the live cycle")
        if self.reference is None:
            raise ScaleSettingError("reference", "replicas share one ENU frame: give lat_deg, lon_deg, alt_m (AMSL) of its origin")
        h_sep = max([self.h_sep_m, *(m.h_sep_m for m in self.separation_by_type.values())])
        need = min_cell_size_m(self.scale_max_speed_m_s, self.live_horizon_s, h_sep)
        if self.scale_cell_size_m < need:
            raise ScaleSettingError(
                "scale_cell_size_m",
                f"{self.scale_cell_size_m:g} m is narrower than two vehicles at scale_max_speed_m_s close in within live_horizon_s plus h_sep_m "
                f"({need:g} m): a conflict across two cells would be missed",
            )
        return check_scale_config(
            ScaleConfig(
                url=self.redis_url,
                cluster=self.redis_cluster,
                key_prefix=self.redis_key_prefix,
                username=self.redis_username,
                password=self.redis_password.get_secret_value() if self.redis_password is not None else None,
                tls_ca_file=self.redis_tls_ca_file,
                tls_cert_file=self.redis_tls_cert_file,
                tls_key_file=self.redis_tls_key_file,
                replica_id=self.replica_id or default_replica_id(),
                cell_size_m=self.scale_cell_size_m,
                lease_s=self.scale_lease_s,
                state_ttl_s=self.scale_state_ttl_s,
                track_keep_s=self.scale_track_keep_s,
                mirror=MirrorScope(self.scale_mirror),
                timeout_s=self.redis_timeout_s,
            )
        )

    def auth_config(self) -> AuthConfig:
        """The authentication settings these settings declare (mode off when auth is)."""
        from service.auth import AuthConfig, AuthMode

        if not self.auth:
            return AuthConfig(mode=AuthMode.OFF)
        return AuthConfig(
            mode=AuthMode.JWT,
            jwks_file=self.jwks_file,
            jwks_url=self.jwks_url,
            audience=self.jwt_audience,
            issuer=self.jwt_issuer,
            api_keys={key: scopes.split() for key, scopes in self.api_keys.items()},
        )

    @model_validator(mode="after")
    def _bridge(self) -> ServiceSettings:
        """The bridge's values, checked by building the bridge's settings from them (also without
        ``mavlink``: no bridge then, but a bad value is still refused at start-up). The error is the
        setting's own, as a field validator's would be."""
        from service.bridge.config import SettingError

        try:
            self.bridge_settings()
        except SettingError as err:
            reason = PydanticCustomError("value_error", "Value error, {reason}", {"reason": err.reason})
            line = InitErrorDetails(type=reason, loc=(err.name,), input=getattr(self, err.name, None))
            raise ValidationError.from_exception_data(type(self).__name__, [line], hide_input=True) from err
        return self

    def bridge_settings(self) -> BridgeSettings:
        """The bridge's settings these settings declare, built as ``trajcast bridge`` builds its own
        (BridgeSettings.from_values; a bad value named by its setting here)."""
        from service.bridge.config import BridgeSettings

        return BridgeSettings.from_values(
            listen=self.mavlink,
            reference=self.reference,
            geoid_undulation_m=self.geoid_undulation_m,
            vehicle_types=self.vehicle_types,
            type_rules=self.vehicle_type_rules,
            default_vehicle_type=self.default_vehicle_type,
            drop_after_s=self.vehicle_drop_after_s,
            request_streams=self.request_streams,
            record_db=str(self.flights_db) if self.flights_db else None,
            signing_mode=self.mavlink_signing_mode,
            signing_keys=self.mavlink_signing_keys,
            limits={name: getattr(self, f"mavlink_{name}") for name in ("alt_min_m", "alt_max_m", "local_max_m", "speed_max_m_s", "wind_max_m_s")},
            max_vehicles=self.mavlink_max_vehicles,
            max_vehicles_per_source=self.mavlink_max_vehicles_per_source,
            max_sources=self.mavlink_max_sources,
            rate_per_source_msg_s=self.mavlink_rate_per_source_msg_s,
            burst_per_source_msgs=self.mavlink_burst_per_source_msgs,
            names=BRIDGE_SETTING_NAMES,
        )

    def minima(self) -> Minima:
        """The live conflict minima these settings declare."""
        from service.live.conflicts import Minima

        return Minima(self.h_sep_m, self.v_sep_m, {t: (m.h_sep_m, m.v_sep_m) for t, m in self.separation_by_type.items()})

    def conformance_policy(self) -> ConformancePolicy:
        """The conformance thresholds these settings declare."""
        from service.utm.conformance import ConformancePolicy

        return ConformancePolicy(
            self.conformance_enter_out_m, self.conformance_leave_in_m, self.conformance_leave_s, self.conformance_lookahead_s, self.conformance_confirm_cycles
        )

    def live_limits(self) -> LiveLimits:
        """The plausible values of live vehicles these settings declare."""
        from service.live.checks import LiveLimits

        return LiveLimits(self.live_max_range_m, self.live_min_z_m, self.live_max_z_m, self.live_max_speed_m_s)


def load_settings(env_file: Path | None = None, *, hint: str = "", **values: Any) -> ServiceSettings:
    """The settings from the environment (and ``env_file``, ``TRAJCAST_*=VALUE`` lines) with ``values``
    over them; ConfigError naming the first invalid setting (``hint`` follows its name) instead of
    pydantic's ValidationError: the way the command line builds them."""
    from pydantic import ValidationError

    from trajcast.errors import ConfigError

    try:
        return ServiceSettings(_env_file=env_file, **values)  # type: ignore[call-arg]
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(p) for p in first.get("loc", ())) or "settings"
        raise ConfigError(f"invalid setting {field}{hint}: {first.get('msg')}") from err
