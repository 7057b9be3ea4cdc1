"""Flight-log readers: real logs in, :class:`sim.flight.Flight` out, ready for the models.

Formats, chosen by the file's extension (case-insensitive). Each reader takes a position source and
a setpoint source that share a frame (the first setpoint source, in the order below, that a position
source goes with); ``meta`` names both, the origin used for geodetic data and which altitude it is.

``.csv``
    The standard flight CSV of :mod:`sim.flight` (``t,x_d,y_d,z_d[,psi_d],x,y,z[,w_x,w_y,w_z]``,
    ENU already), read by :meth:`Flight.from_csv`.
``.ulg``
    PX4 ULog, read with pyulog; instance 0 of each topic; times are each message's ``timestamp``
    (microseconds since boot, or since the epoch where PX4 logs so). Position:
    ``vehicle_local_position`` (``x, y, z``; only samples with ``xy_valid`` and ``z_valid``; estimator
    resets are counted in ``meta['position_resets']``), or else ``vehicle_global_position`` (``lat,
    lon, alt`` AMSL) placed in the local frame through the first valid ``home_position`` (PX4 logs
    home's local ``x, y, z`` beside its latitude, longitude and altitude). Setpoint: the first of
    ``trajectory_setpoint`` (the position controller's input; newer PX4: ``position[0..2], yaw``, older:
    ``x, y, z, yaw``) and ``vehicle_local_position_setpoint`` (the controller's own telemetry) that has
    a sample with finite x, y, z. Wind (optional): ``wind`` or else ``wind_estimate``
    (``windspeed_north, windspeed_east``; no vertical wind is logged, it is 0).
``.tlog``
    MAVLink telemetry log (as written by ground stations: per message an 8-byte big-endian time in
    microseconds since the Unix epoch, then the packet), read with pymavlink. Only the vehicle's
    messages are used: the (system, component) of a ``HEARTBEAT`` whose autopilot is not
    ``MAV_AUTOPILOT_INVALID`` and whose type is not a ground station, companion computer or
    peripheral (:data:`models.logs_mavlink.NON_VEHICLE_TYPES`); of several vehicles, the one that sent
    most position messages (``meta['other_vehicles']`` names the rest); a log without any
    ``HEARTBEAT``: the sender of most position messages other than system 255. Position:
    ``LOCAL_POSITION_NED``, or else ``GLOBAL_POSITION_INT`` (``lat, lon`` and ``alt``, AMSL;
    ``relative_alt`` is not used; samples at lat = lon = 0, sent before a fix, are dropped) through an
    origin: ``GPS_GLOBAL_ORIGIN`` (the local frame's own origin), else ``HOME_POSITION``, else the first
    ``GLOBAL_POSITION_INT`` received while ``GPS_RAW_INT`` had a 3-D fix (``fix_type >= 3``), each the
    first that passes :func:`sim.frames.geodetic_problem`. Setpoint, the first usable of:
    ``POSITION_TARGET_LOCAL_NED`` (``MAV_FRAME_LOCAL_NED``; its frame is the autopilot's local one,
    so with ``GLOBAL_POSITION_INT`` it needs ``GPS_GLOBAL_ORIGIN``); ``POSITION_TARGET_GLOBAL_INT``
    (altitude AMSL, or above home plus home's AMSL altitude from ``HOME_POSITION`` or else
    ``GLOBAL_POSITION_INT``'s ``alt - relative_alt``; above-terrain frames are not usable); and in
    missions the item flown: ``MISSION_CURRENT`` names the item, whose ``MISSION_ITEM_INT`` (a navigation
    command with a position, sent by the vehicle or to it) gives the setpoint, held until the next
    item and in force only in a mission mode (``MISSION_CURRENT.mission_mode`` where the autopilot
    reports it, else the ``HEARTBEAT``'s mode AUTO / MISSION). Targets whose ``type_mask`` ignores any of
    x, y, z (bits 0-2) are in force but are no position setpoint; a yaw ignored by bit 10 counts as no
    yaw. Wind (optional): ``WIND_COV``. Time base: ``time_boot_ms / 1000`` (the autopilot's clock, free
    of telemetry-link jitter); messages without it (``WIND_COV``, ``MISSION_CURRENT``, ``HEARTBEAT``)
    are placed by the tlog's own timestamp shifted onto the boot clock by the median offset seen on the
    position messages. If ``time_boot_ms`` is 0 throughout, the tlog timestamps are used for all.
``.bin``
    ArduPilot DataFlash log, read with pymavlink's ``DFReader_binary``; times are ``TimeUS``
    (microseconds since boot). Position: ``XKF1`` (EKF3) or else ``NKF1`` (EKF2), lowest core ``C``:
    ``PN, PE, PD``, metres NED from the EKF origin; or else ``POS`` (``Lat, Lng, Alt`` AMSL) through an
    origin: ``ORGN`` Type 0 (the EKF origin), else ``ORGN`` Type 1 (home), else the first ``GPS`` with
    ``Status >= 3``. Setpoint: the position controller's targets ``PSCN.TPN``, ``PSCE.TPE``,
    ``PSCD.TPD`` (newer ArduPilot, metres NED from the EKF origin; the three joined at the
    ``PSCN`` times, each with the sample logged nearest; ``PSC``/``PSCZ`` of older versions are not
    read), or else the mission items executed (``MISE``, or ``CMD`` in logs without ``MISE``: the
    versions without it wrote ``CMD`` as each item started), each held until the next while the flight mode
    (``MODE``) is AUTO; ``Frame`` is read as a ``MAV_FRAME`` (AMSL or above home; home's AMSL altitude
    from ``ORGN`` Type 1 or ``POS.Alt - RelHomeAlt``). No yaw target is read. Wind (optional): ``XKF2``
    or ``NKF2`` ``VWN, VWE``.

Frames and units: everything returned is local ENU (x east, y north, z up), metres, radians, seconds.
NED and geodetic coordinates exist only inside the raw logs and are converted through
:mod:`sim.frames` (:class:`~sim.frames.LocalFrame`, ``ned_to_enu``, ``yaw_ned_to_enu_rad``); see
:mod:`models.logs_common` for how geodetic data enter the local frame.

Time base of :func:`read_log`: the position stream's own samples (not resampled). Onto it,

- setpoints are held (zero-order hold: the last setpoint at or before each position sample), since a
  setpoint is a command that stays in force until the next one; a streamed setpoint (everything but
  mission items) stays in force for at most ``max(1 s, 5 x its median interval)``, after which the
  stream has stopped (another flight mode). Position samples with no position setpoint in force are
  dropped: before the first one, after a stream went stale, and under a setpoint that is no position
  (PX4 logs NaN for axes not under position control; a MAVLink target may ignore position; a mission
  item may have none, or the vehicle may be out of its mission mode). ``meta['dropped_without_setpoint']``
  counts them and ``meta['setpoint_holes']`` the stretches inside the flight; each such stretch is a
  hole in the time base, which :func:`resample` splits at when it is longer than ``max_gap_s``. Yaw is
  held from the last finite yaw (before the first one, the first one is used; none at all: 0,
  ``meta['yaw_setpoint'] = 'absent'``);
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

Every problem with a log is a :class:`~trajcast.errors.FlightLogError`, one line naming the file and
what is missing or wrong (the topics or messages looked for and what the log has instead); bad
``dt_s`` / ``max_gap_s`` arguments are a :class:`~trajcast.errors.ConfigError`.
"""

from __future__ import annotations

import logging
import math
import numbers
from collections.abc import Callable
from pathlib import Path

import numpy as np

from models.logs_common import interp_columns
from models.logs_mavlink import read_dataflash, read_tlog
from models.logs_ulog import read_ulog
from sim.flight import Flight
from sim.frames import wrap_angle_array_rad
from trajcast.errors import ConfigError, DatasetError, FlightLogError

log = logging.getLogger(__name__)

DEFAULT_MAX_GAP_S = 0.2  # s; the default gap is max(DEFAULT_MAX_GAP_S, DEFAULT_MAX_GAP_STEPS * dt_s)
DEFAULT_MAX_GAP_STEPS = 5
SUPPORTED_EXTENSIONS = (".csv", ".ulg", ".tlog", ".bin")

# A segment whose every sample lies within this fraction of dt_s of the uniform grid is taken as it
# is (copied onto the grid). 5 % absorbs logger clock drift: the 100 Hz NanoBench CSVs drift by up
# to 0.4 ms over 27 s; re-stamping by that moves a 1 m/s vehicle by 0.4 mm.
_UNIFORM_TOL = 0.05

# --- public API -----------------------------------------------------------------------------------


def read_log(path: str | Path) -> Flight:
    """Read a flight log by extension: ``.csv`` (standard flight CSV), ``.ulg`` (PX4 ULog), ``.tlog``
    (MAVLink telemetry log) or ``.bin`` (ArduPilot DataFlash log).

    Returns the raw flight on the position stream's time base, ENU: setpoints held (zero-order hold),
    wind interpolated linearly (0 if absent). ``meta`` names the source and the streams used.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    readers: dict[str, Callable[[Path], Flight]] = {".csv": _read_csv, ".ulg": read_ulog, ".tlog": read_tlog, ".bin": read_dataflash}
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
        interp_columns(grid, t, flight.pos_d_m[rows]),
        psi_d_rad,
        interp_columns(grid, t, flight.pos_m[rows]),
        interp_columns(grid, t, flight.wind_m_s[rows]),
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
