"""What the flight-log readers share (:mod:`models.logs`): streams, origins, pairing, assembly.

A reader finds, in its log, the position sources (a local NED one, a geodetic one), the setpoint
sources (local NED or geodetic, in order of preference) and the points that can anchor geodetic
coordinates; :func:`pair` picks the first setpoint source that a position source can share a frame
with, and :func:`assemble` puts the setpoints on the position time base, ENU. Every conversion goes
through :mod:`sim.frames`.

Frames: a *local* stream is metres NED from the autopilot's own local origin (its estimator's
origin). A *geodetic* stream is latitude, longitude (degrees, WGS-84) and altitude (metres above
mean sea level). Geodetic coordinates enter a local frame through an :class:`Origin`:

- a *tie* of the local frame: a point whose position in that frame is known (the estimator's origin
  itself, or a home position logged with its local coordinates). Through it, geodetic and local
  streams mix;
- an *anchor*: any trusted fixed point (a home position without local coordinates, the first
  position with a 3-D GPS fix). Through it, geodetic positions and geodetic setpoints share a frame,
  but local setpoints cannot join them.

Altitudes above mean sea level are used as the height of :class:`sim.frames.LocalFrame` on both
sides; the geoid's offset from the ellipsoid is constant to a millimetre over a flight's extent, so
it cancels from every difference.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.flight import Flight
from sim.frames import LocalFrame, enu_to_ned, geodetic_problem, ned_to_enu, yaw_ned_to_enu_rad
from trajcast.errors import FlightLogError

log = logging.getLogger(__name__)

# A streamed setpoint (one the autopilot publishes continuously while it controls position) is in
# force for at most max(STALE_MIN_S, STALE_STEPS x the stream's median interval) after its sample: a
# stream that stops means the autopilot left position control (another flight mode), and holding its
# last value through that stretch would invent a setpoint.
STALE_MIN_S = 1.0
STALE_STEPS = 5
ABSENT = "absent"  # a setpoint source the log does not have at all


@dataclass
class Stream:
    """One topic or message stream as logged: times (s) and values (M, k).

    Local streams: x, y, z metres NED (setpoints: then yaw, rad NED, NaN when not controlled).
    Geodetic streams: lat_deg, lon_deg, alt_m AMSL (setpoints: then yaw). A setpoint row with NaN in
    x, y or z means "no position setpoint in force from here" (an axis not under position control, a
    velocity-only target, a mission item without a position, a flight mode outside the mission).
    """

    name: str  # topic or message name, for meta and error messages
    fields: tuple[str, ...]  # names of the value columns
    t_s: NDArray[np.float64]
    values: NDArray[np.float64]
    geodetic: bool = False
    streamed: bool = True  # setpoints: published continuously (goes stale), or held until the next (mission items)
    note: dict[str, Any] = field(default_factory=dict)  # what the reader adds to meta when the stream is used

    def finite_rows(self) -> int:
        """Rows whose first three values are all finite."""
        return int(np.count_nonzero(np.all(np.isfinite(self.values[:, :3]), axis=1)))


@dataclass(frozen=True)
class Origin:
    """A WGS-84 point (altitude AMSL) that places geodetic coordinates in a local NED frame, in which
    the point itself sits at ``offset_ned_m`` (zero when it is the frame's origin)."""

    source: str  # where it came from: "GPS_GLOBAL_ORIGIN", "home_position", ...
    lat_deg: float
    lon_deg: float
    alt_m: float
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_ned_m(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) metres NED in the frame; NaN in, NaN out."""
        frame = LocalFrame(self.lat_deg, self.lon_deg, self.alt_m)
        return enu_to_ned(frame.to_enu_m(lat_deg, lon_deg, alt_m)) + np.asarray(self.offset_ned_m)

    def describe(self) -> str:
        return f"{self.source} (lat {self.lat_deg:.7f}, lon {self.lon_deg:.7f}, {self.alt_m:.2f} m AMSL)"


def first_origin(source: str, rows: NDArray[np.float64], offsets_ned_m: NDArray[np.float64] | None = None) -> tuple[Origin | None, str]:
    """The first row (lat_deg, lon_deg, alt_m) of ``rows`` that can anchor a frame
    (:func:`sim.frames.geodetic_problem`), and a description: what was used, or why nothing was."""
    if rows.shape[0] == 0:
        return None, f"no {source}"
    for i, (lat, lon, alt) in enumerate(rows[:, :3].tolist()):
        if geodetic_problem(lat, lon, alt) is None:
            north, east, down = (0.0, 0.0, 0.0) if offsets_ned_m is None else offsets_ned_m[i, :3].tolist()
            origin = Origin(source, lat, lon, alt, (north, east, down))
            return origin, origin.describe()
    lat, lon, alt = rows[0, :3].tolist()
    return None, f"{rows.shape[0]} {source} but none usable ({geodetic_problem(lat, lon, alt)})"


def geodetic_rows_ok(values: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Per row (lat_deg, lon_deg, alt_m, ...): True where it is a real position (no geodetic_problem)."""
    return np.array([geodetic_problem(lat, lon, alt) is None for lat, lon, alt in values[:, :3].tolist()], dtype=bool)


def to_local(stream: Stream, origin: Origin) -> Stream:
    """A geodetic stream in the origin's local NED frame (extra columns, such as yaw, kept)."""
    if not stream.geodetic:
        return stream
    ned = origin.to_ned_m(stream.values[:, 0], stream.values[:, 1], stream.values[:, 2])
    values = np.hstack([ned, stream.values[:, 3:]])
    fields = ("x", "y", "z", *stream.fields[3:])
    return Stream(stream.name, fields, stream.t_s, values, geodetic=False, streamed=stream.streamed, note=stream.note)


# --- pairing: which position source goes with which setpoint source --------------------------------


@dataclass
class Sources:
    """What a log offers, as a reader found it; ``*_report`` say, for error messages, what is there
    and what is missing (one clause each)."""

    local_position: Stream | None
    global_position: Stream | None
    setpoints: Sequence[Stream]  # in order of preference, each with at least one finite row
    local_tie: Origin | None  # places geodetic coordinates in the local frame
    anchors: Sequence[Origin]  # further points for geodetic positions with geodetic setpoints
    position_report: str  # e.g. "no LOCAL_POSITION_NED; 724 GLOBAL_POSITION_INT, none with a fix"
    setpoint_report: str  # e.g. "none of A, B with finite values (A: absent, B: 313 samples, all NaN)"
    tie_name: str  # what would tie the local frame, for messages: "GPS_GLOBAL_ORIGIN"
    local_name: str  # the local and geodetic position sources the reader looks for, for messages
    global_name: str


def pair(path: Path, src: Sources) -> tuple[Stream, Stream, dict[str, Any]]:
    """The first setpoint source (in order) that a position source shares a frame with, and that
    position source, both local NED; meta says which and through what origin.

    A local setpoint goes with the local position, or with the geodetic one through the local tie. A
    geodetic setpoint goes with the local position through the tie, or with the geodetic position
    through the tie or an anchor (both converted through the same point).
    """
    have_position = src.local_position is not None or src.global_position is not None
    if not src.setpoints:
        what = f"the log has {_position_names(src)} but " if have_position else ""
        text = f"{path}: no position setpoints: {what}{src.setpoint_report}"
        if not have_position:
            text += f"; and no usable position: {src.position_report}"
        raise FlightLogError(text)
    if not have_position:
        raise FlightLogError(f"{path}: no usable position: {src.position_report}")
    refusals = []
    for sp in src.setpoints:
        chosen = _pair_one(sp, src)
        if chosen is not None:
            position, setpoint, origin = chosen
            meta: dict[str, Any] = {**position.note, **setpoint.note}
            if origin is not None:
                meta["origin"] = origin.describe()
            return position, setpoint, meta
        refusals.append(_refusal(sp, src))
    raise FlightLogError(f"{path}: no position shares a frame with the setpoints: {'; '.join(refusals)}; positions: {src.position_report}")


def gather_setpoints(candidates: Sequence[tuple[str, Callable[[], tuple[Stream | None, str]]]]) -> tuple[list[Stream], dict[str, str]]:
    """Build each candidate setpoint source in order: the usable streams, and per unusable one what
    is wrong with it (those merely absent are left out: :func:`none_of` says "absent" for them)."""
    streams: list[Stream] = []
    found: dict[str, str] = {}
    for name, build in candidates:
        stream, problem = build()
        if stream is not None:
            streams.append(stream)
        elif problem != ABSENT:
            found[name] = problem
    return streams, found


def _position_names(src: Sources) -> str:
    return " and ".join(s.name for s in (src.local_position, src.global_position) if s is not None)


def _pair_one(sp: Stream, src: Sources) -> tuple[Stream, Stream, Origin | None] | None:
    local, glob, tie = src.local_position, src.global_position, src.local_tie
    if not sp.geodetic:
        if local is not None:
            return local, sp, None
        if glob is not None and tie is not None:
            return to_local(glob, tie), sp, tie
        return None
    if local is not None and tie is not None:
        return local, to_local(sp, tie), tie
    if glob is not None:
        anchor = tie if tie is not None else next(iter(src.anchors), None)
        if anchor is not None:
            return to_local(glob, anchor), to_local(sp, anchor), anchor
    return None


def _refusal(sp: Stream, src: Sources) -> str:
    if not sp.geodetic:
        return f"{sp.name} is in the autopilot's local frame and needs {src.local_name}, or {src.global_name} with {src.tie_name}"
    return f"{sp.name} is geodetic and needs {src.global_name} with a trusted origin, or {src.local_name} with {src.tie_name}"


# --- assembly: position + setpoint (+ wind) -> Flight ---------------------------------------------


def assemble(path: Path, position: Stream, setpoint: Stream, wind: Stream | None, meta: dict[str, Any]) -> Flight:
    """Check the streams and put setpoint and wind on the position time base; NED -> ENU.

    ``position``: x, y, z NED. ``setpoint``: x, y, z, yaw NED (NaN rows: no position setpoint in
    force). ``wind``: north, east, down, or None. Position samples with no position setpoint in force
    (before the first one, under a NaN row, or after a streamed setpoint went stale) are dropped; how
    many, and in how many interior stretches, is in ``meta``.
    """
    position = dedupe(path, position)
    if position.t_s.shape[0] < 2:
        raise FlightLogError(f"{path}: {position.name} needs at least 2 samples, has {position.t_s.shape[0]}")
    for k, name in enumerate(position.fields[:3]):
        bad = np.flatnonzero(~np.isfinite(position.values[:, k]))
        if bad.size:
            i = int(bad[0])
            raise FlightLogError(f"{path}: {position.name}.{name} is NaN/inf at sample {i} (t={position.t_s[i]:.6f} s) and {bad.size - 1} more")

    setpoint = dedupe(path, setpoint)
    if setpoint.finite_rows() == 0:
        raise FlightLogError(f"{path}: {setpoint.name} has no sample with finite {', '.join(setpoint.fields[:3])}")
    idx = np.searchsorted(setpoint.t_s, position.t_s, side="right") - 1
    in_force = idx >= 0
    row = np.maximum(idx, 0)
    in_force &= np.all(np.isfinite(setpoint.values[row, :3]), axis=1)
    if setpoint.streamed:
        stale_s = stale_after_s(setpoint.t_s)
        in_force &= position.t_s - setpoint.t_s[row] <= stale_s
    kept = np.flatnonzero(in_force)
    if kept.size < 2:
        raise FlightLogError(f"{path}: fewer than 2 {position.name} samples while a {setpoint.name} position setpoint is in force")
    inside = ~in_force[kept[0] : kept[-1] + 1]
    holes = int(np.count_nonzero(np.diff(inside.astype(np.int8)) == 1))
    dropped = int(position.t_s.shape[0] - kept.size)
    if dropped:
        log.info(
            "%s: dropped %d of %d %s samples with no %s position setpoint in force (%d interior stretch(es))",
            path,
            dropped,
            position.t_s.shape[0],
            position.name,
            setpoint.name,
            holes,
        )
    meta["dropped_without_setpoint"] = dropped
    meta["setpoint_holes"] = holes

    t_s = position.t_s[kept]
    pos_ned = position.values[kept, :3]
    pos_d_ned = setpoint.values[row[kept], :3]

    yaw_rows = np.isfinite(setpoint.values[:, 3]) if setpoint.values.shape[1] > 3 else np.zeros(setpoint.t_s.shape[0], dtype=bool)
    if np.any(yaw_rows):
        psi_d_rad = yaw_ned_to_enu_rad(hold(setpoint.t_s[yaw_rows], setpoint.values[yaw_rows, 3], t_s))
        meta["yaw_setpoint"] = setpoint.name
    else:
        psi_d_rad = np.zeros_like(t_s)
        meta["yaw_setpoint"] = "absent"

    wind_ned = np.zeros((t_s.shape[0], 3))
    meta["wind"] = "absent"
    if wind is not None:
        wind = dedupe(path, finite_rows(wind, 3))
        if wind.t_s.shape[0]:
            wind_ned = interp_columns(t_s, wind.t_s, wind.values)
            meta["wind"] = wind.name
        else:
            log.warning("%s: %s has no finite sample; wind taken as 0", path, wind.name)

    meta.update({"position": position.name, "setpoint": setpoint.name})
    return Flight(t_s, ned_to_enu(pos_d_ned), psi_d_rad, ned_to_enu(pos_ned), ned_to_enu(wind_ned), meta)


def stale_after_s(t_s: NDArray[np.float64]) -> float:
    """How long a sample of a streamed setpoint stays in force: see STALE_MIN_S."""
    if t_s.shape[0] < 2:
        return STALE_MIN_S
    return max(STALE_MIN_S, STALE_STEPS * float(np.median(np.diff(t_s))))


def dedupe(path: Path, stream: Stream) -> Stream:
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
        return _rows(stream, ~repeated)
    return stream


def finite_rows(stream: Stream, n_cols: int) -> Stream:
    """Only the rows whose first ``n_cols`` values are all finite."""
    return _rows(stream, np.all(np.isfinite(stream.values[:, :n_cols]), axis=1))


def _rows(stream: Stream, keep: NDArray[np.bool_]) -> Stream:
    return Stream(stream.name, stream.fields, stream.t_s[keep], stream.values[keep], stream.geodetic, stream.streamed, stream.note)


def hold(t_from: NDArray[np.float64], values: NDArray[np.float64], t_to: NDArray[np.float64]) -> NDArray[np.float64]:
    """Zero-order hold: per ``t_to``, the last row of ``values`` at or before it (the first row before the first)."""
    idx = np.searchsorted(t_from, t_to, side="right") - 1
    return values[np.maximum(idx, 0)]


def interp_columns(t_to: NDArray[np.float64], t_from: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linear interpolation of each column of ``values`` (M, k) onto ``t_to``; constant beyond the ends."""
    return np.column_stack([np.interp(t_to, t_from, values[:, k]) for k in range(values.shape[1])])


def nearest_join(t_to: NDArray[np.float64], t_from: NDArray[np.float64], values: NDArray[np.float64], tol_s: float) -> NDArray[np.float64]:
    """Per ``t_to``, the row of ``values`` logged nearest in time, or NaN where none is within ``tol_s``."""
    if t_from.shape[0] == 0:
        return np.full((t_to.shape[0], values.shape[1]), np.nan)
    right = np.clip(np.searchsorted(t_from, t_to), 0, t_from.shape[0] - 1)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(t_from[left] - t_to) <= np.abs(t_from[right] - t_to), left, right)
    out = values[nearest].astype(np.float64)
    out[np.abs(t_from[nearest] - t_to) > tol_s] = np.nan
    return out


def none_of(names: Sequence[str], found: dict[str, str]) -> str:
    """'none of A, B is in the log', or 'none of A, B has a finite position (A: absent; B: 313
    samples, all NaN)' where some are there but unusable (``found``: name -> what is wrong)."""
    if not found:
        return f"none of {', '.join(names)} is in the log"
    detail = "; ".join(f"{name}: {found.get(name, ABSENT)}" for name in names)
    return f"none of {', '.join(names)} has a usable position ({detail})"


def plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def mavutil() -> ModuleType:
    """pymavlink's mavutil, parsing MAVLink 2 (which also reads MAVLink 1 packets).

    pymavlink keeps its wire protocol in process-wide state (the ``MAVLINK20`` variable and the
    loaded dialect) and switches to MAVLink 2 itself on the first v2 packet it sees; selecting it
    up front makes reading independent of what the log starts with.
    """
    import os

    from pymavlink import mavutil as module

    if module.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        module.set_dialect(module.current_dialect)
    return module
