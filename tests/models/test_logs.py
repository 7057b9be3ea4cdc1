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
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pyulog import ULog

from models.logs import DEFAULT_MAX_GAP_S, default_max_gap_s, read_flights, read_log, resample
from sim.flight import Flight
from sim.frames import enu_to_ned, wrap_angle_array_rad, yaw_enu_to_ned_rad, yaw_ned_to_enu_rad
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
    kind = "uint64_t" if field == "timestamp" else "float"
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

    The tlog time lags the boot clock by 30 ms +- link jitter; a ground station (system 255) also
    sends a LOCAL_POSITION_NED that must be ignored.
    """
    vehicle = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    jitter = np.random.default_rng(3).uniform(0.0, 0.004, n)
    t = T0_S + 0.02 * np.arange(n)
    pos, pos_d, yaw, wind = (enu_to_ned(a) if a.ndim == 2 else yaw_enu_to_ned_rad(a) for a in circle(t))
    packets = []
    for i in range(n):
        wall = EPOCH_S + t[i] + 0.03 + jitter[i]
        ms = round(t[i] * 1000)
        packets.append((wall, vehicle.local_position_ned_encode(ms, *pos[i], 0, 0, 0).pack(vehicle)))
        if i % 5 == 4:  # velocity-only setpoint: position ignored (type_mask bits 0-2)
            packets.append((wall, vehicle.position_target_local_ned_encode(ms, 1, 0b111, 99.0, 99.0, 99.0, 1, 0, 0, 0, 0, 0, 0.0, 0).pack(vehicle)))
        else:
            packets.append((wall, vehicle.position_target_local_ned_encode(ms, 1, 0b1000_1111_1000, *pos_d[i], 0, 0, 0, 0, 0, 0, yaw[i], 0).pack(vehicle)))
        if with_wind:
            packets.append((wall, vehicle.wind_cov_encode(0, *wind[i], 0, 0, 0, 0, 0).pack(vehicle)))
        if i == 3:
            packets.append((wall, gcs.local_position_ned_encode(ms, 50.0, 50.0, 50.0, 0, 0, 0).pack(gcs)))
    return packets, t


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
        "setpoint": "trajectory_setpoint",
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
    # samples 10..19 of the setpoint were dropped: the last good one (9) is held over their span
    held = (f.t_s >= t[2 + 2 * 9]) & (f.t_s < t[2 + 2 * 20])
    np.testing.assert_allclose(f.pos_d_m[held], np.broadcast_to(f.pos_d_m[held][0], f.pos_d_m[held].shape))


def test_ulog_wind_estimate_topic_is_the_fallback(tmp_path: Path) -> None:
    topics, _ = ulog_topics(51)
    topics["wind_estimate"] = topics.pop("wind")
    write_ulog(tmp_path / "f.ulg", topics)
    f = read_log(tmp_path / "f.ulg")
    assert f.meta["wind"] == "wind_estimate"
    np.testing.assert_allclose(f.wind_m_s, circle(f.t_s)[3], atol=1e-5)


def _drop(topic: str):
    return lambda topics: topics.pop(topic)


def _set(topic: str, field: str, index: int, value: float):
    def change(topics: dict[str, dict[str, np.ndarray]]) -> None:
        topics[topic][field][index] = value

    return change


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (_drop("vehicle_local_position"), r"no 'vehicle_local_position' topic"),
        (_drop("trajectory_setpoint"), r"no setpoint topic \(need 'vehicle_local_position_setpoint' or 'trajectory_setpoint'\)"),
        (_set("vehicle_local_position", "y", 7, np.nan), r"vehicle_local_position\.y is NaN/inf at sample 7"),
        (lambda topics: topics["trajectory_setpoint"]["position"].fill(np.nan), r"trajectory_setpoint has no sample with finite position\[0\]"),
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
    with pytest.raises(FlightLogError, match=r"topic 'trajectory_setpoint' lacks the fields timestamp and \(x, y, z, yaw\) or \(position\[0\]"):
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

    np.testing.assert_allclose(f.t_s, t, atol=1e-9)  # time_boot_ms, not the jittered tlog time
    pos, pos_d, yaw, wind = circle(f.t_s)
    np.testing.assert_allclose(f.pos_m, pos, atol=1e-5)  # the ground station's position is not mixed in
    # every 5th setpoint ignores position and is skipped: the one before it is held
    usable = np.arange(t.shape[0]) % 5 != 4
    np.testing.assert_allclose(f.pos_d_m[usable], pos_d[usable], atol=1e-5)
    np.testing.assert_allclose(f.pos_d_m[~usable], pos_d[np.flatnonzero(~usable) - 1], atol=1e-5)
    assert np.all(angle_error(f.psi_d_rad[usable], yaw[usable]) < 1e-5)
    # wind is placed by the tlog time minus its median lag: within the link jitter (<= 4 ms at 0.5 m/s^2)
    np.testing.assert_allclose(f.wind_m_s, wind, atol=0.5 * 0.004)
    assert f.wind_m_s[:, 1] == pytest.approx(-1.0) and np.all(f.wind_m_s[:, 2] == 0.0)
    assert f.meta["format"] == "tlog" and f.meta["system"] == 1 and f.meta["time_base"] == "time_boot_ms" and f.meta["wind"] == "WIND_COV"


def test_tlog_without_wind_and_without_boot_time(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packets = []
    for i in range(20):
        wall = EPOCH_S + 0.1 * i
        packets.append((wall, mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0, 0, 0).pack(mav)))
        packets.append((wall, mav.position_target_local_ned_encode(0, 1, 1 << 10, 1.0, 2.0, -3.5, 0, 0, 0, 0, 0, 0, 1.0, 0).pack(mav)))
    write_tlog(tmp_path / "f.tlog", packets)
    f = read_log(tmp_path / "f.tlog")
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
        (_tlog_without("LOCAL_POSITION_NED"), r"no LOCAL_POSITION_NED message"),
        (_tlog_without("POSITION_TARGET_LOCAL_NED"), r"no POSITION_TARGET_LOCAL_NED message from system 1"),
        (_tlog_time_back, r"LOCAL_POSITION_NED time is not monotonic: it goes back at sample 101 \(14\.500000 s -> 1\.000000 s\)"),
        (_tlog_all_velocity, r"no usable POSITION_TARGET_LOCAL_NED: all 1 ignore a position axis \(type_mask bits 0-2\)"),
    ],
)
def test_tlog_without_the_needed_data_is_rejected(tmp_path: Path, edit, needle: str) -> None:
    packets, _ = tlog_packets(with_wind=False)
    write_tlog(tmp_path / "bad.tlog", edit(packets))
    with pytest.raises(FlightLogError, match=needle) as info:
        read_log(tmp_path / "bad.tlog")
    assert str(tmp_path / "bad.tlog") in str(info.value)


def test_tlog_nan_position_is_rejected(tmp_path: Path) -> None:
    packets, _ = tlog_packets(n=10, with_wind=False)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packets.append((packets[-1][0] + 0.02, mav.local_position_ned_encode(14_000, 0.0, 0.0, float("nan"), 0, 0, 0).pack(mav)))
    write_tlog(tmp_path / "nan.tlog", packets)
    with pytest.raises(FlightLogError, match=r"nan\.tlog: LOCAL_POSITION_NED\.z is NaN/inf at sample 10"):
        read_log(tmp_path / "nan.tlog")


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
    (tmp_path / "f.bin").write_bytes(b"\x00")
    with pytest.raises(FlightLogError, match=r"f\.bin: unsupported flight log extension '\.bin'; supported: \.csv, \.ulg, \.tlog"):
        read_log(tmp_path / "f.bin")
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
