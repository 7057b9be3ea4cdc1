"""DAIDALUS-style alert levels by time to loss of separation, with M-of-N and hysteresis.

Raw level (per detection cycle, per pair): :func:`level_for` of the time to first loss,
t_first_loss - now: WARNING when <= ``warning_s`` (15 s; a pair already in loss has a time to loss
<= 0), CAUTION when <= ``caution_s`` (30 s), ADVISORY when <= ``advisory_s`` (60 s), else NONE (also
for a pair with no predicted loss).

Reported level (:class:`AlertTracker`, per pair key, one :meth:`AlertTracker.update` per cycle):

- **raising (M of N)**: the reported level rises to the highest level L such that at least ``m`` of
  the pair's last ``n`` raw levels (default 2 of 3) were >= L; a single-cycle flicker never raises;
- **lowering (hysteresis)**: a reported level L is kept while the raw level has been below L for
  less than ``hysteresis_s`` (default 4 s), measured from the first cycle of the current unbroken run
  of raw levels below L; then the reported level drops to the highest level still held that way
  (at least the current raw level), possibly straight to NONE;
- **forgetting**: pairs tracked but absent from a cycle's raw levels count as NONE in that cycle; a
  pair whose raw level has been NONE for ``forget_after_s`` (default 30 s) is dropped (as if never seen).

Times are seconds on any monotonic clock: ``now_s`` is passed explicitly (tests) or read from the
injected ``clock`` (default :func:`time.monotonic`); it must not go backwards.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Generic, TypeVar

from service.conflicts.engine import Conflict
from trajcast.errors import ConflictError

log = logging.getLogger(__name__)

K = TypeVar("K", bound=Hashable)


class AlertLevel(IntEnum):
    """Ordered: a higher value is more urgent."""

    NONE = 0
    ADVISORY = 1
    CAUTION = 2
    WARNING = 3


_LEVELS_UP = (AlertLevel.ADVISORY, AlertLevel.CAUTION, AlertLevel.WARNING)


def _finite(name: str, value: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConflictError(f"{name}: not a number ({value!r})") from None
    if not math.isfinite(x):
        raise ConflictError(f"{name}: must be finite (got {value!r})")
    return x


@dataclass(frozen=True)
class AlertThresholds:
    """Times to loss (s) at or below which each level is raised: 0 <= warning_s <= caution_s <= advisory_s."""

    warning_s: float = 15.0
    caution_s: float = 30.0
    advisory_s: float = 60.0

    def __post_init__(self) -> None:
        w = _finite("warning_s", self.warning_s)
        c = _finite("caution_s", self.caution_s)
        a = _finite("advisory_s", self.advisory_s)
        if w < 0.0:
            raise ConflictError(f"warning_s: must be >= 0 s (got {w:g})")
        if c < w:
            raise ConflictError(f"caution_s: must be >= warning_s ({c:g} < {w:g})")
        if a < c:
            raise ConflictError(f"advisory_s: must be >= caution_s ({a:g} < {c:g})")


def level_for(time_to_loss_s: float | None, thresholds: AlertThresholds = AlertThresholds()) -> AlertLevel:
    """The raw level for a time to first loss (s); None or +inf (no predicted loss) is NONE."""
    if time_to_loss_s is None:
        return AlertLevel.NONE
    try:
        t = float(time_to_loss_s)
    except (TypeError, ValueError):
        raise ConflictError(f"time_to_loss_s: not a number ({time_to_loss_s!r})") from None
    if math.isnan(t) or t == -math.inf:
        raise ConflictError(f"time_to_loss_s: must be a number or +inf (got {time_to_loss_s!r})")
    if t <= thresholds.warning_s:
        return AlertLevel.WARNING
    if t <= thresholds.caution_s:
        return AlertLevel.CAUTION
    if t <= thresholds.advisory_s:
        return AlertLevel.ADVISORY
    return AlertLevel.NONE


def pair_key(a: K, b: K) -> tuple[K, K]:
    """The opaque key of a pair of vehicle uids, independent of their order (uids must be orderable)."""
    if a == b:
        raise ConflictError(f"pair_key: a vehicle cannot conflict with itself ({a!r})")
    return (a, b) if a < b else (b, a)  # type: ignore[operator]


def raw_levels(
    conflicts: Iterable[Conflict], uids: Sequence[K], now_s: float = 0.0, thresholds: AlertThresholds = AlertThresholds()
) -> dict[tuple[K, K], AlertLevel]:
    """Raw levels of one cycle's conflicts, keyed by :func:`pair_key` of ``uids[i]``, ``uids[j]``.

    ``now_s`` is the current time in the forecasts' time base (time to loss = t_first_loss_s - now_s).
    """
    now = _finite("now_s", now_s)
    out: dict[tuple[K, K], AlertLevel] = {}
    for c in conflicts:
        if not (0 <= c.i < len(uids) and 0 <= c.j < len(uids)):
            raise ConflictError(f"uids: {len(uids)} given, conflict refers to vehicles {c.i} and {c.j}")
        out[pair_key(uids[c.i], uids[c.j])] = level_for(c.t_first_loss_s - now, thresholds)
    return out


@dataclass(frozen=True)
class AlertPolicy:
    """M of N to raise, hysteresis to lower, and when to forget a quiet pair (seconds)."""

    m: int = 2
    n: int = 3
    hysteresis_s: float = 4.0
    forget_after_s: float = 30.0

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or self.n < 1:
            raise ConflictError(f"n: must be an integer >= 1 (got {self.n!r})")
        if not isinstance(self.m, int) or not 1 <= self.m <= self.n:
            raise ConflictError(f"m: must be an integer in [1, n = {self.n}] (got {self.m!r})")
        if _finite("hysteresis_s", self.hysteresis_s) < 0.0:
            raise ConflictError(f"hysteresis_s: must be >= 0 s (got {self.hysteresis_s:g})")
        if _finite("forget_after_s", self.forget_after_s) <= 0.0:
            raise ConflictError(f"forget_after_s: must be > 0 s (got {self.forget_after_s:g})")


@dataclass
class _PairState:
    window: deque[AlertLevel]  # the last n raw levels
    reported: AlertLevel = AlertLevel.NONE
    below_since: dict[AlertLevel, float] = field(default_factory=dict)  # level -> first cycle of the run of raw levels below it
    last_active_s: float = 0.0  # last cycle with a raw level above NONE


class AlertTracker(Generic[K]):
    """Raw per-cycle levels in, reported levels out, per pair key (see the module docstring)."""

    def __init__(self, policy: AlertPolicy = AlertPolicy(), clock: Callable[[], float] = time.monotonic) -> None:
        self.policy = policy
        self._clock = clock
        self._pairs: dict[K, _PairState] = {}
        self._last_now: float | None = None

    def __len__(self) -> int:
        return len(self._pairs)

    def __contains__(self, key: object) -> bool:
        return key in self._pairs

    def reported(self, key: K) -> AlertLevel:
        """The reported level of a pair (NONE if not tracked)."""
        state = self._pairs.get(key)
        return state.reported if state is not None else AlertLevel.NONE

    def adopt(self, key: K, reported: AlertLevel, now_s: float) -> None:
        """Track a pair from another tracker's reported level (a pair whose work moved here): as if its
        last n raw levels had been that level, so it is neither raised again nor lowered before
        hysteresis says so. A pair already tracked is left as it is."""
        if key in self._pairs or reported <= AlertLevel.NONE:
            return
        now = _finite("now_s", now_s)
        self._pairs[key] = _PairState(deque([reported] * self.policy.n, maxlen=self.policy.n), reported=reported, last_active_s=now)

    def update(self, raw: Mapping[K, AlertLevel], now_s: float | None = None) -> dict[K, AlertLevel]:
        """One detection cycle: the raw level of every pair in conflict now (absent pairs are NONE).

        Returns the reported level of every pair still tracked after this cycle (NONE included).
        """
        now = _finite("now_s", self._clock() if now_s is None else now_s)
        if self._last_now is not None and now < self._last_now:
            raise ConflictError(f"now_s: {now:g} is earlier than the previous update ({self._last_now:g})")
        self._last_now = now
        levels: dict[K, AlertLevel] = {}
        for key, value in raw.items():
            try:
                levels[key] = AlertLevel(value)
            except ValueError:
                raise ConflictError(f"raw: level {value!r} of pair {key!r} is not an AlertLevel") from None
        for key, level in levels.items():
            if key not in self._pairs and level > AlertLevel.NONE:
                self._pairs[key] = _PairState(deque(maxlen=self.policy.n), last_active_s=now)
        out: dict[K, AlertLevel] = {}
        for key in list(self._pairs):
            state = self._pairs[key]
            self._step(state, levels.get(key, AlertLevel.NONE), now)
            if now - state.last_active_s >= self.policy.forget_after_s:
                log.debug("pair %r forgotten: quiet for %.1f s", key, now - state.last_active_s)
                del self._pairs[key]
                continue
            out[key] = state.reported
        return out

    def _step(self, state: _PairState, level: AlertLevel, now: float) -> None:
        p = self.policy
        state.window.append(level)
        if level > AlertLevel.NONE:
            state.last_active_s = now
        for lv in _LEVELS_UP:
            if level >= lv:
                state.below_since.pop(lv, None)
            else:
                state.below_since.setdefault(lv, now)
        m_of_n = AlertLevel.NONE
        for lv in _LEVELS_UP:
            if sum(1 for w in state.window if w >= lv) >= p.m:
                m_of_n = lv
        if m_of_n > state.reported:
            state.reported = m_of_n
            return
        held = AlertLevel.NONE
        for lv in reversed(_LEVELS_UP):
            if lv > state.reported:
                continue
            since = state.below_since.get(lv)
            if since is None or now - since < p.hysteresis_s:
                held = lv
                break
        state.reported = held
