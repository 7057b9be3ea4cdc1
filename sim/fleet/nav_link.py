"""The MAVLink side of flying a simulated vehicle somewhere: commands and setpoints, in PX4's semantics.

:mod:`sim.fleet.link` hands these to :class:`Guidance`; frames are converted here (NED and
WGS-84 -> each vehicle's local ENU, through :mod:`sim.frames`), and the stack
(:mod:`sim.fleet.stack`) does the flying.

Commands (COMMAND_LONG or COMMAND_INT):

- ``MAV_CMD_DO_REPOSITION`` (192, MAVSDK's ``action.goto_location``): fly to latitude, longitude
  (COMMAND_INT x, y in degE7; COMMAND_LONG param5, param6 in degrees) and altitude (z / param7; AMSL
  in frames GLOBAL / GLOBAL_INT and for COMMAND_LONG, above home in GLOBAL_RELATIVE_ALT(_INT)) in
  Hold. NaN (or x = y = 0, or INT32_MAX) keeps that part of the position. param1 > 0 is the speed
  (else ``MPC_XY_CRUISE``); param2 bit 0 (MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) switches to Hold
  from any mode, else the command only works in Hold; param4 is the heading in radians, as PX4 reads
  it and MAVSDK sends it (NaN: keep; param2 bit 1: relative to the current heading). Denied on the
  ground, for a position out of the WGS-84 range or more than 100 km from home.
- ``MAV_CMD_NAV_RETURN_TO_LAUNCH`` (20): Return mode.
- ``MAV_CMD_MISSION_START`` (300): Mission mode from item param1 (NaN: the current item).
- ``MAV_CMD_DO_SET_MISSION_CURRENT`` (224): the current mission item (param1).
- ``MAV_CMD_DO_CHANGE_SPEED`` (178): param1 speed type (0, 1 horizontal, 2 climb, 3 descent),
  param2 the speed (-1 no change, -2 the default).

Messages:

- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED; LOCAL_OFFSET_NED (position relative to
  the vehicle, NED axes); BODY_NED (position as LOCAL_NED, velocity and acceleration forward /
  right / down in the heading frame, as MAVSDK's ``offboard.set_velocity_body`` sends them);
  BODY_OFFSET_NED and BODY_FRD (both: position relative to the vehicle and everything in the
  heading frame; as PX4 the heading is the vehicle's yaw, roll and pitch are left out). Other frames
  are counted as bad input and ignored.
- SET_POSITION_TARGET_GLOBAL_INT in frames GLOBAL_INT / GLOBAL (altitude AMSL) and
  GLOBAL_RELATIVE_ALT(_INT) (above home); velocities and accelerations NED. Terrain frames are ignored.
- MANUAL_CONTROL (x, y, r in [-1000, 1000], z in [0, 1000]; INT16_MAX: axis unused, centred) to
  vehicle ``target``: the sticks of position mode (POSCTL); other modes ignore them.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.mission import SpeedKind
from sim.fleet.mission_link import GLOBAL_FRAMES, GLOBAL_FRAMES_AMSL, MAX_DISTANCE_M
from sim.fleet.px4 import FlightMode
from sim.fleet.stack import CommandResult
from sim.frames import enu_to_ned, heading_frame_to_ned, ned_to_enu, yaw_enu_to_ned_rad, yaw_ned_to_enu_rad

if TYPE_CHECKING:
    from sim.fleet.link import FleetLink

log = logging.getLogger(__name__)

INT32_MAX = 2**31 - 1
INT16_MAX = 2**15 - 1
COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_DO_REPOSITION,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
        mavlink.MAV_CMD_MISSION_START,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
        mavlink.MAV_CMD_DO_CHANGE_SPEED,
    }
)
MODE_COMMANDS = frozenset({mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_MISSION_START})
MESSAGES = frozenset(
    {mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL}
)
LOCAL_FRAMES = frozenset(
    {mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD}
)
OFFSET_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD})
HEADING_FRAMES = frozenset({mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD})
MASK_YAW, MASK_YAW_RATE = 1024, 2048


def enu_type_mask(ned_mask: int) -> int:
    """A POSITION_TARGET_TYPEMASK over NED axes (N, E, D per group) -> over ENU axes (E, N, U)."""
    out = ned_mask & ~0x1FF
    for group in range(3):
        n, e, d = (ned_mask >> (3 * group)) & 1, (ned_mask >> (3 * group + 1)) & 1, (ned_mask >> (3 * group + 2)) & 1
        out |= (e | (n << 1) | (d << 2)) << (3 * group)
    return out


class Guidance:
    """Commands and setpoints that move the vehicles of a link."""

    def __init__(self, link: FleetLink) -> None:
        self.link = link

    # --- commands -------------------------------------------------------------------------------------

    def command(self, i: int, msg: mavlink.MAVLink_message) -> CommandResult:
        """One of :data:`COMMANDS` for vehicle i; its result."""
        f = self.link.fleet
        cmd, p1, p2 = msg.command, float(msg.param1), float(msg.param2)
        valid = math.isfinite(p1) and p1 >= 0  # a mission item index, a speed type
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._reposition(i, msg)
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = f.set_mode(i, FlightMode.RTL)
        elif cmd == mavlink.MAV_CMD_MISSION_START:
            result = f.start_mission(i, int(p1) if valid else None)
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = f.set_mission_current(i, int(p1)) if valid else CommandResult.DENIED
        elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            result = f.change_speed(i, SpeedKind(int(p1)), p2) if valid and p1 in tuple(SpeedKind) else CommandResult.DENIED
        else:
            result = CommandResult.UNSUPPORTED
        return result

    def _reposition(self, i: int, msg: mavlink.MAVLink_message) -> CommandResult:
        f, home = self.link.fleet, self.link.homes[i]
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_INT:
            frame, lat, lon, alt = int(msg.frame), msg.x * 1e-7, msg.y * 1e-7, float(msg.z)
            keep_xy = (msg.x, msg.y) in ((0, 0), (INT32_MAX, INT32_MAX))
        else:
            frame, lat, lon, alt = mavlink.MAV_FRAME_GLOBAL, float(msg.param5), float(msg.param6), float(msg.param7)
            keep_xy = not (math.isfinite(lat) and math.isfinite(lon)) or lat == lon == 0.0
        if frame not in GLOBAL_FRAMES:
            log.warning("vehicle %d: DO_REPOSITION in frame %d denied (global frames only)", self.link.sysids[i], frame)
            return CommandResult.DENIED
        if not keep_xy and not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            log.warning("vehicle %d: DO_REPOSITION to %.7f, %.7f denied: out of range", self.link.sysids[i], lat, lon)
            return CommandResult.DENIED
        if keep_xy:  # where the vehicle is, for the conversion of the altitude
            here_lat, here_lon, _ = home.to_geodetic(f.pos_m[i])
            lat, lon = float(here_lat), float(here_lon)
        alt_amsl = alt if frame in GLOBAL_FRAMES_AMSL else home.alt_m + alt
        target = home.to_enu_m(lat, lon, alt_amsl if math.isfinite(alt_amsl) else home.alt_m + f.pos_m[i, 2])
        if math.hypot(target[0], target[1]) > MAX_DISTANCE_M:
            log.warning("vehicle %d: DO_REPOSITION %.0f km from home denied", self.link.sysids[i], math.hypot(target[0], target[1]) / 1000)
            return CommandResult.DENIED
        goal = np.array([np.nan if keep_xy else target[0], np.nan if keep_xy else target[1], target[2] if math.isfinite(alt_amsl) else np.nan])
        flags = int(msg.param2) if math.isfinite(msg.param2) else 0
        yaw = math.nan
        if math.isfinite(msg.param4):  # PX4 reads the heading in radians
            heading = float(msg.param4)
            if flags & mavlink.MAV_DO_REPOSITION_FLAGS_RELATIVE_YAW:
                heading += float(yaw_enu_to_ned_rad(f.attitude_rad[i, 2]))
            yaw = float(yaw_ned_to_enu_rad(heading))
        change_mode = bool(flags & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
        return f.reposition(i, goal, float(msg.param1), yaw, change_mode)

    # --- setpoints and sticks ------------------------------------------------------------------------------

    def message(self, i: int, msg: mavlink.MAVLink_message) -> None:
        """One of :data:`MESSAGES` for vehicle i (addressed to it)."""
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL:
            self._manual(i, msg)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._local_setpoint(i, msg)
        else:
            self._global_setpoint(i, msg)

    def _manual(self, i: int, msg: mavlink.MAVLink_message) -> None:
        def axis(value: int, lo: float, centre: float) -> float:
            return centre if value == INT16_MAX else min(max(value / 1000.0, lo), 1.0)

        sticks = np.array([axis(msg.x, -1.0, 0.0), axis(msg.y, -1.0, 0.0), axis(msg.z, 0.0, 0.5), axis(msg.r, -1.0, 0.0)])
        self.link.fleet.set_manual_control(i, sticks)

    def _ignored(self, i: int, why: str) -> None:
        self.link.stats.bad_input += 1
        log.info("vehicle %d: setpoint ignored: %s", self.link.sysids[i], why)

    def _local_setpoint(self, i: int, msg: mavlink.MAVLink_message) -> None:
        frame = int(msg.coordinate_frame)
        if frame not in LOCAL_FRAMES:
            self._ignored(i, f"frame {frame} (local NED, offset and body frames only)")
            return
        vals, mask = self._finite(msg)
        f = self.link.fleet
        pos, vel, acc = vals[0:3], vals[3:6], vals[6:9]
        if frame in HEADING_FRAMES:  # forward, right, down by the vehicle's heading
            heading = float(yaw_enu_to_ned_rad(f.attitude_rad[i, 2]))
            vel, acc = heading_frame_to_ned(vel, heading), heading_frame_to_ned(acc, heading)
            if frame in OFFSET_FRAMES:
                pos = heading_frame_to_ned(pos, heading)
        if frame in OFFSET_FRAMES:
            pos = pos + enu_to_ned(f.pos_m[i])
        self._offboard(i, ned_to_enu(pos), vel, acc, mask, msg)

    def _global_setpoint(self, i: int, msg: mavlink.MAVLink_message) -> None:
        frame = int(msg.coordinate_frame)
        if frame not in GLOBAL_FRAMES:
            self._ignored(i, f"frame {frame} (global frames without terrain only)")
            return
        vals, mask = self._finite(msg)
        f, home = self.link.fleet, self.link.homes[i]
        pos_enu = np.zeros(3)
        if (mask & 0x7) != 0x7:  # a position is used
            lat, lon, alt = msg.lat_int * 1e-7, msg.lon_int * 1e-7, vals[2]
            if (mask & 0x3) == 0x3:  # altitude only: where the vehicle is
                here = home.to_geodetic(f.pos_m[i])
                lat, lon = float(here[0]), float(here[1])
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._ignored(i, f"position {lat:.7f}, {lon:.7f} out of range")
                return
            alt_amsl = alt if frame in GLOBAL_FRAMES_AMSL else home.alt_m + alt
            pos_enu = home.to_enu_m(lat, lon, alt_amsl)
            if math.hypot(pos_enu[0], pos_enu[1]) > MAX_DISTANCE_M:
                self._ignored(i, f"position {math.hypot(pos_enu[0], pos_enu[1]) / 1000:.0f} km from home")
                return
        self._offboard(i, pos_enu, vals[3:6], vals[6:9], mask, msg)

    @staticmethod
    def _finite(msg: mavlink.MAVLink_message) -> tuple[NDArray[np.float64], int]:
        """The nine position / velocity / acceleration values (x, y, z or the global message's
        altitude) and the type_mask; an axis whose value is not finite counts as ignored, whatever
        the mask says."""
        z = msg.alt if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT else msg.z
        x = 0.0 if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT else msg.x
        y = 0.0 if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT else msg.y
        vals = np.array([x, y, z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz], dtype=float)
        mask = int(msg.type_mask)
        bad = ~np.isfinite(vals)
        vals[bad] = 0.0
        for k in np.flatnonzero(bad).tolist():
            mask |= 1 << k
        return vals, mask

    def _offboard(
        self, i: int, pos_enu: NDArray[np.float64], vel_ned: NDArray[np.float64], acc_ned: NDArray[np.float64], mask: int, msg: mavlink.MAVLink_message
    ) -> None:
        enu_mask = enu_type_mask(mask)
        yaw = float(yaw_ned_to_enu_rad(msg.yaw)) if math.isfinite(msg.yaw) else 0.0
        if not math.isfinite(msg.yaw):
            enu_mask |= MASK_YAW
        rate = -float(msg.yaw_rate) if math.isfinite(msg.yaw_rate) else 0.0
        if not math.isfinite(msg.yaw_rate):
            enu_mask |= MASK_YAW_RATE
        self.link.fleet.set_offboard_setpoint(i, pos_enu, ned_to_enu(vel_ned), ned_to_enu(acc_ned), yaw, rate, enu_mask)
