"""What the running service holds: settings, the bridge, engines, the live cycle and its latest result, metrics, declared intents."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from service.bridge.bridge import Bridge
from service.forecast import ForecastEngine, MicroBatcher
from service.heavy import HeavyWork
from service.jobs import Jobs
from service.live.cycle import CycleResult, LiveCycle
from service.live.plans import PlanStore
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.stream.hub import StreamHub
from service.utm.declared import IntentStore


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

    @property
    def clock(self) -> Callable[[], float]:
        """The service clock: the bridge's (wall-clock seconds in a Redis deployment, so that every
        replica reads a plan's times alike), else monotonic seconds."""
        return self.bridge.clock if self.bridge is not None else time.monotonic
