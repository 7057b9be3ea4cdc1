"""The reference of the auto modes: jerk-limited, batched over vehicles (numpy; no loop over vehicles).

Missions, Return, Hold / reposition and position mode (:mod:`sim.fleet.auto`) give each vehicle a
goal: a point (with the horizontal speed it may have when it gets there), or a velocity. Every
0.01 s period :meth:`ReferenceGenerator.step` moves each vehicle's reference (position, velocity,
acceleration; local ENU) towards its goal within PX4's limits: speed (``MPC_XY_CRUISE`` or what the
mission asks, climb and descent rates), acceleration (``MPC_ACC_HOR``, ``MPC_ACC_UP_MAX``,
``MPC_ACC_DOWN_MAX``) and jerk (``MPC_JERK_AUTO``). It is not PX4's algorithm (PX4 runs a
jerk-limited smoother per axis behind its waypoint logic); what it does:

- **Axes.** Horizontally a point is approached along a *leg axis* and across it: the leg starts at
  the previous goal if the reference is near it (a waypoint flown through: the line between the
  waypoints), else where the reference is, so the reference flies the straight line to the goal, and a
  velocity left over from the previous leg is taken out across the axis. Vertically the goal altitude
  is approached on its own axis, at the climb rate going up and the descent rate going down, with the
  smaller of the two acceleration limits (so that braking a climb, an acceleration downwards, stays
  within the downward limit too).
- **Per axis** the law picks the acceleration to head for: the one that brings the speed fastest to
  its target without overshooting it (sqrt(2 j |gap|), where the gap counts the speed the current
  acceleration still adds while it ramps to zero at the jerk limit). The target is the speed limit
  towards the goal, but no more than a jerk-limited stop from zero acceleration allows over the
  distance left (the goal speed at the goal). If one period of heading there would leave the
  reference unable to stop at the goal (or slow to the goal speed) within the remaining distance, the
  axis brakes with the full acceleration limit instead. The stopping distance is exact for a
  jerk-limited stop (acceleration ramped to a peak, held, ramped back to zero), so the reference
  arrives without overshoot, in about the time-optimal time.
- **Sharing the horizontal limit.** The cross axis takes what it needs first (a corner's leftover
  velocity is taken out before the reference speeds up along the new leg); the leg axis speeds up
  within what is left, but when it must brake it gets the whole limit and the cross axis waits. A
  velocity goal (position mode) is one law on the velocity vector: the error's direction, the
  time-optimal size.
- **Limits as norms.** The acceleration moves towards the one wanted by at most the jerk limit times
  the period (a vector norm), and the acceleration and speed vectors are clipped to their limits (the
  projection onto a ball never increases the change of a vector that was inside it, so the clip keeps
  the jerk within its limit); vertically the same per axis. So speed, acceleration and jerk never
  exceed their limits, whatever the geometry.
- **Arrival.** Within 0.1 mm of a goal point with a goal speed of zero, nearly at rest, the
  reference is set onto it and stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.frames import wrap_angle_array_rad

EPS = 1e-9
NO_GOAL_M = 1e12  # the distance "to the goal" on an axis that has a velocity goal instead
ARRIVED_M = 1e-4  # a reference this close to its goal point, nearly at rest, is put onto it
ARRIVED_M_S = 1e-3
NEW_GOAL_M = 1e-3  # a goal that moved by more than this horizontally starts a new leg
LEG_FROM_PREVIOUS_M = 15.0  # a new leg starts at the previous goal if the reference is this close to it

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Limits:
    """The limits of the vehicles in one :meth:`ReferenceGenerator.step` call, each (k,)."""

    speed_h_m_s: Array
    acc_h_m_s2: Array
    jerk_m_s3: Array
    speed_up_m_s: Array
    speed_dn_m_s: Array
    acc_up_m_s2: Array
    acc_dn_m_s2: Array


def stop_distance_m(speed: Array, acc: Array, v_final: Array, a_max: Array, j_max: Array) -> Array:
    """Distance a 1-D reference moving at ``speed`` (towards the goal, m/s) with acceleration ``acc``
    needs to slow to ``v_final`` and end with zero acceleration, braking as hard as the limits allow:
    the acceleration ramps at ``j_max`` to a peak deceleration (at most ``a_max``), holds it, and ramps
    back to zero as the speed reaches ``v_final``. Elementwise."""
    w = speed - v_final  # speed to lose
    acc2 = acc * acc
    brake = 2.0 * j_max * w + acc * np.abs(acc) > 0.0  # the current acceleration, released, would not do it
    peak = np.where(brake, np.minimum(a_max, np.sqrt(np.maximum(j_max * w + 0.5 * acc2, 0.0))), 0.0)
    t1 = np.maximum(np.where(brake, acc + peak, acc), 0.0) / j_max  # acc -> -peak (or acc -> 0)
    t2 = np.maximum(w + (0.5 * acc2 - peak * peak) / j_max, 0.0) / np.maximum(peak, EPS) * brake
    t3 = peak / j_max  # -peak -> 0
    w1 = w + (acc - 0.5 * j_max * t1) * t1
    w2 = w1 - peak * t2
    d = t1 * (w + t1 * (0.5 * acc - j_max * t1 / 6.0)) + t2 * (w1 - 0.5 * peak * t2) + t3 * (w2 + t3 * (j_max * t3 / 6.0 - 0.5 * peak))
    return d + v_final * (t1 + t2 + t3)  # relative to a frame moving at v_final, plus its travel


def _reach_m_s(dist: Array, v_final: Array, a_max: Array, j_max: Array) -> Array:
    """The highest speed from which a jerk-limited stop (from zero acceleration) still slows to
    ``v_final`` within ``dist`` (>= 0): the inverse of :func:`stop_distance_m` at zero acceleration."""
    k = a_max * a_max / j_max
    return 0.5 * (np.sqrt(k * k + 4.0 * (2.0 * a_max * dist + v_final * (v_final + k))) - k)


def _wanted_acc(
    dist: Array, speed: Array, acc: Array, v_final: Array, v_target: Array, a_max: Array, a_speed_up: Array, j_max: Array, dt: float
) -> tuple[Array, Array]:
    """The acceleration one axis should head for this period, and whether it must brake (elementwise).
    ``dist`` to the goal along the axis (signed; NO_GOAL_M: no goal point), ``speed`` and ``acc`` along
    it; ``v_target`` is the speed limit towards the goal or, without a goal point, the velocity.

    Towards the target speed (no faster than a stop at the goal allows, :func:`_reach_m_s`) it is the
    time-optimal sqrt(2 j |gap|) with ``gap`` the target less the speed the current acceleration still
    adds while it ramps to zero (linear, |gap| / (2 dt), for the last bit, so that a reference at its
    speed does not chatter), within ``a_speed_up`` (<= ``a_max``). If one period of heading there would
    leave the reference unable to stop at the goal (or slow to ``v_final``) in the distance left, it is
    full braking (``a_max``) instead."""
    sign = np.where(dist < 0.0, -1.0, 1.0)  # past the goal: mirror the axis (the goal speed no longer applies)
    dist, speed, acc = dist * sign, speed * sign, acc * sign
    v_final = v_final * (sign > 0.0)
    goal = dist < NO_GOAL_M
    v_target = np.where(goal, np.minimum(v_target, _reach_m_s(np.minimum(dist, NO_GOAL_M), v_final, a_max, j_max)), v_target)
    gap = v_target - (speed + acc * np.abs(acc) / (2.0 * j_max))
    size = np.abs(gap)
    wanted = np.copysign(np.minimum(np.minimum(np.sqrt(2.0 * j_max * size), size / (2.0 * dt)), a_speed_up), gap)
    acc1 = acc + np.minimum(np.maximum(wanted - acc, -j_max * dt), j_max * dt)
    speed1 = speed + acc1 * dt
    late = goal & (stop_distance_m(speed1, acc1, v_final, a_max, j_max) > dist - 0.5 * (speed + speed1) * dt)
    return sign * np.where(late, -a_max, wanted), late


def _clip_norm(x: Array, y: Array, limit: Array) -> tuple[Array, Array]:
    scale = np.minimum(1.0, limit / np.maximum(np.hypot(x, y), EPS))
    return x * scale, y * scale


class ReferenceGenerator:
    """The jerk-limited reference of n vehicles; it keeps each vehicle's horizontal leg axis."""

    def __init__(self, n: int) -> None:
        self._axis = np.tile([1.0, 0.0], (n, 1))  # leg axis (unit, ENU horizontal)
        self._goal_xy = np.full((n, 2), np.nan)  # the goal the axis belongs to

    def step(
        self,
        rows: NDArray[np.intp],
        ref: Array,
        goal_m: Array,
        vel_goal_m_s: Array,
        velocity_mode: NDArray[np.bool_],
        v_final_m_s: Array,
        lim: Limits,
        dt: float,
    ) -> Array:
        """One period for the vehicles ``rows`` (k,): their references ``ref`` (k, >= 9: position,
        velocity, acceleration, ENU) move towards ``goal_m`` (k, 3), or follow ``vel_goal_m_s`` (k, 3)
        where ``velocity_mode``; ``v_final_m_s`` is the horizontal speed allowed at a goal point.
        Returns the new (k, 9) position, velocity and acceleration."""
        k = len(rows)
        to_goal = goal_m - ref[:, 0:3]
        # leg axes: a new goal point starts a new leg
        new_leg = ~(velocity_mode | (np.abs(goal_m[:, :2] - self._goal_xy[rows]) <= NEW_GOAL_M).all(axis=1))
        if new_leg.any():
            # the leg starts at the previous goal if the reference is near it (a waypoint flown through:
            # the line between the waypoints), else where the reference is
            prev = self._goal_xy[rows]
            near = np.hypot(prev[:, 0] - ref[:, 0], prev[:, 1] - ref[:, 1]) < LEG_FROM_PREVIOUS_M  # False for NaN
            start = np.where(near[:, None], prev, ref[:, 0:2])
            leg = goal_m[:, :2] - start
            d = np.hypot(leg[:, 0], leg[:, 1])
            reset = new_leg & (d > EPS)
            self._axis[rows[reset]] = leg[reset] / d[reset, None]
            self._goal_xy[rows[new_leg]] = goal_m[new_leg, :2]
        if velocity_mode.any():
            self._goal_xy[rows[velocity_mode]] = np.nan
        ux, uy = self._axis[rows, 0], self._axis[rows, 1]
        vel, acc = ref[:, 3:6], ref[:, 6:9]
        vx, vy, ax, ay = vel[:, 0], vel[:, 1], acc[:, 0], acc[:, 1]
        a_h, j_h, v_h = lim.acc_h_m_s2, lim.jerk_m_s3, lim.speed_h_m_s

        # per axis (along the leg towards the goal, across it back onto the leg line, up), the wanted
        # acceleration from its own law (:func:`_wanted_acc`); horizontally within a shared limit:
        # the cross axis first (so that a velocity left over from the last leg is taken out before the
        # reference speeds up along the new one), unless the leg axis must brake, then it gets all of it
        x_al = to_goal[:, 0] * ux + to_goal[:, 1] * uy
        a_cr = ay * ux - ax * uy
        up = np.where(velocity_mode, vel_goal_m_s[:, 2], to_goal[:, 2]) >= 0.0
        a_z = np.minimum(lim.acc_up_m_s2, lim.acc_dn_m_s2)  # one limit for speeding up and braking on the axis
        dist, speed, accel, v_final, v_target, a_max, a_up, j_max = (np.empty((k, 3)) for _ in range(8))
        dist[:, 0] = np.where(velocity_mode, NO_GOAL_M, x_al)
        dist[:, 1] = np.where(velocity_mode, NO_GOAL_M, to_goal[:, 1] * ux - to_goal[:, 0] * uy)
        dist[:, 2] = np.where(velocity_mode, NO_GOAL_M, to_goal[:, 2])
        speed[:, 0], speed[:, 1], speed[:, 2] = vx * ux + vy * uy, vy * ux - vx * uy, vel[:, 2]
        accel[:, 0], accel[:, 1], accel[:, 2] = ax * ux + ay * uy, a_cr, acc[:, 2]
        v_final[:, 0], v_final[:, 1:] = np.minimum(v_final_m_s, v_h), 0.0
        v_target[:, 0] = v_target[:, 1] = v_h
        v_target[:, 2] = np.where(velocity_mode, vel_goal_m_s[:, 2], np.where(up, lim.speed_up_m_s, lim.speed_dn_m_s))
        a_max[:, 0] = a_max[:, 1] = a_up[:, 1] = a_h
        a_max[:, 2] = a_up[:, 2] = a_z
        a_up[:, 0] = np.sqrt(np.maximum(a_h * a_h - a_cr * a_cr, EPS))  # what the cross axis leaves
        j_max[:, 0] = j_max[:, 1] = j_max[:, 2] = j_h
        want, late = _wanted_acc(dist, speed, accel, v_final, v_target, a_max, a_up, j_max, dt)
        want_al, want_cr = want[:, 0], np.where(late[:, 0], 0.0, want[:, 1])
        want_x, want_y = want_al * ux - want_cr * uy, want_al * uy + want_cr * ux
        # a velocity goal: one law on the velocity vector (the error's direction, the time-optimal size)
        a_n = np.hypot(ax, ay)
        gx, gy = vel_goal_m_s[:, 0] - (vx + ax * a_n / (2.0 * j_h)), vel_goal_m_s[:, 1] - (vy + ay * a_n / (2.0 * j_h))
        g_n = np.hypot(gx, gy)
        mag = np.minimum(np.minimum(np.sqrt(2.0 * j_h * g_n), g_n / (2.0 * dt)), a_h) / np.maximum(g_n, EPS)
        want_x, want_y = np.where(velocity_mode, gx * mag, want_x), np.where(velocity_mode, gy * mag, want_y)
        # towards the wanted acceleration at most at the jerk limit: both inside the limit, so the new
        # acceleration is too
        dx, dy = _clip_norm(want_x - ax, want_y - ay, j_h * dt)
        ax1, ay1 = _clip_norm(ax + dx, ay + dy, a_h)
        vx1, vy1 = _clip_norm(vx + ax1 * dt, vy + ay1 * dt, v_h)

        want_z = want[:, 2]
        az1 = acc[:, 2] + np.minimum(np.maximum(want_z - acc[:, 2], -j_h * dt), j_h * dt)
        az1 = np.minimum(np.maximum(az1, -lim.acc_dn_m_s2), lim.acc_up_m_s2)
        vz1 = np.minimum(np.maximum(vel[:, 2] + az1 * dt, -lim.speed_dn_m_s), lim.speed_up_m_s)
        j_lim = j_h
        out = np.empty((k, 9))
        out[:, 3], out[:, 4], out[:, 5] = vx1, vy1, vz1
        out[:, 6], out[:, 7], out[:, 8] = ax1, ay1, az1
        out[:, 0:3] = ref[:, 0:3] + 0.5 * (vel + out[:, 3:6]) * dt
        arrived = (
            ~velocity_mode
            & (v_final_m_s <= 0.0)
            & (np.abs(goal_m - out[:, 0:3]) < ARRIVED_M).all(axis=1)
            & (np.abs(out[:, 3:6]) < ARRIVED_M_S).all(axis=1)
            & (np.abs(acc) < 0.5 * j_lim[:, None] * dt).all(axis=1)  # so that zeroing it stays within the jerk limit
        )
        if arrived.any():
            out[arrived, 0:3] = goal_m[arrived]
            out[arrived, 3:9] = 0.0
        return out


def yaw_step(yaw_rad: Array, yaw_goal_rad: Array, rate_max_rad_s: Array | float, dt: float) -> tuple[Array, Array]:
    """Turn each yaw (ENU) towards its goal (NaN: keep) no faster than ``rate_max_rad_s``; the new
    yaw and the rate flown."""
    err = wrap_angle_array_rad(np.where(np.isnan(yaw_goal_rad), yaw_rad, yaw_goal_rad) - yaw_rad)
    step = np.asarray(rate_max_rad_s) * dt
    turn = np.minimum(np.maximum(err, -step), step)
    return wrap_angle_array_rad(yaw_rad + turn), turn / dt
