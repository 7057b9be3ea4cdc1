"""Which values of a live vehicle can be trusted: its current state (:func:`check_vehicle`), its
forecast input (:func:`check_input`) and its forecast (:func:`check_forecast`), each against
:class:`LiveLimits`. A check answers why a vehicle cannot be forecast, or None; a vehicle with a
reason is :attr:`VehicleState.INVALID`. The bridge's own verdict
(:attr:`~service.bridge.view.VehicleInfo.invalid_reason`) is taken as it is; these checks do not
trust the bridge to have checked."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import VehicleInfo
from service.forecast import Forecast, ForecastInput


class VehicleState(enum.Enum):
    """Whether the live cycle can forecast a vehicle."""

    OK = "ok"
    INVALID = "invalid"  # its data cannot be forecast: see the reason
    NO_POSITION = "no_position"  # nothing trusted places it yet (no GPS fix, no origin): see VehicleInfo.position_reason


@dataclass(frozen=True)
class LiveLimits:
    """What a live vehicle's values may be (shared ENU frame): beyond them it is INVALID, not forecast.

    Horizontal positions within ``max_range_m`` of the frame's origin, heights in [min_z_m, max_z_m]
    (ENU up, from the reference altitude), velocities, setpoint velocities and wind up to
    ``max_speed_m_s``; a forecast must stay within the same box and move no faster than
    ``max_speed_m_s`` from the vehicle's last position (plus ``FORECAST_SLACK_M``)."""

    max_range_m: float = 1_000_000.0
    min_z_m: float = -1_000.0
    max_z_m: float = 20_000.0
    max_speed_m_s: float = 150.0


FORECAST_SLACK_M = 100.0  # a forecast may be this far beyond max_speed_m_s * lead time (the model's start-up)
MAX_ABS_YAW_RAD = 1_000.0  # yaw setpoints beyond this are not angles


def _points_problem(name: str, pts: NDArray[np.float64], limits: LiveLimits) -> str | None:
    """Why positions (K, 3) are not plausible, or None."""
    if not np.all(np.isfinite(pts)):
        return f"{name}: non-finite value"
    if pts.size and float(np.max(np.hypot(pts[..., 0], pts[..., 1]))) > limits.max_range_m:
        return f"{name}: farther than {limits.max_range_m:g} m from the reference"
    if pts.size and (float(pts[..., 2].min()) < limits.min_z_m or float(pts[..., 2].max()) > limits.max_z_m):
        return f"{name}: height outside [{limits.min_z_m:g}, {limits.max_z_m:g}] m"
    return None


def _speed_problem(name: str, vel: NDArray[np.float64], limits: LiveLimits) -> str | None:
    if not np.all(np.isfinite(vel)):
        return f"{name}: non-finite value"
    if vel.size and float(np.max(np.linalg.norm(vel.reshape(-1, 3), axis=1))) > limits.max_speed_m_s:
        return f"{name}: faster than {limits.max_speed_m_s:g} m/s"
    return None


def check_vehicle(v: VehicleInfo, limits: LiveLimits) -> str | None:
    """Why a vehicle's current state cannot be trusted (the bridge's reason first), or None."""
    if v.invalid_reason is not None:
        return v.invalid_reason
    if v.position_enu_m is not None and (why := _points_problem("position_enu_m", np.asarray(v.position_enu_m, dtype=float)[None], limits)):
        return why
    if v.setpoint_enu_m is not None:  # NaN: a component not given (type mask); infinities and far values are not
        sp = np.asarray(v.setpoint_enu_m, dtype=float)
        if (why := _points_problem("setpoint_enu_m", np.where(np.isnan(sp), 0.0, sp)[None], limits)) is not None:
            return why
    for name, vec in (("velocity_enu_m_s", v.velocity_enu_m_s), ("setpoint_velocity_enu_m_s", v.setpoint_velocity_enu_m_s), ("wind_enu_m_s", v.wind_enu_m_s)):
        if vec is not None:
            arr = np.asarray(vec, dtype=float)
            if name == "setpoint_velocity_enu_m_s":
                arr = np.where(np.isnan(arr), 0.0, arr)
            if (why := _speed_problem(name, arr, limits)) is not None:
                return why
    if v.setpoint_yaw_rad is not None and math.isinf(v.setpoint_yaw_rad):
        return "setpoint_yaw_rad: non-finite value"
    return None


def check_input(inp: ForecastInput, limits: LiveLimits) -> str | None:
    """Why a live vehicle's forecast input is not plausible, or None."""
    if not np.all(np.isfinite(inp.t_s)):
        return "history t_s: non-finite value"
    for name, pts in (("history position", inp.pos_m), ("history setpoint", inp.setpoint_m), ("plan", inp.plan_m)):
        if pts is not None and (why := _points_problem(name, pts, limits)) is not None:
            return why
    for name, vel in (("history wind", inp.wind_m_s), ("setpoint velocity", inp.setpoint_vel_m_s)):
        if vel is not None and (why := _speed_problem(name, vel, limits)) is not None:
            return why
    for name, yaw in (("history yaw setpoint", inp.yaw_sp_rad), ("plan yaw", inp.plan_yaw_rad)):
        if yaw is not None and not (np.all(np.isfinite(yaw)) and float(np.max(np.abs(yaw), initial=0.0)) <= MAX_ABS_YAW_RAD):
            return f"{name}: non-finite or beyond {MAX_ABS_YAW_RAD:g} rad"
    return None


def check_forecast(fc: Forecast, inp: ForecastInput, limits: LiveLimits) -> str | None:
    """Why a forecast is not to be served (non-finite, outside the limits, faster than max_speed_m_s), or None."""
    if fc.t_s.ndim != 1 or fc.pos_m.shape != (fc.t_s.size, 3) or not np.all(np.isfinite(fc.t_s)):
        return "forecast: malformed times or positions"
    if (why := _points_problem("forecast", fc.pos_m, limits)) is not None:
        return why
    if not np.all(np.isfinite(fc.setpoint_m)):
        return "forecast: non-finite setpoints"
    if fc.t_s.size:
        lead = fc.t_s - float(inp.t_s[-1])
        moved = np.linalg.norm(fc.pos_m - inp.pos_m[-1], axis=1)
        if np.any(moved > limits.max_speed_m_s * np.maximum(lead, 0.0) + FORECAST_SLACK_M):
            return f"forecast: moves faster than {limits.max_speed_m_s:g} m/s"
    return None
