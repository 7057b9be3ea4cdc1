"""PX4 ULog in (pyulog): see :mod:`models.logs` for the topics used and in what order."""

from __future__ import annotations

import logging
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.logs_common import ABSENT, Origin, Sources, Stream, assemble, first_origin, gather_setpoints, geodetic_rows_ok, none_of, pair, plural
from sim.flight import Flight
from trajcast.errors import FlightLogError

log = logging.getLogger(__name__)

ULOG_POSITION_TOPIC = "vehicle_local_position"
ULOG_GLOBAL_POSITION_TOPIC = "vehicle_global_position"
ULOG_HOME_TOPIC = "home_position"
# trajectory_setpoint is the position controller's input (what it is told), vehicle_local_position_setpoint
# the controller's own telemetry of what it tracks; the input first.
ULOG_SETPOINT_TOPICS = ("trajectory_setpoint", "vehicle_local_position_setpoint")
ULOG_WIND_TOPICS = ("wind", "wind_estimate")
_POSITION_FIELDS = (("x", "y", "z"),)
_POSITION_VALID_FIELDS = ("xy_valid", "z_valid")
_GLOBAL_FIELDS = (("lat", "lon", "alt"),)
_HOME_FIELDS = (("lat", "lon", "alt", "x", "y", "z"),)
_HOME_VALID_FIELDS = ("valid_hpos", "valid_alt", "valid_lpos")
_SETPOINT_FIELDS = (("position[0]", "position[1]", "position[2]", "yaw"), ("x", "y", "z", "yaw"))
_WIND_FIELDS = (("windspeed_north", "windspeed_east"),)

Topics = Mapping[str, Mapping[str, NDArray[Any]]]


def read_ulog(path: Path) -> Flight:
    from pyulog import ULog
    from pyulog.core import ULogException

    topics = [ULOG_POSITION_TOPIC, ULOG_GLOBAL_POSITION_TOPIC, ULOG_HOME_TOPIC, *ULOG_SETPOINT_TOPICS, *ULOG_WIND_TOPICS]
    try:
        ulog = ULog(str(path), topics)
    except (ULogException, OSError, ValueError, struct.error, IndexError, KeyError, UnicodeDecodeError) as err:
        raise FlightLogError(f"{path}: not a readable ULog file ({err})") from err
    data: Topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}

    local, local_report = _local_position(path, data)
    glob, glob_report = _global_position(path, data)
    tie, tie_report = _home_tie(data)
    position_report = f"{local_report}; {glob_report}" + (f"; {tie_report}" if glob is not None else "")

    setpoints, found = gather_setpoints([(topic, lambda topic=topic: _setpoint(data, topic)) for topic in ULOG_SETPOINT_TOPICS])
    sources = Sources(
        local_position=local,
        global_position=glob,
        setpoints=setpoints,
        local_tie=tie,
        anchors=(),
        position_report=position_report,
        setpoint_report=none_of(ULOG_SETPOINT_TOPICS, found),
        tie_name=f"{ULOG_HOME_TOPIC} (with valid local coordinates)",
        local_name=ULOG_POSITION_TOPIC,
        global_name=ULOG_GLOBAL_POSITION_TOPIC,
    )
    position, setpoint, meta = pair(path, sources)
    return assemble(path, position, setpoint, _wind(path, data), {"source": str(path), "format": "ulg", **meta})


def _setpoint(data: Topics, topic: str) -> tuple[Stream | None, str]:
    if topic not in data:
        return None, ABSENT
    fields = _fields(data[topic], _SETPOINT_FIELDS)
    if fields is None:
        return None, f"no position fields, it has {', '.join(sorted(data[topic]))}"
    stream = ulog_stream(topic, data[topic], fields)
    if stream.finite_rows() == 0:
        return None, f"{plural(stream.t_s.shape[0], 'sample')}, all NaN"
    return stream, ""


def _local_position(path: Path, data: Topics) -> tuple[Stream | None, str]:
    """vehicle_local_position, only its samples the estimator marks valid (xy_valid, z_valid)."""
    topic = ULOG_POSITION_TOPIC
    if topic not in data:
        return None, f"no {topic}"
    stream = ulog_stream(topic, data[topic], _required(path, topic, data[topic], _POSITION_FIELDS))
    n = stream.t_s.shape[0]
    valid = np.ones(n, dtype=bool)
    for flag in _POSITION_VALID_FIELDS:
        if flag in data[topic]:
            valid &= np.asarray(data[topic][flag]) != 0
    if not np.any(valid):
        never = [f for f in _POSITION_VALID_FIELDS if f in data[topic] and not np.any(np.asarray(data[topic][f]) != 0)]
        return None, f"{topic} never has a valid position ({' and '.join(never)} = 0 in all {n} samples)"
    stream.note = {"altitude": f"{topic}.z (down from the estimator's origin)"}
    if not np.all(valid):
        log.info("%s: %s: dropped %d of %d samples the estimator marks invalid (xy_valid/z_valid)", path, topic, int(np.sum(~valid)), n)
        stream.note["position_invalid_dropped"] = int(np.sum(~valid))
        stream = Stream(stream.name, stream.fields, stream.t_s[valid], stream.values[valid], note=stream.note)
    resets = _resets(data[topic], valid)
    if resets:
        log.warning("%s: %s: the estimator reset its position %d time(s) while valid (steps in position)", path, topic, resets)
        stream.note["position_resets"] = resets
    return stream, f"{topic}: {plural(stream.t_s.shape[0], 'valid sample')}"


def _resets(fields: Mapping[str, NDArray[Any]], valid: NDArray[np.bool_]) -> int:
    """How often the xy or z reset counter changes between consecutive valid samples."""
    count = 0
    for name in ("xy_reset_counter", "z_reset_counter"):
        if name in fields:
            counter = np.asarray(fields[name], dtype=np.int64)[valid]
            count += int(np.count_nonzero(np.diff(counter)))
    return count


def _global_position(path: Path, data: Topics) -> tuple[Stream | None, str]:
    topic = ULOG_GLOBAL_POSITION_TOPIC
    if topic not in data:
        return None, f"no {topic}"
    stream = ulog_stream(topic, data[topic], _required(path, topic, data[topic], _GLOBAL_FIELDS))
    ok = geodetic_rows_ok(stream.values)
    if not np.any(ok):
        return None, f"{topic} has no valid position in {plural(ok.size, 'sample')}"
    note = {"altitude": f"{topic}.alt (AMSL)"}
    if not np.all(ok):
        note["position_invalid_dropped"] = int(np.sum(~ok))
    return Stream(
        topic, ("lat_deg", "lon_deg", "alt_m"), stream.t_s[ok], stream.values[ok], geodetic=True, note=note
    ), f"{topic}: {int(ok.sum())} valid samples"


def _home_tie(data: Topics) -> tuple[Origin | None, str]:
    """The first home_position with a valid global and local position: it ties geodetic coordinates
    to the local frame (PX4 logs home's local x, y, z beside its latitude, longitude, altitude)."""
    topic = ULOG_HOME_TOPIC
    if topic not in data or _fields(data[topic], _HOME_FIELDS) is None:
        return None, f"no {topic} with lat, lon, alt, x, y, z"
    home = data[topic]
    rows = np.column_stack([np.asarray(home[f], dtype=np.float64) for f in _HOME_FIELDS[0]])
    valid = np.ones(rows.shape[0], dtype=bool)
    for flag in _HOME_VALID_FIELDS:
        if flag in home:
            valid &= np.asarray(home[flag]) != 0
    if not np.any(valid):
        return None, f"{topic} never valid ({', '.join(f for f in _HOME_VALID_FIELDS if f in home)})"
    return first_origin(topic, rows[valid, :3], rows[valid, 3:6])


def _wind(path: Path, data: Topics) -> Stream | None:
    topic = next((name for name in ULOG_WIND_TOPICS if name in data), None)
    if topic is None:
        return None
    fields = _fields(data[topic], _WIND_FIELDS)
    if fields is None:
        log.warning("%s: topic %r lacks %s; wind taken as 0", path, topic, ", ".join(_WIND_FIELDS[0]))
        return None
    horizontal = ulog_stream(topic, data[topic], fields)
    down = np.zeros((horizontal.t_s.shape[0], 1))  # PX4 estimates no vertical wind
    return Stream(topic, (*horizontal.fields, "down"), horizontal.t_s, np.hstack([horizontal.values, down]))


def _fields(data: Mapping[str, NDArray[Any]], namings: Sequence[tuple[str, ...]]) -> tuple[str, ...] | None:
    """The first naming whose fields (and ``timestamp``) the topic has."""
    if "timestamp" not in data:
        return None
    return next((naming for naming in namings if all(f in data for f in naming)), None)


def _required(path: Path, topic: str, data: Mapping[str, NDArray[Any]], namings: Sequence[tuple[str, ...]]) -> tuple[str, ...]:
    fields = _fields(data, namings)
    if fields is None:
        wanted = " or ".join("(" + ", ".join(naming) + ")" for naming in namings)
        raise FlightLogError(f"{path}: topic {topic!r} lacks the fields timestamp and {wanted}; it has {', '.join(sorted(data))}")
    return fields


def ulog_stream(topic: str, data: Mapping[str, NDArray[Any]], fields: tuple[str, ...]) -> Stream:
    """The topic's ``timestamp`` (µs) in seconds and the named fields, float64."""
    t_s = np.asarray(data["timestamp"], dtype=np.float64) * 1e-6
    values = np.column_stack([np.asarray(data[f], dtype=np.float64) for f in fields])
    return Stream(topic, fields, t_s, values)
