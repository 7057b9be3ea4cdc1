"""A fleet of simulated PX4-like quadrotors: flight modes, setpoints and physics, batched, no I/O.

Each vehicle runs the paper's plant and PD controller (:class:`sim.simulator.Simulator`, all
vehicles in one batch) at 0.01 s, under a small PX4-like flight stack:

- it sits disarmed on the ground at its home until armed; armed on the ground it waits for a
  takeoff (auto-disarm after ``COM_DISARM_PRFLT``);
- ``TAKEOFF`` climbs at ``MPC_TKO_SPEED`` to ``MIS_TAKEOFF_ALT`` (or the altitude asked for), then
  holds; ``HOLD`` keeps the position held at entry; ``LAND`` descends at ``MPC_LAND_SPEED``, and on
  touch-down the vehicle is on the ground and disarms after ``COM_DISARM_LAND``;
- ``OFFBOARD`` follows the last SET_POSITION_TARGET_LOCAL_NED (position, velocity and acceleration
  feed-forward per axis as its type_mask says) and falls back to ``HOLD`` after ``COM_OF_LOSS_T``
  without setpoints; entering it needs setpoints already flowing, as in PX4;
- ``MISSION`` flies an uploaded mission (:mod:`sim.fleet.mission`), or a scripted setpoint table (a
  path or a smooth-turn mission from a scenario) and then lands;
- ``RTL`` returns home and lands, ``POSCTL`` flies MANUAL_CONTROL sticks (:mod:`sim.fleet.auto`);
  ``HOLD`` in the air brakes to a stop and holds, or flies to a reposition point.

In Hold (in the air), Mission (uploaded), Return and position mode the controller's reference
comes from the jerk-limited generator (:mod:`sim.fleet.trajectory`: speed, acceleration and jerk
limits); in the other modes it is the mode's target after a PX4-like speed limiter (horizontal speed
``MPC_XY_VEL_MAX``, climb and descent rates). That reference is what the vehicle reports as its
setpoint. Everything is in each vehicle's local ENU frame with its home as origin; NED and
geodetic coordinates exist only in the MAVLink layer (:mod:`sim.fleet.link`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.dynamics import N_REF, hover_state
from sim.fleet.auto import AutoModes, RtlPhase, land_speed_m_s, stopping_point
from sim.fleet.mission import Missions, NavItem, NavKind, SpeedKind
from sim.fleet.px4 import PX4_DEFAULTS, FlightMode, LandedState
from sim.fleet.script import ScriptTables, SetpointTable
from sim.params import VehicleParams
from sim.simulator import DT_S, Simulator
from sim.wind import DrydenWind

GROUND_CONTACT_M = 0.05  # below this height a landing vehicle has touched down
LIFTOFF_TARGET_M = 0.3  # an armed vehicle on the ground lifts off when its target is this high,
LIFTOFF_CLIMB_M_S = 0.1  # or when it is asked to climb at least this fast

# the modes as plain ints for the per-period array comparisons (an enum member lookup costs microseconds)
_HOLD, _TAKEOFF, _LAND, _OFFBOARD = int(FlightMode.HOLD), int(FlightMode.TAKEOFF), int(FlightMode.LAND), int(FlightMode.OFFBOARD)
_MISSION, _RTL, _POSCTL = int(FlightMode.MISSION), int(FlightMode.RTL), int(FlightMode.POSCTL)
_NAV_TAKEOFF, _NAV_LAND, _RTL_LANDING = int(NavKind.TAKEOFF), int(NavKind.LAND), int(RtlPhase.LAND)


class CommandResult(enum.IntEnum):
    """MAV_RESULT values a command can get."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore".
MASK_POS = (1, 2, 4)
MASK_VEL = (8, 16, 32)
MASK_ACC = (64, 128, 256)
MASK_YAW = 1024
MASK_YAW_RATE = 2048


@dataclass(frozen=True)
class FleetVehicle:
    """One vehicle of a fleet: its MAVLink system id, type, home and what it does by itself."""

    sysid: int
    params: VehicleParams
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float  # AMSL (the simulator's geometry treats the geoid and the ellipsoid as one)
    start_s: float = 0.0  # when a scripted vehicle arms and takes off
    mission: SetpointTable | None = None  # None: idle until a client flies it
    yaw0_rad: float = math.pi / 2  # ENU yaw on the ground (pi/2: facing north)
    geoid_undulation_m: float = 0.0  # what its GPS receiver reports as ellipsoid height - AMSL (GPS_RAW_INT.alt_ellipsoid - alt)


class Fleet:
    """B vehicles; :meth:`step` advances all of them by one 0.01 s period.

    Command methods take the vehicle's index and return a :class:`CommandResult`; the MAVLink
    layer maps MAVLink commands onto them.
    """

    def __init__(self, vehicles: list[FleetVehicle], wind: DrydenWind, seed: int = 0, settings: dict[str, float] | None = None) -> None:
        self.vehicles = list(vehicles)
        b = len(self.vehicles)
        self.n = b
        self.settings = dict(PX4_DEFAULTS) | (settings or {})
        self.dt_s = DT_S
        self.t_s = 0.0
        params = [v.params for v in self.vehicles]
        state0 = np.array([hover_state((0.0, 0.0, 0.0), v.yaw0_rad, v.params) for v in self.vehicles]).reshape(b, -1)
        self.sim = Simulator(params, wind, state0, seed=seed)
        self.wind = wind
        self._ground_state = state0.copy()
        self.armed = np.zeros(b, dtype=bool)
        self.on_ground = np.ones(b, dtype=bool)
        self.mode = np.full(b, int(FlightMode.HOLD), dtype=np.int8)
        self.landed_state = np.full(b, int(LandedState.ON_GROUND), dtype=np.int8)
        self.ref = np.zeros((b, N_REF))  # the limited reference the controller follows, local ENU
        self.ref[:, 9] = [v.yaw0_rad for v in self.vehicles]
        self.hold = self.ref[:, :3].copy()  # HOLD target
        self.hold_yaw = self.ref[:, 9].copy()
        self.takeoff_alt_m = np.full(b, self.settings["MIS_TAKEOFF_ALT"])
        self.offboard = np.zeros((b, N_REF))  # last offboard setpoint (ENU), with
        self.offboard_mask = np.full(b, 0xFFFF, dtype=np.int64)  # its type_mask (all ignored: none yet)
        self.offboard_t_s = np.full(b, -np.inf)
        self.armed_since_s = np.zeros(b)
        self.landed_since_s = np.zeros(b)
        self.scripted = np.array([v.mission is not None for v in self.vehicles])
        self.started = np.zeros(b, dtype=bool)
        self.mission_begun = np.zeros(b, dtype=bool)
        self.start_s = np.array([v.start_s for v in self.vehicles])
        self.script = ScriptTables([v.mission for v in self.vehicles])
        self.pos_m = np.zeros((b, 3))  # measured position, local ENU
        self.vel_m_s = np.zeros((b, 3))  # ground velocity, local ENU
        self.wind_m_s = np.zeros((b, 3))
        # the auto modes: their goals, the jerk-limited reference generator, missions, Return
        self.auto = AutoModes(b)
        self.goals, self.rtl = self.auto.goals, self.auto.rtl
        self.missions = Missions(b)
        self.hold_speed_m_s = np.full(b, np.nan)  # reposition speed (NaN: MPC_XY_CRUISE)
        self.manual = np.tile([0.0, 0.0, 0.5, 0.0], (b, 1))  # MANUAL_CONTROL x, y, z, r, normalised
        self.manual_t_s = np.full(b, -np.inf)

    # --- commands ----------------------------------------------------------------------------------

    def arm(self, i: int, arm: bool, force: bool = False) -> CommandResult:
        if arm:
            if not self.armed[i]:
                self.armed[i] = True
                self.armed_since_s[i] = self.t_s
                # armed in Mission mode with a mission, the mission starts (PX4); else Hold
                in_mission = self.mode[i] == FlightMode.MISSION and self._flies_upload(i)
                self._enter(i, FlightMode.MISSION if in_mission else FlightMode.HOLD)
            return CommandResult.ACCEPTED
        if not self.on_ground[i] and not force:
            return CommandResult.DENIED  # PX4 refuses to disarm in the air unless forced
        self._disarm(i)
        return CommandResult.ACCEPTED

    def takeoff(self, i: int, alt_amsl_m: float = math.nan) -> CommandResult:
        if not self.armed[i]:
            return CommandResult.DENIED
        if math.isfinite(alt_amsl_m):
            rel = alt_amsl_m - self.vehicles[i].home_alt_m
            if rel < LIFTOFF_TARGET_M:
                return CommandResult.DENIED
            self.takeoff_alt_m[i] = rel
        else:
            self.takeoff_alt_m[i] = self.settings["MIS_TAKEOFF_ALT"]
        self._enter(i, FlightMode.TAKEOFF)
        return CommandResult.ACCEPTED

    def land(self, i: int) -> CommandResult:
        if self.on_ground[i] and self.armed[i]:
            self.landed_since_s[i] = self.t_s  # already down: disarm after COM_DISARM_LAND
        return self._enter(i, FlightMode.LAND) if self.armed[i] else CommandResult.ACCEPTED

    def set_mode(self, i: int, mode: FlightMode) -> CommandResult:
        refused = self._refusal(i, mode)
        if refused is not None:
            return refused
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(i)
        if mode is FlightMode.LAND:
            return self.land(i)
        return self._enter(i, mode)

    def _refusal(self, i: int, mode: FlightMode) -> CommandResult | None:
        """Why vehicle i cannot enter ``mode`` now, or None."""
        s = self.settings
        if mode is FlightMode.OFFBOARD and self.t_s - self.offboard_t_s[i] > s["COM_OF_LOSS_T"]:
            return CommandResult.TEMPORARILY_REJECTED  # PX4: offboard needs a setpoint stream first
        if mode is FlightMode.MISSION and not (self.scripted[i] or self.missions.count[i] > 0):
            return CommandResult.DENIED  # no mission
        if mode is FlightMode.RTL and (not self.armed[i] or self.on_ground[i]):
            return CommandResult.DENIED
        if mode is FlightMode.POSCTL and self.t_s - self.manual_t_s[i] > s["COM_RC_LOSS_T"]:
            return CommandResult.TEMPORARILY_REJECTED  # PX4: position mode needs manual control input
        return None

    def set_offboard_setpoint(
        self,
        i: int,
        pos_enu_m: NDArray[np.float64],
        vel_enu_m_s: NDArray[np.float64],
        acc_enu_m_s2: NDArray[np.float64],
        yaw_rad: float,
        yaw_rate_rad_s: float,
        type_mask: int,
    ) -> None:
        """A SET_POSITION_TARGET_LOCAL_NED, already in local ENU (the type_mask bits are per NED
        axis; :mod:`sim.fleet.link` swaps them to ENU order before calling)."""
        sp = self.offboard[i]
        sp[0:3], sp[3:6], sp[6:9] = pos_enu_m, vel_enu_m_s, acc_enu_m_s2
        sp[9], sp[10] = yaw_rad, yaw_rate_rad_s
        self.offboard_mask[i] = int(type_mask)
        self.offboard_t_s[i] = self.t_s

    # --- missions, Return, reposition, sticks ----------------------------------------------------------

    def load_mission(self, i: int, items: list[NavItem], current: int = 0) -> None:
        """Vehicle i's mission is now ``items`` (empty: none); it replaces a scenario's scripted
        mission. Flying Mission mode, the vehicle goes on with the new mission (none: Hold)."""
        self.scripted[i] = False
        self.missions.load(i, items, current)
        if self.mode[i] == _MISSION and not items:
            self._enter(i, FlightMode.HOLD)
        self._resume_mission(i)

    def set_mission_current(self, i: int, seq: int) -> CommandResult:
        if not self.missions.set_current(i, seq):
            return CommandResult.DENIED
        self._resume_mission(i)
        return CommandResult.ACCEPTED

    def start_mission(self, i: int, first: int | None = None) -> CommandResult:
        """MAV_CMD_MISSION_START: Mission mode, from item ``first`` if given."""
        if self.missions.count[i] == 0 and not self.scripted[i]:
            return CommandResult.DENIED
        if first is not None and not self.scripted[i] and not self.missions.set_current(i, first):
            return CommandResult.DENIED
        return self.set_mode(i, FlightMode.MISSION)

    def change_speed(self, i: int, kind: SpeedKind, speed_m_s: float) -> CommandResult:
        """MAV_CMD_DO_CHANGE_SPEED: the mission's speeds, and a reposition's."""
        if not self.missions.change_speed(i, kind, speed_m_s):
            return CommandResult.DENIED
        if kind in (SpeedKind.AIRSPEED, SpeedKind.GROUNDSPEED) and speed_m_s != -1.0:
            self.hold_speed_m_s[i] = speed_m_s if speed_m_s > 0 else np.nan
        return CommandResult.ACCEPTED

    def reposition(self, i: int, target_enu_m: NDArray[np.float64], speed_m_s: float, yaw_rad: float, change_mode: bool) -> CommandResult:
        """MAV_CMD_DO_REPOSITION: fly to ``target_enu_m`` in Hold (NaN components: keep, from where the
        vehicle can stop), at ``speed_m_s`` if > 0 (else MPC_XY_CRUISE), turning to ``yaw_rad`` (ENU;
        NaN: keep). Without ``change_mode`` only in Hold. Denied on the ground."""
        if not self.armed[i] or self.on_ground[i]:
            return CommandResult.DENIED
        if self.mode[i] != FlightMode.HOLD:
            if not change_mode:
                return CommandResult.DENIED
            self._enter(i, FlightMode.HOLD)
        base = stopping_point(self.ref[i : i + 1], self.settings)[0]
        self.hold[i] = np.where(np.isnan(target_enu_m), base, target_enu_m)
        self.hold_speed_m_s[i] = speed_m_s if math.isfinite(speed_m_s) and speed_m_s > 0 else np.nan
        if math.isfinite(yaw_rad):
            self.hold_yaw[i] = yaw_rad
        return CommandResult.ACCEPTED

    def set_manual_control(self, i: int, sticks: NDArray[np.float64]) -> None:
        """MANUAL_CONTROL, normalised: x, y, r in [-1, 1], z in [0, 1]; flown in POSCTL only."""
        self.manual[i] = sticks
        self.manual_t_s[i] = self.t_s

    def _flies_upload(self, i: int) -> bool:
        return bool(not self.scripted[i] and self.missions.count[i] > 0)

    def _resume_mission(self, i: int) -> None:
        """Flying its uploaded mission, vehicle i (re)starts its current item."""
        if self._flies_upload(i) and self.mode[i] == _MISSION and self.armed[i]:
            self.missions.begin(i, self.t_s, self.ref[i, :3], bool(self.on_ground[i]), self.settings)

    def _enter(self, i: int, mode: FlightMode) -> CommandResult:
        self.mode[i] = int(mode)
        if mode is FlightMode.HOLD:
            airborne = not self.on_ground[i]
            self.hold[i] = stopping_point(self.ref[i : i + 1], self.settings)[0] if airborne else self.pos_m[i] * [1.0, 1.0, 0.0]
            self.hold_yaw[i] = self.ref[i, 9]
            self.hold_speed_m_s[i] = np.nan
        elif mode is FlightMode.MISSION:
            self._resume_mission(i)
        elif mode is FlightMode.RTL:
            self.rtl.begin(i, self.ref[i, :3], self.settings)
        return CommandResult.ACCEPTED

    def _disarm(self, i: int) -> None:
        self.armed[i] = False
        self.on_ground[i] = True
        self.mode[i] = int(FlightMode.HOLD)

    # --- the period ----------------------------------------------------------------------------------

    def step(self) -> None:
        """Advance every vehicle by one period: mode logic, limiter, physics, ground contact."""
        t, s = self.t_s, self.settings
        mode = self.mode
        # scripted vehicles arm and take off at their start; their mission begins at its first sample
        go = self.scripted & ~self.started & (t >= self.start_s)
        for i in np.flatnonzero(go):  # rare events, not a per-period loop
            self.started[i] = True
            self.arm(int(i), True)
            self.takeoff_alt_m[i] = max(self.script.refs[i, 0, 2], LIFTOFF_TARGET_M + 0.1)
            self._enter(int(i), FlightMode.TAKEOFF)
        mission_refs, mission_over = self.script.sample(t)
        waiting = (mode == _TAKEOFF) | (mode == _HOLD)
        to_mission = self.scripted & self.started & ~self.mission_begun & ~self.on_ground & waiting & (t >= self.script.t0_s) & ~mission_over
        mode[to_mission] = _MISSION
        self.mission_begun |= to_mission
        mode[(mode == _MISSION) & mission_over & self.scripted] = _LAND
        lost = (mode == _OFFBOARD) & (t - self.offboard_t_s > s["COM_OF_LOSS_T"])
        for i in np.flatnonzero(lost):
            self._enter(int(i), FlightMode.HOLD)
        sticks_lost = (mode == _POSCTL) & (t - self.manual_t_s > s["COM_RC_LOSS_T"])
        for i in np.flatnonzero(sticks_lost):  # PX4's manual control loss failsafe (NAV_RCL_ACT): Return
            self._enter(int(i), FlightMode.RTL if self.armed[i] and not self.on_ground[i] else FlightMode.HOLD)

        target, vmax_up, vmax_dn = self._targets(mission_refs)
        new_ref = self._limit(self.ref, target, vmax_up, vmax_dn)
        climb = (target[:, 2] > LIFTOFF_TARGET_M) | (target[:, 5] > LIFTOFF_CLIMB_M_S)
        descend = (mode == _LAND) | (target[:, 2] <= GROUND_CONTACT_M)
        rows = self.auto.plan(self)
        if rows.size:
            new_ref[rows] = self.auto.references(self, rows)
            g = self.goals
            vz_goal = g.vel_m_s[rows, 2]
            vel_mode = g.velocity_mode[rows]
            climb[rows] = np.where(vel_mode, vz_goal > LIFTOFF_CLIMB_M_S, g.pos_m[rows, 2] > LIFTOFF_TARGET_M)
            descend[rows] = np.where(vel_mode, vz_goal < -LIFTOFF_CLIMB_M_S, g.pos_m[rows, 2] <= GROUND_CONTACT_M)
        self.ref = new_ref
        for i in self.missions.rtl_requests:  # a mission's RETURN_TO_LAUNCH item
            if self.mode[i] == _MISSION and self.armed[i] and not self.on_ground[i]:
                self._enter(i, FlightMode.RTL)
        self.missions.rtl_requests.clear()

        # lift-off and touch-down
        airborne_target = self.armed & climb
        self.on_ground &= ~airborne_target
        was_down = self.on_ground.copy()
        xy_before = self.sim.state[:, :2].copy()
        pos, wind = self.sim.step(self.ref)
        st = self.sim.state
        touch = ~self.on_ground & (st[:, 2] <= GROUND_CONTACT_M) & descend
        self.on_ground |= touch
        self.landed_since_s[touch] = t
        crashed_low = ~self.on_ground & (st[:, 2] < 0.0)
        st[crashed_low, 2] = 0.0  # the ground stops a vehicle that dips below it while flying
        st[crashed_low, 5] = np.maximum(st[crashed_low, 5], 0.0)
        g = self.on_ground
        if np.any(g):  # on the ground: level, at rest where it stood (or touched down), whatever the wind
            xy = np.where(was_down[:, None], xy_before, st[:, :2])[g]
            yaw = st[g, 8].copy()
            st[g] = self._ground_state[g]
            st[g, :2], st[g, 8] = xy, yaw
            self.ref[g, 2] = 0.0
            self.ref[g, 3:9] = 0.0
            pos = np.where(g[:, None], st[:, :3], pos)
        self.pos_m = pos
        self.wind_m_s = wind
        self.vel_m_s = np.where(g[:, None], 0.0, st[:, 3:6] + wind)

        # timers: auto-disarm after landing, or armed on the ground without taking off
        land_done = g & self.armed & (t - self.landed_since_s >= s["COM_DISARM_LAND"]) & (self.landed_since_s > self.armed_since_s)
        idle = g & self.armed & (mode != _TAKEOFF) & (t - self.armed_since_s >= s["COM_DISARM_PRFLT"]) & (self.landed_since_s <= self.armed_since_s)
        for i in np.flatnonzero(land_done | idle):
            self._disarm(int(i))
        # takeoff ends when the climbing reference reaches the altitude (the PD has no integrator: in a
        # steady vertical wind the vehicle itself settles off it)
        takeoff_done = (mode == _TAKEOFF) & ~self.on_ground & (np.abs(self.ref[:, 2] - self.takeoff_alt_m) < 1e-9)
        for i in np.flatnonzero(takeoff_done):
            self._enter(int(i), FlightMode.HOLD)
            self.hold[i, 2] = self.takeoff_alt_m[i]  # hold the altitude asked for, not where the climb ended
        self._update_landed_state()
        self.t_s = t + self.dt_s

    def _targets(self, mission_refs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(B, 11) what each vehicle's mode asks for, and its climb / descent rate limits (B,)."""
        s, mode, ref = self.settings, self.mode, self.ref
        target = np.zeros_like(ref)
        target[:, :3] = self.hold
        target[:, 9] = self.hold_yaw
        vup = np.full(self.n, s["MPC_Z_VEL_MAX_UP"])
        vdn = np.full(self.n, s["MPC_Z_VEL_MAX_DN"])

        tk = mode == _TAKEOFF
        target[tk, :2] = ref[tk, :2]
        target[tk, 2] = self.takeoff_alt_m[tk]
        target[tk, 9] = ref[tk, 9]
        vup[tk] = s["MPC_TKO_SPEED"]

        ld = mode == _LAND
        target[ld, :2] = ref[ld, :2]
        target[ld, 2] = -1.0  # keep descending until touch-down
        target[ld, 9] = ref[ld, 9]
        vdn[ld] = land_speed_m_s(self.pos_m[ld, 2], s)

        ms = mode == _MISSION
        target[ms] = mission_refs[ms]

        ob = mode == _OFFBOARD
        if np.any(ob):
            target[ob] = self._offboard_targets(ob)
        disarmed = ~self.armed
        target[disarmed, :3] = self.pos_m[disarmed] * [1.0, 1.0, 0.0]
        target[disarmed, 9] = ref[disarmed, 9]
        return target, vup, vdn

    def _offboard_targets(self, ob: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Per axis: the setpoint's position if given, else its velocity integrated from the
        current reference, else the current reference; feed-forward terms where given."""
        sp, mask, ref = self.offboard[ob], self.offboard_mask[ob], self.ref[ob]
        out = ref.copy()
        out[:, 3:9] = 0.0
        for axis in range(3):
            use_pos = (mask & MASK_POS[axis]) == 0
            use_vel = (mask & MASK_VEL[axis]) == 0
            use_acc = (mask & MASK_ACC[axis]) == 0
            vel = np.where(use_vel, sp[:, 3 + axis], 0.0)
            out[:, axis] = np.where(use_pos, sp[:, axis], ref[:, axis] + vel * self.dt_s)
            out[:, 3 + axis] = vel
            out[:, 6 + axis] = np.where(use_acc, sp[:, 6 + axis], 0.0)
        use_yaw = (mask & MASK_YAW) == 0
        use_rate = (mask & MASK_YAW_RATE) == 0
        rate = np.where(use_rate, sp[:, 10], 0.0)
        out[:, 9] = np.where(use_yaw, sp[:, 9], ref[:, 9] + rate * self.dt_s)
        out[:, 10] = rate
        return out

    def _limit(self, ref: NDArray[np.float64], target: NDArray[np.float64], vup: NDArray[np.float64], vdn: NDArray[np.float64]) -> NDArray[np.float64]:
        """Move the reference towards the target no faster than the speed limits; where the limit
        binds, the feed-forward is the limited motion itself."""
        dt = self.dt_s
        d = target[:, :3] - ref[:, :3]
        dh = d[:, :2]
        nh = np.hypot(dh[:, 0], dh[:, 1])
        max_h = self.settings["MPC_XY_VEL_MAX"] * dt
        scale = np.where(nh > max_h, max_h / np.maximum(nh, 1e-12), 1.0)
        dz = np.clip(d[:, 2], -vdn * dt, vup * dt)
        limited = (scale < 1.0) | (dz != d[:, 2])
        step = np.column_stack([dh * scale[:, None], dz])
        out = target.copy()
        out[:, :3] = ref[:, :3] + step
        out[limited, 3:6] = step[limited] / dt
        out[limited, 6:9] = 0.0
        return out

    def _update_landed_state(self) -> None:
        ls = np.full(self.n, int(LandedState.IN_AIR), dtype=np.int8)
        m, mi = self.mode, self.missions
        in_mission = (m == _MISSION) & ~self.scripted & ~mi.finished
        taking_off = (m == _TAKEOFF) | (in_mission & (mi.climb_first | (mi.kind == _NAV_TAKEOFF)))
        landing = (m == _LAND) | (in_mission & mi.landing & (mi.kind == _NAV_LAND)) | ((m == _RTL) & (self.rtl.phase == _RTL_LANDING))
        ls[taking_off & ~self.on_ground] = int(LandedState.TAKEOFF)
        ls[landing & ~self.on_ground] = int(LandedState.LANDING)
        ls[self.on_ground] = int(LandedState.ON_GROUND)
        self.landed_state = ls

    # --- what the vehicles report --------------------------------------------------------------------

    @property
    def attitude_rad(self) -> NDArray[np.float64]:
        """(B, 3) roll, pitch, yaw (ENU, body FLU)."""
        return self.sim.state[:, 6:9]

    @property
    def rates_rad_s(self) -> NDArray[np.float64]:
        return self.sim.state[:, 9:12]
