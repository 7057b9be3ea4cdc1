"""The rest of a vehicle's mission as the setpoints it will be given: a PX4-like reference trajectory.

A vehicle flying its mission (PX4's Mission mode, ArduPilot's Auto) will be sent no setpoints from
outside: its own navigator turns the remaining items into a reference. :func:`mission_reference`
predicts that reference as PX4's multicopter navigator flies it, with the vehicle's own parameters
(read by the bridge, :mod:`service.bridge.params`; PX4's defaults, :data:`MISSION_DEFAULTS`, otherwise):

- from where the vehicle is, each position item in turn along a straight leg; horizontally at most
  ``MPC_XY_CRUISE`` (or what a DO_CHANGE_SPEED item said), vertically at most ``MPC_Z_V_AUTO_UP`` /
  ``_DN``, the leg's speed the largest that keeps both;
- speeds change at ``MPC_ACC_HOR`` (trapezoidal: no jerk limit); a waypoint without hold time
  followed by another is flown through at the speed that turns onto the next leg at half of
  ``MPC_ACC_HOR`` on a circle touching both legs an acceptance radius (param2, else ``NAV_ACC_RAD``) from the corner,
  ``sqrt(a r / tan(turn / 2))``; every other item is stopped at, and its hold time (param1) waited;
- a takeoff climbs straight up at ``MPC_TKO_SPEED``; a land item flies over its point and descends at
  ``MPC_Z_V_AUTO_DN``, at ``MPC_LAND_SPEED`` in its last 5 m; after the last item (or a land, or an
  item it cannot place) the reference holds.

It is not PX4's jerk-limited smoother: corners are flown as points (PX4 cuts them within the
acceptance radius) and speed changes are instantaneous in acceleration. The forecast's interval for
the ``mission`` intent source covers what this misses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.missions import MissionItem
from sim.fleet.px4 import PX4_DEFAULTS

# PX4's defaults of what the prediction reads (sim.fleet.px4 copies PX4's; the fleet flies with them)
MISSION_DEFAULTS: dict[str, float] = {
    k: PX4_DEFAULTS.get(k, v)
    for k, v in {
        "MPC_XY_CRUISE": 5.0,
        "MPC_ACC_HOR": 3.0,
        "MPC_Z_V_AUTO_UP": 3.0,
        "MPC_Z_V_AUTO_DN": 1.5,
        "MPC_TKO_SPEED": 1.5,
        "MPC_LAND_SPEED": 0.7,
        "MIS_TAKEOFF_ALT": 2.5,
        "NAV_ACC_RAD": 10.0,
    }.items()
}
SAMPLE_S = 0.5  # the reference is sampled this often (a plan for the forecast, straight between samples)
LAND_SLOW_M = 5.0  # the last metres of a landing at MPC_LAND_SPEED


def mission_params(answered: Mapping[str, float]) -> dict[str, float]:
    """The parameters the prediction uses: the vehicle's own where it answered, PX4's defaults otherwise."""
    return {**MISSION_DEFAULTS, **{k: v for k, v in answered.items() if math.isfinite(v) and v > 0}}


def _trapezoid(length_m: float, v_in: float, v_out: float, v_max: float, acc: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(times, distances) of a leg flown from v_in to v_out, at most v_max, accelerating at acc:
    the knots of a piecewise-constant-acceleration profile, (K,) each, starting at (0, 0)."""
    v_in, v_out = min(v_in, v_max), min(v_out, v_max)
    # the peak speed reachable: accelerate from v_in and brake to v_out within the length
    v_peak = min(v_max, math.sqrt(max((2 * acc * length_m + v_in**2 + v_out**2) / 2.0, 0.0)))
    if v_peak < max(v_in, v_out):  # too short to reach v_out from v_in: accelerate or brake throughout
        v_peak = max(v_in, v_out)
        v_out = min(v_out, math.sqrt(v_in**2 + 2 * acc * length_m))
    d_acc = max(v_peak**2 - v_in**2, 0.0) / (2 * acc)
    d_dec = max(v_peak**2 - v_out**2, 0.0) / (2 * acc)
    d_cruise = max(length_m - d_acc - d_dec, 0.0)
    t_acc = (v_peak - v_in) / acc
    t_cruise = d_cruise / v_peak if v_peak > 0 else 0.0
    t_dec = (v_peak - v_out) / acc
    return np.array([0.0, t_acc, t_acc + t_cruise, t_acc + t_cruise + t_dec]), np.array([0.0, d_acc, d_acc + d_cruise, length_m])


def _distance_at(t: NDArray[np.float64], knots_t: NDArray[np.float64], knots_d: NDArray[np.float64], v_in: float, acc: float) -> NDArray[np.float64]:
    """Distance along a trapezoidal leg at times t (within it): exact on each constant-acceleration piece."""
    out = np.empty_like(t)
    v0 = v_in
    for k in range(3):
        t0, t1 = knots_t[k], knots_t[k + 1]
        seg = (t >= t0) & (t <= t1)
        a = 0.0 if k == 1 else (acc if k == 0 else -acc)
        tau = t[seg] - t0
        out[seg] = knots_d[k] + v0 * tau + 0.5 * a * tau**2
        v0 = v0 + a * (t1 - t0)
    return np.minimum(out, knots_d[-1])


def _corner_speed(leg_in: NDArray[np.float64], leg_out: NDArray[np.float64], radius_m: float, acc: float) -> float:
    n_in, n_out = float(np.linalg.norm(leg_in[:2])), float(np.linalg.norm(leg_out[:2]))
    if n_in < 1e-6 or n_out < 1e-6:
        return 0.0
    turn = math.acos(min(max(float(np.dot(leg_in[:2], leg_out[:2])) / (n_in * n_out), -1.0), 1.0))
    if turn > math.radians(170.0):
        return 0.0
    half = math.tan(turn / 2.0)
    return math.inf if half < 1e-6 else math.sqrt(acc * radius_m / half)


def mission_reference(
    pos_now_m: NDArray[np.float64],
    speed_now_m_s: float,
    items: Sequence[MissionItem],
    items_enu_m: NDArray[np.float64],
    current_seq: int,
    params: Mapping[str, float],
    horizon_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The reference over the next ``horizon_s`` from the vehicle's position: (times from now (P,),
    positions (P, 3) shared ENU), or None if no item from ``current_seq`` on can be placed."""
    s = params
    cruise = s["MPC_XY_CRUISE"]
    acc = s["MPC_ACC_HOR"]
    # the legs: (target, speed limit along the leg, hold after, stop at it, item kind)
    targets: list[tuple[NDArray[np.float64], float, float, bool]] = []
    radii: dict[int, float] = {}  # target index -> acceptance radius, where the item gives one
    here = np.asarray(pos_now_m, dtype=float)
    prev = here
    for it in items[: max(current_seq, 0)]:  # a speed change already flown past still holds
        if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0 and int(it.param1) in (0, 1):
            cruise = float(it.param2)
    for k in range(max(current_seq, 0), len(items)):
        it, p = items[k], items_enu_m[k]
        if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if it.param2 > 0 and int(it.param1) in (0, 1):
                cruise = float(it.param2)
            continue
        if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = p[2] if np.isfinite(p[2]) else prev[2] + s["MIS_TAKEOFF_ALT"]
            goal = np.array([prev[0], prev[1], max(alt, prev[2])])
            targets.append((goal, s["MPC_TKO_SPEED"], 0.0, True))
            prev = goal
            continue
        if it.command == mavlink.MAV_CMD_NAV_LAND:
            over = np.array([p[0], p[1], prev[2]]) if np.all(np.isfinite(p[:2])) else prev.copy()
            targets.append((over, cruise, 0.0, True))
            ground = p[2] if np.isfinite(p[2]) else prev[2] - 1e3  # unknown ground: descends for the horizon
            slow = max(ground + LAND_SLOW_M, ground)
            if over[2] > slow:
                targets.append((np.array([over[0], over[1], slow]), s["MPC_Z_V_AUTO_DN"], 0.0, True))
            targets.append((np.array([over[0], over[1], ground]), s["MPC_LAND_SPEED"], math.inf, True))
            break
        if it.command not in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LOITER_UNLIM):
            continue  # other DO items change nothing here; RTL and the like end the prediction below
        if not np.all(np.isfinite(p)):
            break
        hold = math.inf if it.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM else max(float(it.param1), 0.0) if math.isfinite(it.param1) else 0.0
        if it.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(it.param2) and it.param2 > 0:
            radii[len(targets)] = float(it.param2)  # its own acceptance radius
        targets.append((p.copy(), cruise, hold, hold > 0))
        prev = p
    if not targets:
        return None
    # speeds at the end of each leg: through a waypoint without hold, onto the next leg
    points = [here] + [t[0] for t in targets]
    ends = []
    for j, (_goal, v_max, _hold, stop) in enumerate(targets):
        if stop or j + 1 >= len(targets):
            ends.append(0.0)
            continue
        leg_in, leg_out = points[j + 1] - points[j], points[j + 2] - points[j + 1]
        ends.append(min(_corner_speed(leg_in, leg_out, radii.get(j, s["NAV_ACC_RAD"]), acc / 2.0), v_max, targets[j + 1][1]))
    times, positions = [np.zeros(1)], [here[None]]
    t0, v_in = 0.0, min(max(speed_now_m_s, 0.0), cruise)
    for j, (goal, v_max, hold, _stop) in enumerate(targets):
        start = points[j]
        d = goal - start
        length = float(np.linalg.norm(d))
        if length > 1e-6:
            # the leg's speed: horizontal at most v_max, vertical at most the auto climb / descent rate
            horiz = float(np.linalg.norm(d[:2])) / length
            vert = abs(float(d[2])) / length
            v_z = s["MPC_Z_V_AUTO_UP"] if d[2] > 0 else s["MPC_Z_V_AUTO_DN"]
            if horiz < 1e-9:  # straight up or down: the item's own vertical speed (takeoff, landing) within the auto rate
                v_z = min(v_z, v_max)
            v_leg = min(v_max / horiz if horiz > 1e-9 else math.inf, v_z / vert if vert > 1e-9 else math.inf)
            kt, kd = _trapezoid(length, v_in, ends[j], v_leg, acc)
            tt = np.arange(SAMPLE_S - (t0 % SAMPLE_S), kt[-1] + 1e-9, SAMPLE_S)
            tt = np.append(tt, kt[-1])
            dist = _distance_at(tt, kt, kd, min(v_in, v_leg), acc)
            times.append(t0 + tt)
            positions.append(start + (dist / length)[:, None] * d[None])
            t0 += float(kt[-1])
        if t0 >= horizon_s:
            break
        if hold > 0:
            dwell = min(hold, horizon_s - t0 + SAMPLE_S)
            times.append(np.array([t0 + dwell]))
            positions.append(goal[None])
            t0 += dwell
            if t0 >= horizon_s:
                break
        v_in = ends[j]
    t = np.concatenate(times)
    pos = np.vstack(positions)
    if t[-1] < horizon_s:  # holds at the last point
        t = np.append(t, horizon_s + SAMPLE_S)
        pos = np.vstack([pos, pos[-1]])
    keep = np.concatenate([[True], np.diff(t) > 1e-9])
    return t[keep], pos[keep]
