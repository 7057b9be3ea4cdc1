"""What a PX4 autopilot says about itself on MAVLink: flight modes, landed states, parameters.

PX4 puts its flight mode in HEARTBEAT.custom_mode as ``main << 16 | sub << 24`` (main and sub
modes of ``px4_custom_mode.h``); a ground station decodes it with the same layout. The simulated
vehicles (:mod:`sim.fleet.stack`) fly a handful of these modes.

``PX4_DEFAULTS`` are the parameters the simulated stack reads, with PX4's default values (as of
PX4 v1.15, from the parameter definitions of ``mc_pos_control``, ``navigator``, ``commander``); the
vehicles answer PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET for exactly these. A PARAM_SET
outside ``PARAM_RANGES`` (PX4's documented minimum and maximum) is clamped into it, and the
PARAM_VALUE answer says the value kept.
"""

from __future__ import annotations

import enum


class Px4MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3  # "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6


def custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode."""
    return (int(main) << 16) | (int(sub) << 24)


def split_custom_mode(value: int) -> tuple[int, int]:
    """(main, sub) of a HEARTBEAT.custom_mode."""
    return (int(value) >> 16) & 0xFF, (int(value) >> 24) & 0xFF


class FlightMode(enum.IntEnum):
    """The modes a simulated vehicle flies; the value indexes the vehicle's mode array."""

    HOLD = 0
    TAKEOFF = 1
    LAND = 2
    OFFBOARD = 3
    MISSION = 4
    RTL = 5
    POSCTL = 6

    @property
    def custom_mode(self) -> int:
        return _CUSTOM[self]

    @property
    def px4_name(self) -> str:
        return _NAMES[self]

    @classmethod
    def from_px4(cls, main: int, sub: int) -> FlightMode | None:
        """The mode a DO_SET_MODE (main, sub) asks for, or None if the simulator cannot fly it.
        Auto-Ready is flown as Hold."""
        if main == Px4MainMode.OFFBOARD:
            return cls.OFFBOARD
        if main == Px4MainMode.POSCTL:
            return cls.POSCTL
        if main == Px4MainMode.AUTO:
            return {
                Px4AutoSubMode.LOITER: cls.HOLD,
                Px4AutoSubMode.READY: cls.HOLD,
                Px4AutoSubMode.TAKEOFF: cls.TAKEOFF,
                Px4AutoSubMode.LAND: cls.LAND,
                Px4AutoSubMode.MISSION: cls.MISSION,
                Px4AutoSubMode.RTL: cls.RTL,
            }.get(sub)  # type: ignore[call-overload]
        return None


_CUSTOM = {
    FlightMode.HOLD: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER),  # 50593792
    FlightMode.TAKEOFF: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF),  # 33816576
    FlightMode.LAND: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND),  # 100925440
    FlightMode.OFFBOARD: custom_mode(Px4MainMode.OFFBOARD),  # 393216
    FlightMode.MISSION: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.MISSION),  # 67371008
    FlightMode.RTL: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.RTL),  # 84148224
    FlightMode.POSCTL: custom_mode(Px4MainMode.POSCTL),  # 196608
}
# RTL and POSCTL are pymavlink's names for these modes too (mavutil.interpret_px4_mode)
_NAMES = {
    FlightMode.HOLD: "HOLD",
    FlightMode.TAKEOFF: "TAKEOFF",
    FlightMode.LAND: "LAND",
    FlightMode.OFFBOARD: "OFFBOARD",
    FlightMode.MISSION: "MISSION",
    FlightMode.RTL: "RTL",
    FlightMode.POSCTL: "POSCTL",
}


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE carries it."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


# PX4's defaults for the behaviour the simulator copies (parameter name: value, unit in the comment).
PX4_DEFAULTS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 2.5,  # m above home
    "MPC_TKO_SPEED": 1.5,  # m/s climb in takeoff
    "MPC_LAND_SPEED": 0.7,  # m/s descent in land, below MPC_LAND_ALT2
    "MPC_LAND_ALT1": 10.0,  # m: above it land descends at MPC_Z_V_AUTO_DN; between ALT1 and ALT2 the speed blends
    "MPC_LAND_ALT2": 5.0,  # m: below it land descends at MPC_LAND_SPEED
    "MPC_XY_VEL_MAX": 12.0,  # m/s horizontal, every mode
    "MPC_Z_VEL_MAX_UP": 3.0,  # m/s (offboard, position mode)
    "MPC_Z_VEL_MAX_DN": 1.5,  # m/s
    "MPC_XY_CRUISE": 5.0,  # m/s horizontal in missions, RTL and reposition unless an item says otherwise
    "MPC_Z_V_AUTO_UP": 3.0,  # m/s climb in auto modes
    "MPC_Z_V_AUTO_DN": 1.5,  # m/s descent in auto modes
    "MPC_ACC_HOR": 3.0,  # m/s^2 horizontal acceleration in auto modes (and position mode)
    "MPC_ACC_UP_MAX": 4.0,  # m/s^2
    "MPC_ACC_DOWN_MAX": 3.0,  # m/s^2
    "MPC_JERK_AUTO": 4.0,  # m/s^3 in auto modes
    "MPC_JERK_MAX": 8.0,  # m/s^3 in position mode
    "MPC_YAWRAUTO_MAX": 60.0,  # deg/s yaw rate in auto modes
    "MPC_VEL_MANUAL": 10.0,  # m/s horizontal at full stick in position mode
    "MPC_MAN_Y_MAX": 150.0,  # deg/s yaw rate at full stick
    "MPC_HOLD_DZ": 0.1,  # stick deadzone (fraction of full deflection) in position mode
    "MPC_XY_MAN_EXPO": 0.6,  # stick expo, horizontal
    "MPC_Z_MAN_EXPO": 0.6,  # stick expo, vertical
    "MPC_YAW_EXPO": 0.6,  # stick expo, yaw
    "NAV_ACC_RAD": 10.0,  # m acceptance radius of a waypoint that gives none
    "NAV_MC_ALT_RAD": 0.8,  # m altitude acceptance of a waypoint (multicopter)
    "RTL_RETURN_ALT": 60.0,  # m above home during the return (at most; see RTL_CONE_ANG)
    "RTL_DESCEND_ALT": 30.0,  # m above home to descend to before landing
    "RTL_LAND_DELAY": 0.0,  # s to wait at RTL_DESCEND_ALT before landing; -1: wait there for ever
    "RTL_CONE_ANG": 45.0,  # deg half-angle of the cone above home that bounds the return altitude; 0: no cone
    "COM_DISARM_LAND": 2.0,  # s on the ground after landing before auto-disarm
    "COM_DISARM_PRFLT": 10.0,  # s armed on the ground without takeoff before auto-disarm
    "COM_OF_LOSS_T": 0.5,  # s without offboard setpoints before the failsafe (Hold)
    "COM_RC_LOSS_T": 0.5,  # s without MANUAL_CONTROL in position mode before the failsafe (Return, PX4's NAV_RCL_ACT)
}


# PX4's documented range of each parameter (min, max); PARAM_SET is clamped into it.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "MIS_TAKEOFF_ALT": (0.0, 10_000.0),
    "MPC_TKO_SPEED": (1.0, 5.0),
    "MPC_LAND_SPEED": (0.6, 4.0),
    "MPC_LAND_ALT1": (0.0, 122.0),
    "MPC_LAND_ALT2": (0.0, 122.0),
    "MPC_XY_VEL_MAX": (0.0, 20.0),
    "MPC_Z_VEL_MAX_UP": (0.5, 8.0),
    "MPC_Z_VEL_MAX_DN": (0.5, 4.0),
    "MPC_XY_CRUISE": (3.0, 20.0),
    "MPC_Z_V_AUTO_UP": (0.5, 8.0),
    "MPC_Z_V_AUTO_DN": (0.5, 4.0),
    "MPC_ACC_HOR": (2.0, 15.0),
    "MPC_ACC_UP_MAX": (2.0, 15.0),
    "MPC_ACC_DOWN_MAX": (2.0, 15.0),
    "MPC_JERK_AUTO": (1.0, 80.0),
    "MPC_JERK_MAX": (0.5, 500.0),
    "MPC_YAWRAUTO_MAX": (5.0, 360.0),
    "MPC_VEL_MANUAL": (3.0, 20.0),
    "MPC_MAN_Y_MAX": (0.0, 400.0),
    "MPC_HOLD_DZ": (0.0, 1.0),
    "MPC_XY_MAN_EXPO": (0.0, 1.0),
    "MPC_Z_MAN_EXPO": (0.0, 1.0),
    "MPC_YAW_EXPO": (0.0, 1.0),
    "NAV_ACC_RAD": (0.05, 200.0),
    "NAV_MC_ALT_RAD": (0.05, 200.0),
    "RTL_RETURN_ALT": (0.0, 10_000.0),
    "RTL_DESCEND_ALT": (0.0, 10_000.0),
    "RTL_LAND_DELAY": (-1.0, 3_600.0),
    "RTL_CONE_ANG": (0.0, 90.0),
    "COM_DISARM_LAND": (0.0, 20.0),
    "COM_DISARM_PRFLT": (0.0, 30.0),
    "COM_OF_LOSS_T": (0.0, 60.0),
    "COM_RC_LOSS_T": (0.0, 35.0),
}
assert set(PARAM_RANGES) == set(PX4_DEFAULTS)
