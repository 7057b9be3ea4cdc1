"""The live side of the service: declared plans, and the cycle that re-forecasts every live vehicle
from the bridge and checks the forecasts for conflicts, once per ``live_period_s``.

A cycle runs in a worker thread (it is numpy and torch work), so the event loop stays free; the
results are swapped in whole, so a reader sees one cycle's forecasts and conflicts, never a mix.

Vehicles are isolated from each other: a vehicle whose data cannot be forecast (a non-finite or
out-of-range value in its state or history, a declared plan out of range, a forecast that comes out
non-finite or absurd, or any exception while forecasting it) is marked :attr:`VehicleState.INVALID`
with the reason (:attr:`LiveSnapshot.errors`) and left out of the cycle's forecasts; the others are
forecast and checked for conflicts as usual. The bridge's own verdict
(:attr:`~service.bridge.view.VehicleInfo.invalid_reason`) is taken as it is; the checks here do
not trust the bridge to have checked (:class:`LiveLimits`).
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.bridge.bridge import Bridge
from service.bridge.view import LinkState, VehicleInfo
from service.forecast import Forecast, ForecastEngine, ForecastInput, UnknownModelError
from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

HISTORY_S = 2.0  # how much of a vehicle's past a live forecast starts from


class VehicleState(enum.Enum):
    """Whether the live cycle can forecast a vehicle."""

    OK = "ok"
    INVALID = "invalid"  # its data cannot be forecast: see the reason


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


@dataclass(frozen=True)
class DeclaredPlan:
    t_s: NDArray[np.float64]  # (P,) service clock
    pos_m: NDArray[np.float64]  # (P, 3) shared ENU
    yaw_rad: NDArray[np.float64] | None  # (P,)


class PlanStore:
    """Declared plans by vehicle id; thread-safe."""

    def __init__(self) -> None:
        self._plans: dict[str, DeclaredPlan] = {}
        self._lock = threading.Lock()

    def put(self, uid: str, plan: DeclaredPlan) -> None:
        with self._lock:
            self._plans[uid] = plan

    def get(self, uid: str) -> DeclaredPlan | None:
        with self._lock:
            return self._plans.get(uid)

    def delete(self, uid: str) -> bool:
        with self._lock:
            return self._plans.pop(uid, None) is not None


@dataclass
class LiveSnapshot:
    """One cycle's results."""

    t_s: float = float("nan")  # service clock at the cycle's start
    forecasts: dict[str, Forecast] = field(default_factory=dict)  # by vehicle id
    vehicles: list[VehicleInfo] = field(default_factory=list)
    duration_s: float = 0.0
    errors: dict[str, str] = field(default_factory=dict)  # vehicle id -> why it is INVALID (no forecast)

    def state(self, uid: str) -> VehicleState:
        return VehicleState.INVALID if uid in self.errors else VehicleState.OK


def forecast_input(bridge: Bridge, info: VehicleInfo, plan: DeclaredPlan | None, horizon_s: float, step_s: float, model_dt_s: float) -> ForecastInput:
    """A live vehicle's forecast request from its bridge history and declared plan (if any)."""
    hist = bridge.history(info.uid, HISTORY_S, model_dt_s)
    sp = hist.setpoint_enu_m.copy()
    known = ~np.isnan(sp).any(axis=1)
    if not known.any():  # no setpoint yet: it holds where it is
        sp[:] = hist.pos_enu_m[-1]
    else:
        first = int(np.argmax(known))
        sp[:first] = sp[first]
        bad = np.isnan(sp)
        sp[bad] = hist.pos_enu_m[bad]
    yaw = np.nan_to_num(hist.yaw_sp_rad, nan=0.0)
    inp = ForecastInput(hist.t_s, hist.pos_enu_m, sp, hist.wind_enu_m_s if hist.wind_known else None, yaw, horizon_s=horizon_s, step_s=step_s)
    now = float(hist.t_s[-1])
    if plan is not None:
        ahead = plan.t_s > now
        if ahead.any():
            inp.plan_t_s, inp.plan_m = plan.t_s[ahead], plan.pos_m[ahead]
            inp.plan_yaw_rad = plan.yaw_rad[ahead] if plan.yaw_rad is not None else None
            return inp
    vel = np.nan_to_num(hist.setpoint_vel_enu_m_s[-1]) if known.any() else np.zeros(3)
    inp.setpoint_vel_m_s = vel  # no plan: the last setpoint moves on with its velocity feed-forward (0: holds)
    return inp


class LiveCycle:
    """Re-forecasts every live vehicle; call :meth:`run_once` (a worker thread does, every period)."""

    def __init__(
        self,
        bridge: Bridge,
        engine: ForecastEngine,
        plans: PlanStore,
        horizon_s: float,
        step_s: float,
        clock: Callable[[], float] = time.monotonic,
        limits: LiveLimits = LiveLimits(),
    ) -> None:
        self.bridge = bridge
        self.engine = engine
        self.plans = plans
        self.horizon_s = horizon_s
        self.step_s = step_s
        self.clock = clock
        self.limits = limits
        self.snapshot = LiveSnapshot()
        self.cycles = 0

    def run_once(self) -> LiveSnapshot:
        t0 = time.perf_counter()
        now = self.clock()
        vehicles = self.bridge.vehicles()
        groups: dict[str, list[tuple[str, ForecastInput]]] = {}
        errors: dict[str, str] = {}
        specs: dict[str, str] = {}  # vehicle type -> spec, resolved once a cycle (it reads the registry)
        for v in vehicles:
            why = check_vehicle(v, self.limits)  # every vehicle, live or not: its state is shown either way
            if why is not None:
                errors[v.uid] = why
                continue
            if v.link_state is not LinkState.LIVE or v.position_enu_m is None:
                continue
            try:
                spec = specs.get(v.vehicle_type) or specs.setdefault(v.vehicle_type, self.engine.resolve_spec(v.vehicle_type))
                dt = self.engine.model(spec).tm.dt_s
                inp = forecast_input(self.bridge, v, self.plans.get(v.uid), self.horizon_s, self.step_s, dt)
                why = check_input(inp, self.limits)
            except (UnknownModelError, BridgeError) as err:
                why = str(err)
            except Exception as err:  # one vehicle's data must not stop the cycle for the others
                log.debug("vehicle %s: forecast input failed: %r", v.uid, err)
                why = f"forecast input failed: {type(err).__name__}: {err}"
            if why is not None:
                errors[v.uid] = why
                continue
            groups.setdefault(spec, []).append((v.uid, inp))
        forecasts: dict[str, Forecast] = {}
        for spec, items in groups.items():
            for uid, inp, fc, failed in self._forecast_group(spec, items):
                why = failed if failed is not None or fc is None else check_forecast(fc, inp, self.limits)
                if why is not None or fc is None:
                    errors[uid] = why or "no forecast"
                else:
                    forecasts[uid] = fc
        snap = LiveSnapshot(now, forecasts, vehicles, time.perf_counter() - t0, errors)
        self.snapshot = snap
        self.cycles += 1
        return snap

    def _forecast_group(self, spec: str, items: list[tuple[str, ForecastInput]]) -> list[tuple[str, ForecastInput, Forecast | None, str | None]]:
        """One rollout for the group; if it fails, one per vehicle, so that one vehicle's failure is its own."""
        try:
            got = self.engine.forecast_many(spec, [inp for _, inp in items])
            if len(got) != len(items):
                raise RuntimeError(f"{len(got)} forecasts for {len(items)} vehicles")
            return [(uid, inp, fc, None) for (uid, inp), fc in zip(items, got, strict=True)]
        except Exception as err:
            log.warning("forecast group %s (%d vehicles) failed, forecasting one by one: %r", spec, len(items), err)
        out: list[tuple[str, ForecastInput, Forecast | None, str | None]] = []
        for uid, inp in items:
            try:
                [fc] = self.engine.forecast_many(spec, [inp])
                out.append((uid, inp, fc, None))
            except Exception as err:
                out.append((uid, inp, None, f"forecast failed: {type(err).__name__}: {err}"))
        return out
