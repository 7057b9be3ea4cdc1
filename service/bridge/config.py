"""The bridge's settings and the rules it reads vehicles by.

:class:`BridgeSettings` is what a :class:`~service.bridge.bridge.Bridge` runs with; both front ends
(``trajcast bridge``'s options and the service's ``TRAJCAST_*`` settings) build it with
:meth:`BridgeSettings.from_values` from the values as given, so that a bad value is refused by the
same check with the same text, named as the front end names it (``--listen: ...``,
``mavlink: ...``). Here too: listen addresses (:func:`parse_listen`), the rules that give a vehicle
its registry type (:class:`TypeRule`, :class:`VehicleTypeMap`), flight-mode names
(:func:`mode_name`) and the plausibility bounds of decoded values (:class:`Limits`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.signing import SigningMode, SigningSettings
from sim.fleet.px4 import FlightMode, split_custom_mode
from sim.frames import GEOID_UNDULATION_MAX_M
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import BridgeError

DEFAULT_LISTEN = "udpin:0.0.0.0:14550"
DEFAULT_RCVBUF_BYTES = 8 << 20


class SettingError(BridgeError):
    """A bridge setting that is not valid: ``name`` says which (a field, or from
    :meth:`BridgeSettings.from_values` the front end's name for the value), ``reason`` what is
    wrong; the message is ``"NAME: REASON"``."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@contextlib.contextmanager
def _about(name: str) -> Iterator[None]:
    """A BridgeError raised inside becomes a SettingError of ``name``."""
    try:
        yield
    except SettingError:
        raise
    except BridgeError as err:
        raise SettingError(name, str(err)) from err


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


def sysid_rule(sysid: int, vehicle_type: str) -> TypeRule:
    """The rule of one system id -> vehicle type entry (BridgeError if either is not valid)."""
    if not 1 <= sysid <= 255:
        raise BridgeError(f"system id must be in 1..255, got {sysid}")
    _valid_vehicle_type(vehicle_type)
    return TypeRule(vehicle_type, sysid=sysid)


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
        for name in ("alt_min_m", "alt_max_m", "local_max_m", "speed_max_m_s", "wind_max_m_s", "time_ahead_max_s"):
            if not math.isfinite(getattr(self, name)):
                raise SettingError(name, f"must be finite, got {getattr(self, name)}")
        if not self.alt_min_m < self.alt_max_m:
            raise SettingError("alt_min_m", f"need alt_min_m < alt_max_m, got {self.alt_min_m}, {self.alt_max_m}")
        for name in ("local_max_m", "speed_max_m_s", "wind_max_m_s", "time_ahead_max_s"):
            if not getattr(self, name) > 0:
                raise SettingError(name, f"must be > 0, got {getattr(self, name)}")


@dataclass
class BridgeSettings:
    """Everything a bridge runs with, checked on construction (SettingError naming the field); a
    front end builds it with :meth:`from_values`."""

    listen: list[tuple[str, int]] = field(default_factory=lambda: [parse_listen(DEFAULT_LISTEN)])  # []: ingest() only, start() refuses
    stale_after_s: float = 3.0
    drop_after_s: float = 60.0
    reference: tuple[float, float, float] | None = None  # lat_deg, lon_deg, alt_m AMSL; None: the first vehicle's home
    geoid_undulation_m: float | None = None  # WGS-84 ellipsoid height - AMSL over the area; None: from a vehicle's GPS_RAW_INT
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
            raise SettingError("drop_after_s", f"need 0 < stale_after_s < drop_after_s, got {self.stale_after_s}, {self.drop_after_s}")
        if self.reference is not None:
            lat, lon, alt = self.reference
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
                point = ",".join(f"{v:g}" for v in self.reference)
                raise SettingError("reference", f"out of range (latitude -90..90, longitude -180..180, a finite altitude): {point}")
        if self.geoid_undulation_m is not None and not (math.isfinite(self.geoid_undulation_m) and abs(self.geoid_undulation_m) <= GEOID_UNDULATION_MAX_M):
            raise SettingError("geoid_undulation_m", f"must be within +-{GEOID_UNDULATION_MAX_M:g} m (the geoid's span), got {self.geoid_undulation_m}")
        if not 1 <= self.receivers <= 16:
            raise SettingError("receivers", f"must be in 1..16, got {self.receivers}")
        with _about("signing_keys"):
            self.signing.check_listen(self.listen)
        if not 1 <= self.max_vehicles <= 100_000:
            raise SettingError("max_vehicles", f"must be in 1..100000, got {self.max_vehicles}")
        if not 1 <= self.max_vehicles_per_source <= self.max_vehicles:
            raise SettingError("max_vehicles_per_source", f"must be in 1..max_vehicles ({self.max_vehicles}), got {self.max_vehicles_per_source}")
        if not 1 <= self.max_sources <= 1_000_000:
            raise SettingError("max_sources", f"must be in 1..1000000, got {self.max_sources}")
        if not (self.rate_per_source_msg_s > 0 and math.isfinite(self.rate_per_source_msg_s)):
            raise SettingError("rate_per_source_msg_s", f"must be a positive number, got {self.rate_per_source_msg_s}")
        if not (self.burst_per_source_msgs >= 1 and math.isfinite(self.burst_per_source_msgs)):
            raise SettingError("burst_per_source_msgs", f"must be at least 1, got {self.burst_per_source_msgs}")

    @classmethod
    def from_values(
        cls,
        *,
        listen: Sequence[str],
        reference: tuple[float, float, float] | None,
        type_rules: Sequence[str],
        default_vehicle_type: str,
        drop_after_s: float,
        request_streams: bool,
        record_db: str | None,
        signing_mode: SigningMode | str,
        signing_keys: Mapping[str, str],
        max_vehicles: int,
        max_vehicles_per_source: int,
        rate_per_source_msg_s: float,
        burst_per_source_msgs: float,
        vehicle_types: Mapping[int, str] | None = None,
        limits: Mapping[str, float] | None = None,
        max_sources: int | None = None,
        names: Mapping[str, str] | None = None,
        geoid_undulation_m: float | None = None,
    ) -> BridgeSettings:
        """The settings from a front end's values as given: listen addresses and type rules as
        text, ``vehicle_types`` as system id -> type (these rules first), signing keys as
        ``{scope: key text}``, ``limits`` as :class:`Limits` fields (None: the defaults, as for
        ``max_sources``). A value that is not valid raises SettingError ``"NAME: what is wrong"``,
        NAME the front end's name for the parameter in ``names`` (else the parameter's own; the
        limits by their Limits field names)."""
        label = names or {}
        try:
            with _about("listen"):
                addresses = [parse_listen(x) for x in listen]
            with _about("vehicle_types"):
                by_sysid = [sysid_rule(s, t) for s, t in (vehicle_types or {}).items()]
            with _about("type_rules"):
                rules = [parse_type_rule(x) for x in type_rules]
            with _about("signing_keys" if signing_keys else "signing_mode"):
                signing = SigningSettings.from_text(signing_keys, signing_mode)
            optional: dict[str, Any] = {}  # None: the field's default
            if limits is not None:
                optional["limits"] = Limits(**limits)
            if max_sources is not None:
                optional["max_sources"] = max_sources
            return cls(
                listen=addresses,
                reference=reference,
                geoid_undulation_m=geoid_undulation_m,
                type_map=VehicleTypeMap((*by_sysid, *rules), default_vehicle_type),
                drop_after_s=drop_after_s,
                request_streams=request_streams,
                record_db=record_db,
                signing=signing,
                max_vehicles=max_vehicles,
                max_vehicles_per_source=max_vehicles_per_source,
                rate_per_source_msg_s=rate_per_source_msg_s,
                burst_per_source_msgs=burst_per_source_msgs,
                **optional,
            )
        except SettingError as err:
            raise SettingError(label.get(err.name, err.name), err.reason) from err
