"""What the running service holds: settings, the bridge, engines, the live cycle, metrics."""

from __future__ import annotations

from dataclasses import dataclass, field

from service.bridge.bridge import Bridge
from service.conflicts.live import LiveAlerts
from service.forecast import ForecastEngine, MicroBatcher
from service.heavy import HeavyWork
from service.jobs import JobManager
from service.live import LiveCycle, PlanStore
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.stream import StreamHub


@dataclass
class Services:
    settings: ServiceSettings
    engine: ForecastEngine
    batcher: MicroBatcher
    plans: PlanStore
    metrics: Metrics
    jobs: JobManager
    bridge: Bridge | None = None
    live: LiveCycle | None = None
    alerts: LiveAlerts = field(default_factory=LiveAlerts)
    stream: StreamHub | None = None  # the WebSocket stream's clients (GET /v1/stream)
    ready: bool = False
    notes: list[str] = field(default_factory=list)
    heavy: HeavyWork = field(default_factory=HeavyWork)  # conflict detection of requests: bounded threads, timeout
