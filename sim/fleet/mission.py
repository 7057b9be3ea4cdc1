"""Uploaded missions as the flight stack flies them in Mission mode (AUTO.MISSION): batched, no I/O.

The MAVLink side (:mod:`sim.fleet.mission_link`) receives, checks and stores the items and hands
the stack their local form, :class:`NavItem` (positions in the vehicle's local ENU frame). Here
each vehicle's current item becomes a goal for the jerk-limited reference (:mod:`sim.fleet.auto`,
:mod:`sim.fleet.trajectory`), as PX4 flies a multicopter mission:

- ``NAV_WAYPOINT``: fly to the point; reached when the vehicle is within the acceptance radius
  (param2, else ``NAV_ACC_RAD``) horizontally and ``NAV_MC_ALT_RAD`` vertically; then wait the hold
  time (param1) and go on. A waypoint without hold time followed by another waypoint is flown
  through: the reference may pass it at the speed that turns onto the next leg with half of
  ``MPC_ACC_HOR`` on a circle touching both legs at the acceptance radius (sqrt(a r / tan(turn / 2))),
  at most the cruise speed; every other waypoint is stopped at.
- ``NAV_TAKEOFF``: climb vertically at ``MPC_TKO_SPEED`` to its altitude (``MIS_TAKEOFF_ALT`` if
  none). A mission started on the ground without one climbs first, straight up, to the first
  item's altitude (at least ``MIS_TAKEOFF_ALT``), as PX4 does.
- ``NAV_LAND``: fly to the point (none: where the vehicle is) at the current altitude, then descend
  (``MPC_LAND_ALT1`` / ``_ALT2`` profile down to ``MPC_LAND_SPEED``); reached at touch-down, after which
  the vehicle disarms by itself (``COM_DISARM_LAND``).
- ``NAV_LOITER_TIME`` (param1 s) and ``NAV_DELAY`` (param1 s, in place) hold, ``NAV_LOITER_UNLIM`` holds
  for ever; ``DO_CHANGE_SPEED`` sets the horizontal speed (types 0, 1), climb (2) or descent (3) rate for
  the rest of the mission (-2: back to the parameter); ``NAV_RETURN_TO_LAUNCH`` ends the mission in
  Return mode.
- An item with autocontinue 0 is held when reached until the current item is set again.
- After the last item the vehicle holds at it (``MISSION_STATE_COMPLETE``); Mission mode entered again
  restarts the mission from its first item.

Every item done (DO items at once, positions when reached and their hold time is over) is reported
once as reached (MISSION_ITEM_REACHED); a change of the current item as soon as it happens
(MISSION_CURRENT).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.fleet.auto import LAND_THROUGH_M, Goals, arrived, land_speed_m_s, settled

Array = NDArray[np.float64]


class NavKind(enum.IntEnum):
    """The mission items a vehicle flies; the value is the MAV_CMD."""

    WAYPOINT = 16
    LOITER_UNLIM = 17
    LOITER_TIME = 19
    RETURN_TO_LAUNCH = 20
    LAND = 21
    TAKEOFF = 22
    DELAY = 93
    CHANGE_SPEED = 178


POSITION_KINDS = frozenset({NavKind.WAYPOINT, NavKind.LOITER_UNLIM, NavKind.LOITER_TIME, NavKind.LAND, NavKind.TAKEOFF})


class SpeedKind(enum.IntEnum):
    """DO_CHANGE_SPEED param1."""

    AIRSPEED = 0
    GROUNDSPEED = 1
    CLIMB = 2
    DESCENT = 3


SPEED_DEFAULT = -2.0  # DO_CHANGE_SPEED param2: back to the vehicle's default
SPEED_UNCHANGED = -1.0


class MissionState(enum.IntEnum):
    """MISSION_CURRENT.mission_state (MAVLink's MISSION_STATE)."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


@dataclass(frozen=True)
class NavItem:
    """One mission item in the vehicle's local ENU frame. A NaN position component means "where the
    vehicle is when the item starts"."""

    kind: NavKind
    pos_enu_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    hold_s: float = 0.0
    acceptance_m: float = math.nan  # NaN: NAV_ACC_RAD
    yaw_rad: float = math.nan  # ENU; NaN: face where the vehicle flies
    speed_kind: SpeedKind = SpeedKind.GROUNDSPEED
    speed_m_s: float = SPEED_UNCHANGED
    autocontinue: bool = True


def corner_speed_m_s(leg_in: Array, leg_out: Array, radius_m: float, acc_m_s2: float) -> float:
    """The speed that turns from one leg onto the next with acc_m_s2 on the circle that touches both
    legs radius_m from the corner: sqrt(a r / tan(turn / 2)); 0 for a turn back."""
    n_in, n_out = float(np.linalg.norm(leg_in)), float(np.linalg.norm(leg_out))
    if n_in < 1e-6 or n_out < 1e-6:
        return 0.0
    turn = math.acos(min(max(float(np.dot(leg_in, leg_out)) / (n_in * n_out), -1.0), 1.0))
    half = math.tan(turn / 2.0)
    if turn > math.radians(170.0):
        return 0.0
    return math.inf if half < 1e-6 else math.sqrt(acc_m_s2 * radius_m / half)


class Missions:
    """The uploaded missions of n vehicles and where each is in its own."""

    def __init__(self, n: int) -> None:
        self.plans: list[tuple[NavItem, ...]] = [() for _ in range(n)]
        self.count = np.zeros(n, dtype=np.int64)
        self.seq = np.zeros(n, dtype=np.int64)  # the current item
        self.reached_seq = np.full(n, -1, dtype=np.int64)  # the last item reached
        self.started = np.zeros(n, dtype=bool)
        self.finished = np.zeros(n, dtype=bool)
        # the current item, resolved when it starts
        self.kind = np.zeros(n, dtype=np.int64)
        self.goal = np.zeros((n, 3))
        self.hold_s = np.zeros(n)
        self.radius_m = np.zeros(n)
        self.v_final_m_s = np.zeros(n)
        self.yaw_rad = np.full(n, np.nan)
        self.autocontinue = np.ones(n, dtype=bool)
        self.reached_at_s = np.full(n, np.nan)
        self.settled_since_s = np.full(n, np.nan)
        self.climb_first = np.zeros(n, dtype=bool)  # started on the ground: straight up first
        self.climb_goal = np.zeros((n, 3))
        self.landing = np.zeros(n, dtype=bool)  # a land item, descending
        # DO_CHANGE_SPEED for the rest of the mission (NaN: the parameter)
        self.speed_h_m_s = np.full(n, np.nan)
        self.speed_up_m_s = np.full(n, np.nan)
        self.speed_dn_m_s = np.full(n, np.nan)
        # what the MAVLink side reports, drained by it
        self.reached_events: list[tuple[int, int]] = []
        self.rtl_requests: list[int] = []

    # --- what the MAVLink side changes -------------------------------------------------------------

    def load(self, i: int, items: Sequence[NavItem], current: int = 0) -> None:
        """A new mission for vehicle i (empty: none), starting at item ``current``."""
        self.plans[i] = tuple(items)
        self.count[i] = len(items)
        self.seq[i] = min(max(current, 0), max(len(items) - 1, 0))
        self.reached_seq[i] = -1
        self.started[i] = self.finished[i] = False
        self.speed_h_m_s[i] = self.speed_up_m_s[i] = self.speed_dn_m_s[i] = np.nan
        self.reached_at_s[i] = np.nan

    def set_current(self, i: int, seq: int) -> bool:
        if not 0 <= seq < self.count[i]:
            return False
        self.seq[i] = seq
        self.finished[i] = False
        self.reached_at_s[i] = np.nan
        return True

    def change_speed(self, i: int, kind: SpeedKind, speed_m_s: float) -> bool:
        """DO_CHANGE_SPEED for vehicle i's mission; False if the values make no sense."""
        if not math.isfinite(speed_m_s) or (speed_m_s <= 0.0 and speed_m_s not in (SPEED_DEFAULT, SPEED_UNCHANGED)):
            return False
        if speed_m_s == SPEED_UNCHANGED:
            return True
        value = np.nan if speed_m_s == SPEED_DEFAULT else speed_m_s
        target = {SpeedKind.CLIMB: self.speed_up_m_s, SpeedKind.DESCENT: self.speed_dn_m_s}.get(kind, self.speed_h_m_s)
        target[i] = value
        return True

    # --- flying ----------------------------------------------------------------------------------------

    def begin(self, i: int, t_s: float, ref_pos: Array, on_ground: bool, s: Mapping[str, float]) -> None:
        """Vehicle i enters Mission mode (or its mission changed while it flies it)."""
        if self.finished[i]:
            self.seq[i] = 0
            self.finished[i] = False
            self.speed_h_m_s[i] = self.speed_up_m_s[i] = self.speed_dn_m_s[i] = np.nan
        self.started[i] = True
        self._start_item(i, int(self.seq[i]), t_s, ref_pos, on_ground, s)

    def update(self, t_s: float, rows: NDArray[np.intp], pos_m: Array, ref: Array, on_ground: NDArray[np.bool_], goals: Goals, s: Mapping[str, float]) -> None:
        """One period of the vehicles ``rows`` flying their missions: items reached, the next ones
        started (rare, one vehicle at a time), and their goals written."""
        busy = rows[~self.finished[rows]]
        if busy.size:
            self._progress(t_s, busy, pos_m, ref, on_ground, s)
        goal = self.goal[rows].copy()
        climb = self.climb_first[rows]
        goal[climb] = self.climb_goal[rows[climb]]
        kind = self.kind[rows]
        landing = self.landing[rows] & (kind == NavKind.LAND)
        goal[landing, 2] = LAND_THROUGH_M
        finished = self.finished[rows]
        yaw = np.where(climb | landing | finished, np.nan, self.yaw_rad[rows])
        goals.point(rows, goal, ref, yaw)
        goals.yaw_rad[rows[climb | landing]] = np.nan
        goals.v_final_m_s[rows] = np.where(climb | finished, 0.0, self.v_final_m_s[rows])
        cruise = np.where(np.isnan(self.speed_h_m_s[rows]), s["MPC_XY_CRUISE"], self.speed_h_m_s[rows])
        goals.speed_h_m_s[rows] = np.minimum(cruise, s["MPC_XY_VEL_MAX"])
        up = np.where(np.isnan(self.speed_up_m_s[rows]), s["MPC_Z_V_AUTO_UP"], self.speed_up_m_s[rows])
        takeoff = climb | (kind == NavKind.TAKEOFF)
        goals.speed_up_m_s[rows] = np.minimum(np.where(takeoff, s["MPC_TKO_SPEED"], up), s["MPC_Z_VEL_MAX_UP"])
        dn = np.where(np.isnan(self.speed_dn_m_s[rows]), s["MPC_Z_V_AUTO_DN"], self.speed_dn_m_s[rows])
        goals.speed_dn_m_s[rows] = np.minimum(np.where(landing, land_speed_m_s(pos_m[rows, 2], s), dn), s["MPC_Z_VEL_MAX_DN"])

    def state(self, in_mission: NDArray[np.bool_]) -> NDArray[np.int64]:
        """MISSION_CURRENT.mission_state of every vehicle."""
        out = np.where(in_mission, int(MissionState.ACTIVE), int(MissionState.PAUSED))
        out = np.where(self.started, out, int(MissionState.NOT_STARTED))
        out = np.where(self.finished, int(MissionState.COMPLETE), out)
        return np.where(self.count == 0, int(MissionState.NO_MISSION), out)

    def _progress(self, t_s: float, rows: NDArray[np.intp], pos_m: Array, ref: Array, on_ground: NDArray[np.bool_], s: Mapping[str, float]) -> None:
        kind = self.kind[rows]
        pos = pos_m[rows]
        alt_rad = s["NAV_MC_ALT_RAD"]
        climb = self.climb_first[rows]
        up_done = climb & (np.abs(pos[:, 2] - self.climb_goal[rows, 2]) < alt_rad)
        self.climb_first[rows[up_done]] = False
        goal = self.goal[rows]
        land = kind == NavKind.LAND
        over = land & ~self.landing[rows] & (np.hypot(pos[:, 0] - goal[:, 0], pos[:, 1] - goal[:, 1]) < self.radius_m[rows])
        self.landing[rows[over]] = True
        near = arrived(pos, goal, self.radius_m[rows], alt_rad)
        at_rest, self.settled_since_s[rows] = settled(ref[rows], goal, self.settled_since_s[rows], t_s)
        ok = np.where(kind == NavKind.TAKEOFF, np.abs(pos[:, 2] - goal[:, 2]) < alt_rad, near) | at_rest
        ok = np.where(land, self.landing[rows] & on_ground[rows], ok & ~self.climb_first[rows])
        newly = ok & np.isnan(self.reached_at_s[rows])
        self.reached_at_s[rows[newly]] = t_s
        reached_at = self.reached_at_s[rows]
        done = ~np.isnan(reached_at) & (t_s - reached_at >= self.hold_s[rows]) & self.autocontinue[rows] & (kind != NavKind.LOITER_UNLIM)
        for i in rows[done].tolist():  # an item done: rare
            self._advance(i, t_s, ref[i, 0:3], bool(on_ground[i]), s)

    def _advance(self, i: int, t_s: float, ref_pos: Array, on_ground: bool, s: Mapping[str, float]) -> None:
        self._reached(i)
        self._start_item(i, int(self.seq[i]) + 1, t_s, ref_pos, on_ground, s)

    def _reached(self, i: int) -> None:
        self.reached_seq[i] = self.seq[i]
        self.reached_events.append((i, int(self.seq[i])))

    def _start_item(self, i: int, seq: int, t_s: float, ref_pos: Array, on_ground: bool, s: Mapping[str, float]) -> None:
        """Make item seq (or the first position item from it on) vehicle i's current one."""
        plan = self.plans[i]
        while seq < len(plan):
            item = plan[seq]
            self.seq[i] = seq
            if item.kind is NavKind.CHANGE_SPEED:
                self.change_speed(i, item.speed_kind, item.speed_m_s)
                self._reached(i)
                seq += 1
                continue
            if item.kind is NavKind.RETURN_TO_LAUNCH:
                self._reached(i)
                self.finished[i] = True
                self.rtl_requests.append(i)
                return
            self._resolve(i, item, seq, t_s, ref_pos, on_ground, s)
            return
        self.seq[i] = max(len(plan) - 1, 0)
        self.finished[i] = True

    def _resolve(self, i: int, item: NavItem, seq: int, t_s: float, ref_pos: Array, on_ground: bool, s: Mapping[str, float]) -> None:
        pos = np.array(item.pos_enu_m)
        goal = np.where(np.isnan(pos), ref_pos, pos)
        kind = item.kind
        self.kind[i] = int(kind)
        self.hold_s[i] = max(item.hold_s, 0.0) if math.isfinite(item.hold_s) else 0.0
        self.radius_m[i] = item.acceptance_m if math.isfinite(item.acceptance_m) and item.acceptance_m > 0 else s["NAV_ACC_RAD"]
        self.yaw_rad[i] = item.yaw_rad
        self.autocontinue[i] = item.autocontinue
        self.reached_at_s[i] = np.nan
        self.settled_since_s[i] = np.nan
        self.landing[i] = False
        self.v_final_m_s[i] = 0.0
        if kind is NavKind.TAKEOFF:
            goal[:2] = ref_pos[:2]
            goal[2] = pos[2] if math.isfinite(pos[2]) else s["MIS_TAKEOFF_ALT"]
        elif kind is NavKind.LAND:
            goal[2] = ref_pos[2]  # over the point at the current altitude first
            self.landing[i] = bool(np.isnan(pos[:2]).all()) or on_ground
        elif kind is NavKind.DELAY:
            goal = ref_pos.copy()
            self.reached_at_s[i] = t_s
        elif kind is NavKind.WAYPOINT and self.hold_s[i] == 0.0 and item.autocontinue:
            self.v_final_m_s[i] = self._fly_through_speed(i, seq, goal, ref_pos, s)
        self.goal[i] = goal
        self.climb_first[i] = on_ground and kind not in (NavKind.TAKEOFF, NavKind.LAND)
        if self.climb_first[i]:
            self.climb_goal[i] = (ref_pos[0], ref_pos[1], max(s["MIS_TAKEOFF_ALT"], goal[2]))

    def _fly_through_speed(self, i: int, seq: int, goal: Array, ref_pos: Array, s: Mapping[str, float]) -> float:
        """The speed at waypoint seq towards the next one, if the next position item is a waypoint."""
        for nxt in self.plans[i][seq + 1 :]:
            if nxt.kind is NavKind.CHANGE_SPEED:
                continue
            if nxt.kind not in (NavKind.WAYPOINT, NavKind.LOITER_TIME, NavKind.LOITER_UNLIM) or np.isnan(nxt.pos_enu_m).any():
                return 0.0
            # half the acceleration limit for the turn: the jerk limit makes the reference take a while to build it
            v = corner_speed_m_s(goal[:2] - ref_pos[:2], np.array(nxt.pos_enu_m[:2]) - goal[:2], float(self.radius_m[i]), 0.5 * s["MPC_ACC_HOR"])
            return min(v, s["MPC_XY_VEL_MAX"])
        return 0.0
