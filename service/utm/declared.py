"""What a live vehicle declared it would fly, as the service's volumes: the intent conformance is
checked against.

Three sources, the first that a vehicle has wins:

1. **operational intent**: F3548 volumes submitted for it (``PUT /v1/vehicles/{id}/operational-intent``),
   kept in an :class:`IntentStore`, as they are;
2. **plan**: its declared 4-D plan (``PUT /v1/vehicles/{id}/plan``), from where the vehicle was when
   the plan was first seen through each waypoint, buffered by :data:`PLAN_H_BUFFER_M` horizontally
   and :data:`PLAN_V_BUFFER_M` vertically; each volume's time span is widened by
   :data:`PLAN_TIME_SLACK_S` on both sides (a vehicle a few seconds late is not out of its plan);
3. **mission**: its own mission as the bridge downloaded it: a corridor along its legs (from where
   the vehicle was when the mission was first seen, through each item that has a place), buffered by
   :data:`MISSION_H_BUFFER_M` and :data:`MISSION_V_BUFFER_M`, at every time (a mission says where,
   not when); a takeoff climbs from the ground below it and a landing descends to the ground, whose
   height the service does not know (those legs' columns are unbounded below).

Built intents are cached per plan object and per downloaded mission.
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.missions import MissionItem, MissionState, VehicleMission
from service.live.plans import DeclaredPlan
from service.utm.intents import buffered_intent
from service.utm.volumes import Volume

PLAN_H_BUFFER_M = 15.0
PLAN_V_BUFFER_M = 10.0
PLAN_TIME_SLACK_S = 5.0
MISSION_H_BUFFER_M = 15.0
MISSION_V_BUFFER_M = 10.0
_PLACED = (
    mavlink.MAV_CMD_NAV_WAYPOINT,
    mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_NAV_LOITER_TIME,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM,
)


class DeclaredSource(enum.StrEnum):
    """Where a vehicle's declared intent comes from."""

    OPERATIONAL_INTENT = "operational_intent"  # F3548 volumes submitted for it
    PLAN = "plan"  # its REST plan, buffered
    MISSION = "mission"  # its own mission, a corridor along its legs


@dataclass(frozen=True)
class DeclaredIntent:
    source: DeclaredSource
    volumes: tuple[Volume, ...]
    declared_s: float  # service clock: when it was submitted or first seen


class IntentStore:
    """Operational intents submitted for vehicles, by vehicle id; thread-safe."""

    def __init__(self) -> None:
        self._intents: dict[str, DeclaredIntent] = {}
        self._lock = threading.Lock()

    def put(self, uid: str, volumes: Sequence[Volume], now_s: float) -> DeclaredIntent:
        intent = DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, tuple(volumes), now_s)
        with self._lock:
            self._intents[uid] = intent
        return intent

    def get(self, uid: str) -> DeclaredIntent | None:
        with self._lock:
            return self._intents.get(uid)

    def delete(self, uid: str) -> bool:
        with self._lock:
            return self._intents.pop(uid, None) is not None

    # what the routes call: here the same as put and delete; shared (service.scale.shared) through Redis
    async def aput(self, uid: str, volumes: Sequence[Volume], now_s: float) -> DeclaredIntent:
        return self.put(uid, volumes, now_s)

    async def adelete(self, uid: str) -> bool:
        return self.delete(uid)


def plan_volumes(plan: DeclaredPlan, start_t_s: float, start_m: NDArray[np.float64]) -> tuple[Volume, ...]:
    """A plan's volumes, flown from ``start_m`` at ``start_t_s`` (see the module)."""
    ahead = plan.t_s > start_t_s
    t = np.concatenate([[start_t_s], plan.t_s[ahead]])
    p = np.vstack([start_m.reshape(1, 3), plan.pos_m[ahead]])
    if t.size < 2:  # the whole plan is past: where it ends, from then on
        t, p = np.array([plan.t_s[-1], max(plan.t_s[-1], start_t_s) + 1.0]), np.vstack([plan.pos_m[-1], plan.pos_m[-1]])
    vols = buffered_intent(t, p, PLAN_H_BUFFER_M, PLAN_V_BUFFER_M).volumes
    return tuple(Volume(v.polygon_enu_m, v.z_min_m, v.z_max_m, v.t_start_s - PLAN_TIME_SLACK_S, v.t_end_s + PLAN_TIME_SLACK_S) for v in vols)


def mission_volumes(items: Sequence[MissionItem], items_enu_m: NDArray[np.float64], start_m: NDArray[np.float64]) -> tuple[Volume, ...]:
    """A mission's corridor from ``start_m`` (see the module); empty when no item has a place."""
    points: list[NDArray[np.float64]] = [np.asarray(start_m, dtype=float)]
    floor: list[bool] = []  # per leg: its column reaches the ground
    for it, p in zip(items, items_enu_m, strict=True):
        if it.command not in _PLACED:
            continue
        prev = points[-1]
        here = np.where(np.isfinite(p), p, prev)  # a takeoff "here", a landing at an unknown height
        if not np.isfinite(here).all():
            continue
        points.append(here)
        floor.append(it.command in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND))
    out = []
    for k, low in enumerate(floor):
        leg = buffered_intent([0.0, 1.0], np.vstack([points[k], points[k + 1]]), MISSION_H_BUFFER_M, MISSION_V_BUFFER_M).volumes[0]
        out.append(Volume(leg.polygon_enu_m, -math.inf if low else leg.z_min_m, leg.z_max_m, -math.inf, math.inf))
    return tuple(out)


class MissionSource(Protocol):
    """Where missions are read from (the bridge)."""

    def mission(self, uid: str) -> VehicleMission: ...

    def mission_enu(self, uid: str) -> tuple[VehicleMission, NDArray[np.float64]]: ...


class DeclaredIntents:
    """Each vehicle's declared intent, from the three sources in order (see the module); the plan and
    mission ones built once per plan and per downloaded mission. Used by one thread (the live cycle)."""

    def __init__(self, store: IntentStore) -> None:
        self.store = store
        self._plans: dict[str, tuple[DeclaredPlan, DeclaredIntent]] = {}
        self._missions: dict[str, tuple[tuple[float | None, int], DeclaredIntent]] = {}

    def resolve(
        self, uid: str, now_s: float, pos_m: NDArray[np.float64] | None, plan: DeclaredPlan | None, missions: MissionSource | None
    ) -> DeclaredIntent | None:
        """The vehicle's intent now (None: it declared none); ``missions`` is read only when the first two
        sources have nothing, its items placed only when the download is new."""
        submitted = self.store.get(uid)
        if submitted is not None:
            return submitted
        if plan is None:
            self._plans.pop(uid, None)
        elif pos_m is not None:
            cached = self._plans.get(uid)
            if cached is None or cached[0] is not plan:
                cached = self._plans[uid] = (plan, DeclaredIntent(DeclaredSource.PLAN, plan_volumes(plan, now_s, pos_m), now_s))
            return cached[1]
        m = missions.mission(uid) if missions is not None else None
        if m is None or m.state is not MissionState.KNOWN or not m.items:
            self._missions.pop(uid, None)
            return None
        key = (m.downloaded_at_s, len(m.items))
        got = self._missions.get(uid)
        if (got is None or got[0] != key) and pos_m is not None and missions is not None:
            m, enu = missions.mission_enu(uid)
            vols = mission_volumes(m.items, enu, pos_m)
            got = self._missions[uid] = (key, DeclaredIntent(DeclaredSource.MISSION, vols, now_s))
        return got[1] if got is not None and got[1].volumes else None

    def forget(self, present: set[str]) -> None:
        """Drop the cached intents of vehicles no longer tracked."""
        for cache in (self._plans, self._missions):
            for uid in [u for u in cache if u not in present]:
                del cache[uid]
