"""Conflicts among the live vehicles: detection on one live cycle's forecasts, and the alert levels
with M-of-N and hysteresis (:mod:`service.conflicts.alerts`), updated once per cycle."""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping

import numpy as np

from service.conflicts.alerts import AlertLevel, AlertTracker, level_for, pair_key
from service.conflicts.engine import Conflict, detect, detect_state_based
from service.live import LiveSnapshot


class ConflictMode(enum.StrEnum):
    FORECAST = "forecast"
    UNCERTAINTY = "uncertainty"
    STATE = "state"


@dataclasses.dataclass(frozen=True)
class Minima:
    """Separation minima of live vehicles: per vehicle type, a default for the others. A pair is
    separated by the larger of its two vehicles' minima (service.conflicts.engine)."""

    h_sep_m: float
    v_sep_m: float
    by_type: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)  # type -> (h, v)

    def of(self, vehicle_type: str | None) -> tuple[float, float]:
        return self.by_type.get(vehicle_type or "", (self.h_sep_m, self.v_sep_m))

    def arrays(self, snap: LiveSnapshot, ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(N,) horizontal and vertical minima of the vehicles ``ids`` of a cycle."""
        types = {v.uid: v.vehicle_type for v in snap.vehicles}
        hv = np.array([self.of(types.get(i)) for i in ids], dtype=float).reshape(len(ids), 2)
        return hv[:, 0], hv[:, 1]


@dataclasses.dataclass(frozen=True)
class LiveConflict:
    a: str
    b: str
    conflict: Conflict  # times on the service clock
    time_to_loss_s: float
    alert: AlertLevel


def live_conflicts(snap: LiveSnapshot, mode: ConflictMode, horizon_s: float, minima: Minima) -> list[LiveConflict]:
    """Conflicts among the vehicles of one live cycle, on a common grid from the cycle's time; the
    alert is the raw level by time to loss."""
    ids = sorted(snap.forecasts)
    if len(ids) < 2:
        return []
    now = snap.t_s
    h_sep_m, v_sep_m = minima.arrays(snap, ids)
    if mode is ConflictMode.STATE:
        by_id = {v.uid: v for v in snap.vehicles}
        pos = np.array([by_id[i].position_enu_m for i in ids], dtype=float)
        vel = np.array([by_id[i].velocity_enu_m_s or (0.0, 0.0, 0.0) for i in ids], dtype=float)
        found = [
            dataclasses.replace(c, t_first_loss_s=c.t_first_loss_s + now, t_last_loss_s=c.t_last_loss_s + now, t_cpa_s=c.t_cpa_s + now)
            for c in detect_state_based(pos, vel, horizon_s, h_sep_m, v_sep_m)
        ]
    else:
        steps = [fc.t_s[1] - fc.t_s[0] for fc in snap.forecasts.values() if fc.t_s.size > 1]
        step = min(steps) if steps else 1.0
        n = max(2, math.floor(horizon_s / step + 1e-9) + 1)
        grid = now + step * np.arange(n)
        pos = np.empty((len(ids), n, 3))
        widen_h = widen_v = None
        if mode is ConflictMode.UNCERTAINTY:
            widen_h, widen_v = np.zeros((len(ids), n)), np.zeros((len(ids), n))
        for k, uid in enumerate(ids):
            fc = snap.forecasts[uid]
            for c in range(3):
                pos[k, :, c] = np.interp(grid, fc.t_s, fc.pos_m[:, c])
            if widen_h is not None and widen_v is not None and fc.half_width_m is not None and np.all(np.isfinite(fc.half_width_m)):
                widen_h[k] = np.interp(grid, fc.t_s, np.hypot(fc.half_width_m[:, 0], fc.half_width_m[:, 1]))
                widen_v[k] = np.interp(grid, fc.t_s, fc.half_width_m[:, 2])
        found = detect(grid, pos, h_sep_m, v_sep_m, widen_h, widen_v)
    out = []
    for c in found:
        ttl = max(0.0, c.t_first_loss_s - now)
        out.append(LiveConflict(ids[c.i], ids[c.j], c, ttl, level_for(c.t_first_loss_s - now)))
    return out


class LiveAlerts:
    """The reported alert level of every pair, updated once per live cycle at the configured minima."""

    def __init__(self, tracker: AlertTracker[tuple[str, str]] | None = None) -> None:
        self.tracker: AlertTracker[tuple[str, str]] = tracker or AlertTracker()
        self.levels: dict[tuple[str, str], AlertLevel] = {}

    def update(self, snap: LiveSnapshot, horizon_s: float, minima: Minima) -> list[LiveConflict]:
        found = live_conflicts(snap, ConflictMode.FORECAST, horizon_s, minima)
        raw = {pair_key(c.a, c.b): c.alert for c in found}
        self.levels = self.tracker.update(raw, snap.t_s)
        return found

    def reported(self, a: str, b: str) -> AlertLevel | None:
        return self.levels.get(pair_key(a, b))
