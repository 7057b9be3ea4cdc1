"""The few autopilot parameters a mission forecast needs, read from each vehicle.

A vehicle flies its mission at its own cruise speed, acceleration and acceptance radius. The bridge
asks each vehicle for them by name (PARAM_REQUEST_READ, all in one datagram, up to
:data:`READ_ROUNDS` rounds :data:`READ_RETRY_S` apart, from upkeep; never waiting) and keeps what it
answers (PARAM_VALUE, parsed with pymavlink from the frame: its name is a char array the fast
decoder does not read). PX4 names are asked of PX4 vehicles; ArduPilot's (``WPNAV_*``, in cm and
cm/s) of ArduPilot ones and converted to PX4's meaning and SI units. What a vehicle does not answer
is taken from PX4's defaults (:data:`sim.fleet.px4.PX4_PARAMS`), and :meth:`ParamReads.values` says
which values are the vehicle's own.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from service.bridge.commands import GCS_COMPID, GCS_SYSID

log = logging.getLogger(__name__)

PARAM_VALUE = 22
READ_ROUNDS = 3
READ_RETRY_S = 1.0

# What the mission forecast reads (PX4 names; the fleet's generator uses the same).
PX4_NAMES = (
    "MPC_XY_CRUISE",
    "MPC_ACC_HOR",
    "MPC_JERK_AUTO",
    "MPC_Z_V_AUTO_UP",
    "MPC_Z_V_AUTO_DN",
    "MPC_ACC_UP_MAX",
    "MPC_ACC_DOWN_MAX",
    "MPC_TKO_SPEED",
    "MPC_LAND_SPEED",
    "MIS_TAKEOFF_ALT",
    "NAV_ACC_RAD",
    "NAV_MC_ALT_RAD",
)
# ArduPilot's parameter -> (PX4 name, factor to PX4's unit)
ARDUPILOT_NAMES: dict[str, tuple[str, float]] = {
    "WPNAV_SPEED": ("MPC_XY_CRUISE", 0.01),  # cm/s
    "WPNAV_ACCEL": ("MPC_ACC_HOR", 0.01),  # cm/s^2
    "WPNAV_RADIUS": ("NAV_ACC_RAD", 0.01),  # cm
    "WPNAV_SPEED_UP": ("MPC_Z_V_AUTO_UP", 0.01),
    "WPNAV_SPEED_DN": ("MPC_Z_V_AUTO_DN", 0.01),
}


@dataclass
class VehicleParams:
    names: tuple[str, ...]  # what is asked, in the vehicle's own naming
    got: dict[str, float] = field(default_factory=dict)  # PX4 name -> value (PX4 units)
    rounds: int = 0
    next_s: float = -math.inf


class ParamReads:
    """Per vehicle key; not thread-safe (the bridge holds its lock)."""

    def __init__(self) -> None:
        self._gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._parser = mavlink.MAVLink(None)
        self.by_key: dict[int, VehicleParams] = {}

    def forget(self, key: int) -> None:
        self.by_key.pop(key, None)

    def due(self, key: int, sysid: int, compid: int, autopilot: float, now_s: float) -> bytes | None:
        """The next round of PARAM_REQUEST_READ for a vehicle, if one is due."""
        vp = self.by_key.get(key)
        if vp is None:
            ardupilot = not math.isnan(autopilot) and int(autopilot) == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            vp = self.by_key[key] = VehicleParams(tuple(ARDUPILOT_NAMES) if ardupilot else PX4_NAMES)
        missing = [n for n in vp.names if _px4_name(n) not in vp.got]
        if not missing or vp.rounds >= READ_ROUNDS or now_s < vp.next_s:
            return None
        vp.rounds += 1
        vp.next_s = now_s + READ_RETRY_S
        out = bytearray()
        for name in missing:
            out += self._gcs.param_request_read_encode(sysid, compid, name.encode(), -1).pack(self._gcs)
        return bytes(out)

    def on_frame(self, key: int, frame: bytes) -> None:
        """One PARAM_VALUE frame of vehicle ``key`` (the raw bytes; its name is read here)."""
        vp = self.by_key.get(key)
        if vp is None:
            return
        try:
            msg = self._parser.decode(bytearray(frame))
        except Exception as err:  # a frame the fast decoder passed but pymavlink does not: ignored
            log.debug("PARAM_VALUE not parsed: %r", err)
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else str(msg.param_id)
        value = float(msg.param_value)
        if name in vp.names and math.isfinite(value):
            vp.got[_px4_name(name)] = value * (ARDUPILOT_NAMES[name][1] if name in ARDUPILOT_NAMES else 1.0)

    def values(self, key: int) -> dict[str, float]:
        """The vehicle's own values (PX4 names and units) it has answered so far."""
        vp = self.by_key.get(key)
        return dict(vp.got) if vp is not None else {}


def _px4_name(name: str) -> str:
    return ARDUPILOT_NAMES[name][0] if name in ARDUPILOT_NAMES else name
