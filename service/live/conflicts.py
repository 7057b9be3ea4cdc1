"""Conflicts among the live vehicles of one cycle: along their forecasts (on a common grid from the
cycle's time, minima optionally widened by the forecasts' intervals) or from their current states,
the worst ``limit`` pairs in bounded memory (:mod:`service.conflicts.engine`), each with its raw alert
level by time to loss. The live cycle runs it at the configured minima; GET /v1/conflicts for any
other query."""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from collections.abc import Callable, Mapping

import numpy as np

from service.conflicts.alerts import AlertLevel, level_for
from service.conflicts.engine import Conflict, detect_state_based_worst, detect_worst
from service.live.forecasts import LiveSnapshot

log = logging.getLogger(__name__)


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


@dataclasses.dataclass(frozen=True)
class LiveConflictSet:
    """The worst conflicts of a cycle (worst first: earliest first loss, then smallest horizontal
    distance at the closest approach), and how many there were (see
    :class:`service.conflicts.engine.Detection`)."""

    conflicts: list[LiveConflict]
    total_at_least: int
    truncated: bool


def _finite_rows(ids: list[str], *arrays: np.ndarray) -> np.ndarray:
    """Which vehicles have only finite values in every array (N, ...): the others are left out."""
    ok = np.ones(len(ids), dtype=bool)
    for arr in arrays:
        ok &= np.isfinite(arr.reshape(len(ids), -1)).all(axis=1)
    if not ok.all():
        log.warning("conflicts: %d vehicles left out for non-finite values: %s", int((~ok).sum()), [i for i, good in zip(ids, ok, strict=True) if not good][:5])
    return ok


def _mask(ids: list[str], involving: Callable[[str], bool] | None) -> np.ndarray | None:
    return None if involving is None else np.fromiter((involving(i) for i in ids), bool, len(ids))


def find_live_conflicts(
    snap: LiveSnapshot, mode: ConflictMode, horizon_s: float, minima: Minima, limit: int | None, involving: Callable[[str], bool] | None = None
) -> LiveConflictSet:
    """The worst ``limit`` conflicts among the vehicles of one live cycle (all with None), on a common
    grid from the cycle's time; the alert is the raw level by time to loss. Memory is bounded by
    ``limit`` and the engine's block size, not by the number of conflicting pairs. A vehicle with a
    non-finite value (the live cycle does not forecast those) is left out, never fails the others.
    With ``involving`` (a vehicle id -> bool), only the pairs with at least one such vehicle."""
    ids = sorted(snap.forecasts)
    if len(ids) < 2:
        return LiveConflictSet([], 0, False)
    now = snap.t_s
    if mode is ConflictMode.STATE:
        by_id = {v.uid: v for v in snap.vehicles}
        pos = np.array([by_id[i].position_enu_m if by_id[i].position_enu_m is not None else (np.nan,) * 3 for i in ids], dtype=float)
        vel = np.array([by_id[i].velocity_enu_m_s or (0.0, 0.0, 0.0) for i in ids], dtype=float)
        ok = _finite_rows(ids, pos, vel)
        ids, pos, vel = [i for i, good in zip(ids, ok, strict=True) if good], pos[ok], vel[ok]
        h_sep_m, v_sep_m = minima.arrays(snap, ids)
        det = detect_state_based_worst(pos, vel, horizon_s, h_sep_m, v_sep_m, limit=limit, involving=_mask(ids, involving))
        found = [
            dataclasses.replace(c, t_first_loss_s=c.t_first_loss_s + now, t_last_loss_s=c.t_last_loss_s + now, t_cpa_s=c.t_cpa_s + now) for c in det.conflicts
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
        ok = _finite_rows(ids, pos)
        if not ok.all():
            ids, pos = [i for i, good in zip(ids, ok, strict=True) if good], pos[ok]
            widen_h, widen_v = (None if w is None else w[ok] for w in (widen_h, widen_v))
        h_sep_m, v_sep_m = minima.arrays(snap, ids)
        det = detect_worst(grid, pos, h_sep_m, v_sep_m, widen_h, widen_v, limit=limit, involving=_mask(ids, involving))
        found = det.conflicts
    out = []
    for c in found:
        ttl = max(0.0, c.t_first_loss_s - now)
        out.append(LiveConflict(ids[c.i], ids[c.j], c, ttl, level_for(c.t_first_loss_s - now)))
    return LiveConflictSet(out, det.total_at_least, det.truncated)


def live_conflicts(snap: LiveSnapshot, mode: ConflictMode, horizon_s: float, minima: Minima, limit: int | None = None) -> list[LiveConflict]:
    """:func:`find_live_conflicts`'s conflicts, worst first."""
    return find_live_conflicts(snap, mode, horizon_s, minima, limit).conflicts
