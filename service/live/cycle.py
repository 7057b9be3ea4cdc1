"""The live cycle: every live vehicle of the bridge re-forecast (:mod:`service.live.forecasts`), the
forecasts checked for conflicts at the configured minima (:mod:`service.live.conflicts`), and the
alert level of every pair tracked from cycle to cycle (M of N, hysteresis:
:class:`~service.conflicts.alerts.AlertTracker`), and each vehicle's conformance to its declared
intent (:class:`~service.utm.conformance.ConformanceMonitor`), all in one :meth:`LiveCycle.run_once`
that returns one :class:`CycleResult`.

A cycle is numpy and torch work: the app's loop runs it in a worker thread and then publishes the
result whole (to the routes and the stream), so a reader sees one cycle's forecasts, conflicts and
levels, never a mix. The app's loop only schedules, publishes and counts.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

from service.bridge.bridge import Bridge
from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel, AlertTracker, pair_key
from service.conflicts.engine import DEFAULT_H_SEP_M, DEFAULT_V_SEP_M
from service.forecast import ForecastEngine
from service.live.checks import LiveLimits
from service.live.conflicts import ConflictMode, LiveConflict, LiveConflictSet, Minima, find_live_conflicts
from service.live.forecasts import LiveSnapshot, forecast_vehicles
from service.live.plans import PlanStore
from service.utm.conformance import ConformanceMonitor, ConformanceStatus


@dataclass(frozen=True)
class CycleResult:
    """One live cycle: its forecasts (:attr:`snapshot`), the worst ``limit`` forecast-mode conflicts at
    ``minima`` over ``horizon_s`` (:attr:`conflicts`), and the reported alert level of every tracked
    pair (:attr:`levels`). The default is the result before any cycle: no vehicle, nothing found."""

    snapshot: LiveSnapshot = field(default_factory=LiveSnapshot)
    conflicts: LiveConflictSet = field(default_factory=lambda: LiveConflictSet([], 0, False))
    levels: Mapping[tuple[str, str], AlertLevel] = field(default_factory=dict)  # pair_key -> reported level (NONE included)
    horizon_s: float | None = None  # the query the conflicts answer; None before any cycle
    minima: Minima | None = None
    limit: int | None = None
    conflicts_s: float = 0.0  # how long the conflicts and the levels took
    conformance: Mapping[str, ConformanceStatus] = field(default_factory=dict)  # vehicle id -> its conformance (those with a declared intent)

    def reported(self, a: str, b: str) -> AlertLevel | None:
        """The tracked level of a pair (None: not tracked)."""
        return self.levels.get(pair_key(a, b))

    def alerts(self) -> list[tuple[LiveConflict, AlertLevel]]:
        """The cycle's conflicts at the level GET /v1/conflicts reports at the configured minima."""
        return tracked_alerts(self.conflicts.conflicts, self.levels)

    def cached(self, horizon_s: float, minima: Minima, limit: int) -> LiveConflictSet | None:
        """The cycle's own conflicts when they answer this forecast-mode query (the same horizon and
        minima, and no more than the cycle kept), cut to ``limit``; None when they do not."""
        if self.horizon_s is None or self.horizon_s != horizon_s or self.minima != minima or (self.limit is not None and limit > self.limit):
            return None
        kept = self.conflicts
        if len(kept.conflicts) <= limit:
            return kept
        return LiveConflictSet(kept.conflicts[:limit], max(kept.total_at_least, len(kept.conflicts)), True)


def tracked_alerts(found: Iterable[LiveConflict], levels: Mapping[tuple[str, str], AlertLevel]) -> list[tuple[LiveConflict, AlertLevel]]:
    """Conflicts with their reported level: the tracked one (``levels``, by pair key), the raw one while
    the pair is not yet tracked; NONE is left out."""
    out = []
    for c in found:
        level = levels.get(pair_key(c.a, c.b)) or c.alert
        if level > AlertLevel.NONE:
            out.append((c, level))
    return out


@dataclass(frozen=True)
class WorkScope:
    """The part of the live picture a cycle works on, when replicas share it (service.scale): the
    vehicles it answers for (``own``), and those around them it checks them against (``halo``). A
    pair is its to report when its lower vehicle id is its own; the halo's forecasts are not its to publish."""

    own: frozenset[str]
    halo: frozenset[str] = frozenset()

    def reports(self, a: str, b: str) -> bool:
        return min(a, b) in self.own


def assess(
    snap: LiveSnapshot, tracker: AlertTracker[tuple[str, str]], horizon_s: float, minima: Minima, limit: int | None, scope: WorkScope | None = None
) -> CycleResult:
    """A cycle's forecasts with their conflicts (forecast mode, the worst ``limit``) and the tracker
    updated with their raw levels. Only the worst ``limit`` pairs are tracked: a pair beyond them
    counts as having no conflict in that cycle. With a ``scope``, only the pairs it reports."""
    t0 = time.perf_counter()
    found = find_live_conflicts(snap, ConflictMode.FORECAST, horizon_s, minima, limit)
    if scope is not None:
        mine = [c for c in found.conflicts if scope.reports(c.a, c.b)]
        found = LiveConflictSet(mine, len(mine), found.truncated)
    levels = tracker.update({pair_key(c.a, c.b): c.alert for c in found.conflicts}, snap.t_s)
    return CycleResult(snap, found, levels, horizon_s, minima, limit, time.perf_counter() - t0)


class LiveCycle:
    """The live cycle over a bridge: call :meth:`run_once` once a period (the app's loop does, in a
    worker thread); it holds the alert tracker from one cycle to the next."""

    def __init__(
        self,
        bridge: Bridge,
        engine: ForecastEngine,
        plans: PlanStore,
        horizon_s: float,
        step_s: float,
        clock: Callable[[], float] = time.monotonic,
        limits: LiveLimits = LiveLimits(),
        *,
        minima: Minima = Minima(DEFAULT_H_SEP_M, DEFAULT_V_SEP_M),
        max_conflicts: int | None = None,
        tracker: AlertTracker[tuple[str, str]] | None = None,
        conformance: ConformanceMonitor | None = None,
    ) -> None:
        self.bridge = bridge
        self.engine = engine
        self.plans = plans
        self.horizon_s = horizon_s
        self.step_s = step_s
        self.clock = clock
        self.limits = limits
        self.minima = minima
        self.max_conflicts = max_conflicts
        self.tracker: AlertTracker[tuple[str, str]] = tracker or AlertTracker()
        self.conformance = conformance
        self.cycles = 0

    def run_once(self, scope: WorkScope | None = None, vehicles: list[VehicleInfo] | None = None) -> CycleResult:
        """One cycle: every vehicle's forecast (or why it has none), the conflicts, the alert levels,
        conformance; with a ``scope``, of its vehicles only (conformance of its own). ``vehicles``:
        the bridge's, read by the caller at the cycle's start (default: read here)."""
        t0 = time.perf_counter()
        now = self.clock()
        if vehicles is None:
            vehicles = self.bridge.vehicles()
        if scope is not None:
            vehicles = [v for v in vehicles if v.uid in scope.own or v.uid in scope.halo]
        forecasts, errors = forecast_vehicles(self.bridge, self.engine, self.plans, vehicles, self.horizon_s, self.step_s, self.limits)
        snap = LiveSnapshot(now, forecasts, vehicles, time.perf_counter() - t0, errors)
        result = assess(snap, self.tracker, self.horizon_s, self.minima, self.max_conflicts, scope)
        if self.conformance is not None:
            own = vehicles if scope is None else [v for v in vehicles if v.uid in scope.own]
            result = dataclasses.replace(result, conformance=self.conformance.update(now, own, forecasts, self.plans, self.bridge))
        self.cycles += 1
        return result
