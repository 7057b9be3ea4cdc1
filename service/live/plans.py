"""Declared plans of live vehicles (PUT /v1/vehicles/{id}/plan): time-stamped 4-D waypoints that a
vehicle's live forecast follows instead of its extrapolated setpoint."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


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

    # what the routes call: here the same as put and delete; shared (service.scale.shared) through Redis
    async def aput(self, uid: str, plan: DeclaredPlan) -> None:
        self.put(uid, plan)

    async def adelete(self, uid: str) -> bool:
        return self.delete(uid)
