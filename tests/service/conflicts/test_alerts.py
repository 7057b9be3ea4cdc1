"""Alert levels by time to loss, M-of-N raising, hysteresis lowering, forgetting, and the engine feeding them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.conflicts.alerts import AlertLevel, AlertPolicy, AlertThresholds, AlertTracker, level_for, pair_key, raw_levels
from service.conflicts.engine import Conflict, detect
from trajcast.errors import ConflictError

N, A, C, W = AlertLevel.NONE, AlertLevel.ADVISORY, AlertLevel.CAUTION, AlertLevel.WARNING
KEY = ("uav-1", "uav-2")


def run(levels: list[AlertLevel], tracker: AlertTracker | None = None, t0: float = 0.0, step_s: float = 1.0) -> list[AlertLevel]:
    """Feed one raw level per cycle for KEY; the reported level after each cycle."""
    tracker = AlertTracker() if tracker is None else tracker  # an empty tracker is falsy (len 0)
    out = []
    for k, lv in enumerate(levels):
        tracker.update({KEY: lv}, now_s=t0 + k * step_s)
        out.append(tracker.reported(KEY))
    return out


@pytest.mark.parametrize(
    ("ttl", "level"),
    [(-3.0, W), (0.0, W), (15.0, W), (15.01, C), (30.0, C), (30.5, A), (60.0, A), (60.01, N), (1e9, N), (math.inf, N), (None, N)],
)
def test_level_for_default_thresholds(ttl: float | None, level: AlertLevel) -> None:
    assert level_for(ttl) is level


def test_level_for_custom_thresholds_and_bad_values() -> None:
    th = AlertThresholds(warning_s=10.0, caution_s=20.0, advisory_s=40.0)
    assert [level_for(t, th) for t in (5, 12, 25, 45)] == [W, C, A, N]
    for bad in (math.nan, -math.inf, "soon"):
        with pytest.raises(ConflictError, match="time_to_loss_s"):
            level_for(bad)  # type: ignore[arg-type]
    with pytest.raises(ConflictError, match="caution_s"):
        AlertThresholds(warning_s=20.0, caution_s=10.0)
    with pytest.raises(ConflictError, match="advisory_s"):
        AlertThresholds(advisory_s=20.0)
    with pytest.raises(ConflictError, match="warning_s"):
        AlertThresholds(warning_s=-1.0)
    with pytest.raises(ConflictError, match="advisory_s"):
        AlertThresholds(advisory_s=math.inf)


def test_raised_only_after_two_of_three() -> None:
    assert run([W, W, W]) == [N, W, W]
    assert run([C, W, W]) == [N, C, W]  # 2 of 3 >= CAUTION at the second cycle, >= WARNING at the third
    assert run([W, N, W]) == [N, N, W]  # two of the last three, not consecutive
    assert run([A, C, W]) == [N, A, C]


def test_single_cycle_flicker_does_not_raise() -> None:
    assert run([W, N, N, W, N, N, W, N, N]) == [N] * 9
    assert run([N, C, N, N, W, N, N, A]) == [N] * 8


def test_lowering_waits_hysteresis() -> None:
    # raised at t = 1; raw NONE from t = 2: still WARNING while below for < 4 s, i.e. until t = 5
    assert run([W, W, N, N, N, N, N, N]) == [N, W, W, W, W, W, N, N]
    # WARNING -> CAUTION raw: lowered to CAUTION (the level still held) after 4 s, not to NONE
    assert run([W, W, C, C, C, C, C, C]) == [N, W, W, W, W, W, C, C]
    # a cycle back at WARNING restarts the count
    assert run([W, W, N, N, W, N, N, N, N, N]) == [N, W, W, W, W, W, W, W, W, N]
    # a slower cycle: 0.5 s steps, the same 4 s
    out = run([W, W] + [N] * 10, step_s=0.5)
    assert out.index(N, 1) == 2 + 8  # first NONE at 4 s after the first cycle below
    # no hysteresis: lowered at once
    assert run([W, W, N], AlertTracker(AlertPolicy(hysteresis_s=0.0))) == [N, W, N]


def test_raise_during_hysteresis() -> None:
    assert run([C, C, N, W, W, N]) == [N, C, C, C, W, W]


def test_absent_pairs_count_as_none_and_are_forgotten() -> None:
    tr: AlertTracker[tuple[str, str]] = AlertTracker(AlertPolicy(forget_after_s=10.0))
    other = ("uav-3", "uav-4")
    assert tr.update({KEY: W, other: C}, now_s=0.0) == {KEY: N, other: N}
    assert tr.update({KEY: W, other: C}, now_s=1.0) == {KEY: W, other: C}
    for t in range(2, 6):
        out = tr.update({KEY: W}, now_s=float(t))  # other absent: NONE for it
    assert out == {KEY: W, other: C}  # other still held: below for 4 s only at t = 6
    assert tr.update({KEY: W}, now_s=6.0)[other] is N
    assert other in tr
    out = tr.update({KEY: W}, now_s=11.0)  # other quiet since t = 1: forgotten at t >= 11
    assert other not in tr and other not in out and len(tr) == 1
    # when it comes back it starts afresh: one cycle does not raise
    assert tr.update({KEY: W, other: W}, now_s=12.0)[other] is N
    # a pair never seen above NONE is not tracked
    tr.update({("a", "b"): N}, now_s=13.0)
    assert ("a", "b") not in tr
    assert tr.reported(("x", "y")) is N


def test_injected_clock_and_time_checks() -> None:
    now = [100.0]
    tr: AlertTracker[str] = AlertTracker(clock=lambda: now[0])
    tr.update({"p": W})
    now[0] = 101.0
    assert tr.update({"p": W}) == {"p": W}
    with pytest.raises(ConflictError, match="now_s"):
        tr.update({"p": W}, now_s=50.0)
    with pytest.raises(ConflictError, match="now_s"):
        tr.update({"p": W}, now_s=math.nan)
    with pytest.raises(ConflictError, match="raw"):
        tr.update({"p": 7}, now_s=102.0)  # type: ignore[dict-item]


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [(dict(m=3, n=2), "m"), (dict(m=0), "m"), (dict(n=0), "n"), (dict(hysteresis_s=-1.0), "hysteresis_s"), (dict(forget_after_s=0.0), "forget_after_s")],
)
def test_bad_policy(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ConflictError, match=name):
        AlertPolicy(**kwargs)  # type: ignore[arg-type]


def test_m_of_n_configurable() -> None:
    tr = AlertTracker(AlertPolicy(m=3, n=4))
    assert run([W, W, N, W, W], tr) == [N, N, N, W, W]
    assert run([W], AlertTracker(AlertPolicy(m=1, n=1))) == [W]


def test_raw_levels_from_conflicts() -> None:
    c = Conflict(0, 2, 25.0, 30.0, 27.0, 3.0, 1.0, 50.0, 15.0)
    uids = [7, 3, 5]
    assert raw_levels([c], uids) == {(5, 7): C}
    assert raw_levels([c], uids, now_s=12.0) == {(5, 7): W}  # 13 s to loss
    assert raw_levels([c], uids, now_s=-40.0) == {(5, 7): N}
    assert pair_key("b", "a") == pair_key("a", "b") == ("a", "b")
    with pytest.raises(ConflictError, match="pair_key"):
        pair_key(1, 1)
    with pytest.raises(ConflictError, match="uids"):
        raw_levels([c], uids[:2])


def test_engine_to_alerts_converging_pair() -> None:
    """Two drones closing head-on at 20 m/s from 2 km: forecasts every 1 s cycle, 60 s ahead."""
    uids = ["a", "b"]
    tracker: AlertTracker[tuple[str, str]] = AlertTracker()
    reported = []
    lead = np.arange(0.0, 61.0, 1.0)
    for now in np.arange(0.0, 100.0, 1.0):
        t = now + lead
        pos = np.stack([np.column_stack([-1000 + 10 * t, 0 * t, 50 + 0 * t]), np.column_stack([1000 - 10 * t, 0 * t, 50 + 0 * t])])
        conflicts = detect(t, pos)
        raw = raw_levels(conflicts, uids, now_s=now)
        reported.append(tracker.update(raw, now_s=now).get(("a", "b"), N))
    # loss at 97.5 s: raw ADVISORY from 37.5 s before (t >= 38), CAUTION from 68, WARNING from 83
    first = {lv: reported.index(lv) for lv in (A, C, W)}
    assert first == {A: 39, C: 69, W: 84}  # one cycle later each: 2 of 3
    assert reported[:39] == [N] * 39
