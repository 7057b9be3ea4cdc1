"""MAVLink telemetry logs (``.tlog``) and ArduPilot DataFlash logs (``.bin``), both read with
pymavlink: see :mod:`models.logs` for the messages used and in what order.

MAVLink's integer encodings (latitude and longitude in degrees x 1e7, altitudes in millimetres,
``time_boot_ms``) are decoded here with the constants below; frames and geodesy go through
:mod:`sim.frames` (by way of :mod:`models.logs_common`).
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.logs_common import (
    ABSENT,
    Origin,
    Sources,
    Stream,
    assemble,
    first_origin,
    gather_setpoints,
    geodetic_rows_ok,
    hold,
    mavutil,
    nearest_join,
    none_of,
    pair,
    plural,
)
from sim.flight import Flight
from sim.frames import geodetic_problem
from trajcast.errors import FlightLogError

log = logging.getLogger(__name__)

DEG_PER_E7 = 1e-7  # MAVLink latitude/longitude fields: degrees x 1e7
M_PER_MM = 1e-3
S_PER_MS = 1e-3
S_PER_US = 1e-6

TLOG_LOCAL_POSITION = "LOCAL_POSITION_NED"
TLOG_GLOBAL_POSITION = "GLOBAL_POSITION_INT"
TLOG_SETPOINT_LOCAL = "POSITION_TARGET_LOCAL_NED"
TLOG_SETPOINT_GLOBAL = "POSITION_TARGET_GLOBAL_INT"
TLOG_MISSION = "MISSION_ITEM_INT"  # with MISSION_CURRENT: the current item is the setpoint
TLOG_WIND = "WIND_COV"
TLOG_SETPOINTS = (TLOG_SETPOINT_LOCAL, TLOG_SETPOINT_GLOBAL, TLOG_MISSION)

# HEARTBEAT types that are not the vehicle (MAV_TYPE_<name>); with MAV_AUTOPILOT_INVALID, these are
# ground stations, companion computers and peripherals
NON_VEHICLE_TYPES = (
    "GCS",
    "ONBOARD_CONTROLLER",
    "GIMBAL",
    "CAMERA",
    "ADSB",
    "ANTENNA_TRACKER",
    "CHARGING_STATION",
    "FLARM",
    "SERVO",
    "ODID",
    "BATTERY",
    "PARACHUTE",
    "LOG",
    "OSD",
    "IMU",
    "GPS",
    "WINCH",
    "ILLUMINATOR",
)
MISSION_MODES = ("AUTO", "MISSION")  # pymavlink's mode names of flying a mission (ArduPilot, PX4)
# mission commands whose latitude, longitude, altitude is where the vehicle is sent (MAV_CMD_NAV_<name>)
NAV_COMMANDS_WITH_POSITION = ("WAYPOINT", "SPLINE_WAYPOINT", "LOITER_UNLIM", "LOITER_TURNS", "LOITER_TIME", "LOITER_TO_ALT", "LAND", "TAKEOFF")

_TYPE_MASK_POSITION_IGNORE = 0b111  # bits 0-2: x, y, z ignored
_TYPE_MASK_YAW_IGNORE = 1 << 10
_GPS_FIX_3D = 3  # GPS_RAW_INT.fix_type, DataFlash GPS.Status: 3 = 3-D fix and better
_MISSION_MODE_IN_MISSION = 1  # MISSION_CURRENT.mission_mode: 0 unknown (older autopilots), 1 in a mission mode


@dataclass(frozen=True)
class _Frames:
    """MAV_FRAME values, looked up in pymavlink's dialect."""

    local_ned: int
    amsl: frozenset[int]  # altitude above mean sea level
    relative: frozenset[int]  # altitude above home

    @classmethod
    def of(cls, mavlink: ModuleType) -> _Frames:
        return cls(
            mavlink.MAV_FRAME_LOCAL_NED,
            frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}),
            frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}),
        )

    def alt_amsl_m(self, frame: NDArray[np.float64], alt_m: NDArray[np.float64], home_alt_m: float | None) -> NDArray[np.float64]:
        """Altitude above mean sea level: as given, or above home plus home's; NaN for other frames
        (above terrain, local) or relative ones without a home altitude."""
        out = np.full(alt_m.shape, np.nan)
        amsl = np.isin(frame, list(self.amsl))
        out[amsl] = alt_m[amsl]
        if home_alt_m is not None:
            rel = np.isin(frame, list(self.relative))
            out[rel] = alt_m[rel] + home_alt_m
        return out


def _nav_commands(mavlink: ModuleType) -> list[int]:
    return [getattr(mavlink, f"MAV_CMD_NAV_{name}") for name in NAV_COMMANDS_WITH_POSITION if hasattr(mavlink, f"MAV_CMD_NAV_{name}")]


def _enum_name(mavlink: ModuleType, enum: str, value: float) -> str:
    entry = mavlink.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum} {int(value)}"


def _table(rows: list[tuple[float, ...]], n_cols: int) -> NDArray[np.float64]:
    return np.asarray(rows, dtype=np.float64).reshape(-1, n_cols)


# --- tlog -------------------------------------------------------------------------------------------

# per message: the fields kept, after (system, component, tlog time)
_TLOG_FIELDS: dict[str, tuple[str, ...]] = {
    "HEARTBEAT": ("type", "autopilot"),
    TLOG_LOCAL_POSITION: ("time_boot_ms", "x", "y", "z"),
    TLOG_GLOBAL_POSITION: ("time_boot_ms", "lat", "lon", "alt", "relative_alt"),
    "GPS_RAW_INT": ("fix_type",),
    "HOME_POSITION": ("latitude", "longitude", "altitude"),
    "GPS_GLOBAL_ORIGIN": ("latitude", "longitude", "altitude"),
    TLOG_SETPOINT_LOCAL: ("time_boot_ms", "coordinate_frame", "type_mask", "x", "y", "z", "yaw"),
    TLOG_SETPOINT_GLOBAL: ("time_boot_ms", "coordinate_frame", "type_mask", "lat_int", "lon_int", "alt", "yaw"),
    TLOG_MISSION: ("target_system", "target_component", "seq", "frame", "command", "x", "y", "z", "mission_type"),
    "MISSION_CURRENT": ("seq", "mission_mode"),
    TLOG_WIND: ("wind_x", "wind_y", "wind_z"),
}


@dataclass
class _Tlog:
    """The tlog's messages of interest: per type a table (system, component, tlog time s, fields...)."""

    tables: dict[str, NDArray[np.float64]]
    modes: list[str]  # per HEARTBEAT row, pymavlink's name of its flight mode

    def col(self, kind: str, field: str) -> NDArray[np.float64]:
        return self.tables[kind][:, 3 + _TLOG_FIELDS[kind].index(field)]

    def count(self, kind: str) -> int:
        return int(self.tables[kind].shape[0])


def _parse_tlog(path: Path, mav: ModuleType) -> _Tlog:
    rows: dict[str, list[tuple[float, ...]]] = {kind: [] for kind in _TLOG_FIELDS}
    modes: list[str] = []
    try:
        conn = mav.mavlink_connection(str(path))
    except (OSError, ValueError, struct.error) as err:
        raise FlightLogError(f"{path}: cannot open MAVLink telemetry log ({err})") from err
    try:
        while (msg := conn.recv_match(type=list(_TLOG_FIELDS), blocking=False)) is not None:
            kind = msg.get_type()
            rows[kind].append((msg.get_srcSystem(), msg.get_srcComponent(), msg._timestamp, *(float(getattr(msg, f, 0)) for f in _TLOG_FIELDS[kind])))
            if kind == "HEARTBEAT":
                modes.append(mav.mode_string_v10(msg))
    except (OSError, ValueError, struct.error) as err:
        raise FlightLogError(f"{path}: cannot parse MAVLink telemetry log ({err})") from err
    finally:
        conn.close()
    return _Tlog({kind: _table(r, 3 + len(_TLOG_FIELDS[kind])) for kind, r in rows.items()}, modes)


def _from(table: NDArray[np.float64], source: tuple[int, int]) -> NDArray[np.bool_]:
    return (table[:, 0] == source[0]) & (table[:, 1] == source[1])


def _select_vehicle(path: Path, tlog: _Tlog, mav: ModuleType) -> tuple[tuple[int, int], dict[str, Any]]:
    """The vehicle's (system, component): a HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID and
    whose type is not a ground station, companion or peripheral; of several, the one that sent most
    position messages. Without any HEARTBEAT, the source of most position messages (not system 255)."""
    mavlink = mav.mavlink
    hb = tlog.tables["HEARTBEAT"]
    non_vehicle = [getattr(mavlink, f"MAV_TYPE_{name}") for name in NON_VEHICLE_TYPES if hasattr(mavlink, f"MAV_TYPE_{name}")]
    is_vehicle = (hb[:, 4] != mavlink.MAV_AUTOPILOT_INVALID) & ~np.isin(hb[:, 3], non_vehicle)

    def n_positions(source: tuple[int, int]) -> int:
        return sum(int(np.count_nonzero(_from(tlog.tables[k], source))) for k in (TLOG_LOCAL_POSITION, TLOG_GLOBAL_POSITION))

    def describe(i: int) -> str:
        return f"{_enum_name(mavlink, 'MAV_TYPE', hb[i, 3])}, {_enum_name(mavlink, 'MAV_AUTOPILOT', hb[i, 4])}"

    first_row: dict[tuple[int, int], int] = {}
    for i in range(hb.shape[0]):
        first_row.setdefault((int(hb[i, 0]), int(hb[i, 1])), i)
    vehicles = [s for s, i in first_row.items() if is_vehicle[i]]
    if vehicles:
        vehicle = max(vehicles, key=n_positions)  # max keeps the first seen among equals
        meta: dict[str, Any] = {"vehicle": describe(first_row[vehicle])}
        if len(vehicles) > 1:
            log.info("%s: %d vehicles in the log; using %d/%d, the one with most position messages", path, len(vehicles), *vehicle)
            meta["other_vehicles"] = [f"{s[0]}/{s[1]} ({describe(first_row[s])})" for s in vehicles if s != vehicle]
        return vehicle, meta
    if hb.shape[0]:
        others = ", ".join(f"{s[0]}/{s[1]} ({describe(i)})" for s, i in first_row.items())
        raise FlightLogError(f"{path}: no vehicle HEARTBEAT: the log's heartbeats are all from ground stations, companions or peripherals ({others})")
    senders: dict[tuple[int, int], int] = {}
    for kind in (TLOG_LOCAL_POSITION, TLOG_GLOBAL_POSITION):
        for sys_id, comp_id in tlog.tables[kind][:, :2].astype(int).tolist():
            if sys_id != 255:
                senders[(sys_id, comp_id)] = senders.get((sys_id, comp_id), 0) + 1
    if not senders:
        raise FlightLogError(f"{path}: no HEARTBEAT and no {TLOG_LOCAL_POSITION} or {TLOG_GLOBAL_POSITION} from a vehicle: no vehicle in this MAVLink log")
    vehicle = max(senders, key=lambda s: senders[s])
    log.info("%s: no HEARTBEAT; taking %d/%d, the sender of most position messages, as the vehicle", path, *vehicle)
    return vehicle, {"vehicle": "unknown: no HEARTBEAT in the log (the sender of most position messages)"}


class _Clock:
    """The vehicle's boot clock (``time_boot_ms``) when its position messages carry it; messages
    without it are placed by their tlog time minus the median lag of the position messages."""

    def __init__(self, tlog: _Tlog, vehicle: tuple[int, int]) -> None:
        boot, wall = [], []
        for kind in (TLOG_LOCAL_POSITION, TLOG_GLOBAL_POSITION):
            mine = _from(tlog.tables[kind], vehicle)
            boot.append(tlog.col(kind, "time_boot_ms")[mine] * S_PER_MS)
            wall.append(tlog.tables[kind][mine, 2])
        boot_s, wall_s = np.concatenate(boot), np.concatenate(wall)
        self.boot = bool(np.any(boot_s != 0))
        self.lag_s = float(np.median(wall_s - boot_s)) if self.boot else 0.0
        self.name = "time_boot_ms" if self.boot else "tlog timestamp"

    def of_boot(self, time_boot_ms: NDArray[np.float64], wall_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return time_boot_ms * S_PER_MS if self.boot else wall_s

    def of_wall(self, wall_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return wall_s - self.lag_s


def read_tlog(path: Path) -> Flight:
    mav = mavutil()
    mavlink = mav.mavlink
    tlog = _parse_tlog(path, mav)
    vehicle, meta = _select_vehicle(path, tlog, mav)
    mine = {kind: _from(table, vehicle) for kind, table in tlog.tables.items()}
    ignored = sum(int(np.count_nonzero(~m)) for k, m in mine.items() if k != TLOG_MISSION)
    if ignored:
        log.info("%s: using %d/%d only; %d messages from other systems or components ignored", path, *vehicle, ignored)
    tables = {kind: table[mine[kind]] for kind, table in tlog.tables.items()}
    clock = _Clock(tlog, vehicle)
    frames = _Frames.of(mavlink)
    meta = {"source": str(path), "format": "tlog", "system": vehicle[0], "component": vehicle[1], **meta, "time_base": clock.name}

    lpn = tables[TLOG_LOCAL_POSITION]
    local = None
    local_report = f"no {TLOG_LOCAL_POSITION}"
    if lpn.shape[0]:
        t = clock.of_boot(lpn[:, 3], lpn[:, 2])
        local = Stream(
            TLOG_LOCAL_POSITION, ("x", "y", "z"), t, lpn[:, 4:7], note={"altitude": f"{TLOG_LOCAL_POSITION}.z (down from the autopilot's local origin)"}
        )
        local_report = f"{TLOG_LOCAL_POSITION}: {lpn.shape[0]} messages"

    gpi = tables[TLOG_GLOBAL_POSITION]
    gpi_geo = np.column_stack([gpi[:, 4] * DEG_PER_E7, gpi[:, 5] * DEG_PER_E7, gpi[:, 6] * M_PER_MM])
    gpi_ok = geodetic_rows_ok(gpi_geo)
    glob, glob_report = _tlog_global_position(tables, clock, gpi_geo, gpi_ok)

    tie, tie_report = first_origin("GPS_GLOBAL_ORIGIN", _geo_e7(tables["GPS_GLOBAL_ORIGIN"]))
    home, home_report = first_origin("HOME_POSITION", _geo_e7(tables["HOME_POSITION"]))
    fix, fix_report = _first_fix(tables, gpi_geo, gpi_ok)
    anchors = [o for o in (home, fix) if o is not None]
    home_alt_m, home_alt_source = _home_alt(home, gpi, gpi_ok)

    setpoints, found = gather_setpoints(
        (
            (TLOG_SETPOINT_LOCAL, lambda: _tlog_local_setpoints(tables, clock, frames)),
            (TLOG_SETPOINT_GLOBAL, lambda: _tlog_global_setpoints(tables, clock, frames, home_alt_m, home_alt_source)),
            (TLOG_MISSION, lambda: _tlog_mission(tlog, tables, vehicle, clock, frames, home_alt_m, home_alt_source, mav)),
        )
    )
    sources = Sources(
        local_position=local,
        global_position=glob,
        setpoints=setpoints,
        local_tie=tie,
        anchors=anchors,
        position_report="; ".join((local_report, glob_report, tie_report, home_report, fix_report)),
        setpoint_report=none_of(TLOG_SETPOINTS, found),
        tie_name="GPS_GLOBAL_ORIGIN",
        local_name=TLOG_LOCAL_POSITION,
        global_name=TLOG_GLOBAL_POSITION,
    )
    try:
        position, setpoint, paired = pair(path, sources)
    except FlightLogError as err:
        raise FlightLogError(f"{err} [vehicle {vehicle[0]}/{vehicle[1]}: {meta['vehicle']}]") from err
    wind = tables[TLOG_WIND]
    wind_stream = Stream(TLOG_WIND, ("wind_x", "wind_y", "wind_z"), clock.of_wall(wind[:, 2]), wind[:, 3:6]) if wind.shape[0] else None
    return assemble(path, position, setpoint, wind_stream, {**meta, **paired})


def _geo_e7(table: NDArray[np.float64]) -> NDArray[np.float64]:
    """(lat_deg, lon_deg, alt_m) of HOME_POSITION / GPS_GLOBAL_ORIGIN rows (degE7, degE7, mm AMSL)."""
    return np.column_stack([table[:, 3] * DEG_PER_E7, table[:, 4] * DEG_PER_E7, table[:, 5] * M_PER_MM])


def _tlog_global_position(tables: dict[str, NDArray[np.float64]], clock: _Clock, geo: NDArray[np.float64], ok: NDArray[np.bool_]) -> tuple[Stream | None, str]:
    gpi = tables[TLOG_GLOBAL_POSITION]
    if gpi.shape[0] == 0:
        return None, f"no {TLOG_GLOBAL_POSITION}"
    if not np.any(ok):
        return None, f"{gpi.shape[0]} {TLOG_GLOBAL_POSITION} but none with a valid position ({geodetic_problem(*geo[0].tolist())})"
    note: dict[str, Any] = {"altitude": f"{TLOG_GLOBAL_POSITION}.alt (AMSL; relative_alt unused)"}
    if not np.all(ok):
        note["position_invalid_dropped"] = int(np.sum(~ok))
    t = clock.of_boot(gpi[ok, 3], gpi[ok, 2])
    stream = Stream(TLOG_GLOBAL_POSITION, ("lat_deg", "lon_deg", "alt_m"), t, geo[ok], geodetic=True, note=note)
    return stream, f"{TLOG_GLOBAL_POSITION}: {int(ok.sum())} valid of {gpi.shape[0]}"


def _first_fix(tables: dict[str, NDArray[np.float64]], gpi_geo: NDArray[np.float64], gpi_ok: NDArray[np.bool_]) -> tuple[Origin | None, str]:
    """The first valid GLOBAL_POSITION_INT received while the last GPS_RAW_INT had a 3-D fix."""
    raw = tables["GPS_RAW_INT"]
    if raw.shape[0] == 0:
        return None, "no GPS_RAW_INT (for a first 3-D fix)"
    fix_type = raw[:, 3]
    if not np.any(fix_type >= _GPS_FIX_3D):
        return None, f"no GPS_RAW_INT with a 3-D fix ({raw.shape[0]} messages, best fix_type {int(fix_type.max())})"
    gpi_t = tables[TLOG_GLOBAL_POSITION][:, 2]
    idx = np.searchsorted(raw[:, 2], gpi_t, side="right") - 1
    with_fix = gpi_ok & (idx >= 0) & (fix_type[np.maximum(idx, 0)] >= _GPS_FIX_3D)
    if not np.any(with_fix):
        return None, f"no valid {TLOG_GLOBAL_POSITION} while GPS_RAW_INT had a 3-D fix"
    lat, lon, alt = gpi_geo[int(np.argmax(with_fix))].tolist()
    origin = Origin(f"first {TLOG_GLOBAL_POSITION} with a 3-D fix", lat, lon, alt)
    return origin, origin.describe()


def _home_alt(home: Origin | None, gpi: NDArray[np.float64], gpi_ok: NDArray[np.bool_]) -> tuple[float | None, str]:
    """Home's altitude AMSL, for setpoints given above home: HOME_POSITION's, else what
    GLOBAL_POSITION_INT implies (alt - relative_alt, its median)."""
    if home is not None:
        return home.alt_m, "HOME_POSITION.altitude"
    if np.any(gpi_ok):
        return float(np.median(gpi[gpi_ok, 6] - gpi[gpi_ok, 7])) * M_PER_MM, f"{TLOG_GLOBAL_POSITION}.alt - relative_alt"
    return None, "none"


def _tlog_local_setpoints(tables: dict[str, NDArray[np.float64]], clock: _Clock, frames: _Frames) -> tuple[Stream | None, str]:
    sp = tables[TLOG_SETPOINT_LOCAL]
    if sp.shape[0] == 0:
        return None, ABSENT
    frame, mask = sp[:, 4].astype(np.int64), sp[:, 5].astype(np.int64)
    usable = (frame == frames.local_ned) & (mask & _TYPE_MASK_POSITION_IGNORE == 0)
    if not np.any(usable):
        return None, f"all {sp.shape[0]} ignore a position axis (type_mask bits 0-2) or are not in MAV_FRAME_LOCAL_NED"
    values = sp[:, 6:10].copy()
    values[~usable, :3] = np.nan  # in force, but not a position setpoint
    values[mask & _TYPE_MASK_YAW_IGNORE != 0, 3] = np.nan
    note = {"setpoint_not_position": int(np.sum(~usable))} if not np.all(usable) else {}
    return Stream(TLOG_SETPOINT_LOCAL, ("x", "y", "z", "yaw"), clock.of_boot(sp[:, 3], sp[:, 2]), values, note=note), ""


def _tlog_global_setpoints(
    tables: dict[str, NDArray[np.float64]], clock: _Clock, frames: _Frames, home_alt_m: float | None, home_alt_source: str
) -> tuple[Stream | None, str]:
    sp = tables[TLOG_SETPOINT_GLOBAL]
    if sp.shape[0] == 0:
        return None, ABSENT
    frame, mask = sp[:, 4], sp[:, 5].astype(np.int64)
    geo = np.column_stack([sp[:, 6] * DEG_PER_E7, sp[:, 7] * DEG_PER_E7, frames.alt_amsl_m(frame, sp[:, 8], home_alt_m)])
    usable = (mask & _TYPE_MASK_POSITION_IGNORE == 0) & np.isfinite(geo[:, 2]) & geodetic_rows_ok(geo)
    if not np.any(usable):
        return None, f"all {sp.shape[0]} ignore a position axis (type_mask bits 0-2), lack a position or have an altitude frame that cannot be converted"
    values = np.column_stack([geo, sp[:, 9]])
    values[~usable, :3] = np.nan
    values[mask & _TYPE_MASK_YAW_IGNORE != 0, 3] = np.nan
    note: dict[str, Any] = {"setpoint_altitude": _altitude_kinds(frame[usable], frames, home_alt_source)}
    if not np.all(usable):
        note["setpoint_not_position"] = int(np.sum(~usable))
    return Stream(TLOG_SETPOINT_GLOBAL, ("lat_deg", "lon_deg", "alt_m", "yaw"), clock.of_boot(sp[:, 3], sp[:, 2]), values, geodetic=True, note=note), ""


def _altitude_kinds(frame: NDArray[np.float64], frames: _Frames, home_alt_source: str) -> str:
    kinds = []
    if np.any(np.isin(frame, list(frames.amsl))):
        kinds.append("AMSL")
    if np.any(np.isin(frame, list(frames.relative))):
        kinds.append(f"above home (+ home AMSL from {home_alt_source})")
    return ", ".join(kinds)


def _tlog_mission(
    tlog: _Tlog,
    tables: dict[str, NDArray[np.float64]],
    vehicle: tuple[int, int],
    clock: _Clock,
    frames: _Frames,
    home_alt_m: float | None,
    home_alt_source: str,
    mav: ModuleType,
) -> tuple[Stream | None, str]:
    """The mission item the vehicle flies: MISSION_CURRENT names its seq; the item is the last
    MISSION_ITEM_INT of that seq received before (else the first after), from the vehicle (a
    download) or to it (an upload). In force only in a mission mode: MISSION_CURRENT.mission_mode
    where the autopilot reports it, else the HEARTBEAT's flight mode (AUTO, MISSION)."""
    current = tables["MISSION_CURRENT"]
    if current.shape[0] == 0:
        return None, ABSENT if tlog.count(TLOG_MISSION) == 0 else "mission items but no MISSION_CURRENT (which item is flown)"
    items_all = tlog.tables[TLOG_MISSION]
    to_vehicle = (items_all[:, 3] == vehicle[0]) | _from(items_all, vehicle)
    items = items_all[to_vehicle & (items_all[:, 11] == 0)]  # mission_type 0: the mission (not fence, rally)
    seqs = sorted({int(s) for s in current[:, 3]})
    if items.shape[0] == 0:
        return None, f"{plural(current.shape[0], 'MISSION_CURRENT message')} (seq {', '.join(map(str, seqs[:5]))}) but no mission item in the log"
    mode = current[:, 4]
    if np.any(mode != 0):
        in_mission = mode == _MISSION_MODE_IN_MISSION
        mode_source = "MISSION_CURRENT.mission_mode"
    else:
        hb = tables["HEARTBEAT"]
        vehicle_modes = [m for m, keep in zip(tlog.modes, _from(tlog.tables["HEARTBEAT"], vehicle), strict=True) if keep]
        if hb.shape[0]:
            flying = np.array([m in MISSION_MODES for m in vehicle_modes], dtype=np.float64)
            in_mission = hold(hb[:, 2], flying, current[:, 2]) > 0
            in_mission &= current[:, 2] >= hb[0, 2]
            mode_source = "HEARTBEAT mode " + "/".join(MISSION_MODES)
        else:
            in_mission = np.ones(current.shape[0], dtype=bool)
            mode_source = "unknown (no HEARTBEAT)"
    nav = _nav_commands(mav.mavlink)
    values = np.full((current.shape[0], 4), np.nan)
    for i, (t_wall, seq) in enumerate(current[:, [2, 3]].tolist()):
        if not in_mission[i]:
            continue
        same = items[items[:, 5] == seq]
        if same.shape[0] == 0:
            continue
        before = same[same[:, 2] <= t_wall]
        item = before[-1] if before.shape[0] else same[0]
        if int(item[7]) not in nav:
            continue
        alt = frames.alt_amsl_m(item[6:7], item[10:11], home_alt_m)[0]
        values[i, :3] = (item[8] * DEG_PER_E7, item[9] * DEG_PER_E7, alt)
    ok = np.all(np.isfinite(values[:, :3]), axis=1)
    ok[ok] = geodetic_rows_ok(values[ok])
    values[~ok, :3] = np.nan
    if not np.any(ok):
        return None, (
            f"{plural(current.shape[0], 'MISSION_CURRENT message')} and {plural(items.shape[0], 'mission item')}, "
            f"but no item with a position was current in a mission mode ({mode_source})"
        )
    note = {"mission_mode": mode_source, "setpoint_altitude": _altitude_kinds(items[:, 6], frames, home_alt_source)}
    return Stream(TLOG_MISSION, ("lat_deg", "lon_deg", "alt_m", "yaw"), clock.of_wall(current[:, 2]), values, geodetic=True, streamed=False, note=note), ""


# --- ArduPilot DataFlash (.bin) -------------------------------------------------------------------

DF_LOCAL_POSITIONS = ("XKF1", "NKF1")  # EKF3, EKF2: PN, PE, PD metres NED from the EKF origin
DF_GLOBAL_POSITION = "POS"  # the AHRS's position: Lat, Lng, Alt (AMSL)
DF_ORIGIN = "ORGN"  # Type 0: the EKF origin, 1: home
DF_GPS = "GPS"
DF_SETPOINT = "PSCN/PSCE/PSCD"  # the position controller's targets TPN, TPE, TPD (newer ArduPilot)
DF_SETPOINT_MESSAGES = (("PSCN", "TPN"), ("PSCE", "TPE"), ("PSCD", "TPD"))
DF_OLD_SETPOINTS = ("PSC", "PSCZ")  # older ArduPilot; not read
DF_MISSIONS = ("MISE", "CMD")  # MISE: executed mission items; CMD: executed in versions without MISE, uploaded in those with it
DF_MODE = "MODE"
DF_WINDS = ("XKF2", "NKF2")  # VWN, VWE
_ORGN_EKF_ORIGIN = 0
_ORGN_HOME = 1

# per message: the columns read (TimeUS first); instance columns (C, I) may be absent
_DF_FIELDS: dict[str, tuple[str, ...]] = {
    **{name: ("TimeUS", "C", "PN", "PE", "PD") for name in DF_LOCAL_POSITIONS},
    DF_GLOBAL_POSITION: ("TimeUS", "Lat", "Lng", "Alt", "RelHomeAlt"),
    DF_ORIGIN: ("TimeUS", "Type", "Lat", "Lng", "Alt"),
    DF_GPS: ("TimeUS", "I", "Status", "Lat", "Lng", "Alt"),
    **{name: ("TimeUS", field) for name, field in DF_SETPOINT_MESSAGES},
    **{name: ("TimeUS", "CNum", "CId", "Lat", "Lng", "Alt", "Frame") for name in DF_MISSIONS},
    DF_MODE: ("TimeUS", "Mode"),
    **{name: ("TimeUS", "C", "VWN", "VWE") for name in DF_WINDS},
}
_DF_OPTIONAL = {"C", "I", "RelHomeAlt"}


@dataclass
class _DataFlash:
    tables: dict[str, NDArray[np.float64]]  # per message: the _DF_FIELDS columns (absent optional ones: 0 / NaN)
    present: set[str]  # message names the log defines (FMT)
    mode_names: dict[int, str]

    def col(self, kind: str, field: str) -> NDArray[np.float64]:
        return self.tables[kind][:, _DF_FIELDS[kind].index(field)]

    def t_s(self, kind: str) -> NDArray[np.float64]:
        return self.col(kind, "TimeUS") * S_PER_US

    def count(self, kind: str) -> int:
        return int(self.tables.get(kind, np.zeros((0, 1))).shape[0])


def _parse_dataflash(path: Path) -> _DataFlash:
    from pymavlink import DFReader

    mav = mavutil()
    try:
        dfl = DFReader.DFReader_binary(str(path))
    except (OSError, ValueError, struct.error, IndexError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise FlightLogError(f"{path}: not a readable DataFlash log ({err})") from err
    try:
        columns = {fmt.name: list(fmt.columns) for fmt in dfl.formats.values()}
        if set(columns) <= {"FMT"}:
            raise FlightLogError(f"{path}: no DataFlash message definitions (FMT): not an ArduPilot DataFlash log")
        wanted = {}
        for name, fields in _DF_FIELDS.items():
            have = columns.get(name)
            if have is not None and all(f in have or f in _DF_OPTIONAL for f in fields):
                wanted[name] = [f if f in have else None for f in fields]
        rows: dict[str, list[tuple[float, ...]]] = {name: [] for name in wanted}
        modes: list[object] = []
        if wanted:
            while (msg := dfl.recv_match(type=list(wanted))) is not None:
                kind = msg.get_type()
                if kind == DF_MODE:
                    modes.append(msg.Mode)
                    rows[kind].append((float(msg.TimeUS), float(len(modes) - 1)))
                    continue
                rows[kind].append(tuple(_df_value(msg, f) for f in wanted[kind]))
        mapping = mav.mode_mapping_bynumber(dfl.mav_type) or {}
    except (OSError, ValueError, struct.error, IndexError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise FlightLogError(f"{path}: cannot parse DataFlash log ({err})") from err
    finally:
        dfl.close()
    tables = {name: _table(r, len(_DF_FIELDS[name])) for name, r in rows.items()}
    # MODE.Mode: a number (named through the vehicle type's mode table) or, in old logs, a name
    names = {i: (str(m).upper() if isinstance(m, str) else str(mapping.get(int(m), f"Mode({int(m)})"))) for i, m in enumerate(modes)}  # type: ignore[call-overload]
    return _DataFlash(tables, set(columns), names)


def _df_value(msg: Any, field: str | None) -> float:
    if field is None:  # an optional column the log's version lacks
        return float("nan")
    value = getattr(msg, field)
    return float(value) if isinstance(value, (int, float)) else float("nan")


def _lowest_instance(df: _DataFlash, kind: str, field: str) -> NDArray[np.float64]:
    """Rows of the lowest instance (EKF core C, GPS instance I) of a multi-instance message."""
    table = df.tables[kind]
    inst = np.nan_to_num(df.col(kind, field), nan=0.0)  # a log without instances: all instance 0
    return table[inst == inst.min()] if table.shape[0] else table


def read_dataflash(path: Path) -> Flight:
    mav = mavutil()
    df = _parse_dataflash(path)
    frames = _Frames.of(mav.mavlink)

    local = None
    local_report = f"none of {', '.join(DF_LOCAL_POSITIONS)}"
    name = next((n for n in DF_LOCAL_POSITIONS if df.count(n)), None)
    if name is not None:
        rows = _lowest_instance(df, name, "C")
        t = rows[:, 0] * S_PER_US
        local = Stream(name, ("PN", "PE", "PD"), t, rows[:, 2:5], note={"altitude": f"{name}.PD (down from the EKF origin)"})
        local_report = f"{name}: {rows.shape[0]} samples"

    glob = None
    glob_report = f"no {DF_GLOBAL_POSITION}"
    pos_ok = np.zeros(0, dtype=bool)
    if df.count(DF_GLOBAL_POSITION):
        geo = df.tables[DF_GLOBAL_POSITION][:, 1:4]
        pos_ok = geodetic_rows_ok(geo)
        if np.any(pos_ok):
            note: dict[str, Any] = {"altitude": f"{DF_GLOBAL_POSITION}.Alt (AMSL)"}
            if not np.all(pos_ok):
                note["position_invalid_dropped"] = int(np.sum(~pos_ok))
            glob = Stream(DF_GLOBAL_POSITION, ("lat_deg", "lon_deg", "alt_m"), df.t_s(DF_GLOBAL_POSITION)[pos_ok], geo[pos_ok], geodetic=True, note=note)
            glob_report = f"{DF_GLOBAL_POSITION}: {int(pos_ok.sum())} valid of {pos_ok.size}"
        else:
            glob_report = f"{df.count(DF_GLOBAL_POSITION)} {DF_GLOBAL_POSITION} but none with a valid position"

    orgn = df.tables.get(DF_ORIGIN, np.zeros((0, 5)))
    tie, tie_report = first_origin("ORGN Type 0 (EKF origin)", orgn[orgn[:, 1] == _ORGN_EKF_ORIGIN, 2:5])
    home, home_report = first_origin("ORGN Type 1 (home)", orgn[orgn[:, 1] == _ORGN_HOME, 2:5])
    gps = _lowest_instance(df, DF_GPS, "I") if df.count(DF_GPS) else np.zeros((0, 6))
    good = gps[gps[:, 2] >= _GPS_FIX_3D] if gps.shape[0] else gps
    fix, fix_report = first_origin("first GPS with Status >= 3", good[:, 3:6])
    if gps.shape[0] and good.shape[0] == 0:
        fix_report = f"no GPS with Status >= 3 ({gps.shape[0]} samples, best Status {int(gps[:, 2].max())})"
    home_alt_m, home_alt_source = (home.alt_m, "ORGN Type 1") if home is not None else (None, "none")
    if home_alt_m is None and np.any(pos_ok):
        pos = df.tables[DF_GLOBAL_POSITION][pos_ok]
        if np.all(np.isfinite(pos[:, 4])):
            home_alt_m, home_alt_source = float(np.median(pos[:, 3] - pos[:, 4])), f"{DF_GLOBAL_POSITION}.Alt - RelHomeAlt"

    mission_key = "/".join(DF_MISSIONS)
    setpoints, found = gather_setpoints(((DF_SETPOINT, lambda: _df_psc(df)), (mission_key, lambda: _df_mission(df, frames, home_alt_m, home_alt_source, mav))))
    sources = Sources(
        local_position=local,
        global_position=glob,
        setpoints=setpoints,
        local_tie=tie,
        anchors=[o for o in (home, fix) if o is not None],
        position_report="; ".join((local_report, glob_report, tie_report, home_report, fix_report)),
        setpoint_report=none_of((DF_SETPOINT, mission_key), found),
        tie_name="ORGN Type 0 (the EKF origin)",
        local_name="/".join(DF_LOCAL_POSITIONS),
        global_name=DF_GLOBAL_POSITION,
    )
    position, setpoint, paired = pair(path, sources)
    return assemble(path, position, setpoint, _df_wind(df), {"source": str(path), "format": "bin", "time_base": "TimeUS", **paired})


def _df_psc(df: _DataFlash) -> tuple[Stream | None, str]:
    """TPN, TPE, TPD joined by time: each PSCN with the PSCE and PSCD logged nearest to it (the
    controller writes the three one after another), within half the PSCN interval."""
    counts = {name: df.count(name) for name, _ in DF_SETPOINT_MESSAGES}
    if not all(counts.values()):
        old = [n for n in DF_OLD_SETPOINTS if n in df.present]
        if not any(counts.values()) and not old:
            return None, ABSENT
        text = ", ".join(f"{name}: {plural(n, 'sample')}" if n else f"{name}: absent" for name, n in counts.items())
        if old:
            text += f"; the log has {'/'.join(old)} (older ArduPilot), which is not read"
        return None, text
    (north, n_field), (east, e_field), (down, d_field) = DF_SETPOINT_MESSAGES
    t = df.t_s(north)
    tol_s = 0.5 * float(np.median(np.diff(t))) if t.shape[0] > 1 else 0.05
    values = np.column_stack(
        [
            df.col(north, n_field),
            nearest_join(t, df.t_s(east), df.col(east, e_field)[:, None], tol_s)[:, 0],
            nearest_join(t, df.t_s(down), df.col(down, d_field)[:, None], tol_s)[:, 0],
            np.full(t.shape[0], np.nan),  # no yaw target in PSC*
        ]
    )
    return Stream(DF_SETPOINT, ("TPN", "TPE", "TPD", "yaw"), t, values), ""


def _df_mission(df: _DataFlash, frames: _Frames, home_alt_m: float | None, home_alt_source: str, mav: ModuleType) -> tuple[Stream | None, str]:
    """Each executed mission item (MISE, else CMD) is the setpoint from its TimeUS until the next;
    only while the flight mode is AUTO when the log has MODE messages."""
    name = next((n for n in DF_MISSIONS if df.count(n)), None)
    if name is None:
        return None, ABSENT
    rows = df.tables[name]
    t = rows[:, 0] * S_PER_US
    nav = np.isin(rows[:, 2], _nav_commands(mav.mavlink))
    geo = np.column_stack([rows[:, 3], rows[:, 4], frames.alt_amsl_m(rows[:, 6], rows[:, 5], home_alt_m)])
    ok = nav & np.isfinite(geo[:, 2]) & geodetic_rows_ok(geo)
    mode_source = "no MODE messages: items held until the next"
    if df.count(DF_MODE):
        modes = df.tables[DF_MODE]
        auto = np.array([df.mode_names[int(i)] == "AUTO" for i in modes[:, 1]], dtype=np.float64)
        in_auto = hold(modes[:, 0] * S_PER_US, auto, t) > 0
        in_auto &= t >= modes[0, 0] * S_PER_US
        ok &= in_auto
        mode_source = "MODE AUTO"
        # leaving AUTO ends the item in force: a NaN row at each change out of AUTO
        leave = modes[1:, 0][np.diff(auto) < 0] * S_PER_US
        t = np.concatenate([t, leave])
        geo = np.vstack([geo, np.full((leave.shape[0], 3), np.nan)])
        ok = np.concatenate([ok, np.zeros(leave.shape[0], dtype=bool)])
        order = np.argsort(t, kind="stable")
        t, geo, ok = t[order], geo[order], ok[order]
    if not np.any(ok):
        return None, f"{plural(rows.shape[0], name)} but none with a position executed in AUTO"
    values = np.column_stack([geo, np.full(t.shape[0], np.nan)])
    values[~ok, :3] = np.nan
    note = {"mission_mode": mode_source, "setpoint_altitude": _altitude_kinds(rows[:, 6], frames, home_alt_source)}
    return Stream(name, ("lat_deg", "lon_deg", "alt_m", "yaw"), t, values, geodetic=True, streamed=False, note=note), ""


def _df_wind(df: _DataFlash) -> Stream | None:
    name = next((n for n in DF_WINDS if df.count(n)), None)
    if name is None:
        return None
    rows = _lowest_instance(df, name, "C")
    values = np.column_stack([rows[:, 2], rows[:, 3], np.zeros(rows.shape[0])])  # no vertical wind estimate
    return Stream(name, ("VWN", "VWE", "down"), rows[:, 0] * S_PER_US, values)
