"""Flight-log readers: real logs in, :class:`sim.flight.Flight` out, ready for the models.

Formats, chosen by the file's extension (case-insensitive):

``.csv``
    The standard flight CSV of :mod:`sim.flight` (``t,x_d,y_d,z_d[,psi_d],x,y,z[,w_x,w_y,w_z]``,
    ENU already), read by :meth:`Flight.from_csv`.
``.ulg``
    PX4 ULog, read with pyulog. Position: ``vehicle_local_position`` (``x, y, z``). Setpoint:
    ``vehicle_local_position_setpoint`` (``x, y, z, yaw``) or else ``trajectory_setpoint`` (newer PX4:
    ``position[0..2], yaw``; older: ``x, y, z, yaw``). Wind (optional): ``wind`` or else
    ``wind_estimate`` (``windspeed_north, windspeed_east``; no vertical wind is logged, it is 0).
    Times are each message's ``timestamp`` (microseconds since boot). Instance 0 of each topic.
``.tlog``
    MAVLink telemetry log (as written by ground stations: per message an 8-byte big-endian time in
    microseconds since the Unix epoch, then the packet), read with pymavlink. Position:
    ``LOCAL_POSITION_NED``; setpoint: ``POSITION_TARGET_LOCAL_NED``; wind (optional): ``WIND_COV``.
    Only messages from the system that sends the first ``LOCAL_POSITION_NED`` are used.
    Time base: ``time_boot_ms / 1000`` (the autopilot's clock, free of telemetry-link jitter) for
    position and setpoint; ``WIND_COV.time_usec`` may be epoch or boot time, so wind is placed by the
    tlog's own timestamp, shifted onto the boot clock by the median offset seen on the position
    messages. If ``time_boot_ms`` is 0 throughout, the tlog timestamps are used for all three.
    Setpoints whose ``type_mask`` ignores any of x, y, z (bits 0-2) or whose frame is not
    ``MAV_FRAME_LOCAL_NED`` are skipped; a yaw ignored by bit 10 counts as no yaw.

Frames and units: everything returned is local ENU (x east, y north, z up), metres, radians, seconds.
NED exists only inside the raw logs and is converted through :mod:`sim.frames` (position and wind by
``ned_to_enu``, headings by ``yaw_ned_to_enu_rad``).

Time base of :func:`read_log`: the position stream's own samples (not resampled). Onto it,

- setpoints are held (zero-order hold: the last setpoint at or before each position sample), since a
  setpoint is a command that stays in force until the next one. Position samples before the first
  setpoint are dropped. PX4 logs NaN for axes not under position control: setpoint rows with NaN in
  x, y or z are dropped first. Yaw is held from the last finite yaw (before the first one, the first
  one is used; none at all: 0, ``meta['yaw_setpoint'] = 'absent'``);
- wind is interpolated linearly (held constant beyond its first and last sample); without a wind
  stream it is 0 and ``meta['wind'] = 'absent'``.

Exactly repeated timestamps within a stream (a message logged twice) keep their first sample; a time
that goes backwards is an error.

Gap rule of :func:`resample`: consecutive position samples further apart than ``max_gap_s`` split the
flight into segments, and no value is ever interpolated across a gap. The default is
``max(DEFAULT_MAX_GAP_S, DEFAULT_MAX_GAP_STEPS * dt_s)``: 0.2 s tolerates a few lost 50-100 Hz
messages (links drop packets) while a longer hole is a real outage; 5 model steps keeps coarse
resampling (say dt = 0.1 s) from splitting at every other sample. Each segment is resampled linearly
onto its own uniform grid ``t0 + k * dt_s`` starting at the segment's first sample time. Times stay
absolute (log time), they are not reset to 0, so segments of one log keep their order and distance.

Every problem with a log is a :class:`~trajcast.errors.FlightLogError` naming the file and the topic,
message or field at fault; bad ``dt_s`` / ``max_gap_s`` arguments are a
:class:`~trajcast.errors.ConfigError`.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.flight import Flight
from sim.frames import ned_to_enu, wrap_angle_array_rad, yaw_ned_to_enu_rad
from trajcast.errors import ConfigError, DatasetError, FlightLogError

log = logging.getLogger(__name__)

DEFAULT_MAX_GAP_S = 0.2  # s; the default gap is max(DEFAULT_MAX_GAP_S, DEFAULT_MAX_GAP_STEPS * dt_s)
DEFAULT_MAX_GAP_STEPS = 5
SUPPORTED_EXTENSIONS = (".csv", ".ulg", ".tlog")

# A segment whose every sample lies within this fraction of dt_s of the uniform grid is taken as it
# is (copied onto the grid). 5 % absorbs logger clock drift: the 100 Hz NanoBench CSVs drift by up
# to 0.4 ms over 27 s; re-stamping by that moves a 1 m/s vehicle by 0.4 mm.
_UNIFORM_TOL = 0.05

ULOG_POSITION_TOPIC = "vehicle_local_position"
ULOG_SETPOINT_TOPICS = ("vehicle_local_position_setpoint", "trajectory_setpoint")
ULOG_WIND_TOPICS = ("wind", "wind_estimate")
_ULOG_POSITION_FIELDS = (("x", "y", "z"),)
_ULOG_SETPOINT_FIELDS = (("x", "y", "z", "yaw"), ("position[0]", "position[1]", "position[2]", "yaw"))
_ULOG_WIND_FIELDS = (("windspeed_north", "windspeed_east"),)

TLOG_POSITION_MSG = "LOCAL_POSITION_NED"
TLOG_SETPOINT_MSG = "POSITION_TARGET_LOCAL_NED"
TLOG_WIND_MSG = "WIND_COV"
_MAV_FRAME_LOCAL_NED = 1
_TYPE_MASK_POSITION_IGNORE = 0b111  # bits 0-2: x, y, z ignored
_TYPE_MASK_YAW_IGNORE = 1 << 10


# --- public API -----------------------------------------------------------------------------------


def read_log(path: str | Path) -> Flight:
    """Read a flight log by extension: ``.csv`` (standard flight CSV), ``.ulg`` (PX4 ULog) or
    ``.tlog`` (MAVLink telemetry log).

    Returns the raw flight on the position stream's time base, ENU: setpoints held (zero-order hold),
    wind interpolated linearly (0 if absent). ``meta`` names the source and the streams used.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    readers: dict[str, Callable[[Path], Flight]] = {".csv": _read_csv, ".ulg": _read_ulog, ".tlog": _read_tlog}
    if suffix not in readers:
        raise FlightLogError(f"{path}: unsupported flight log extension {path.suffix or '(none)'!r}; supported: {', '.join(SUPPORTED_EXTENSIONS)}")
    _check_readable(path)
    flight = readers[suffix](path)
    log.info("%s: %d samples over %.2f s (%s)", path, flight.n_samples, flight.duration_s, suffix[1:])
    return flight


def default_max_gap_s(dt_s: float) -> float:
    """The gap used when none is given: ``max(DEFAULT_MAX_GAP_S, DEFAULT_MAX_GAP_STEPS * dt_s)``."""
    return max(DEFAULT_MAX_GAP_S, DEFAULT_MAX_GAP_STEPS * dt_s)


def resample(flight: Flight, dt_s: float, max_gap_s: float | None = None) -> list[Flight]:
    """Resample onto uniform grids of step ``dt_s`` (linear interpolation), one Flight per segment.

    Consecutive samples further apart than ``max_gap_s`` (default :func:`default_max_gap_s`) split
    the flight; nothing is interpolated across a gap. Each segment's grid starts at its own first
    sample time (absolute, not reset to 0). Segments of fewer than 2 resampled samples are dropped.
    ``meta`` is the flight's plus ``source``, ``segment`` (index in the returned list), ``dt_s`` and
    ``max_gap_s``. A segment already on the grid (every sample within 5 % of dt_s of it) is copied,
    not interpolated: resampling a uniform flight at its own step is the identity.
    """
    gap_s = _check_steps(dt_s, max_gap_s)
    source = str(flight.meta.get("source", "<in-memory flight>"))
    t = flight.t_s
    if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 1
        raise FlightLogError(f"{source}: time must increase strictly, it does not at sample {bad} (t={t[bad]:.6f} s)")
    starts = [0, *(np.flatnonzero(np.diff(t) > gap_s) + 1).tolist()]
    stops = [*starts[1:], t.shape[0]]
    segments: list[Flight] = []
    for start, stop in zip(starts, stops, strict=True):
        segment = _resample_segment(flight, start, stop, dt_s)
        if segment is None:
            log.debug("%s: dropped a segment of %d samples at t=%.3f s (shorter than 2 steps)", source, stop - start, t[start])
            continue
        segment.meta = {**flight.meta, "source": source, "segment": len(segments), "dt_s": float(dt_s), "max_gap_s": gap_s}
        segments.append(segment)
    if len(starts) > 1:
        log.info("%s: %d gap(s) > %.3g s, %d segment(s) kept of %d", source, len(starts) - 1, gap_s, len(segments), len(starts))
    return segments


def read_flights(path: str | Path, dt_s: float, max_gap_s: float | None = None) -> list[Flight]:
    """:func:`read_log` then :func:`resample`; a FlightLogError if no segment remains."""
    gap_s = _check_steps(dt_s, max_gap_s)
    flight = read_log(path)
    raw_step_s = float(np.median(np.diff(flight.t_s)))
    if raw_step_s > dt_s * (1.0 + _UNIFORM_TOL):  # upsampling
        log.warning("%s: resampling a log of median step %.3g s to dt_s=%.3g s interpolates between samples", path, raw_step_s, dt_s)
    segments = resample(flight, dt_s, gap_s)
    if not segments:
        raise FlightLogError(
            f"{path}: no usable segment at dt_s={dt_s:g} s: every stretch between gaps > {gap_s:g} s is shorter than 2 steps "
            f"(the log's median sample interval is {raw_step_s:.3g} s; a larger max_gap_s may help)"
        )
    return segments


# --- common assembly: raw streams -> Flight ------------------------------------------------------


@dataclass
class _Stream:
    """One topic or message stream as logged: times (s), values (M, k) in the log's frame (NED)."""

    name: str  # topic or message name, for error messages
    fields: tuple[str, ...]  # names of the value columns
    t_s: NDArray[np.float64]
    values: NDArray[np.float64]


def _assemble(path: Path, position: _Stream, setpoint: _Stream, wind: _Stream | None, meta: dict[str, Any]) -> Flight:
    """Check the streams and put setpoint and wind on the position time base; NED -> ENU.

    ``position``: x, y, z NED. ``setpoint``: x, y, z, yaw NED (yaw may be NaN). ``wind``: north, east,
    down, or None.
    """
    position = _dedupe(path, position)
    if position.t_s.shape[0] < 2:
        raise FlightLogError(f"{path}: {position.name} needs at least 2 samples, has {position.t_s.shape[0]}")
    for k, field in enumerate(position.fields):
        bad = np.flatnonzero(~np.isfinite(position.values[:, k]))
        if bad.size:
            i = int(bad[0])
            raise FlightLogError(f"{path}: {position.name}.{field} is NaN/inf at sample {i} (t={position.t_s[i]:.6f} s) and {bad.size - 1} more")

    setpoint = _dedupe(path, _finite_rows(setpoint, 3))
    if setpoint.t_s.shape[0] == 0:
        raise FlightLogError(f"{path}: {setpoint.name} has no sample with finite {', '.join(setpoint.fields[:3])} (NaN marks axes not under position control)")

    keep = position.t_s >= setpoint.t_s[0]
    if not np.all(keep):
        log.info("%s: dropped %d position samples before the first setpoint at t=%.3f s", path, int(np.sum(~keep)), setpoint.t_s[0])
    t_s = position.t_s[keep]
    if t_s.shape[0] < 2:
        raise FlightLogError(f"{path}: fewer than 2 {position.name} samples from the first {setpoint.name} on (t >= {setpoint.t_s[0]:.6f} s)")
    pos_ned = position.values[keep]
    pos_d_ned = _hold(setpoint.t_s, setpoint.values[:, :3], t_s)

    yaw_rows = np.isfinite(setpoint.values[:, 3])
    if np.any(yaw_rows):
        psi_d_rad = yaw_ned_to_enu_rad(_hold(setpoint.t_s[yaw_rows], setpoint.values[yaw_rows, 3], t_s))
        meta["yaw_setpoint"] = setpoint.name
    else:
        psi_d_rad = np.zeros_like(t_s)
        meta["yaw_setpoint"] = "absent"

    wind_ned = np.zeros((t_s.shape[0], 3))
    meta["wind"] = "absent"
    if wind is not None:
        wind = _dedupe(path, _finite_rows(wind, 3))
        if wind.t_s.shape[0]:
            wind_ned = _interp_columns(t_s, wind.t_s, wind.values)
            meta["wind"] = wind.name
        else:
            log.warning("%s: %s has no finite sample; wind taken as 0", path, wind.name)

    meta.update({"position": position.name, "setpoint": setpoint.name})
    return Flight(t_s, ned_to_enu(pos_d_ned), psi_d_rad, ned_to_enu(pos_ned), ned_to_enu(wind_ned), meta)


def _dedupe(path: Path, stream: _Stream) -> _Stream:
    """Reject non-finite or decreasing times; drop exact repeats of a time (keep the first)."""
    t = stream.t_s
    if not np.all(np.isfinite(t)):
        raise FlightLogError(f"{path}: {stream.name} has a non-finite time at sample {int(np.argmax(~np.isfinite(t)))}")
    step = np.diff(t)
    if np.any(step < 0):
        i = int(np.argmax(step < 0))
        raise FlightLogError(f"{path}: {stream.name} time is not monotonic: it goes back at sample {i + 1} ({t[i]:.6f} s -> {t[i + 1]:.6f} s)")
    repeated = np.concatenate([[False], step == 0])
    if np.any(repeated):
        log.debug("%s: %s: dropped %d samples repeating the previous time", path, stream.name, int(np.sum(repeated)))
        return _Stream(stream.name, stream.fields, t[~repeated], stream.values[~repeated])
    return stream


def _finite_rows(stream: _Stream, n_cols: int) -> _Stream:
    """Only the rows whose first ``n_cols`` values are all finite."""
    ok = np.all(np.isfinite(stream.values[:, :n_cols]), axis=1)
    return _Stream(stream.name, stream.fields, stream.t_s[ok], stream.values[ok])


def _hold(t_from: NDArray[np.float64], values: NDArray[np.float64], t_to: NDArray[np.float64]) -> NDArray[np.float64]:
    """Zero-order hold: per ``t_to``, the last row of ``values`` at or before it (the first row before the first)."""
    idx = np.searchsorted(t_from, t_to, side="right") - 1
    return values[np.maximum(idx, 0)]


def _interp_columns(t_to: NDArray[np.float64], t_from: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linear interpolation of each column of ``values`` (M, k) onto ``t_to``; constant beyond the ends."""
    return np.column_stack([np.interp(t_to, t_from, values[:, k]) for k in range(values.shape[1])])


# --- resampling ------------------------------------------------------------------------------------


def _check_steps(dt_s: float, max_gap_s: float | None) -> float:
    """Validate ``dt_s`` and ``max_gap_s``; return the gap to use."""
    _check_positive("dt_s", dt_s)
    if max_gap_s is None:
        return default_max_gap_s(float(dt_s))
    _check_positive("max_gap_s", max_gap_s)
    return float(max_gap_s)


def _check_positive(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive number of seconds, got {value!r}")


def _resample_segment(flight: Flight, start: int, stop: int, dt_s: float) -> Flight | None:
    """Samples ``start:stop`` (no gap inside) on the grid ``t[start] + k * dt_s``; None if < 2 samples."""
    t = flight.t_s[start:stop]
    # the last grid point may pass the last sample by up to _UNIFORM_TOL steps; np.interp holds it there
    n_out = math.floor((t[-1] - t[0]) / dt_s + _UNIFORM_TOL) + 1
    if n_out < 2:
        return None
    grid = t[0] + dt_s * np.arange(n_out)
    rows = slice(start, stop)
    if n_out == t.shape[0] and np.max(np.abs(t - grid)) <= _UNIFORM_TOL * dt_s:
        # already uniform (the 100 Hz CSVs): take the samples as they are
        return Flight(grid, flight.pos_d_m[rows].copy(), flight.psi_d_rad[rows].copy(), flight.pos_m[rows].copy(), flight.wind_m_s[rows].copy())
    psi_d_rad = wrap_angle_array_rad(np.interp(grid, t, np.unwrap(flight.psi_d_rad[rows])))
    return Flight(
        grid,
        _interp_columns(grid, t, flight.pos_d_m[rows]),
        psi_d_rad,
        _interp_columns(grid, t, flight.pos_m[rows]),
        _interp_columns(grid, t, flight.wind_m_s[rows]),
    )


# --- readers ---------------------------------------------------------------------------------------


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise FlightLogError(f"flight log not found: {path}")
    if not path.is_file():
        raise FlightLogError(f"{path}: not a file")
    try:
        with path.open("rb") as handle:
            handle.read(1)
    except OSError as err:
        raise FlightLogError(f"{path}: cannot read flight log ({err})") from err


def _read_csv(path: Path) -> Flight:
    try:
        flight = Flight.from_csv(path)
    except DatasetError as err:
        raise FlightLogError(str(err)) from err
    flight.meta.update({"source": str(path), "format": "csv"})
    return flight


def _read_ulog(path: Path) -> Flight:
    from pyulog import ULog
    from pyulog.core import ULogException

    topics = [ULOG_POSITION_TOPIC, *ULOG_SETPOINT_TOPICS, *ULOG_WIND_TOPICS]
    try:
        ulog = ULog(str(path), topics)
    except (ULogException, OSError, ValueError, struct.error, IndexError, KeyError, UnicodeDecodeError) as err:
        raise FlightLogError(f"{path}: not a readable ULog file ({err})") from err
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}

    if ULOG_POSITION_TOPIC not in data:
        raise FlightLogError(f"{path}: ULog has no {ULOG_POSITION_TOPIC!r} topic (the measured position)")
    position = _ulog_stream(path, ULOG_POSITION_TOPIC, data[ULOG_POSITION_TOPIC], _ULOG_POSITION_FIELDS)

    setpoint_topic = next((name for name in ULOG_SETPOINT_TOPICS if name in data), None)
    if setpoint_topic is None:
        raise FlightLogError(f"{path}: ULog has no setpoint topic (need {' or '.join(map(repr, ULOG_SETPOINT_TOPICS))})")
    setpoint = _ulog_stream(path, setpoint_topic, data[setpoint_topic], _ULOG_SETPOINT_FIELDS)

    wind = None
    wind_topic = next((name for name in ULOG_WIND_TOPICS if name in data), None)
    if wind_topic is not None:
        try:
            horizontal = _ulog_stream(path, wind_topic, data[wind_topic], _ULOG_WIND_FIELDS)
        except FlightLogError as err:
            log.warning("%s; wind taken as 0", err)
        else:
            down = np.zeros((horizontal.t_s.shape[0], 1))  # PX4 estimates no vertical wind
            wind = _Stream(wind_topic, (*horizontal.fields, "down"), horizontal.t_s, np.hstack([horizontal.values, down]))
    return _assemble(path, position, setpoint, wind, {"source": str(path), "format": "ulg"})


def _ulog_stream(path: Path, topic: str, data: Mapping[str, NDArray[Any]], namings: Sequence[tuple[str, ...]]) -> _Stream:
    """The topic's ``timestamp`` (µs) in seconds and the first complete naming of its fields."""
    fields = next((naming for naming in namings if all(f in data for f in naming)), None)
    if fields is None or "timestamp" not in data:
        wanted = " or ".join("(" + ", ".join(naming) + ")" for naming in namings)
        raise FlightLogError(f"{path}: topic {topic!r} lacks the fields timestamp and {wanted}; it has {', '.join(sorted(data))}")
    t_s = np.asarray(data["timestamp"], dtype=np.float64) * 1e-6
    values = np.column_stack([np.asarray(data[f], dtype=np.float64) for f in fields])
    return _Stream(topic, fields, t_s, values)


def _mavutil() -> ModuleType:
    """pymavlink's mavutil, parsing MAVLink 2 (which also reads MAVLink 1 packets).

    pymavlink keeps its wire protocol in process-wide state (the ``MAVLINK20`` variable and the
    loaded dialect) and switches to MAVLink 2 itself on the first v2 packet it sees; selecting it
    up front makes reading independent of what the log starts with.
    """
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def _read_tlog(path: Path) -> Flight:
    mavutil = _mavutil()
    wanted = [TLOG_POSITION_MSG, TLOG_SETPOINT_MSG, TLOG_WIND_MSG]
    n_cols = {TLOG_POSITION_MSG: 6, TLOG_SETPOINT_MSG: 9, TLOG_WIND_MSG: 5}  # as appended below
    rows: dict[str, list[tuple[float, ...]]] = {name: [] for name in wanted}
    try:
        conn = mavutil.mavlink_connection(str(path))
    except (OSError, ValueError, struct.error) as err:
        raise FlightLogError(f"{path}: cannot open MAVLink telemetry log ({err})") from err
    try:
        while (msg := conn.recv_match(type=wanted, blocking=False)) is not None:
            kind = msg.get_type()
            head = (float(msg.get_srcSystem()), float(msg._timestamp))
            if kind == TLOG_POSITION_MSG:
                rows[kind].append((*head, msg.time_boot_ms, msg.x, msg.y, msg.z))
            elif kind == TLOG_SETPOINT_MSG:
                rows[kind].append((*head, msg.time_boot_ms, msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z, msg.yaw))
            elif kind == TLOG_WIND_MSG:
                rows[kind].append((*head, msg.wind_x, msg.wind_y, msg.wind_z))
    except (OSError, ValueError, struct.error) as err:
        raise FlightLogError(f"{path}: cannot parse MAVLink telemetry log ({err})") from err
    finally:
        conn.close()

    if not rows[TLOG_POSITION_MSG]:
        raise FlightLogError(f"{path}: no {TLOG_POSITION_MSG} message (the measured position); is it a MAVLink telemetry log?")
    system = float(rows[TLOG_POSITION_MSG][0][0])
    tables = {name: _from_system(np.asarray(r, dtype=np.float64).reshape(-1, n_cols[name]), system) for name, r in rows.items()}
    pos, sp, wind = tables[TLOG_POSITION_MSG], tables[TLOG_SETPOINT_MSG], tables[TLOG_WIND_MSG]
    if any(len(r) != len(tables[name]) for name, r in rows.items()):
        log.info("%s: using system %d only; messages from other systems ignored", path, int(system))
    if sp.shape[0] == 0:
        raise FlightLogError(f"{path}: no {TLOG_SETPOINT_MSG} message from system {int(system)} (the position setpoint)")

    meta: dict[str, Any] = {"source": str(path), "format": "tlog", "system": int(system)}
    if np.any(pos[:, 2] != 0):
        meta["time_base"] = "time_boot_ms"
        pos_t, sp_t = pos[:, 2] * 1e-3, sp[:, 2] * 1e-3
        wind_t = wind[:, 1] - float(np.median(pos[:, 1] - pos_t))
    else:
        meta["time_base"] = "tlog timestamp"
        pos_t, sp_t, wind_t = pos[:, 1], sp[:, 1], wind[:, 1]
    position = _Stream(TLOG_POSITION_MSG, ("x", "y", "z"), pos_t, pos[:, 3:6])

    frame, mask = sp[:, 3].astype(np.int64), sp[:, 4].astype(np.int64)
    usable = (frame == _MAV_FRAME_LOCAL_NED) & (mask & _TYPE_MASK_POSITION_IGNORE == 0)
    if not np.any(usable):
        raise FlightLogError(
            f"{path}: no usable {TLOG_SETPOINT_MSG}: all {sp.shape[0]} ignore a position axis (type_mask bits 0-2) or are not in MAV_FRAME_LOCAL_NED"
        )
    if not np.all(usable):
        log.info("%s: skipped %d %s without a local NED position (type_mask/frame)", path, int(np.sum(~usable)), TLOG_SETPOINT_MSG)
    sp_values = sp[:, 5:9].copy()
    sp_values[mask & _TYPE_MASK_YAW_IGNORE != 0, 3] = np.nan
    setpoint = _Stream(TLOG_SETPOINT_MSG, ("x", "y", "z", "yaw"), sp_t[usable], sp_values[usable])

    wind_stream = _Stream(TLOG_WIND_MSG, ("wind_x", "wind_y", "wind_z"), wind_t, wind[:, 2:5]) if wind.shape[0] else None
    return _assemble(path, position, setpoint, wind_stream, meta)


def _from_system(table: NDArray[np.float64], system: float) -> NDArray[np.float64]:
    """Rows of a tlog table (first column: source system) sent by ``system``."""
    return table[table[:, 0] == system]
