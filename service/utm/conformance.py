"""Conformance monitoring: is each live vehicle inside what it declared, and will it stay there?

A vehicle with a declared intent (:mod:`service.utm.declared`) is, each live cycle:

- ``nonconforming`` when its position now is outside every volume active now by more than
  ``enter_out_m`` (1 m: above the GPS's horizontal accuracy), or no volume is active now while it
  flies after its intent began (with how far out, and since when);
- ``predicted_nonconforming`` when it is inside but its live forecast's positions (the point
  forecast, not the interval: the interval of a long forecast leaves any tight volume) are outside by
  more than ``enter_out_m`` at some time within ``lookahead_s`` (30 s), in ``confirm_cycles`` (2)
  cycles in a row (with the first time it is predicted outside);
- ``conforming`` otherwise, and also before its intent's first volume begins and while it is on the
  ground disarmed (not flying: nothing to conform to).

Hysteresis: ``nonconforming`` is entered at once and left only once the vehicle has been inside by at
least ``leave_in_m`` (1 m) for ``leave_s`` (3 s) without a break; ``predicted_nonconforming`` is left
once no cycle has predicted an exit for ``leave_s``. ``warned_s`` keeps when the current episode's
warning was raised, so that a nonconforming vehicle says how long before it left it was warned.
Every change of state is logged (a warning when it worsens): the alert, beside the conformance alerts
of the stream (:meth:`ConformanceStatus.alert`).
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import LandedState, VehicleInfo
from service.forecast import Forecast
from service.utm.declared import DeclaredIntent, DeclaredIntents, DeclaredSource, IntentStore
from service.utm.volumes import distance_outside_m, signed_distance_m

if TYPE_CHECKING:
    from service.bridge.bridge import Bridge
    from service.live.plans import PlanStore

log = logging.getLogger(__name__)


class ConformanceState(enum.StrEnum):
    CONFORMING = "conforming"
    PREDICTED_NONCONFORMING = "predicted_nonconforming"
    NONCONFORMING = "nonconforming"


_RANK = {ConformanceState.CONFORMING: 0, ConformanceState.PREDICTED_NONCONFORMING: 1, ConformanceState.NONCONFORMING: 2}


@dataclass(frozen=True)
class ConformancePolicy:
    """Thresholds of the states (see the module): distances in m, times in s."""

    enter_out_m: float = 1.0
    leave_in_m: float = 1.0
    leave_s: float = 3.0
    lookahead_s: float = 30.0
    confirm_cycles: int = 2


@dataclass(frozen=True)
class ConformanceStatus:
    """One vehicle's conformance after a cycle (times on the service clock)."""

    uid: str
    source: DeclaredSource
    state: ConformanceState
    since_s: float  # when the current state was entered
    distance_m: float  # signed distance to the volumes active now: > 0 outside, < 0 inside (depth); inf: none active
    distance_outside_m: float  # how far outside every volume in space, whatever the time (0 inside one)
    outside_since_s: float | None  # nonconforming: since when
    predicted_exit_s: float | None  # the first forecast time outside (predicted or nonconforming), if any
    warned_s: float | None  # when this episode's predicted_nonconforming was raised
    volumes: int
    reason: str

    @property
    def warning_lead_s(self) -> float | None:
        """How long before leaving it was warned (nonconforming, after a warning)."""
        if self.outside_since_s is None or self.warned_s is None:
            return None
        return self.outside_since_s - self.warned_s

    def alert(self) -> dict[str, Any] | None:
        """The stream's alert for a vehicle not conforming (None when it conforms)."""
        if self.state is ConformanceState.CONFORMING:
            return None
        return {"kind": "conformance", "vehicle": self.uid, "state": self.state.value, **{k: v for k, v in self.as_dict().items() if k not in ("uid", "state")}}

    def as_dict(self) -> dict[str, Any]:
        def num(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else float(x)

        return {
            "uid": self.uid,
            "source": self.source.value,
            "state": self.state.value,
            "since_s": num(self.since_s),
            "distance_m": num(self.distance_m),
            "distance_outside_m": num(self.distance_outside_m),
            "outside_since_s": num(self.outside_since_s),
            "predicted_exit_s": num(self.predicted_exit_s),
            "warned_s": num(self.warned_s),
            "warning_lead_s": num(self.warning_lead_s),
            "volumes": self.volumes,
            "reason": self.reason,
        }


@dataclass
class _Track:
    state: ConformanceState = ConformanceState.CONFORMING
    since_s: float = -math.inf
    outside_since_s: float | None = None
    inside_since_s: float | None = None  # the current unbroken run of "inside by leave_in_m"
    predicted_run: int = 0  # cycles in a row predicting an exit
    last_predicted_s: float | None = None
    warned_s: float | None = None


@dataclass
class ConformanceMonitor:
    """The states of every vehicle with a declared intent, cycle to cycle. :meth:`update` runs in the
    live cycle's thread; ``store`` (the submitted intents) is shared with the routes."""

    store: IntentStore = field(default_factory=IntentStore)
    policy: ConformancePolicy = field(default_factory=ConformancePolicy)

    def __post_init__(self) -> None:
        self.declared = DeclaredIntents(self.store)
        self._tracks: dict[str, _Track] = {}

    def update(
        self, now_s: float, vehicles: Sequence[VehicleInfo], forecasts: Mapping[str, Forecast], plans: PlanStore, bridge: Bridge | None
    ) -> dict[str, ConformanceStatus]:
        """One cycle: every vehicle's state (by id), for those that have a declared intent."""
        out: dict[str, ConformanceStatus] = {}
        present = {v.uid for v in vehicles}
        for v in vehicles:
            pos = None if v.position_enu_m is None or not all(math.isfinite(c) for c in v.position_enu_m) else np.array(v.position_enu_m, dtype=float)
            intent = self.declared.resolve(v.uid, now_s, pos, plans.get(v.uid), bridge)
            if intent is None or not intent.volumes:
                self._tracks.pop(v.uid, None)
                continue
            flying = v.armed or v.landed_state not in (LandedState.ON_GROUND, LandedState.UNDEFINED)
            t_pos = v.position_t_s if v.position_t_s is not None and math.isfinite(v.position_t_s) else now_s
            out[v.uid] = self.assess(v.uid, intent, now_s, pos, t_pos, flying, forecasts.get(v.uid))
        self.declared.forget(present)
        for uid in [u for u in self._tracks if u not in present]:
            del self._tracks[uid]
        return out

    def assess(
        self, uid: str, intent: DeclaredIntent, now: float, pos: NDArray[np.float64] | None, t_pos: float, flying: bool, fc: Forecast | None
    ) -> ConformanceStatus:
        """One vehicle's cycle: its position ``pos`` (shared ENU, at ``t_pos``; None: unknown) and
        forecast against its intent, the state updated (see the module)."""
        p = self.policy
        tr = self._tracks.setdefault(uid, _Track(since_s=now))
        vols = intent.volumes
        started = now >= min(vol.t_start_s for vol in vols)
        if pos is None:
            d_now, d_space = math.nan, math.nan
        else:
            d_now = float(signed_distance_m(vols, [t_pos], pos[None])[0])
            d_space = float(distance_outside_m(vols, pos[None])[0])
        exit_s = None
        if fc is not None:
            ahead = (fc.t_s > now) & (fc.t_s <= now + p.lookahead_s) & (fc.t_s >= min(vol.t_start_s for vol in vols))
            if ahead.any():
                d = signed_distance_m(vols, fc.t_s[ahead], fc.pos_m[ahead])
                out = np.flatnonzero(d > p.enter_out_m)
                exit_s = float(fc.t_s[ahead][out[0]]) if out.size else None
        monitored = started and flying and pos is not None
        outside = monitored and d_now > p.enter_out_m
        inside_deep = not monitored or d_now <= -p.leave_in_m
        tr.inside_since_s = (tr.inside_since_s if tr.inside_since_s is not None else now) if inside_deep else None
        tr.predicted_run = tr.predicted_run + 1 if (exit_s is not None and flying) else 0
        if tr.predicted_run >= p.confirm_cycles:
            tr.last_predicted_s = now
        new = tr.state
        if outside:
            new = ConformanceState.NONCONFORMING
        elif tr.state is ConformanceState.NONCONFORMING and tr.inside_since_s is not None and now - tr.inside_since_s >= p.leave_s:
            new = ConformanceState.CONFORMING
        if new is not ConformanceState.NONCONFORMING:
            predicting = tr.predicted_run >= p.confirm_cycles
            held = tr.last_predicted_s is not None and now - tr.last_predicted_s < p.leave_s and monitored
            if predicting and (monitored or not started):
                new = ConformanceState.PREDICTED_NONCONFORMING
            elif new is ConformanceState.PREDICTED_NONCONFORMING and not held:
                new = ConformanceState.CONFORMING
        self._enter(uid, tr, new, now, d_now, exit_s)
        return ConformanceStatus(
            uid,
            intent.source,
            tr.state,
            tr.since_s,
            d_now,
            d_space,
            tr.outside_since_s,
            exit_s,
            tr.warned_s,
            len(vols),
            _reason(tr.state, started, flying, pos is not None, d_now, exit_s, now),
        )

    def _enter(self, uid: str, tr: _Track, new: ConformanceState, now: float, d_now: float, exit_s: float | None) -> None:
        if new is tr.state:
            return
        old = tr.state
        if new is ConformanceState.NONCONFORMING:
            tr.outside_since_s = now
        else:
            tr.outside_since_s = None
        if new is ConformanceState.PREDICTED_NONCONFORMING:
            tr.warned_s = now
        elif new is ConformanceState.CONFORMING:
            tr.warned_s = None
        tr.state, tr.since_s = new, now
        level = logging.WARNING if _RANK[new] > _RANK[old] else logging.INFO
        ahead = f", predicted outside at +{exit_s - now:.1f} s" if exit_s is not None else ""
        log.log(level, "vehicle %s: %s -> %s (distance %.1f m%s)", uid, old.value, new.value, d_now, ahead)


def _reason(state: ConformanceState, started: bool, flying: bool, has_pos: bool, d_now: float, exit_s: float | None, now: float) -> str:
    if not has_pos:
        return "no position"
    if not flying:
        return "not flying"
    if not started:
        return "its intent has not begun" + (f"; predicted outside {exit_s - now:.1f} s ahead" if exit_s is not None else "")
    if state is ConformanceState.NONCONFORMING:
        return "no volume is active now" if math.isinf(d_now) else f"outside its volumes by {d_now:.1f} m"
    if state is ConformanceState.PREDICTED_NONCONFORMING:
        return f"its forecast leaves its volumes {exit_s - now:.1f} s ahead" if exit_s is not None else "its forecast left its volumes within the last cycles"
    return f"inside its volumes ({-d_now:.1f} m from their edge)"
