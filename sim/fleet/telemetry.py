"""What a simulated vehicle streams: the telemetry messages, PX4's default rates, and their
encoding from the fleet's state (ENU, SI) into MAVLink's units and frames (NED, degE7, mm, cm/s).

A :class:`Snapshot` converts every vehicle's state once per period (numpy, all vehicles); each
message is then encoded per vehicle from it. The sending side is :mod:`sim.fleet.link`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.px4 import FlightMode
from sim.frames import attitude_enu_to_ned_rad, enu_to_ned, yaw_enu_to_ned_rad

if TYPE_CHECKING:
    from sim.fleet.link import FleetLink


class Stream(enum.IntEnum):
    """The telemetry a vehicle streams; the value is the MAVLink message id."""

    HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
    GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
    ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
    LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    POSITION_TARGET_LOCAL_NED = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
    WIND_COV = mavlink.MAVLINK_MSG_ID_WIND_COV
    HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
    EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
    MISSION_CURRENT = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT


# PX4's Onboard link defaults (Hz; PX4 SITL's API link on 14540 runs in Onboard mode), in fleet
# time. GPS_RAW_INT (PX4: every new fix) is sent at 1 Hz; MISSION_CURRENT at 1 Hz as PX4's mission
# manager sends it (and at once when it changes, :mod:`sim.fleet.mission_link`).
DEFAULT_RATES_HZ: dict[Stream, float] = {
    Stream.HEARTBEAT: 1.0,
    Stream.SYS_STATUS: 5.0,
    Stream.GPS_RAW_INT: 1.0,
    Stream.ATTITUDE: 100.0,
    Stream.LOCAL_POSITION_NED: 30.0,
    Stream.GLOBAL_POSITION_INT: 50.0,
    Stream.POSITION_TARGET_LOCAL_NED: 10.0,
    Stream.WIND_COV: 10.0,
    Stream.HOME_POSITION: 0.5,
    Stream.EXTENDED_SYS_STATE: 5.0,
    Stream.MISSION_CURRENT: 1.0,
}


STREAMS = tuple(DEFAULT_RATES_HZ)


ON_REQUEST = {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, *[int(s) for s in STREAMS]}  # MAV_CMD_REQUEST_MESSAGE


# SYS_STATUS sensor bits a healthy small quadrotor reports present, enabled and healthy.
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK  # MAVSDK's is_armable
)


# What the vehicles do (AUTOPILOT_VERSION.capabilities); not geofence or rally points (MISSION_FENCE,
# MISSION_RALLY), attitude setpoints, terrain, FTP or parameter extensions.
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)


PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0, release


_AUTO_FLAGS = mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
_POSCTL_FLAGS = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED


class Snapshot:
    """The fleet's state at one instant in MAVLink's units and frames, computed once per period
    for all vehicles (numpy), read per message."""

    def __init__(self, link: FleetLink) -> None:
        f = link.fleet
        self.link = link
        self.f = f
        self.pos_ned = enu_to_ned(f.pos_m)
        self.vel_ned = enu_to_ned(f.vel_m_s)
        self.wind_ned = enu_to_ned(f.wind_m_s)
        roll, pitch, yaw = attitude_enu_to_ned_rad(*f.attitude_rad.T)
        self.att = np.column_stack([roll, pitch, yaw])
        rates = f.rates_rad_s
        self.rates = np.column_stack([rates[:, 0], -rates[:, 1], -rates[:, 2]])
        ref = f.ref
        self.sp = np.column_stack([enu_to_ned(ref[:, 0:3]), enu_to_ned(ref[:, 3:6]), enu_to_ned(ref[:, 6:9]), yaw_enu_to_ned_rad(ref[:, 9]), -ref[:, 10]])
        self._geo: tuple[NDArray[np.float64], ...] | None = None

    @property
    def geo(self) -> tuple[NDArray[np.float64], ...]:
        if self._geo is None:
            self._geo = self.link.home_geodetic(self.f.pos_m)
        return self._geo

    def message(self, i: int, stream: Stream) -> mavlink.MAVLink_message:
        return _ENCODERS[stream](self, i, self.link.mav[i])


def _heartbeat(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    f = s.f
    mode = FlightMode(int(f.mode[i]))
    armed = bool(f.armed[i])
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_POSCTL_FLAGS if mode is FlightMode.POSCTL else _AUTO_FLAGS)
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, mode.custom_mode, status, 3)


def _sys_status(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    return mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 250, 16200, 1200 if s.f.armed[i] else 50, 95, 0, 0, 0, 0, 0, 0)


# The receiver accuracies a u-blox M8/M9 class GPS reports in open sky (PX4 SITL sends similar ones).
GPS_H_ACC_MM, GPS_V_ACC_MM, GPS_VEL_ACC_MM_S = 800, 1200, 200


def _gps_raw_int(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    lat, lon, alt = s.geo
    v = s.vel_ned[i]
    speed = math.hypot(v[0], v[1])
    cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000 if speed > 0.1 else 65535
    alt_ellipsoid_mm = round((alt[i] + s.f.vehicles[i].geoid_undulation_m) * 1000)
    return mav.gps_raw_int_encode(
        s.link.time_usec(i),
        3,
        round(lat[i] * 1e7),
        round(lon[i] * 1e7),
        round(alt[i] * 1000),
        80,
        120,
        round(speed * 100),
        cog,
        12,
        alt_ellipsoid_mm,
        GPS_H_ACC_MM,
        GPS_V_ACC_MM,
        GPS_VEL_ACC_MM_S,
    )


def _attitude(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    a, r = s.att[i].tolist(), s.rates[i].tolist()
    return mav.attitude_encode(s.link.time_boot_ms(i), a[0], a[1], a[2], r[0], r[1], r[2])


def _local_position(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    p, v = s.pos_ned[i].tolist(), s.vel_ned[i].tolist()
    return mav.local_position_ned_encode(s.link.time_boot_ms(i), p[0], p[1], p[2], v[0], v[1], v[2])


def _global_position(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    lat, lon, alt = s.geo
    v = s.vel_ned[i]
    hdg = round(math.degrees(s.att[i, 2]) % 360.0 * 100) % 36000
    return mav.global_position_int_encode(
        s.link.time_boot_ms(i),
        round(lat[i] * 1e7),
        round(lon[i] * 1e7),
        round(alt[i] * 1000),
        round(s.f.pos_m[i, 2] * 1000),
        round(v[0] * 100),
        round(v[1] * 100),
        round(v[2] * 100),
        hdg,
    )


def _position_target(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    sp = s.sp[i].tolist()
    return mav.position_target_local_ned_encode(s.link.time_boot_ms(i), mavlink.MAV_FRAME_LOCAL_NED, 0, *sp)


def _wind_cov(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    w = s.wind_ned[i].tolist()
    alt = s.f.vehicles[i].home_alt_m + float(s.f.pos_m[i, 2])
    return mav.wind_cov_encode(s.link.time_usec(i), w[0], w[1], w[2], 0.0, 0.0, alt, 0.0, 0.0)


def _home_position(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    v = s.f.vehicles[i]
    lat, lon, alt = round(v.home_lat_deg * 1e7), round(v.home_lon_deg * 1e7), round(v.home_alt_m * 1000)
    return mav.home_position_encode(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.link.time_usec(i))


def _extended_sys_state(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, int(s.f.landed_state[i]))


def _mission_current(s: Snapshot, i: int, mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
    return s.link.missions.current_message(i)


_ENCODERS: dict[Stream, Callable[[Snapshot, int, mavlink.MAVLink], mavlink.MAVLink_message]] = {
    Stream.HEARTBEAT: _heartbeat,
    Stream.SYS_STATUS: _sys_status,
    Stream.GPS_RAW_INT: _gps_raw_int,
    Stream.ATTITUDE: _attitude,
    Stream.LOCAL_POSITION_NED: _local_position,
    Stream.GLOBAL_POSITION_INT: _global_position,
    Stream.POSITION_TARGET_LOCAL_NED: _position_target,
    Stream.WIND_COV: _wind_cov,
    Stream.HOME_POSITION: _home_position,
    Stream.EXTENDED_SYS_STATE: _extended_sys_state,
    Stream.MISSION_CURRENT: _mission_current,
}

assert set(_ENCODERS) == set(STREAMS)
