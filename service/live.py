"""The live side of the service: declared plans, and the cycle that re-forecasts every live vehicle
from the bridge and checks the forecasts for conflicts, once per ``live_period_s``.

A cycle runs in a worker thread (it is numpy and torch work), so the event loop stays free; the
results are swapped in whole, so a reader sees one cycle's forecasts and conflicts, never a mix.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.bridge.bridge import Bridge, LinkState, VehicleInfo
from service.forecast import Forecast, ForecastEngine, ForecastInput, UnknownModelError
from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

HISTORY_S = 2.0  # how much of a vehicle's past a live forecast starts from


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
    errors: dict[str, str] = field(default_factory=dict)  # vehicle id -> why it has no forecast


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
        self, bridge: Bridge, engine: ForecastEngine, plans: PlanStore, horizon_s: float, step_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.bridge = bridge
        self.engine = engine
        self.plans = plans
        self.horizon_s = horizon_s
        self.step_s = step_s
        self.clock = clock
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
            if v.link_state is not LinkState.LIVE or v.position_enu_m is None:
                continue
            try:
                spec = specs.get(v.vehicle_type) or specs.setdefault(v.vehicle_type, self.engine.resolve_spec(v.vehicle_type))
                dt = self.engine.model(spec).tm.dt_s
                inp = forecast_input(self.bridge, v, self.plans.get(v.uid), self.horizon_s, self.step_s, dt)
            except (UnknownModelError, BridgeError) as err:
                errors[v.uid] = str(err)
                continue
            groups.setdefault(spec, []).append((v.uid, inp))
        forecasts: dict[str, Forecast] = {}
        for spec, items in groups.items():
            for (uid, _), fc in zip(items, self.engine.forecast_many(spec, [inp for _, inp in items]), strict=True):
                forecasts[uid] = fc
        snap = LiveSnapshot(now, forecasts, vehicles, time.perf_counter() - t0, errors)
        self.snapshot = snap
        self.cycles += 1
        return snap
