"""The bridge's settings and the rules it reads vehicles by.

:class:`BridgeSettings` is what a :class:`~service.bridge.bridge.Bridge` runs with; here too: listen
addresses (:func:`parse_listen`), the rules that give a vehicle its registry type
(:class:`TypeRule`, :class:`VehicleTypeMap`), flight-mode names (:func:`mode_name`) and the
plausibility bounds of decoded values (:class:`Limits`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.signing import SigningSettings
from sim.fleet.px4 import FlightMode, split_custom_mode
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import BridgeError

DEFAULT_LISTEN = "udpin:0.0.0.0:14550"
DEFAULT_RCVBUF_BYTES = 8 << 20


def parse_listen(text: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` (or ``udp:``) -> (host, port)."""
    scheme, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udp") or not host or not port.isdigit() or not (0 <= int(port) < 65536):
        raise BridgeError(f"listen address must look like udpin:HOST:PORT, got {text!r}")
    return host, int(port)


# --- vehicle types ---------------------------------------------------------------------------------

RULE_FIELDS = ("sysid", "mav_type", "autopilot", "vendor_id", "product_id")
_RULE_RANGES = {"sysid": (1, 255), "mav_type": (0, 255), "autopilot": (0, 255), "vendor_id": (0, 65535), "product_id": (0, 65535)}
_RULE_ENUMS = {"mav_type": "MAV_TYPE", "autopilot": "MAV_AUTOPILOT"}  # names from pymavlink's enums


@dataclass(frozen=True)
class TypeRule:
    """Map vehicles to a registry vehicle type: every given field must match (None: any)."""

    vehicle_type: str
    sysid: int | None = None
    mav_type: int | None = None  # HEARTBEAT.type
    autopilot: int | None = None  # HEARTBEAT.autopilot
    vendor_id: int | None = None  # AUTOPILOT_VERSION.vendor_id
    product_id: int | None = None  # AUTOPILOT_VERSION.product_id

    @property
    def needs_autopilot_version(self) -> bool:
        return self.vendor_id is not None or self.product_id is not None


def _rule_value(name: str, text: str) -> int:
    """One field's value: an integer (``7``, ``0x26ac``) or, for mav_type and autopilot, a
    pymavlink enum name with or without its prefix (``quadrotor``, ``MAV_AUTOPILOT_PX4``)."""
    try:
        value = int(text, 0)
    except ValueError:
        enum_name = _RULE_ENUMS.get(name)
        if enum_name is None:
            raise BridgeError(f"{name} must be an integer, got {text!r}") from None
        entries = {e.name: v for v, e in mavlink.enums[enum_name].items() if not e.name.endswith("_ENUM_END")}
        key = text.upper()
        value_or_none = entries.get(key, entries.get(f"{enum_name}_{key}"))
        if value_or_none is None:
            raise BridgeError(f"unknown {name} {text!r} (an integer or a {enum_name}_* name, e.g. {next(iter(entries))})") from None
        value = value_or_none
    lo, hi = _RULE_RANGES[name]
    if not lo <= value <= hi:
        raise BridgeError(f"{name} must be in {lo}..{hi}, got {text!r}")
    return value


def _valid_vehicle_type(vehicle_type: str) -> None:
    from models.registry import validate_vehicle_type
    from trajcast.errors import RegistryError

    try:
        validate_vehicle_type(vehicle_type)
    except RegistryError as err:
        raise BridgeError(str(err)) from err


def parse_type_rule(text: str) -> TypeRule:
    """``SYSID=TYPE`` or ``FIELD:VALUE[,FIELD:VALUE ...]=TYPE`` -> TypeRule (BridgeError naming
    what is wrong). FIELD is one of :data:`RULE_FIELDS`, e.g. ``7=bebop-like``,
    ``autopilot:ardupilotmega,mav_type:quadrotor=arducopter-quad``, ``vendor_id:0x26ac=px4-x500``."""
    match, sep, vehicle_type = text.rpartition("=")
    if not sep or not match.strip():
        raise BridgeError(f"vehicle type rule must be SYSID=TYPE or FIELD:VALUE[,FIELD:VALUE]=TYPE, got {text!r}")
    try:
        _valid_vehicle_type(vehicle_type.strip())
    except BridgeError as err:
        raise BridgeError(f"vehicle type rule {text!r}: {err}") from err
    fields: dict[str, int] = {}
    try:
        if ":" not in match:
            fields["sysid"] = _rule_value("sysid", match.strip())
        for part in match.split(",") if ":" in match else ():
            name, colon, value = part.partition(":")
            name = name.strip()
            if not colon or name not in RULE_FIELDS:
                raise BridgeError(f"{part.strip()!r} must be FIELD:VALUE with FIELD one of {', '.join(RULE_FIELDS)}")
            if name in fields:
                raise BridgeError(f"{name} given twice")
            fields[name] = _rule_value(name, value.strip())
    except BridgeError as err:
        raise BridgeError(f"vehicle type rule {text!r}: {err}") from err
    return TypeRule(vehicle_type.strip(), **fields)


@dataclass(frozen=True)
class VehicleTypeMap:
    """The first rule that matches names a vehicle's type; with none, ``default``. A rule on
    AUTOPILOT_VERSION fields matches once the vehicle has sent one (the bridge asks for it)."""

    rules: tuple[TypeRule, ...] = ()
    default: str = DEFAULT_VEHICLE_TYPE

    @property
    def needs_autopilot_version(self) -> bool:
        return any(r.needs_autopilot_version for r in self.rules)

    def resolve(self, sysid: int, mav_type: float, autopilot: float, vendor: float, product: float) -> str:
        have = {"sysid": sysid, "mav_type": mav_type, "autopilot": autopilot, "vendor_id": vendor, "product_id": product}
        for rule in self.rules:
            if all(getattr(rule, k) is None or getattr(rule, k) == v for k, v in have.items()):
                return rule.vehicle_type
        return self.default


def mode_name(autopilot: float, mav_type: float, custom_mode: float) -> str:
    """A HEARTBEAT's flight mode by name (NaN fields: not heard yet). PX4: the simulated fleet's names
    (HOLD, MISSION, OFFBOARD, TAKEOFF, LAND), other PX4 modes by pymavlink's names (POSCTL, RTL, ...);
    ArduPilot: pymavlink's table for the vehicle type (GUIDED, LOITER, ...); else ``custom:<n>``."""
    if math.isnan(custom_mode):
        return "unknown"
    custom = int(custom_mode)
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = split_custom_mode(custom)
        fm = FlightMode.from_px4(main, sub)
        if fm is not None and fm.custom_mode == custom:
            return fm.px4_name
        name = mavutil.interpret_px4_mode(0, custom)
        return name if name != "UNKNOWN" else f"custom:{custom}"
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and not math.isnan(mav_type):
        name = (mavutil.mode_mapping_bynumber(int(mav_type)) or {}).get(custom)
        if name is not None:
            return name
    return f"custom:{custom}"


# --- settings --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """The plausibility bounds a decoded value must satisfy to reach a track (checked in the
    compiled pass, :mod:`service.bridge.tracks`; settings ``TRAJCAST_MAVLINK_*``)."""

    alt_min_m: float = -500.0  # AMSL, GLOBAL_POSITION_INT.alt, HOME_POSITION.altitude, WIND_COV.wind_alt
    alt_max_m: float = 10_000.0
    local_max_m: float = 100_000.0  # |x|, |y| of local positions and setpoints (|z| <= alt_max_m - alt_min_m)
    speed_max_m_s: float = 100.0  # |velocity| of positions and setpoints
    wind_max_m_s: float = 60.0  # horizontal wind and |vertical wind|
    time_ahead_max_s: float = 5.0

    def __post_init__(self) -> None:
        values = (self.alt_min_m, self.alt_max_m, self.local_max_m, self.speed_max_m_s, self.wind_max_m_s, self.time_ahead_max_s)
        if not all(math.isfinite(v) for v in values):
            raise BridgeError(f"MAVLink limits must be finite, got {self}")
        if not self.alt_min_m < self.alt_max_m:
            raise BridgeError(f"need alt_min_m < alt_max_m, got {self.alt_min_m}, {self.alt_max_m}")
        for name in ("local_max_m", "speed_max_m_s", "wind_max_m_s", "time_ahead_max_s"):
            if not getattr(self, name) > 0:
                raise BridgeError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass
class BridgeSettings:
    """Everything a bridge runs with, checked on construction (BridgeError)."""

    listen: list[tuple[str, int]] = field(default_factory=lambda: [parse_listen(DEFAULT_LISTEN)])
    stale_after_s: float = 3.0
    drop_after_s: float = 60.0
    reference: tuple[float, float, float] | None = None  # lat_deg, lon_deg, alt_m; None: the first vehicle's home
    type_map: VehicleTypeMap = field(default_factory=VehicleTypeMap)
    request_streams: bool = False
    rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES
    # Sockets per listen address (SO_REUSEPORT): the kernel spreads senders over them by address, so
    # each adds a receive buffer to absorb bursts, and their threads decode in parallel.
    receivers: int = 4
    record_db: str | None = None  # SQLite file for flight recording; None: no recording
    record_gap_s: float = 10.0
    signing: SigningSettings = field(default_factory=SigningSettings)  # MAVLink 2 signing keys and mode (service.bridge.signing)
    limits: Limits = field(default_factory=Limits)  # what a decoded value must satisfy to reach a track
    max_vehicles: int = 2000  # tracked at once; more new ones are refused (counted) until some are dropped
    max_vehicles_per_source: int = 256  # per source address (ip, port); a router forwarding a fleet is one source
    max_sources: int = 8192  # source addresses known at once (one with no vehicle is forgotten after drop_after_s)
    rate_per_source_msg_s: float = 20_000.0  # decoded messages per second per source address (token bucket)
    burst_per_source_msgs: float = 20_000.0  # the bucket's size: what a source may send at once

    def __post_init__(self) -> None:
        if not (0 < self.stale_after_s < self.drop_after_s):
            raise BridgeError(f"need 0 < stale_after_s < drop_after_s, got {self.stale_after_s}, {self.drop_after_s}")
        if not self.listen:
            raise BridgeError("at least one listen address is needed")
        if not 1 <= self.receivers <= 16:
            raise BridgeError(f"receivers must be in 1..16, got {self.receivers}")
        self.signing.check_listen(self.listen)
        if not 1 <= self.max_vehicles <= 100_000:
            raise BridgeError(f"max_vehicles must be in 1..100000, got {self.max_vehicles}")
        if not 1 <= self.max_vehicles_per_source <= self.max_vehicles:
            raise BridgeError(f"max_vehicles_per_source must be in 1..max_vehicles ({self.max_vehicles}), got {self.max_vehicles_per_source}")
        if not 1 <= self.max_sources <= 1_000_000:
            raise BridgeError(f"max_sources must be in 1..1000000, got {self.max_sources}")
        if not (self.rate_per_source_msg_s > 0 and math.isfinite(self.rate_per_source_msg_s)):
            raise BridgeError(f"rate_per_source_msg_s must be a positive number, got {self.rate_per_source_msg_s}")
        if not (self.burst_per_source_msgs >= 1 and math.isfinite(self.burst_per_source_msgs)):
            raise BridgeError(f"burst_per_source_msgs must be at least 1, got {self.burst_per_source_msgs}")
