"""Goals of the modes whose reference comes from the jerk-limited generator (:mod:`sim.fleet.trajectory`).

Batched over vehicles, no I/O, local ENU (home at the origin). :class:`Goals` is what the modes
hand the generator each period; this module fills it for

- **Hold** (PX4's Auto Loiter): in the air the reference brakes to where it can stop and stays
  there; ``MAV_CMD_DO_REPOSITION`` moves that point (at ``MPC_XY_CRUISE`` or the speed asked for);
- **Return** (:class:`Rtl`): climb to the return altitude (``RTL_RETURN_ALT``, lowered near home by
  the cone ``RTL_CONE_ANG``: at horizontal distance d the return altitude is d / tan(cone), within
  [``RTL_DESCEND_ALT``, ``RTL_RETURN_ALT``], never below the altitude at the start), fly home, descend
  to ``RTL_DESCEND_ALT``, wait ``RTL_LAND_DELAY`` (-1: for ever), land;
- **Position mode** (:func:`manual_velocity`): MANUAL_CONTROL sticks to velocity goals as PX4 scales
  them (deadzone ``MPC_HOLD_DZ``, expo, ``MPC_VEL_MANUAL`` horizontally in the heading frame,
  ``MPC_Z_VEL_MAX_UP`` / ``_DN`` vertically, ``MPC_MAN_Y_MAX`` yaw rate); centred sticks brake to a
  stop and hold there.

Missions (:mod:`sim.fleet.mission`) fill the same goals. :class:`AutoModes` gathers every vehicle's
goal each period and turns them into references; the stack (:mod:`sim.fleet.stack`) runs it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from sim.dynamics import N_REF
from sim.fleet.px4 import FlightMode
from sim.fleet.trajectory import Limits, ReferenceGenerator, stop_distance_m, yaw_step
from sim.frames import heading_frame_to_ned, ned_to_enu, yaw_enu_to_ned_rad

if TYPE_CHECKING:
    from sim.fleet.stack import Fleet

Array = NDArray[np.float64]
YAW_TOWARDS_M = 2.0  # farther than this from its goal (horizontally), an auto mode faces where it flies (MPC_YAW_MODE 0)
SETTLED_M = 0.01  # a reference this close to its goal point, this slow,
SETTLED_M_S = 0.05
SETTLED_S = 3.0  # for this long, counts as arrived even if the vehicle is not within the acceptance radius
LAND_THROUGH_M = -1.0  # a landing reference aims this far below the ground, so it descends until touch-down


@dataclass
class Goals:
    """What each vehicle's auto mode asks of the generator this period, (n,) or (n, 3)."""

    active: NDArray[np.bool_]  # the generator flies this vehicle
    pos_m: Array  # goal point, ENU
    vel_m_s: Array  # velocity goal, ENU, where velocity_mode
    velocity_mode: NDArray[np.bool_]
    v_final_m_s: Array  # horizontal speed allowed at the goal point
    speed_h_m_s: Array
    speed_up_m_s: Array
    speed_dn_m_s: Array
    jerk_m_s3: Array
    yaw_rad: Array  # ENU; NaN: keep
    yaw_rate_rad_s: Array  # position mode: the yaw rate the stick asks for (yaw_rad NaN)

    @classmethod
    def empty(cls, n: int) -> Goals:
        return cls(np.zeros(n, bool), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool), *(np.zeros(n) for _ in range(7)))

    def reset(self, s: Mapping[str, float]) -> None:
        """No vehicle active; auto-mode defaults for the ones that become active."""
        self.active[:] = False
        self.velocity_mode[:] = False
        self.v_final_m_s[:] = 0.0
        self.speed_h_m_s[:] = min(s["MPC_XY_CRUISE"], s["MPC_XY_VEL_MAX"])
        self.speed_up_m_s[:] = s["MPC_Z_V_AUTO_UP"]
        self.speed_dn_m_s[:] = s["MPC_Z_V_AUTO_DN"]
        self.jerk_m_s3[:] = s["MPC_JERK_AUTO"]
        self.yaw_rad[:] = np.nan
        self.yaw_rate_rad_s[:] = 0.0

    def point(self, rows: NDArray[np.intp], goal_m: Array, ref: Array, yaw_rad: Array | None = None) -> None:
        """Vehicles ``rows`` fly to ``goal_m`` (k, 3), facing where they fly while far from it
        unless ``yaw_rad`` (k,) is given (NaN entries: the same rule)."""
        self.active[rows] = True
        self.pos_m[rows] = goal_m
        self.yaw_rad[rows] = facing(ref[rows], goal_m) if yaw_rad is None else np.where(np.isnan(yaw_rad), facing(ref[rows], goal_m), yaw_rad)


def facing(ref: Array, goal_m: Array) -> Array:
    """ENU yaw towards the goal from the reference (k, >= 3), NaN (keep) when within YAW_TOWARDS_M."""
    d = goal_m[:, :2] - ref[:, :2]
    far = np.hypot(d[:, 0], d[:, 1]) > YAW_TOWARDS_M
    return np.where(far, np.arctan2(d[:, 1], d[:, 0]), np.nan)


def land_speed_m_s(height_m: Array, s: Mapping[str, float]) -> Array:
    """PX4's landing descent: ``MPC_Z_V_AUTO_DN`` above ``MPC_LAND_ALT1``, ``MPC_LAND_SPEED`` below
    ``MPC_LAND_ALT2``, blended linearly between."""
    lo, hi = sorted((s["MPC_LAND_ALT2"], s["MPC_LAND_ALT1"]))
    return np.interp(height_m, [lo, max(hi, lo + 1e-6)], [s["MPC_LAND_SPEED"], max(s["MPC_Z_V_AUTO_DN"], s["MPC_LAND_SPEED"])])


def stopping_point(ref: Array, s: Mapping[str, float]) -> Array:
    """(k, 3) where references (k, >= 9) moving with their velocity and acceleration can stop with
    the auto-mode limits: the point a vehicle entering Hold brakes to."""
    out = ref[:, 0:3].copy()
    vel_h = ref[:, 3:5]
    speed = np.hypot(vel_h[:, 0], vel_h[:, 1])
    moving = speed > 1e-6
    if np.any(moving):
        u = vel_h[moving] / speed[moving, None]
        a_along = np.sum(ref[moving, 6:8] * u, axis=1)
        k = int(moving.sum())
        d = stop_distance_m(speed[moving], a_along, np.zeros(k), np.full(k, s["MPC_ACC_HOR"]), np.full(k, s["MPC_JERK_AUTO"]))
        out[moving, :2] += u * d[:, None]
    vz, az = ref[:, 5], ref[:, 8]
    up = vz >= 0.0
    a_max = np.full(len(vz), min(s["MPC_ACC_UP_MAX"], s["MPC_ACC_DOWN_MAX"]))  # as the generator brakes vertically
    dz = stop_distance_m(np.abs(vz), np.where(up, az, -az), np.zeros(len(vz)), a_max, np.full(len(vz), s["MPC_JERK_AUTO"]))
    out[:, 2] += np.where(up, dz, -dz)
    return out


def arrived(pos_m: Array, goal_m: Array, radius_m: Array, alt_radius_m: float) -> NDArray[np.bool_]:
    """A vehicle at ``pos_m`` is within ``radius_m`` of its goal horizontally and within
    ``alt_radius_m`` (``NAV_MC_ALT_RAD``) vertically: PX4's multicopter waypoint acceptance."""
    d = pos_m - goal_m
    return (np.hypot(d[:, 0], d[:, 1]) < radius_m) & (np.abs(d[:, 2]) < alt_radius_m)


def settled(ref: Array, goal_m: Array, since_s: Array, t_s: float) -> tuple[NDArray[np.bool_], Array]:
    """The reference has been at its goal point, at rest, for SETTLED_S: the goal counts as reached
    even if the vehicle is not within the acceptance radius (the simulated PD controller has no
    integrator, so a steady wind can hold it off its reference). Returns (settled, the new
    since_s)."""
    at = (np.abs(ref[:, 0:3] - goal_m) < SETTLED_M).all(axis=1) & (np.abs(ref[:, 3:6]) < SETTLED_M_S).all(axis=1)
    since = np.where(at, np.where(np.isnan(since_s), t_s, since_s), np.nan)
    return at & (t_s - since >= SETTLED_S), since


class RtlPhase(enum.IntEnum):
    CLIMB = 0
    RETURN = 1
    DESCEND = 2
    LOITER = 3
    LAND = 4


class Rtl:
    """Return mode of n vehicles: phase and return altitude of each."""

    def __init__(self, n: int) -> None:
        self.phase = np.zeros(n, dtype=np.int8)
        self.alt_m = np.zeros(n)
        self.start_xy = np.zeros((n, 2))
        self.loiter_until_s = np.zeros(n)
        self.settled_since_s = np.full(n, np.nan)

    def begin(self, i: int, ref_pos: Array, s: Mapping[str, float]) -> None:
        """Vehicle i enters Return from ``ref_pos`` (its reference position)."""
        dist = math.hypot(ref_pos[0], ref_pos[1])
        cone = s["RTL_CONE_ANG"]
        lo, hi = min(s["RTL_DESCEND_ALT"], s["RTL_RETURN_ALT"]), s["RTL_RETURN_ALT"]
        if cone <= 0.0:
            alt = hi
        elif cone >= 90.0:
            alt = lo
        else:
            alt = min(max(dist / math.tan(math.radians(cone)), lo), hi)
        self.alt_m[i] = max(alt, float(ref_pos[2]))
        self.start_xy[i] = ref_pos[:2]
        self.phase[i] = RtlPhase.CLIMB
        self.settled_since_s[i] = np.nan

    def update(self, t_s: float, rows: NDArray[np.intp], pos_m: Array, ref: Array, goals: Goals, s: Mapping[str, float]) -> None:
        """Advance the phases of the vehicles ``rows`` in Return and write their goals."""
        for _ in range(len(RtlPhase)):  # a phase may be done at once (already high enough, no delay)
            goal = self._goal(rows, s)
            done = self._done(t_s, rows, pos_m, ref, goal, s)
            if not done.any():
                break
            for i in rows[done].tolist():  # phase changes: rare events
                self._next(i, t_s, s)
        phase = self.phase[rows]
        goal = self._goal(rows, s)
        yaw = np.where(phase == RtlPhase.CLIMB, np.nan, facing(ref[rows], goal))
        goals.point(rows, goal, ref, yaw)
        land = phase == RtlPhase.LAND
        goals.speed_dn_m_s[rows[land]] = land_speed_m_s(pos_m[rows[land], 2], s)

    def _goal(self, rows: NDArray[np.intp], s: Mapping[str, float]) -> Array:
        phase = self.phase[rows]
        goal = np.zeros((len(rows), 3))
        climb = phase == RtlPhase.CLIMB
        goal[climb, :2] = self.start_xy[rows[climb]]
        goal[:, 2] = self.alt_m[rows]
        low = (phase == RtlPhase.DESCEND) | (phase == RtlPhase.LOITER)
        goal[low, 2] = np.minimum(self.alt_m[rows[low]], s["RTL_DESCEND_ALT"])
        goal[phase == RtlPhase.LAND, 2] = LAND_THROUGH_M
        return goal

    def _done(self, t_s: float, rows: NDArray[np.intp], pos_m: Array, ref: Array, goal: Array, s: Mapping[str, float]) -> NDArray[np.bool_]:
        phase = self.phase[rows]
        near = arrived(pos_m[rows], goal, np.full(len(rows), s["NAV_ACC_RAD"]), s["NAV_MC_ALT_RAD"])
        at_rest, self.settled_since_s[rows] = settled(ref[rows], goal, self.settled_since_s[rows], t_s)
        flying = (phase == RtlPhase.CLIMB) | (phase == RtlPhase.RETURN) | (phase == RtlPhase.DESCEND)
        waited = (phase == RtlPhase.LOITER) & (t_s >= self.loiter_until_s[rows])
        return (flying & (near | at_rest)) | waited

    def _next(self, i: int, t_s: float, s: Mapping[str, float]) -> None:
        phase = RtlPhase(int(self.phase[i]))
        if phase is RtlPhase.LAND:
            return
        self.phase[i] = phase + 1
        self.settled_since_s[i] = np.nan
        if phase + 1 == RtlPhase.LOITER:
            delay = s["RTL_LAND_DELAY"]
            self.loiter_until_s[i] = math.inf if delay < 0 else t_s + delay


def _shape(stick: Array, expo: float, deadzone: float) -> Array:
    """PX4's stick shaping: a deadzone around the centre (the rest rescaled to full range), then
    expo: (1 - e) x + e x^3."""
    x = np.clip(stick, -1.0, 1.0)
    dz = min(max(deadzone, 0.0), 0.99)
    x = np.sign(x) * np.maximum(np.abs(x) - dz, 0.0) / (1.0 - dz)
    e = min(max(expo, 0.0), 1.0)
    return (1.0 - e) * x + e * x**3


def manual_velocity(sticks: Array, yaw_enu_rad: Array, s: Mapping[str, float]) -> tuple[Array, Array]:
    """Position mode: sticks (k, 4) as MANUAL_CONTROL carries them, normalised (x forward and y right
    in [-1, 1], z throttle in [0, 1] with 0.5 centred, r yaw in [-1, 1]) -> the velocity goal (k, 3),
    ENU, and the yaw rate (k,), ENU (counter-clockwise)."""
    dz = s["MPC_HOLD_DZ"]
    fwd = _shape(sticks[:, 0], s["MPC_XY_MAN_EXPO"], dz)
    right = _shape(sticks[:, 1], s["MPC_XY_MAN_EXPO"], dz)
    norm = np.maximum(np.hypot(fwd, right), 1.0)  # the stick vector is at most full deflection
    vmax = min(s["MPC_VEL_MANUAL"], s["MPC_XY_VEL_MAX"])
    climb = _shape(2.0 * sticks[:, 2] - 1.0, s["MPC_Z_MAN_EXPO"], dz)
    down_frd = np.column_stack([fwd / norm * vmax, right / norm * vmax, -np.where(climb >= 0.0, climb * s["MPC_Z_VEL_MAX_UP"], climb * s["MPC_Z_VEL_MAX_DN"])])
    vel = ned_to_enu(heading_frame_to_ned(down_frd, yaw_enu_to_ned_rad(yaw_enu_rad)))
    yaw_rate_ned = _shape(sticks[:, 3], s["MPC_YAW_EXPO"], dz) * math.radians(s["MPC_MAN_Y_MAX"])
    return vel, -yaw_rate_ned


_HOLD, _MISSION, _RTL, _POSCTL = int(FlightMode.HOLD), int(FlightMode.MISSION), int(FlightMode.RTL), int(FlightMode.POSCTL)


class AutoModes:
    """The vehicles of a fleet that the generator flies (Hold in the air, an uploaded mission,
    Return, position mode; armed): their goals each period and the references they give."""

    def __init__(self, n: int) -> None:
        self.goals = Goals.empty(n)
        self.generator = ReferenceGenerator(n)
        self.rtl = Rtl(n)

    def plan(self, f: Fleet) -> NDArray[np.intp]:
        """Write this period's goals; the vehicles that have one."""
        s, mode, g, armed = f.settings, f.mode, self.goals, f.armed
        hold = (mode == _HOLD) & armed & ~f.on_ground
        mission = (mode == _MISSION) & ~f.scripted & (f.missions.count > 0) & armed
        if not (hold | mission | (armed & ((mode == _RTL) | (mode == _POSCTL)))).any():
            return np.empty(0, dtype=np.intp)  # nobody (a fleet on the ground, or on scripted missions)
        g.reset(s)
        rows = np.flatnonzero(hold)
        if rows.size:
            g.point(rows, f.hold[rows], f.ref, f.hold_yaw[rows])
            speed = f.hold_speed_m_s[rows]
            g.speed_h_m_s[rows] = np.minimum(np.where(np.isnan(speed), s["MPC_XY_CRUISE"], speed), s["MPC_XY_VEL_MAX"])
        rows = np.flatnonzero(mission)
        if rows.size:
            f.missions.update(f.t_s, rows, f.pos_m, f.ref, f.on_ground, g, s)
        rows = np.flatnonzero((mode == _RTL) & armed)
        if rows.size:
            self.rtl.update(f.t_s, rows, f.pos_m, f.ref, g, s)
        rows = np.flatnonzero((mode == _POSCTL) & armed)
        if rows.size:
            vel, rate = manual_velocity(f.manual[rows], f.ref[rows, 9], s)
            g.active[rows] = True
            g.velocity_mode[rows] = True
            g.vel_m_s[rows] = vel
            g.yaw_rate_rad_s[rows] = rate
            g.jerk_m_s3[rows] = s["MPC_JERK_MAX"]
            g.speed_h_m_s[rows] = min(s["MPC_VEL_MANUAL"], s["MPC_XY_VEL_MAX"])
            g.speed_up_m_s[rows] = s["MPC_Z_VEL_MAX_UP"]
            g.speed_dn_m_s[rows] = s["MPC_Z_VEL_MAX_DN"]
        return np.flatnonzero(g.active)

    def references(self, f: Fleet, rows: NDArray[np.intp]) -> Array:
        """(k, 11) the next references of the vehicles ``rows``: the generator's position, velocity
        and acceleration; the yaw turned towards its goal at ``MPC_YAWRAUTO_MAX`` (position mode: the
        stick's rate)."""
        s, g, k = f.settings, self.goals, len(rows)
        lim = Limits(
            g.speed_h_m_s[rows],
            np.full(k, s["MPC_ACC_HOR"]),
            g.jerk_m_s3[rows],
            g.speed_up_m_s[rows],
            g.speed_dn_m_s[rows],
            np.full(k, s["MPC_ACC_UP_MAX"]),
            np.full(k, s["MPC_ACC_DOWN_MAX"]),
        )
        out = np.zeros((k, N_REF))
        out[:, 0:9] = self.generator.step(rows, f.ref[rows], g.pos_m[rows], g.vel_m_s[rows], g.velocity_mode[rows], g.v_final_m_s[rows], lim, f.dt_s)
        yaw = f.ref[rows, 9]
        vel_mode = g.velocity_mode[rows]
        turned, rate = yaw_step(yaw, g.yaw_rad[rows], math.radians(s["MPC_YAWRAUTO_MAX"]), f.dt_s)
        out[:, 9] = np.where(vel_mode, yaw + g.yaw_rate_rad_s[rows] * f.dt_s, turned)
        out[:, 10] = np.where(vel_mode, g.yaw_rate_rad_s[rows], rate)
        return out
