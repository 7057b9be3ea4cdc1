"""The forecast stage of the live cycle: every vehicle of the bridge checked and, when it is live, forecast
from its recent history and its declared plan (if any), one rollout per model.

Vehicles are isolated from each other: a vehicle whose data cannot be forecast (a non-finite or
out-of-range value in its state or history, a declared plan out of range, a forecast that comes out
non-finite or absurd, or any exception while forecasting it; :mod:`service.live.checks`) is marked
:attr:`~service.live.checks.VehicleState.INVALID` with the reason (:attr:`LiveSnapshot.errors`) and
left out of the forecasts; a rollout that fails for a group of vehicles is retried vehicle by
vehicle, so that one vehicle's failure is its own.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.bridge.bridge import Bridge
from service.bridge.missions import MissionState
from service.bridge.view import LinkState, VehicleInfo
from service.forecast import Forecast, ForecastEngine, ForecastInput, UnknownModelError
from service.intent import IntentSource, history_velocity_m_s
from service.live.checks import LiveLimits, VehicleState, check_forecast, check_input, check_vehicle
from service.live.missions import mission_params, mission_reference
from service.live.plans import DeclaredPlan, PlanStore
from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

HISTORY_S = 2.0  # how much of a vehicle's past a live forecast starts from


@dataclass
class LiveSnapshot:
    """One cycle's forecasts: the vehicles as the bridge gave them, the forecast of each one that could
    be forecast, and why each of the others could not."""

    t_s: float = float("nan")  # service clock at the cycle's start
    forecasts: dict[str, Forecast] = field(default_factory=dict)  # by vehicle id
    vehicles: list[VehicleInfo] = field(default_factory=list)
    duration_s: float = 0.0  # how long the forecasts took
    errors: dict[str, str] = field(default_factory=dict)  # vehicle id -> why it is INVALID (no forecast)

    def state(self, uid: str) -> VehicleState:
        return VehicleState.INVALID if uid in self.errors else VehicleState.OK


MISSION_MODES = frozenset({"MISSION", "AUTO"})  # PX4's AUTO.MISSION and ArduPilot's Auto, as service.bridge.config names them


def _mission_plan(
    bridge: Bridge, info: VehicleInfo, t_s: NDArray[np.float64], pos_m: NDArray[np.float64], horizon_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The predicted reference of the rest of the vehicle's mission (times from now > 0, positions), or None."""
    mission, items_enu = bridge.mission_enu(info.uid)
    if mission.state is not MissionState.KNOWN or not mission.items or mission.current_seq is None:
        return None
    speed = float(np.linalg.norm(history_velocity_m_s(t_s, pos_m)[:2]))
    ref = mission_reference(pos_m[-1], speed, mission.items, items_enu, mission.current_seq, mission_params(bridge.vehicle_params(info.uid)), horizon_s)
    if ref is None:
        return None
    ahead = ref[0] > 1e-9
    return ref[0][ahead], ref[1][ahead]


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
    inp.intent = IntentSource.SETPOINTS if known.any() else IntentSource.NONE
    now = float(hist.t_s[-1])
    if plan is not None:
        ahead = plan.t_s > now
        if ahead.any():
            inp.intent = IntentSource.DECLARED_PLAN
            inp.plan_t_s, inp.plan_m = plan.t_s[ahead], plan.pos_m[ahead]
            inp.plan_yaw_rad = plan.yaw_rad[ahead] if plan.yaw_rad is not None else None
            return inp
    if info.mode in MISSION_MODES:  # flying its own mission: the rest of it is the plan
        ref = _mission_plan(bridge, info, hist.t_s, hist.pos_enu_m, horizon_s)
        if ref is not None:
            inp.intent = IntentSource.MISSION
            inp.plan_t_s, inp.plan_m = now + ref[0], ref[1]
            return inp
    vel = np.nan_to_num(hist.setpoint_vel_enu_m_s[-1]) if known.any() else np.zeros(3)
    inp.setpoint_vel_m_s = vel  # no plan: the last setpoint moves on with its velocity feed-forward (0: holds)
    return inp


def forecast_vehicles(
    bridge: Bridge,
    engine: ForecastEngine,
    plans: PlanStore,
    vehicles: Sequence[VehicleInfo],
    horizon_s: float,
    step_s: float,
    limits: LiveLimits,
) -> tuple[dict[str, Forecast], dict[str, str]]:
    """The forecasts of the live vehicles among ``vehicles`` (by id), and why each vehicle that cannot
    be forecast cannot (by id; every vehicle is checked, live or not: its state is shown either way)."""
    groups: dict[str, list[tuple[str, ForecastInput]]] = {}
    errors: dict[str, str] = {}
    specs: dict[str, str] = {}  # vehicle type -> spec, resolved once a cycle (it reads the registry)
    for v in vehicles:
        why = check_vehicle(v, limits)
        if why is not None:
            errors[v.uid] = why
            continue
        if v.link_state is not LinkState.LIVE or v.position_enu_m is None:
            continue
        try:
            spec = specs.get(v.vehicle_type) or specs.setdefault(v.vehicle_type, engine.resolve_spec(v.vehicle_type))
            dt = engine.model(spec).tm.dt_s
            inp = forecast_input(bridge, v, plans.get(v.uid), horizon_s, step_s, dt)
            why = check_input(inp, limits)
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
        for uid, inp, fc, failed in _forecast_group(engine, spec, items):
            why = failed if failed is not None or fc is None else check_forecast(fc, inp, limits)
            if why is not None or fc is None:
                errors[uid] = why or "no forecast"
            else:
                forecasts[uid] = fc
    return forecasts, errors


def _forecast_group(engine: ForecastEngine, spec: str, items: list[tuple[str, ForecastInput]]) -> list[tuple[str, ForecastInput, Forecast | None, str | None]]:
    """One rollout for the group; if it fails, one per vehicle, so that one vehicle's failure is its own."""
    try:
        got = engine.forecast_many(spec, [inp for _, inp in items])
        if len(got) != len(items):
            raise RuntimeError(f"{len(got)} forecasts for {len(items)} vehicles")
        return [(uid, inp, fc, None) for (uid, inp), fc in zip(items, got, strict=True)]
    except Exception as err:
        log.warning("forecast group %s (%d vehicles) failed, forecasting one by one: %r", spec, len(items), err)
    out: list[tuple[str, ForecastInput, Forecast | None, str | None]] = []
    for uid, inp in items:
        try:
            [fc] = engine.forecast_many(spec, [inp])
            out.append((uid, inp, fc, None))
        except Exception as err:
            out.append((uid, inp, None, f"forecast failed: {type(err).__name__}: {err}"))
    return out
