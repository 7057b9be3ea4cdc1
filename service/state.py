"""What the running service holds: settings, the bridge, engines, the live cycle and its latest result, metrics, declared intents."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from service.bridge.bridge import Bridge
from service.bridge.view import VehicleHistory, VehicleInfo
from service.forecast import ForecastEngine, MicroBatcher
from service.heavy import HeavyWork
from service.jobs import Jobs
from service.live.cycle import CycleResult, LiveCycle
from service.live.plans import PlanStore
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.stream.hub import StreamHub
from service.utm.declared import IntentStore
from trajcast.errors import UnknownVehicleError


@dataclass
class Services:
    settings: ServiceSettings
    engine: ForecastEngine
    batcher: MicroBatcher
    plans: PlanStore
    metrics: Metrics
    jobs: Jobs  # fine-tune jobs: embedded (service.jobs.JobManager) or shared by replicas (service.scale.jobs)
    bridge: Bridge | None = None
    live: LiveCycle | None = None  # the live cycle (None without a bridge)
    last_cycle: CycleResult = field(default_factory=CycleResult)  # the live cycle's latest result, published by the app's loop
    stream: StreamHub | None = None  # the WebSocket stream's clients (GET /v1/stream)
    ready: bool = False
    notes: list[str] = field(default_factory=list)
    heavy: HeavyWork = field(default_factory=HeavyWork)  # conflict detection of requests: bounded threads, timeout
    intents: IntentStore = field(default_factory=IntentStore)  # operational intents declared for live vehicles (conformance)
    scale: Any = None  # the replica's part in a Redis deployment (service.scale.node.ScaleNode), None in one process

    def vehicles(self) -> list[VehicleInfo]:
        """Every vehicle the service shows: its bridge's, and in a Redis deployment every replica's
        (:meth:`service.scale.node.ScaleNode.vehicles`)."""
        if self.scale is not None:
            return self.scale.vehicles()  # type: ignore[no-any-return]
        return self.bridge.vehicles() if self.bridge is not None else []

    def vehicle(self, uid: str) -> VehicleInfo:
        """One vehicle by id (UnknownVehicleError): its bridge's row, or its owner's where that is fresher."""
        if self.bridge is None:
            raise UnknownVehicleError(f"unknown vehicle {uid!r}: no MAVLink bridge is running")
        try:
            local = self.bridge.vehicle(uid)
        except UnknownVehicleError:
            if self.scale is None:
                raise
            local = None
        if self.scale is None:
            return local
        return self.scale.row(uid, local)  # type: ignore[no-any-return]

    def history(self, uid: str, duration_s: float, step_s: float) -> VehicleHistory:
        """A vehicle's recent track: its bridge's, else (a vehicle of a cell this replica does not
        mirror) the positions its owner published. UnknownVehicleError, VehicleDataError."""
        if self.bridge is None:
            raise UnknownVehicleError(f"unknown vehicle {uid!r}: no MAVLink bridge is running")
        try:
            return self.bridge.history(uid, duration_s, step_s)
        except UnknownVehicleError:
            if self.scale is None:
                raise
        return self.scale.picture.history(uid, duration_s, step_s)  # type: ignore[no-any-return]

    async def track_in_bridge(self, uid: str) -> None:
        """In a Redis deployment, a vehicle this replica does not mirror read into its bridge from its
        cell's stream (a GET that needs its track: the live forecast, its mission)."""
        if self.scale is not None:
            await self.scale.peek(uid)

    @property
    def clock(self) -> Callable[[], float]:
        """The service clock: the bridge's (wall-clock seconds in a Redis deployment, so that every
        replica reads a plan's times alike), else monotonic seconds."""
        return self.bridge.clock if self.bridge is not None else time.monotonic
