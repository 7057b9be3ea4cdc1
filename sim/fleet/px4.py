"""What a PX4 autopilot says about itself on MAVLink: flight modes, landed states, parameters.

PX4 puts its flight mode in HEARTBEAT.custom_mode as ``main << 16 | sub << 24`` (main and sub
modes of ``px4_custom_mode.h``); a ground station decodes it with the same layout. The simulated
vehicles (:mod:`sim.fleet.stack`) fly a handful of these modes.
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

    @property
    def custom_mode(self) -> int:
        return _CUSTOM[self]

    @property
    def px4_name(self) -> str:
        return _NAMES[self]

    @classmethod
    def from_px4(cls, main: int, sub: int) -> FlightMode | None:
        """The mode a DO_SET_MODE (main, sub) asks for, or None if the simulator cannot fly it.
        Position control (POSCTL) and Auto-Ready are flown as Hold, as a vehicle without sticks would."""
        if main == Px4MainMode.OFFBOARD:
            return cls.OFFBOARD
        if main == Px4MainMode.POSCTL:
            return cls.HOLD
        if main == Px4MainMode.AUTO:
            return {
                Px4AutoSubMode.LOITER: cls.HOLD,
                Px4AutoSubMode.READY: cls.HOLD,
                Px4AutoSubMode.TAKEOFF: cls.TAKEOFF,
                Px4AutoSubMode.LAND: cls.LAND,
                Px4AutoSubMode.MISSION: cls.MISSION,
            }.get(sub)  # type: ignore[call-overload]
        return None


_CUSTOM = {
    FlightMode.HOLD: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER),  # 50593792
    FlightMode.TAKEOFF: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF),  # 33816576
    FlightMode.LAND: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND),  # 100925440
    FlightMode.OFFBOARD: custom_mode(Px4MainMode.OFFBOARD),  # 393216
    FlightMode.MISSION: custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.MISSION),  # 67371008
}
_NAMES = {FlightMode.HOLD: "HOLD", FlightMode.TAKEOFF: "TAKEOFF", FlightMode.LAND: "LAND", FlightMode.OFFBOARD: "OFFBOARD", FlightMode.MISSION: "MISSION"}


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
    "MPC_LAND_SPEED": 0.7,  # m/s descent in land
    "MPC_XY_VEL_MAX": 12.0,  # m/s horizontal
    "MPC_Z_VEL_MAX_UP": 3.0,  # m/s
    "MPC_Z_VEL_MAX_DN": 1.5,  # m/s
    "COM_DISARM_LAND": 2.0,  # s on the ground after landing before auto-disarm
    "COM_DISARM_PRFLT": 10.0,  # s armed on the ground without takeoff before auto-disarm
    "COM_OF_LOSS_T": 0.5,  # s without offboard setpoints before the failsafe (Hold)
}
