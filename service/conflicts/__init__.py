"""Conflict detection along forecasts and from current states, and DAIDALUS-style alerting.

:mod:`service.conflicts.engine` finds every pair that loses separation (broad phase on a spatial
index, exact narrow phase; :func:`detect_worst` keeps only the worst K, in bounded memory);
:mod:`service.conflicts.alerts` turns times to loss into alert levels that do not flicker; :mod:`trajcast.bench.conflicts` is ``trajcast bench conflicts``.
"""

from service.conflicts.alerts import AlertLevel, AlertPolicy, AlertThresholds, AlertTracker, level_for, pair_key, raw_levels
from service.conflicts.engine import (
    DEFAULT_H_SEP_M,
    DEFAULT_V_SEP_M,
    Conflict,
    Detection,
    all_pairs_state_based,
    detect,
    detect_brute_force,
    detect_state_based,
    detect_state_based_worst,
    detect_worst,
)

__all__ = [
    "DEFAULT_H_SEP_M",
    "DEFAULT_V_SEP_M",
    "AlertLevel",
    "AlertPolicy",
    "AlertThresholds",
    "AlertTracker",
    "Conflict",
    "Detection",
    "all_pairs_state_based",
    "detect",
    "detect_brute_force",
    "detect_state_based",
    "detect_state_based_worst",
    "detect_worst",
    "level_for",
    "pair_key",
    "raw_levels",
]
