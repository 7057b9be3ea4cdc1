"""Flight-log readers: CSV, PX4 ULog, MAVLink tlog; frames, hold/interpolation, resampling, gaps, errors.

The ULog and tlog files are written here with pyulog and pymavlink from a known ENU trajectory,
converted to NED on writing, so reading them back proves the frame conversion.
"""

from __future__ import annotations

import struct
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from pymavlink import DFReader
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pyulog import ULog

from models.logs import DEFAULT_MAX_GAP_S, default_max_gap_s, read_flights, read_log, resample
from sim.flight import Flight
from sim.frames import LocalFrame, enu_to_ned, ned_to_enu, wrap_angle_array_rad, yaw_enu_to_ned_rad, yaw_ned_to_enu_rad
from trajcast.errors import ConfigError, DatasetError, FlightLogError

T0_S = 12.5  # log time of the first sample: logs do not start at 0, and read_log keeps log time


def circle(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ENU: actual position (circle r = 2 m, climbing), setpoint 0.3 rad ahead, yaw along track, wind."""

    def on_circle(phase: np.ndarray) -> np.ndarray:
        return np.column_stack([1.0 + 2.0 * np.cos(phase), -1.0 + 2.0 * np.sin(phase), 5.0 + 0.1 * (t_s - T0_S)])

    phase = 1.5 * (t_s - T0_S)
    yaw_enu = wrap_angle_array_rad(phase + 2.5)  # crosses +-pi at t0 + 0.43 s
    wind_enu = np.column_stack([3.0 + 0.5 * (t_s - T0_S), -1.0 * np.ones_like(t_s), np.zeros_like(t_s)])
    return on_circle(phase), on_circle(phase + 0.3), yaw_enu, wind_enu


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(wrap_angle_array_rad(a - b))


# --- writers ---------------------------------------------------------------------------------------


def write_ulog(path: Path, topics: dict[str, dict[str, np.ndarray]]) -> None:
    """A ULog with one instance per topic; ``timestamp`` in µs (uint64), other fields float, (N, k) -> float[k].

    pyulog has no public API to build a log in memory: ULog(None) and its message-format and
    subscription classes are filled here the way its parser fills them, then its own write_ulog.
    """
    ulog = ULog(None)
    for msg_id, (name, fields) in enumerate(topics.items()):
        spec = "".join(_ulog_field_spec(field, v) for field, v in fields.items())
        ulog._message_formats[name] = ULog.MessageFormat(f"{name}:{spec}".encode(), None)
        subscription = ULog._MessageAddLogged(struct.pack("<BH", 0, msg_id) + name.encode(), None, ulog._message_formats)
        records = np.zeros(len(fields["timestamp"]), dtype=subscription.dtype)
        for field, v in fields.items():
            if v.ndim == 2:
                for k in range(v.shape[1]):
                    records[f"{field}[{k}]"] = v[:, k]
            else:
                records[field] = v
        subscription.buffer = bytearray(records.tobytes())
        ulog._data_list.append(ULog.Data(subscription))
    ulog.write_ulog(str(path))


def _ulog_field_spec(field: str, values: np.ndarray) -> str:
    kind = "uint64_t" if field == "timestamp" else "double" if field in ("lat", "lon") else "float"
    return f"{kind}[{values.shape[1]}] {field};" if values.ndim == 2 else f"{kind} {field};"


def us(t_s: np.ndarray) -> np.ndarray:
    return np.round(t_s * 1e6).astype(np.uint64)


def ulog_topics(n: int = 201) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray]:
    """Position at 100 Hz; trajectory_setpoint at 50 Hz, starting 2 samples late; wind at 10 Hz."""
    t = T0_S + 0.01 * np.arange(n)
    pos = circle(t)[0]
    t_sp = t[2::2]
    _, sp, sp_yaw, _ = circle(t_sp)
    t_wind = T0_S + 0.1 * np.arange(int(n / 10) + 1)
    wind = enu_to_ned(circle(t_wind)[3])
    topics = {
        "vehicle_local_position": {"timestamp": us(t), **dict(zip("xyz", enu_to_ned(pos).T, strict=True))},
        "trajectory_setpoint": {"timestamp": us(t_sp), "position": enu_to_ned(sp), "yaw": yaw_enu_to_ned_rad(sp_yaw)},
        "wind": {"timestamp": us(t_wind), "windspeed_north": wind[:, 0], "windspeed_east": wind[:, 1]},
    }
    return topics, t


def write_tlog(path: Path, packets: list[tuple[float, bytes]]) -> None:
    """The tlog format as pymavlink's own logger writes it: big-endian uint64 µs, then the packet."""
    with path.open("wb") as handle:
        for t_s, packet in packets:
            handle.write(struct.pack(">Q", round(t_s * 1e6)) + packet)


EPOCH_S = 1.7e9  # wall clock of boot


def tlog_packets(dialect: ModuleType = mavlink2, n: int = 101, *, with_wind: bool = True) -> tuple[list[tuple[float, bytes]], np.ndarray]:
    """Vehicle (system 1) at 50 Hz: position, setpoint (one message in 5 ignores position), wind.

    The tlog time lags the boot clock by 30 ms +- link jitter. Beside the vehicle, as in real tlogs: a
    ground station (system 255) and a companion computer on the vehicle's own system (1/194), each
    with its HEARTBEAT and a LOCAL_POSITION_NED that must be ignored.
    """
    vehicle = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    companion = dialect.MAVLink(None, srcSystem=1, srcComponent=194)
    jitter = np.random.default_rng(3).uniform(0.0, 0.004, n)
    t = T0_S + 0.02 * np.arange(n)
    pos, pos_d, yaw, wind = (enu_to_ned(a) if a.ndim == 2 else yaw_enu_to_ned_rad(a) for a in circle(t))
    packets = []
    for i in range(n):
        wall = EPOCH_S + t[i] + 0.03 + jitter[i]
        ms = round(t[i] * 1000)
        if i % 25 == 0:
            packets.append((wall, heartbeat(vehicle, dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA)))
            packets.append((wall, heartbeat(gcs, dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID)))
            packets.append((wall, heartbeat(companion, dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID)))
        packets.append((wall, vehicle.local_position_ned_encode(ms, *pos[i], 0, 0, 0).pack(vehicle)))
        if i % 5 == 4:  # velocity-only setpoint: position ignored (type_mask bits 0-2)
            packets.append((wall, vehicle.position_target_local_ned_encode(ms, 1, 0b111, 99.0, 99.0, 99.0, 1, 0, 0, 0, 0, 0, 0.0, 0).pack(vehicle)))
        else:
            packets.append((wall, vehicle.position_target_local_ned_encode(ms, 1, 0b1000_1111_1000, *pos_d[i], 0, 0, 0, 0, 0, 0, yaw[i], 0).pack(vehicle)))
        if with_wind:
            packets.append((wall, vehicle.wind_cov_encode(0, *wind[i], 0, 0, 0, 0, 0).pack(vehicle)))
        if i == 3:
            packets.append((wall, gcs.local_position_ned_encode(ms, 50.0, 50.0, 50.0, 0, 0, 0).pack(gcs)))
            packets.append((wall, companion.local_position_ned_encode(ms + 1, -40.0, 40.0, 9.0, 0, 0, 0).pack(companion)))
    return packets, t


def heartbeat(mav, mav_type: int, autopilot: int, custom_mode: int = 0) -> bytes:
    base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED if custom_mode else 0
    return mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode, mavlink2.MAV_STATE_ACTIVE).pack(mav)


def test_heading_ned_to_yaw_enu() -> None:
    north, east, south, west = 0.0, np.pi / 2, np.pi, -np.pi / 2  # NED headings, clockwise from north
    np.testing.assert_allclose(yaw_ned_to_enu_rad([north, east, south, west]), [np.pi / 2, 0.0, -np.pi / 2, np.pi], atol=1e-12)
    np.testing.assert_allclose(yaw_enu_to_ned_rad(yaw_ned_to_enu_rad([0.3, -2.9, 3.1])), [0.3, -2.9, 3.1], atol=1e-12)
    assert np.isnan(yaw_ned_to_enu_rad(np.nan))


# --- ULog --------------------------------------------------------------------------------------------


def test_ulog_read_in_enu_with_setpoint_held_and_wind_interpolated(tmp_path: Path) -> None:
    topics, t = ulog_topics()
    write_ulog(tmp_path / "f.ulg", topics)
    f = read_log(tmp_path / "f.ulg")

    # position samples before the first setpoint (t[2]) are dropped; time stays log time, in s
    np.testing.assert_allclose(f.t_s, t[2:], atol=1e-9)
    pos, _, _, wind = circle(f.t_s)
    np.testing.assert_allclose(f.pos_m, pos, atol=1e-5)
    ned = topics["vehicle_local_position"]
    np.testing.assert_allclose(f.pos_m[:, 1], ned["x"][2:], atol=1e-6)  # north -> +y
    np.testing.assert_allclose(f.pos_m[:, 0], ned["y"][2:], atol=1e-6)  # east -> +x
    np.testing.assert_allclose(f.pos_m[:, 2], -ned["z"][2:], atol=1e-6)  # down -> -z

    # setpoints at 50 Hz, held: every odd sample repeats the setpoint 10 ms before it
    _, sp_at_own_time, yaw_at_own_time, _ = circle(f.t_s[::2])
    np.testing.assert_allclose(f.pos_d_m[::2], sp_at_own_time, atol=1e-5)
    np.testing.assert_allclose(f.pos_d_m[1::2], sp_at_own_time[: f.pos_d_m[1::2].shape[0]], atol=1e-5)
    assert np.all(angle_error(f.psi_d_rad[::2], yaw_at_own_time) < 1e-5)
    assert np.ptp(f.psi_d_rad) > 6.0  # the yaw crossed +-pi, still matches
    yaw_ned = topics["trajectory_setpoint"]["yaw"]
    np.testing.assert_allclose(np.cos(f.psi_d_rad[::2]), np.sin(yaw_ned[: f.psi_d_rad[::2].shape[0]]), atol=1e-6)  # heading from north

    # wind: linear in time, so the 10 Hz samples interpolate exactly; vertical 0
    np.testing.assert_allclose(f.wind_m_s, wind, atol=1e-5)
    assert f.wind_m_s[0, 0] > 3.0 and f.wind_m_s[0, 1] == pytest.approx(-1.0)
    assert f.meta == {
        "source": str(tmp_path / "f.ulg"),
        "format": "ulg",
        "position": "vehicle_local_position",
        "altitude": "vehicle_local_position.z (down from the estimator's origin)",
        "setpoint": "trajectory_setpoint",
        "dropped_without_setpoint": 2,  # the two position samples before the first setpoint
        "setpoint_holes": 0,
        "yaw_setpoint": "trajectory_setpoint",
        "wind": "wind",
    }


@pytest.mark.parametrize("setpoint_topic", ["vehicle_local_position_setpoint", "trajectory_setpoint"])
def test_ulog_older_field_names_nan_setpoints_and_no_wind(tmp_path: Path, setpoint_topic: str) -> None:
    topics, t = ulog_topics()
    sp = topics.pop("trajectory_setpoint")
    del topics["wind"]
    xyz = sp.pop("position").copy()
    xyz[10:20, 2] = np.nan  # PX4: an axis not under position control
    yaw = np.full_like(sp["yaw"], np.nan)  # yaw not controlled
    topics[setpoint_topic] = {"timestamp": sp["timestamp"], **dict(zip("xyz", xyz.T, strict=True)), "yaw": yaw}
    write_ulog(tmp_path / "old.ulg", topics)
    f = read_log(tmp_path / "old.ulg")
    assert f.meta["setpoint"] == setpoint_topic and f.meta["wind"] == "absent" and f.meta["yaw_setpoint"] == "absent"
    assert np.all(np.isfinite(f.pos_d_m)) and np.all(f.psi_d_rad == 0.0) and np.all(f.wind_m_s == 0.0)
    # while setpoints 10..19 are NaN no position setpoint is in force: those 20 samples are dropped, not
    # given the last finite setpoint; the hole (0.2 s) is a gap that resample splits at
    t_sp = t[2::2]
    hole = (t >= t_sp[10]) & (t < t_sp[20])
    assert not np.any(np.isin(np.round(f.t_s, 6), np.round(t[hole], 6)))
    assert f.n_samples == t.shape[0] - 2 - 20 and f.meta["dropped_without_setpoint"] == 22 and f.meta["setpoint_holes"] == 1
    np.testing.assert_allclose(f.pos_d_m, circle(t_sp)[1][np.searchsorted(t_sp, f.t_s + 1e-9) - 1], atol=1e-5)
    before, after = resample(f, 0.01, max_gap_s=0.1)
    assert before.t_s[-1] < t_sp[10] <= t_sp[20] <= after.t_s[0]


def test_ulog_wind_estimate_topic_is_the_fallback(tmp_path: Path) -> None:
    topics, _ = ulog_topics(51)
    topics["wind_estimate"] = topics.pop("wind")
    write_ulog(tmp_path / "f.ulg", topics)
    f = read_log(tmp_path / "f.ulg")
    assert f.meta["wind"] == "wind_estimate"
    np.testing.assert_allclose(f.wind_m_s, circle(f.t_s)[3], atol=1e-5)


def test_ulog_global_position_through_home_when_the_local_one_is_never_valid(tmp_path: Path) -> None:
    topics, t = ulog_topics(101)
    local = topics["vehicle_local_position"]
    local["xy_valid"], local["z_valid"] = np.zeros(t.shape[0]), np.ones(t.shape[0])  # PX4 without a horizontal estimate
    home_ned = np.array([1.0, -2.0, -0.5])  # home is not the estimator's origin
    frame = LocalFrame(*HOME)
    lat, lon, alt = frame.to_geodetic(circle(t)[0] - ned_to_enu(home_ned))
    topics["vehicle_global_position"] = {"timestamp": local["timestamp"], "lat": lat, "lon": lon, "alt": alt}
    one = np.ones(1)
    topics["home_position"] = {"timestamp": local["timestamp"][:1], "lat": HOME[0] * one, "lon": HOME[1] * one, "alt": HOME[2] * one}
    topics["home_position"].update({**dict(zip("xyz", home_ned[:, None], strict=True)), "valid_hpos": one, "valid_alt": one, "valid_lpos": one})
    write_ulog(tmp_path / "global.ulg", topics)
    f = read_log(tmp_path / "global.ulg")
    np.testing.assert_allclose(f.t_s, t[2:], atol=1e-9)
    np.testing.assert_allclose(f.pos_m, circle(f.t_s)[0], atol=1e-3)  # in the setpoints' local frame: alt is a float32
    assert f.meta["position"] == "vehicle_global_position" and f.meta["altitude"] == "vehicle_global_position.alt (AMSL)"
    assert f.meta["origin"] == "home_position (lat 47.3977420, lon 8.5455940, 488.00 m AMSL)"

    del topics["home_position"]
    write_ulog(tmp_path / "nohome.ulg", topics)
    with pytest.raises(FlightLogError) as info:
        read_log(tmp_path / "nohome.ulg")
    assert str(info.value) == (
        f"{tmp_path / 'nohome.ulg'}: no position shares a frame with the setpoints: trajectory_setpoint is in the autopilot's local frame "
        "and needs vehicle_local_position, or vehicle_global_position with home_position (with valid local coordinates); positions: "
        "vehicle_local_position never has a valid position (xy_valid = 0 in all 101 samples); vehicle_global_position: 101 valid samples; "
        "no home_position with lat, lon, alt, x, y, z"
    )


def _drop(topic: str):
    return lambda topics: topics.pop(topic)


def _set(topic: str, field: str, index: int, value: float):
    def change(topics: dict[str, dict[str, np.ndarray]]) -> None:
        topics[topic][field][index] = value

    return change


def _all_nan(topic: str, field: str):
    return lambda topics: topics[topic][field].fill(np.nan)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (
            _drop("vehicle_local_position"),
            r"bad\.ulg: no usable position: no vehicle_local_position; no vehicle_global_position$",
        ),
        (
            _drop("trajectory_setpoint"),
            r"no position setpoints: the log has vehicle_local_position but none of trajectory_setpoint, vehicle_local_position_setpoint is in the log$",
        ),
        (_set("vehicle_local_position", "y", 7, np.nan), r"vehicle_local_position\.y is NaN/inf at sample 7"),
        (
            _all_nan("trajectory_setpoint", "position"),
            r"no position setpoints: the log has vehicle_local_position but none of trajectory_setpoint, vehicle_local_position_setpoint "
            r"has a usable position \(trajectory_setpoint: 25 samples, all NaN; vehicle_local_position_setpoint: absent\)$",
        ),
    ],
)
def test_ulog_without_the_needed_data_is_rejected(tmp_path: Path, change, needle: str) -> None:
    topics, _ = ulog_topics(51)
    change(topics)
    write_ulog(tmp_path / "bad.ulg", topics)
    with pytest.raises(FlightLogError, match=needle) as info:
        read_log(tmp_path / "bad.ulg")
    assert str(tmp_path / "bad.ulg") in str(info.value)


@pytest.mark.parametrize(("topic", "sample"), [("vehicle_local_position", 30), ("trajectory_setpoint", 5)])
def test_ulog_time_going_back_is_rejected(tmp_path: Path, topic: str, sample: int) -> None:
    topics, _ = ulog_topics(51)
    write_ulog(tmp_path / "back.ulg", topics)
    # pyulog's writer sorts by time, so the file is patched: data message 'D', msg_id, timestamp
    msg_id, stamp = list(topics).index(topic), int(topics[topic]["timestamp"][sample])
    old, new = (b"D" + struct.pack("<HQ", msg_id, ts) for ts in (stamp, stamp - 50_000))
    data = (tmp_path / "back.ulg").read_bytes()
    assert data.count(old) == 1
    (tmp_path / "back.ulg").write_bytes(data.replace(old, new))
    with pytest.raises(FlightLogError, match=rf"back\.ulg: {topic} time is not monotonic: it goes back at sample {sample} \("):
        read_log(tmp_path / "back.ulg")


def test_ulog_setpoint_topic_without_position_fields_is_rejected(tmp_path: Path) -> None:
    topics, _ = ulog_topics(51)
    topics["trajectory_setpoint"] = {"timestamp": topics["trajectory_setpoint"]["timestamp"], "velocity": np.zeros((25, 3))}
    write_ulog(tmp_path / "bad.ulg", topics)
    with pytest.raises(FlightLogError, match=r"\(trajectory_setpoint: no position fields, it has timestamp, velocity\[0\], velocity\[1\], velocity\[2\];"):
        read_log(tmp_path / "bad.ulg")


def test_a_file_that_is_not_a_ulog_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "junk.ulg").write_bytes(b"this is not a ULog file at all")
    with pytest.raises(FlightLogError, match=r"junk\.ulg: not a readable ULog file"):
        read_log(tmp_path / "junk.ulg")


# --- tlog ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dialect", [mavlink2, mavlink1], ids=["mavlink2", "mavlink1"])
def test_tlog_read_in_enu_on_the_boot_clock(tmp_path: Path, dialect: ModuleType) -> None:
    packets, t = tlog_packets(dialect)
    write_tlog(tmp_path / "f.tlog", packets)
    f = read_log(tmp_path / "f.tlog")

    # every 5th setpoint ignores position: no position setpoint is in force until the next, so the
    # position sample it came with is dropped (not given the previous setpoint)
    usable = np.arange(t.shape[0]) % 5 != 4
    np.testing.assert_allclose(f.t_s, t[usable], atol=1e-9)  # time_boot_ms, not the jittered tlog time
    pos, pos_d, yaw, wind = circle(f.t_s)
    np.testing.assert_allclose(f.pos_m, pos, atol=1e-5)  # neither the ground station's nor the companion's position is mixed in
    np.testing.assert_allclose(f.pos_d_m, pos_d, atol=1e-5)
    assert np.all(angle_error(f.psi_d_rad, yaw) < 1e-5)
    # wind is placed by the tlog time minus its median lag: within the link jitter (<= 4 ms at 0.5 m/s^2)
    np.testing.assert_allclose(f.wind_m_s, wind, atol=0.5 * 0.004)
    assert f.wind_m_s[:, 1] == pytest.approx(-1.0) and np.all(f.wind_m_s[:, 2] == 0.0)
    assert f.meta["format"] == "tlog" and (f.meta["system"], f.meta["component"]) == (1, 1)
    assert f.meta["vehicle"] == "MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA" and "other_vehicles" not in f.meta
    assert f.meta["time_base"] == "time_boot_ms" and f.meta["wind"] == "WIND_COV" and f.meta["position"] == "LOCAL_POSITION_NED"
    assert f.meta["setpoint_not_position"] == 20 and f.meta["dropped_without_setpoint"] == 20 and f.meta["setpoint_holes"] == 20


def test_tlog_without_wind_and_without_boot_time(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packets = []
    for i in range(20):
        wall = EPOCH_S + 0.1 * i
        packets.append((wall, mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0, 0, 0).pack(mav)))
        packets.append((wall, mav.position_target_local_ned_encode(0, 1, 1 << 10, 1.0, 2.0, -3.5, 0, 0, 0, 0, 0, 0, 1.0, 0).pack(mav)))
    write_tlog(tmp_path / "f.tlog", packets)
    f = read_log(tmp_path / "f.tlog")
    assert f.meta["vehicle"].startswith("unknown: no HEARTBEAT")  # the sender of the positions
    assert f.meta["time_base"] == "tlog timestamp" and f.meta["wind"] == "absent" and f.meta["yaw_setpoint"] == "absent"
    np.testing.assert_allclose(f.t_s - EPOCH_S, 0.1 * np.arange(20), atol=1e-6)
    np.testing.assert_allclose(f.pos_m[0], [2.0, 1.0, 3.0])  # east, north, up
    np.testing.assert_allclose(f.pos_d_m[0], [2.0, 1.0, 3.5])
    assert np.all(f.psi_d_rad == 0.0)  # yaw ignored per type_mask bit 10


def _tlog_without(kind: str):
    def edit(packets: list[tuple[float, bytes]]) -> list[tuple[float, bytes]]:
        msg_id = {"LOCAL_POSITION_NED": 32, "POSITION_TARGET_LOCAL_NED": 85}[kind]
        return [(t, p) for t, p in packets if int.from_bytes(p[7:10], "little") != msg_id]

    return edit


def _tlog_time_back(packets: list[tuple[float, bytes]]) -> list[tuple[float, bytes]]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return [*packets, (packets[-1][0], mav.local_position_ned_encode(1000, 0, 0, 0, 0, 0, 0).pack(mav))]


def _tlog_all_velocity(packets: list[tuple[float, bytes]]) -> list[tuple[float, bytes]]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    kept = _tlog_without("POSITION_TARGET_LOCAL_NED")(packets)
    return [*kept, (kept[-1][0], mav.position_target_local_ned_encode(99_999, 1, 0b111, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0).pack(mav))]


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (
            _tlog_without("LOCAL_POSITION_NED"),
            r"no usable position: no LOCAL_POSITION_NED; no GLOBAL_POSITION_INT; no GPS_GLOBAL_ORIGIN; no HOME_POSITION; "
            r"no GPS_RAW_INT \(for a first 3-D fix\) \[vehicle 1/1: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA\]$",
        ),
        (
            _tlog_without("POSITION_TARGET_LOCAL_NED"),
            r"no position setpoints: the log has LOCAL_POSITION_NED but none of POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT, "
            r"MISSION_ITEM_INT is in the log \[vehicle 1/1",
        ),
        (_tlog_time_back, r"LOCAL_POSITION_NED time is not monotonic: it goes back at sample 101 \(14\.500000 s -> 1\.000000 s\)"),
        (
            _tlog_all_velocity,
            r"has a usable position \(POSITION_TARGET_LOCAL_NED: all 1 ignore a position axis \(type_mask bits 0-2\) or are not in MAV_FRAME_LOCAL_NED; "
            r"POSITION_TARGET_GLOBAL_INT: absent; MISSION_ITEM_INT: absent\)",
        ),
    ],
)
def test_tlog_without_the_needed_data_is_rejected(tmp_path: Path, edit, needle: str) -> None:
    packets, _ = tlog_packets(with_wind=False)
    write_tlog(tmp_path / "bad.tlog", edit(packets))
    with pytest.raises(FlightLogError, match=needle) as info:
        read_log(tmp_path / "bad.tlog")
    assert str(tmp_path / "bad.tlog") in str(info.value) and "\n" not in str(info.value)
    assert "is it a MAVLink telemetry log" not in str(info.value)


def _packet_source(packet: bytes) -> tuple[int, int, int]:
    """(system, component, message id) of a MAVLink 2 packet."""
    return packet[5], packet[6], int.from_bytes(packet[7:10], "little")


def test_tlog_vehicle_is_the_heartbeat_with_most_positions(tmp_path: Path) -> None:
    packets, _ = tlog_packets(with_wind=False)
    other = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    packets.append((packets[0][0], heartbeat(other, mavlink2.MAV_TYPE_HEXAROTOR, mavlink2.MAV_AUTOPILOT_PX4)))
    for i in range(10):  # a second vehicle, with fewer position messages
        ms = 20_000 + 100 * i
        packets.append((packets[i][0], other.local_position_ned_encode(ms, 5.0, 5.0, -5.0, 0, 0, 0).pack(other)))
        packets.append((packets[i][0], other.position_target_local_ned_encode(ms, 1, 0, 5.0, 5.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(other)))
    write_tlog(tmp_path / "two.tlog", packets)
    f = read_log(tmp_path / "two.tlog")
    assert (f.meta["system"], f.meta["component"]) == (1, 1) and f.meta["other_vehicles"] == ["2/1 (MAV_TYPE_HEXAROTOR, MAV_AUTOPILOT_PX4)"]
    np.testing.assert_allclose(f.pos_m, circle(f.t_s)[0], atol=1e-5)

    # without the vehicle's own HEARTBEAT, the ground station and the companion are not taken for it
    alone = [(w, p) for w, p in packets if _packet_source(p)[2] != 0 or _packet_source(p)[0] == 255 or _packet_source(p)[1] == 194]
    write_tlog(tmp_path / "gcs.tlog", alone)
    with pytest.raises(FlightLogError, match=r"no vehicle HEARTBEAT: .*\(255/190 \(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID\), 1/194 \(MAV_TYPE_ONBOARD_CONTROLLER"):
        read_log(tmp_path / "gcs.tlog")


HOME = (47.397742, 8.545594, 488.0)  # lat, lon (deg), alt (m AMSL)


def geodetic_ints(frame: LocalFrame, pos_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MAVLink's integers of ENU positions in ``frame``: lat, lon (degE7), alt (mm AMSL)."""
    lat, lon, alt = frame.to_geodetic(pos_enu)
    return np.round(lat * 1e7).astype(int), np.round(lon * 1e7).astype(int), np.round(alt * 1000).astype(int)


def test_tlog_global_positions_through_home_with_global_setpoints(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    home = LocalFrame(*HOME)
    t = T0_S + 0.1 * np.arange(41)
    pos, pos_d, yaw, _ = circle(t)
    lat, lon, alt_mm = geodetic_ints(home, pos)
    sp_lat, sp_lon, sp_alt_mm = geodetic_ints(home, pos_d)
    packets = [(EPOCH_S, heartbeat(mav, mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA))]
    # ArduPilot's HOME_POSITION: x = y = z = 0 whatever home's local position is
    packets.append((EPOCH_S, mav.home_position_encode(*geodetic_ints(home, np.zeros(3)), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0).pack(mav)))
    for i in range(3):  # before a fix: lat = lon = 0
        packets.append((EPOCH_S + 0.01 * i, mav.global_position_int_encode(round(t[0] * 1000) - 30 + 10 * i, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)))
    for i in range(t.shape[0]):
        wall, ms = EPOCH_S + t[i], round(t[i] * 1000)
        rel_mm = alt_mm[i] - round(HOME[2] * 1000)
        packets.append((wall, mav.global_position_int_encode(ms, lat[i], lon[i], alt_mm[i], rel_mm, 0, 0, 0, 0).pack(mav)))
        rel_m = (sp_alt_mm[i] - round(HOME[2] * 1000)) / 1000  # above home, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        target = mav.position_target_global_int_encode(ms, 6, 0b1000_1111_1000, sp_lat[i], sp_lon[i], rel_m, 0, 0, 0, 0, 0, 0, yaw_enu_to_ned_rad(yaw[i]), 0)
        packets.append((wall, target.pack(mav)))
    write_tlog(tmp_path / "global.tlog", packets)
    f = read_log(tmp_path / "global.tlog")
    np.testing.assert_allclose(f.t_s, t, atol=1e-9)
    np.testing.assert_allclose(f.pos_m, pos, atol=0.01)  # the integers' resolution: 1e-7 deg is 1.1 cm
    np.testing.assert_allclose(f.pos_d_m, pos_d, atol=0.01)
    assert np.all(angle_error(f.psi_d_rad, yaw) < 1e-5)
    assert f.meta["position"] == "GLOBAL_POSITION_INT" and f.meta["setpoint"] == "POSITION_TARGET_GLOBAL_INT"
    assert f.meta["origin"].startswith("HOME_POSITION (lat 47.3977420, lon 8.5455940, 488.00 m AMSL)")
    assert f.meta["altitude"] == "GLOBAL_POSITION_INT.alt (AMSL; relative_alt unused)" and f.meta["position_invalid_dropped"] == 3
    assert f.meta["setpoint_altitude"] == "above home (+ home AMSL from HOME_POSITION.altitude)"

    # the same positions with local setpoints: HOME_POSITION does not place the autopilot's local frame
    local = [(w, p) for w, p in packets if _packet_source(p)[2] != 87]
    local += [(EPOCH_S + t[i], mav.position_target_local_ned_encode(round(t[i] * 1000), 1, 0, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)) for i in range(5)]
    write_tlog(tmp_path / "local.tlog", sorted(local, key=lambda wp: wp[0]))
    with pytest.raises(
        FlightLogError,
        match=r"no position shares a frame with the setpoints: POSITION_TARGET_LOCAL_NED is in the autopilot's local frame and needs "
        r"LOCAL_POSITION_NED, or GLOBAL_POSITION_INT with GPS_GLOBAL_ORIGIN; positions: no LOCAL_POSITION_NED; GLOBAL_POSITION_INT: 41 valid of 44;",
    ):
        read_log(tmp_path / "local.tlog")
    # with GPS_GLOBAL_ORIGIN (the local frame's origin, here home) they do
    origin = mav.gps_global_origin_encode(*geodetic_ints(home, np.zeros(3)), 0).pack(mav)
    write_tlog(tmp_path / "origin.tlog", [(EPOCH_S, origin), *sorted(local, key=lambda wp: wp[0])])
    g = read_log(tmp_path / "origin.tlog")
    assert g.meta["origin"].startswith("GPS_GLOBAL_ORIGIN") and g.meta["setpoint"] == "POSITION_TARGET_LOCAL_NED"
    np.testing.assert_allclose(g.pos_m, pos[: g.n_samples], atol=0.01)
    np.testing.assert_allclose(g.pos_d_m, np.broadcast_to([2.0, 1.0, 3.0], g.pos_d_m.shape))


def test_tlog_mission_items_flown_are_the_setpoints_from_the_first_fix_origin(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    home = LocalFrame(*HOME)
    t = 0.1 * np.arange(41)  # 4 s at 10 Hz
    pos = np.column_stack([2.0 * t, 1.0 + 0.0 * t, 5.0 + 0.5 * t])  # ENU from home
    lat, lon, alt_mm = geodetic_ints(home, pos)
    wp_enu = {1: np.array([10.0, 0.0, 10.0]), 2: np.array([10.0, 10.0, 12.0])}
    packets = []
    for seq in range(4):  # the mission as the ground station uploads it: home, A (above home), B (AMSL), RTL
        if seq in wp_enu:
            la, lo, al = geodetic_ints(home, wp_enu[seq])
            frame, z = (6, float(wp_enu[seq][2])) if seq == 1 else (5, al / 1000)
        else:
            (la, lo, al), frame, z = geodetic_ints(home, np.zeros(3)), 0, HOME[2]
        command = mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH if seq == 3 else mavlink2.MAV_CMD_NAV_WAYPOINT
        if seq == 3:
            la, lo, z = 0, 0, 0.0
        item = gcs.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, 0, 0, 0, 0, la, lo, z, 0)
        packets.append((EPOCH_S - 1.0, item.pack(gcs)))
    for i in range(t.shape[0]):
        wall, ms = EPOCH_S + t[i], 1000 + round(t[i] * 1000)
        if i % 5 == 0:  # LOITER (5) for the first second, then AUTO (3)
            packets.append((wall, heartbeat(mav, mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 5 if t[i] < 1.0 - 1e-9 else 3)))
        packets.append((wall, mav.gps_raw_int_encode(0, 0 if i < 5 else 3, lat[i], lon[i], alt_mm[i], 0, 0, 0, 0, 8).pack(mav)))
        packets.append((wall, mav.global_position_int_encode(ms, lat[i], lon[i], alt_mm[i], alt_mm[i] - round(HOME[2] * 1000), 0, 0, 0, 0).pack(mav)))
        packets.append((wall, mav.mission_current_encode(1 if t[i] < 2.0 - 1e-9 else 2 if t[i] < 3.0 - 1e-9 else 3).pack(mav)))
    write_tlog(tmp_path / "mission.tlog", packets)
    f = read_log(tmp_path / "mission.tlog")

    in_auto = (t >= 1.0 - 1e-9) & (t < 3.0 - 1e-9)  # item 3 (RTL) has no position: no setpoint after 3 s
    np.testing.assert_allclose(f.t_s, 1.0 + t[in_auto], atol=1e-9)
    # the origin: the first position after the GPS had a 3-D fix (sample 5)
    assert f.meta["origin"].startswith("first GLOBAL_POSITION_INT with a 3-D fix")
    np.testing.assert_allclose(f.pos_m, pos[in_auto] - pos[5], atol=0.02)
    expected = np.where((t[in_auto] < 2.0 - 1e-9)[:, None], wp_enu[1], wp_enu[2]) - pos[5]
    np.testing.assert_allclose(f.pos_d_m, expected, atol=0.02)
    assert f.meta["setpoint"] == "MISSION_ITEM_INT" and f.meta["mission_mode"] == "HEARTBEAT mode AUTO/MISSION"
    assert f.meta["setpoint_altitude"] == "AMSL, above home (+ home AMSL from GLOBAL_POSITION_INT.alt - relative_alt)"


def test_tlog_nan_position_is_rejected(tmp_path: Path) -> None:
    packets, _ = tlog_packets(n=10, with_wind=False)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packets.append((packets[-1][0] + 0.02, mav.local_position_ned_encode(14_000, 0.0, 0.0, float("nan"), 0, 0, 0).pack(mav)))
    write_tlog(tmp_path / "nan.tlog", packets)
    with pytest.raises(FlightLogError, match=r"nan\.tlog: LOCAL_POSITION_NED\.z is NaN/inf at sample 10"):
        read_log(tmp_path / "nan.tlog")


# --- ArduPilot DataFlash (.bin) ----------------------------------------------------------------------

# ArduPilot 4.x message definitions (name, format, columns) as its logs carry them in FMT records;
# GPS with a subset of its columns (the reader and DFReader go by the FMT's names)
DF_FORMATS = {
    "MSG": ("QZ", "TimeUS,Message"),
    "MODE": ("QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    "ORGN": ("QBLLe", "TimeUS,Type,Lat,Lng,Alt"),
    "GPS": ("QBBLLe", "TimeUS,I,Status,Lat,Lng,Alt"),
    "XKF1": ("QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "POS": ("QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    "PSCN": ("Qffffffff", "TimeUS,TPN,PN,DVN,TVN,VN,DAN,TAN,AN"),
    "PSCE": ("Qffffffff", "TimeUS,TPE,PE,DVE,TVE,VE,DAE,TAE,AE"),
    "PSCD": ("Qffffffff", "TimeUS,TPD,PD,DVD,TVD,VD,DAD,TAD,AD"),
    "MISE": ("QHHHffffLLfB", "TimeUS,CTot,CNum,CId,Prm1,Prm2,Prm3,Prm4,Lat,Lng,Alt,Frame"),
}


class DataFlashWriter:
    """A DataFlash log written with pymavlink's own encoders (DFFormat, DFReader_binary's
    make_format_msgbuf and make_msgbuf, the helpers its tools write logs with)."""

    def __init__(self) -> None:
        self.formats = {0x80: DFReader.DFFormat(0x80, "FMT", 89, "BBnNZ", "Type,Length,Name,Format,Columns")}  # what make_* read
        self.by_name: dict[str, DFReader.DFFormat] = {}
        self.data = bytearray()

    def write(self, name: str, **values: object) -> None:
        if name not in self.by_name:
            fmt, columns = DF_FORMATS[name]
            self.by_name[name] = DFReader.DFFormat(130 + len(self.by_name), name, 0, fmt, columns)
            self.data += DFReader.DFReader_binary.make_format_msgbuf(self, self.by_name[name])  # type: ignore[arg-type]
        fmt = self.by_name[name]
        row = [values.get(c, 0) for c in fmt.columns]
        self.data += DFReader.DFReader_binary.make_msgbuf(self, fmt, row)  # type: ignore[arg-type]

    def save(self, path: Path) -> Path:
        path.write_bytes(bytes(self.data))
        return path


def us_int(t_s: float) -> int:
    return round(t_s * 1e6)


def test_dataflash_ekf_positions_and_position_controller_targets(tmp_path: Path) -> None:
    t = T0_S + 0.02 * np.arange(401)  # XKF1 at 50 Hz for 8 s
    pos_ned = enu_to_ned(circle(t)[0])
    t_sp = t[::2]  # PSCN/PSCE/PSCD at 25 Hz, each written a few microseconds after the one before
    sp_ned = enu_to_ned(circle(t_sp)[1])
    w = DataFlashWriter()
    w.write("MSG", TimeUS=us_int(T0_S - 1), Message=b"ArduCopter V4.5.7 (2a3dc4b7)")
    for i in range(t.shape[0]):
        for core, offset_m in ((0, 0.0), (1, 100.0)):  # the lowest EKF core is used
            w.write("XKF1", TimeUS=us_int(t[i]) + core, C=core, PN=pos_ned[i, 0] + offset_m, PE=pos_ned[i, 1], PD=pos_ned[i, 2])
        k = i // 2
        if i % 2 == 0 and not 100 <= k < 150:  # from 4 s to 6 s only the vertical controller runs (as in AltHold): PSCD alone
            w.write("PSCN", TimeUS=us_int(t_sp[k]) + 3, TPN=sp_ned[k, 0], PN=pos_ned[i, 0])
            w.write("PSCE", TimeUS=us_int(t_sp[k]) + 6, TPE=sp_ned[k, 1], PE=pos_ned[i, 1])
        if i % 2 == 0:
            w.write("PSCD", TimeUS=us_int(t_sp[k]) + 9, TPD=sp_ned[k, 2], PD=pos_ned[i, 2])
    f = read_log(w.save(tmp_path / "f.bin"))

    np.testing.assert_allclose(f.pos_m, circle(f.t_s)[0], atol=1e-5)
    t_pscn = np.delete(t_sp, np.s_[100:150])
    held = circle(t_pscn[np.searchsorted(t_pscn + 3e-6, f.t_s, side="right") - 1])[1]
    np.testing.assert_allclose(f.pos_d_m, held, atol=1e-5)  # TPE and TPD joined to TPN though logged microseconds later
    # PSCN stops at 4 s: its last target stays in force for 1 s (a streamed setpoint's staleness), then
    # no horizontal target is in force and the samples are dropped
    assert f.t_s[0] == pytest.approx(t_sp[0] + 0.02) and np.all((f.t_s < t_sp[100] + 1.0 + 1e-6) | (f.t_s >= t_sp[150]))
    assert np.any(f.t_s > t_sp[150]) and f.meta["setpoint_holes"] == 1
    assert f.meta["format"] == "bin" and f.meta["position"] == "XKF1" and f.meta["setpoint"] == "PSCN/PSCE/PSCD"
    assert f.meta["altitude"] == "XKF1.PD (down from the EKF origin)" and f.meta["yaw_setpoint"] == "absent" and f.meta["wind"] == "absent"


def test_dataflash_mission_items_executed_in_auto_through_the_home_origin(tmp_path: Path) -> None:
    home = LocalFrame(*HOME)
    t = 0.1 * np.arange(41)
    pos = np.column_stack([2.0 * t, 1.0 + 0.0 * t, 5.0 + 0.5 * t])
    lat, lon, alt = home.to_geodetic(pos)
    wp_enu = {1: np.array([10.0, 0.0, 10.0]), 2: np.array([10.0, 10.0, 12.0])}
    w = DataFlashWriter()
    w.write("MSG", TimeUS=1, Message=b"ArduCopter V4.5.7 (2a3dc4b7)")
    w.write("ORGN", TimeUS=2, Type=1, Lat=round(HOME[0] * 1e7), Lng=round(HOME[1] * 1e7), Alt=round(HOME[2] * 100))  # home, cm
    w.write("MODE", TimeUS=3, Mode=5, ModeNum=5)  # LOITER
    for i in range(t.shape[0]):
        now = us_int(1.0 + t[i])
        if i == 10:
            w.write("MODE", TimeUS=now - 2, Mode=3, ModeNum=3)  # AUTO
        if i == 30:
            w.write("MODE", TimeUS=now - 2, Mode=5, ModeNum=5)  # LOITER: the item in force ends
        if i in (10, 15):  # items executed: WP 1 above home, WP 2 AMSL
            seq = 1 if i == 10 else 2
            la, lo, al = home.to_geodetic(wp_enu[seq])
            frame, z = (3, float(wp_enu[seq][2])) if seq == 1 else (0, float(al))
            w.write("MISE", TimeUS=now - 1, CTot=3, CNum=seq, CId=16, Lat=round(float(la) * 1e7), Lng=round(float(lo) * 1e7), Alt=z, Frame=frame)
        w.write("POS", TimeUS=now, Lat=round(float(lat[i]) * 1e7), Lng=round(float(lon[i]) * 1e7), Alt=float(alt[i]), RelHomeAlt=float(alt[i] - HOME[2]))
    f = read_log(w.save(tmp_path / "mission.bin"))

    # in AUTO from sample 10: WP 1 is in force until WP 2 starts at sample 15; LOITER at 30 ends it
    kept = (np.arange(t.shape[0]) >= 10) & (np.arange(t.shape[0]) < 30)
    np.testing.assert_allclose(f.t_s, 1.0 + t[kept], atol=1e-9)
    np.testing.assert_allclose(f.pos_m, pos[kept], atol=0.01)  # relative to ORGN Type 1 (home), the anchor
    expected = np.where((np.arange(t.shape[0])[kept] < 15)[:, None], wp_enu[1], wp_enu[2])
    np.testing.assert_allclose(f.pos_d_m, expected, atol=0.01)
    assert f.meta["origin"].startswith("ORGN Type 1 (home)") and f.meta["setpoint"] == "MISE" and f.meta["mission_mode"] == "MODE AUTO"
    assert f.meta["setpoint_altitude"] == "AMSL, above home (+ home AMSL from ORGN Type 1)" and f.meta["altitude"] == "POS.Alt (AMSL)"


def test_dataflash_without_the_needed_data_is_rejected(tmp_path: Path) -> None:
    w = DataFlashWriter()
    for i in range(20):
        w.write("GPS", TimeUS=100_000 * i, I=0, Status=1)  # no fix
        w.write("POS", TimeUS=100_000 * i + 1)  # lat = lon = 0
    with pytest.raises(FlightLogError) as info:
        read_log(w.save(tmp_path / "nofix.bin"))
    assert str(info.value) == (
        f"{tmp_path / 'nofix.bin'}: no position setpoints: none of PSCN/PSCE/PSCD, MISE/CMD is in the log; and no usable position: "
        "none of XKF1, NKF1; 20 POS but none with a valid position; no ORGN Type 0 (EKF origin); no ORGN Type 1 (home); "
        "no GPS with Status >= 3 (20 samples, best Status 1)"
    )
    (tmp_path / "junk.bin").write_bytes(b"this is not a DataFlash log" * 40)
    with pytest.raises(FlightLogError, match=r"junk\.bin: no DataFlash message definitions \(FMT\): not an ArduPilot DataFlash log"):
        read_log(tmp_path / "junk.bin")


# --- CSV, extensions, files ------------------------------------------------------------------------


def uniform_flight(t_s: np.ndarray) -> Flight:
    pos, pos_d, yaw, wind = circle(t_s)
    return Flight(t_s, pos_d, yaw, pos, wind, {"source": "memory"})


def test_csv_is_read_through_the_standard_reader(tmp_path: Path) -> None:
    flight = uniform_flight(T0_S + 0.01 * np.arange(150))
    flight.to_csv(tmp_path / "f.csv")
    f = read_log(tmp_path / "f.csv")
    np.testing.assert_allclose(f.pos_m, flight.pos_m, atol=1e-6)
    assert f.meta == {"source": str(tmp_path / "f.csv"), "format": "csv"}


def test_epoch_times_survive_the_flight_csv(tmp_path: Path) -> None:
    # a log's own clock (the PX4 SITL log starts at 1710773350 s): 9 significant digits were whole
    # seconds there, and 100 rows at 0.01 s collapsed onto one time
    t = 1.7e9 + 0.01 * np.arange(300)
    flight = uniform_flight(t)
    flight.to_csv(tmp_path / "epoch.csv")
    back = read_log(tmp_path / "epoch.csv")
    np.testing.assert_allclose(back.t_s - 1.7e9, t - 1.7e9, atol=1e-6)
    assert np.all(np.diff(back.t_s) > 0.0099) and back.t_s.shape == t.shape
    np.testing.assert_allclose(back.pos_m, flight.pos_m, rtol=1e-8)


def test_csv_errors_become_flight_log_errors(tmp_path: Path) -> None:
    (tmp_path / "bad.csv").write_text("t,x_d,y_d,z_d,x,y\n0,0,0,0,0,0\n")
    with pytest.raises(FlightLogError, match=r"bad\.csv: missing column 'z'") as info:
        read_log(tmp_path / "bad.csv")
    assert isinstance(info.value.__cause__, DatasetError)
    (tmp_path / "back.csv").write_text("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0.02,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n")
    with pytest.raises(FlightLogError, match=r"back\.csv:4: column 't' must increase strictly"):
        read_log(tmp_path / "back.csv")
    (tmp_path / "nan.csv").write_text("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0.01,0,0,0,nan,0,0\n")
    with pytest.raises(FlightLogError, match=r"nan\.csv:3: non-finite value"):
        read_log(tmp_path / "nan.csv")


def test_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    (tmp_path / "f.log").write_bytes(b"\x00")
    with pytest.raises(FlightLogError, match=r"f\.log: unsupported flight log extension '\.log'; supported: \.csv, \.ulg, \.tlog, \.bin"):
        read_log(tmp_path / "f.log")
    with pytest.raises(FlightLogError, match=r"flight log not found: .*nowhere\.ulg"):
        read_log(tmp_path / "nowhere.ulg")
    with pytest.raises(FlightLogError, match=r"flight log not found"):
        read_flights(tmp_path / "nowhere.tlog", 0.02)


# --- resampling ------------------------------------------------------------------------------------


def test_resample_uniform_flight_is_identity_and_halves_at_twice_the_step() -> None:
    flight = uniform_flight(T0_S + 0.01 * np.arange(201))  # 2.00 s at 100 Hz
    (same,) = resample(flight, 0.01)
    for name in ("pos_d_m", "psi_d_rad", "pos_m", "wind_m_s"):
        np.testing.assert_array_equal(getattr(same, name), getattr(flight, name))
    np.testing.assert_allclose(same.t_s, flight.t_s, atol=1e-9)
    assert same.meta == {"source": "memory", "segment": 0, "dt_s": 0.01, "max_gap_s": DEFAULT_MAX_GAP_S}

    (half,) = resample(flight, 0.02)
    assert half.n_samples == 101 and half.t_s[0] == T0_S and half.t_s[-1] == pytest.approx(T0_S + 2.0)
    np.testing.assert_allclose(half.pos_m, flight.pos_m[::2], atol=1e-12)
    np.testing.assert_allclose(half.psi_d_rad, flight.psi_d_rad[::2], atol=1e-12)


def test_resample_interpolates_linearly_and_yaw_across_pi() -> None:
    t = T0_S + np.cumsum(np.r_[0.0, np.random.default_rng(0).uniform(0.005, 0.015, 199)])
    ramp = np.column_stack([t, 2 * t, -t])
    yaw = wrap_angle_array_rad(3.0 + 2.0 * (t - T0_S))  # passes +pi at t0 + 0.07 s
    flight = Flight(t, ramp, yaw, ramp, ramp, {"source": "jittered"})
    (f,) = resample(flight, 0.01)
    assert f.n_samples == int((t[-1] - t[0]) / 0.01) + 1
    np.testing.assert_allclose(f.pos_m, np.column_stack([f.t_s, 2 * f.t_s, -f.t_s]), atol=1e-9)
    assert np.all(angle_error(f.psi_d_rad, 3.0 + 2.0 * (f.t_s - T0_S)) < 1e-9)


def test_a_gap_splits_the_flight_and_is_not_interpolated(tmp_path: Path) -> None:
    t = np.r_[T0_S + 0.01 * np.arange(101), T0_S + 1.5 + 0.01 * np.arange(51)]  # 0.5 s hole after 1.0 s
    uniform_flight(t).to_csv(tmp_path / "gap.csv")
    first, second = read_flights(tmp_path / "gap.csv", 0.02)
    assert (first.n_samples, second.n_samples) == (51, 26)
    assert first.t_s[0] == pytest.approx(T0_S) and first.t_s[-1] == pytest.approx(T0_S + 1.0)
    assert second.t_s[0] == pytest.approx(T0_S + 1.5)  # its own first sample, log time kept
    assert not np.any((np.r_[first.t_s, second.t_s] > T0_S + 1.0 + 1e-9) & (np.r_[first.t_s, second.t_s] < T0_S + 1.5 - 1e-9))
    assert (first.meta["segment"], second.meta["segment"]) == (0, 1) and second.meta["source"] == str(tmp_path / "gap.csv")
    # a gap larger than the hole keeps one segment, interpolated across it
    (whole,) = read_flights(tmp_path / "gap.csv", 0.02, max_gap_s=1.0)
    assert whole.n_samples == 101 and np.any((whole.t_s > T0_S + 1.1) & (whole.t_s < T0_S + 1.4))


def test_short_segments_are_dropped_and_nothing_usable_is_an_error(tmp_path: Path) -> None:
    t = np.r_[T0_S + 0.01 * np.arange(50), T0_S + 1.0, T0_S + 2.0 + 0.01 * np.arange(2)]
    assert [s.n_samples for s in resample(uniform_flight(t), 0.01)] == [50, 2]  # the lone sample is dropped
    assert resample(uniform_flight(t), 0.02)[-1].t_s[0] == pytest.approx(T0_S)  # the 10 ms pair is < 2 steps
    uniform_flight(T0_S + 0.5 * np.arange(10)).to_csv(tmp_path / "sparse.csv")
    with pytest.raises(FlightLogError, match=r"sparse\.csv: no usable segment at dt_s=0\.02 s.*median sample interval is 0\.5 s"):
        read_flights(tmp_path / "sparse.csv", 0.02)
    assert len(read_flights(tmp_path / "sparse.csv", 0.1, max_gap_s=0.6)) == 1


def test_default_gap_and_bad_steps() -> None:
    assert default_max_gap_s(0.01) == DEFAULT_MAX_GAP_S and default_max_gap_s(0.1) == pytest.approx(0.5)
    flight = uniform_flight(T0_S + 0.01 * np.arange(10))
    for bad in (0.0, -0.01, float("nan"), "0.01"):
        with pytest.raises(ConfigError, match="dt_s must be a positive number"):
            resample(flight, bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_gap_s must be a positive number"):
        resample(flight, 0.01, 0.0)


def test_ulog_and_tlog_through_read_flights(tmp_path: Path) -> None:
    topics, _ = ulog_topics()
    write_ulog(tmp_path / "f.ulg", topics)
    (f,) = read_flights(tmp_path / "f.ulg", 0.02)
    assert f.n_samples == 100 and f.meta["format"] == "ulg" and f.meta["dt_s"] == 0.02  # 1.98 s after the first setpoint
    packets, _ = tlog_packets()
    write_tlog(tmp_path / "f.tlog", packets)
    (g,) = read_flights(tmp_path / "f.tlog", 0.02)
    assert g.n_samples == 101 and g.meta["system"] == 1


# --- real flights ----------------------------------------------------------------------------------


def test_reads_the_shared_real_flights_at_100_hz(shared_flights: Path) -> None:
    durations = {"B2_circle_medium_rep1.csv": 21.8, "B3_figure8_slow_rep1.csv": 21.3, "B6_linear_ramp_rep2.csv": 26.7}
    for name, duration_s in durations.items():
        path = shared_flights / "nanobench" / name
        raw = read_log(path)
        (f,) = read_flights(path, 0.01)
        np.testing.assert_allclose(np.diff(f.t_s), 0.01, atol=1e-9)
        assert f.duration_s == pytest.approx(duration_s, abs=0.05)
        assert np.all(f.wind_m_s == 0.0) and f.meta["format"] == "csv"
        if f.n_samples == raw.n_samples:  # 100 Hz with a drifting clock (<= 0.4 ms): taken as it is
            np.testing.assert_array_equal(f.pos_m, raw.pos_m)
            np.testing.assert_array_equal(f.pos_d_m, raw.pos_d_m)
        else:  # B2 lost one sample, at 5.26 s: filled linearly, the rest within the clock drift
            assert name.startswith("B2") and f.n_samples == raw.n_samples + 1
            np.testing.assert_allclose(f.pos_m[526], (raw.pos_m[525] + raw.pos_m[526]) / 2, atol=1e-4)
            np.testing.assert_allclose(f.pos_m[:526], raw.pos_m[:526], atol=1e-4)
        (half,) = read_flights(path, 0.02)
        assert half.n_samples == (f.n_samples + 1) // 2


# --- the real logs in ../shared/logs: each imported or refused with its true reason ----------------


def test_real_px4_sitl_log_imports_via_trajectory_setpoint(shared_logs: Path) -> None:
    path = shared_logs / "px4" / "sample_px4_events.ulg"
    f = read_log(path)
    # both setpoint topics are NaN in parts (vehicle_local_position_setpoint is finite from 16.35 s to
    # 27.75 s only): trajectory_setpoint, the position controller's input, is the one taken
    assert f.meta["setpoint"] == "trajectory_setpoint" and f.meta["position"] == "vehicle_local_position"
    # positions before the estimator is valid (xy_valid at 10.05 s) and before trajectory_setpoint is
    # finite (10.14 s) are dropped; the rest is one stretch at about 10 Hz
    assert f.meta["position_invalid_dropped"] == 98 and f.meta["dropped_without_setpoint"] == 1 and f.meta["setpoint_holes"] == 0
    assert f.n_samples == 214 and f.duration_s == pytest.approx(21.3, abs=0.01)
    assert f.t_s[0] == pytest.approx(1710773360.15, abs=0.01)  # epoch-based log time, kept
    assert np.all(np.diff(f.t_s) > 0.09) and np.all(np.diff(f.t_s) < 0.11)
    # plausible metres: a takeoff to 2.16 m, hover, landing; horizontally within 7 cm of the start
    assert np.all(np.isfinite(f.pos_m)) and np.all(np.isfinite(f.pos_d_m)) and f.pos_m.dtype == np.float64
    assert np.ptp(f.pos_m[:, 0]) < 0.07 and np.ptp(f.pos_m[:, 1]) < 0.08
    assert f.pos_m[:, 2].max() == pytest.approx(2.159, abs=0.01)
    assert np.max(np.abs(np.diff(f.pos_m, axis=0))) < 0.11  # continuous: at most 1.1 m/s between samples
    assert np.median(f.tracking_error_m()) < 0.1
    (segment,) = read_flights(path, 0.1)
    assert segment.n_samples == 214


@pytest.mark.parametrize(("name", "n_position"), [("sample_log_small.ulg", 636), ("sample_appended_multiple.ulg", 95)])
def test_real_px4_logs_without_position_setpoints_are_refused(shared_logs: Path, name: str, n_position: int) -> None:
    # a CubeOrange and a PX4FMU_V4PRO board: attitude and rate setpoints only, and no horizontal
    # position estimate (x = y = 0, xy_valid = 0 throughout)
    with pytest.raises(FlightLogError) as info:
        read_log(shared_logs / "px4" / name)
    assert str(info.value) == (
        f"{shared_logs / 'px4' / name}: no position setpoints: none of trajectory_setpoint, vehicle_local_position_setpoint is in the log; "
        f"and no usable position: vehicle_local_position never has a valid position (xy_valid = 0 in all {n_position} samples); "
        "no vehicle_global_position"
    )


def test_real_ardusub_tlog_is_refused_for_what_it_lacks(shared_logs: Path) -> None:
    # ArduSub 4.1.2, in MANUAL throughout: no GPS (GPS_RAW_INT fix_type 0 in all 484), so
    # GLOBAL_POSITION_INT is 0/0 throughout; no LOCAL_POSITION_NED, no position target, no mission.
    # Its companion (1/194) and the ground station (255/240) send heartbeats of their own.
    path = shared_logs / "ardupilot" / "ardusub_00025.tlog"
    with pytest.raises(FlightLogError) as info:
        read_log(path)
    assert str(info.value) == (
        f"{path}: no position setpoints: none of POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT, MISSION_ITEM_INT has a usable position "
        "(POSITION_TARGET_LOCAL_NED: absent; POSITION_TARGET_GLOBAL_INT: absent; MISSION_ITEM_INT: 484 MISSION_CURRENT messages (seq 0) "
        "but no mission item in the log); and no usable position: no LOCAL_POSITION_NED; 724 GLOBAL_POSITION_INT but none with a valid "
        "position (lat = lon = 0, what an autopilot sends before a GPS fix); no GPS_GLOBAL_ORIGIN; no HOME_POSITION; no GPS_RAW_INT with a "
        "3-D fix (484 messages, best fix_type 0) [vehicle 1/1: MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA]"
    )
