"""Conflict detection along forecasts and from current states, and DAIDALUS-style alerting.

- :mod:`~service.conflicts.engine`: every pair that loses separation, or only the worst K in bounded
  memory; the definitions it computes exactly;
- :mod:`~service.conflicts.segments`: its input as linear segments, and the exact per-segment solution;
- :mod:`~service.conflicts.broadphase`: the candidate pairs, from boxes on a grid or a k-d tree;
- :mod:`~service.conflicts.reference`: the all-pairs references the engine is tested against;
- :mod:`~service.conflicts.alerts`: times to loss turned into alert levels that do not flicker;
The live vehicles' conflicts are found by :mod:`service.live.conflicts`, in the live cycle.

``trajcast bench conflicts`` is :mod:`trajcast.bench.conflicts`.
"""
