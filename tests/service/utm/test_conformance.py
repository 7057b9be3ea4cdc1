"""Conformance states cycle by cycle: the warning from the forecast, the exit, the hysteresis back, and
the intents declared by a plan and by a mission."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.missions import MissionItem
from service.forecast import Forecast
from service.live.plans import DeclaredPlan
from service.utm.conformance import ConformanceMonitor, ConformancePolicy, ConformanceState
from service.utm.declared import PLAN_H_BUFFER_M, PLAN_TIME_SLACK_S, DeclaredIntent, DeclaredSource, mission_volumes, plan_volumes
from service.utm.volumes import Volume, contains

STRIP = np.array([[-50.0, -20.0], [2000.0, -20.0], [2000.0, 20.0], [-50.0, 20.0]])
CORRIDOR = DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, (Volume(STRIP, 0.0, 50.0, 0.0, 1000.0),), 0.0)


def straight(now: float, pos: np.ndarray, vel: np.ndarray, horizon_s: float = 60.0) -> Forecast:
    t = now + np.arange(1.0, horizon_s + 1.0)
    p = pos + (t - now)[:, None] * vel
    return Forecast(t, p, np.ones_like(p), p, "test@1", 0.9)


def run(monitor: ConformanceMonitor, side_m_s: float, t0: float, t1: float, turn_s: float, back_s: float | None = None) -> list[tuple[float, object]]:
    """A vehicle east at 5 m/s, sideways at side_m_s from turn_s (back towards the middle from back_s), 0.5 s cycles."""
    out = []
    y = 0.0
    for now in np.arange(t0, t1, 0.5):
        vy = 0.0 if now < turn_s else side_m_s
        if back_s is not None and now >= back_s:
            vy = -side_m_s if y > 0.0 else 0.0
        y = max(y + 0.5 * vy, 0.0) if now >= turn_s else 0.0
        pos = np.array([5.0 * now, y, 25.0])
        st = monitor.assess("v", CORRIDOR, float(now), pos, float(now), True, straight(float(now), pos, np.array([5.0, vy, 0.0])))
        out.append((float(now), st))
    return out


def test_warned_before_the_exit_with_the_exit_time_and_how_long_before() -> None:
    monitor = ConformanceMonitor(policy=ConformancePolicy(lookahead_s=30.0))
    got = run(monitor, 1.0, 10.0, 60.0, turn_s=20.0)
    states = [st.state for _, st in got]
    first_warn = next(t for t, st in got if st.state is ConformanceState.PREDICTED_NONCONFORMING)
    first_out = next(t for t, st in got if st.state is ConformanceState.NONCONFORMING)
    assert states[0] is ConformanceState.CONFORMING and first_warn < first_out
    # y passes 21 m (out by the 1 m threshold) 21 s after the turn
    assert first_out == pytest.approx(20.0 + 21.0, abs=0.6)
    warned = next(st for _, st in got if st.state is ConformanceState.PREDICTED_NONCONFORMING)
    assert warned.predicted_exit_s == pytest.approx(first_out, abs=1.1)
    out = next(st for _, st in got if st.state is ConformanceState.NONCONFORMING)
    assert out.outside_since_s == first_out and out.warned_s == first_warn
    assert out.warning_lead_s == pytest.approx(first_out - first_warn)
    assert out.distance_m > 1.0 and "outside its volumes" in out.reason


def test_back_inside_it_conforms_again_only_after_the_hysteresis() -> None:
    policy = ConformancePolicy()
    monitor = ConformanceMonitor(policy=policy)
    got = run(monitor, 2.0, 10.0, 80.0, turn_s=20.0, back_s=35.0)
    states = [(t, st.state) for t, st in got]
    out_t = [t for t, s in states if s is ConformanceState.NONCONFORMING]
    assert out_t, "never left"
    last_out = max(out_t)
    inside_deep = next(t for t, st in got if t > min(out_t) and st.distance_m <= -policy.leave_in_m)
    assert last_out >= inside_deep + policy.leave_s - 0.5 - 1e-9  # held for leave_s once back in by leave_in_m
    assert states[-1][1] is ConformanceState.CONFORMING


def test_a_single_cycle_of_predicted_exit_does_not_warn() -> None:
    monitor = ConformanceMonitor()
    pos = np.array([100.0, 0.0, 25.0])
    st = monitor.assess("v", CORRIDOR, 20.0, pos, 20.0, True, straight(20.0, pos, np.array([0.0, 5.0, 0.0])))
    assert st.state is ConformanceState.CONFORMING and st.predicted_exit_s is not None  # predicted, not yet confirmed
    st = monitor.assess("v", CORRIDOR, 20.5, pos, 20.5, True, straight(20.5, pos, np.array([5.0, 0.0, 0.0])))
    assert st.state is ConformanceState.CONFORMING and st.predicted_exit_s is None


def test_not_flying_or_before_the_intent_it_is_not_out() -> None:
    monitor = ConformanceMonitor()
    far = np.array([500.0, 500.0, 25.0])
    st = monitor.assess("v", CORRIDOR, 20.0, far, 20.0, False, None)
    assert st.state is ConformanceState.CONFORMING and st.reason == "not flying"
    later = DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, (Volume(CORRIDOR.volumes[0].polygon_enu_m, 0.0, 50.0, 100.0, 200.0),), 0.0)
    st = monitor.assess("w", later, 20.0, far, 20.0, True, None)
    assert st.state is ConformanceState.CONFORMING and "not begun" in st.reason
    st = monitor.assess("w", later, 250.0, np.array([0.0, 0.0, 25.0]), 250.0, True, None)
    assert st.state is ConformanceState.NONCONFORMING and math.isinf(st.distance_m) and "no volume" in st.reason


def test_a_plan_is_a_buffered_4d_corridor_with_time_slack() -> None:
    plan = DeclaredPlan(np.array([110.0, 130.0]), np.array([[100.0, 0.0, 30.0], [100.0, 100.0, 30.0]]), None)
    vols = plan_volumes(plan, 100.0, np.array([0.0, 0.0, 30.0]))
    t = np.array([105.0, 120.0, 120.0, 130.0 + PLAN_TIME_SLACK_S - 0.1])
    p = np.array([[50.0, 0.0, 30.0], [100.0, 50.0, 30.0], [100.0 + PLAN_H_BUFFER_M - 0.5, 50.0, 30.0], [100.0, 100.0, 30.0]])
    assert contains(vols, t, p).all()
    assert not contains(vols, [120.0], [[100.0 + PLAN_H_BUFFER_M + 0.5, 50.0, 30.0]]).any()
    assert not contains(vols, [130.0 + PLAN_TIME_SLACK_S + 0.1], [[100.0, 100.0, 30.0]]).any()


def item(seq: int, command: int) -> MissionItem:
    return MissionItem(seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0, True)


def test_a_mission_is_a_corridor_along_its_legs_at_every_time() -> None:
    commands = (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LAND)
    items = [item(k, c) for k, c in enumerate(commands)]
    enu = np.array([[math.nan, math.nan, 20.0], [math.nan] * 3, [200.0, 0.0, 20.0], [200.0, 100.0, math.nan]])
    vols = mission_volumes(items, enu, np.array([0.0, 0.0, 0.0]))
    assert len(vols) == 3  # climb, leg, landing leg (the speed change has no place)
    inside = np.array([[0.0, 0.0, 10.0], [100.0, 5.0, 22.0], [200.0, 50.0, 20.0], [200.0, 100.0, -30.0]])
    assert contains(vols, np.full(4, 1e6), inside).all()  # at any time; the landing column reaches down
    assert not contains(vols, [0.0], [[100.0, 40.0, 20.0]]).any()


def test_the_stream_frame_carries_each_vehicles_conformance_and_an_alert_for_those_off_their_intent() -> None:
    from service.schemas.stream import StreamFilter
    from service.stream.hub import StreamHub
    from tests.service.test_stream import hand_made_snapshot, view_of

    snap = hand_made_snapshot()
    a, b, _c = (v.uid for v in snap.vehicles)
    monitor = ConformanceMonitor()
    inside = monitor.assess(a, CORRIDOR, 100.0, np.array([0.0, 0.0, 10.0]), 100.0, True, None)
    outside = monitor.assess(b, CORRIDOR, 100.0, np.array([1000.0, 60.0, 10.0]), 100.0, True, None)
    assert (inside.state, outside.state) == (ConformanceState.CONFORMING, ConformanceState.NONCONFORMING)
    frame = StreamHub().build(snap, (), None, None, force=True, conformance={a: inside, b: outside})
    assert frame is not None
    vehicles, alerts = view_of(frame)
    va, vb, vc = vehicles
    assert va["conformance"]["state"] == "conforming" and vc["conformance"] is None
    assert vb["conformance"]["state"] == "nonconforming" and vb["conformance"]["distance_m"] == pytest.approx(40.0)
    [alert] = alerts
    assert (alert["kind"], alert["vehicle"], alert["level"], alert["state"]) == ("conformance", b, "warning", "nonconforming")
    assert view_of(frame, StreamFilter(vehicles=frozenset({a})))[1] == []  # the alert follows its vehicle through the filters


def test_the_live_cycles_monitor_takes_the_submitted_volumes_then_the_plan_then_the_mission() -> None:
    """A bridge vehicle (MAVLink frames ingested) with a downloaded mission: its mission is its intent
    until a plan is declared, and submitted volumes win over both."""
    from service.live.plans import PlanStore
    from tests.service.bridge.test_bridge import ADDR
    from tests.service.test_live_missions import with_mission

    bridge, v = with_mission([(100.0, 0.0, 20.0), (100.0, 100.0, 20.0)])
    for k in range(11):  # east at 5 m/s, 20 m up, 40 m north: the corridor starts where it is when first seen
        bridge.ingest([v.heartbeat(), v.local(1000 + 100 * k, (40.0, 0.5 * k, -20.0), (0.0, 5.0, 0.0))], [ADDR] * 2, now_s=1000.0 + 0.1 * k)
    plans = PlanStore()
    monitor = ConformanceMonitor()
    [st] = monitor.update(1001.0, bridge.vehicles(), {}, plans, bridge).values()
    assert st.source is DeclaredSource.MISSION and st.volumes == 2 and st.state is ConformanceState.CONFORMING
    bridge.ingest([v.heartbeat(), v.local(2200, (120.0, 0.0, -20.0), (0.0, 0.0, 0.0))], [ADDR] * 2, now_s=1001.2)  # 80 m off its first leg
    info = bridge.vehicles()[0]
    [st] = monitor.update(1001.2, [info], {}, plans, bridge).values()
    assert st.source is DeclaredSource.MISSION and st.state is ConformanceState.NONCONFORMING and st.distance_m > 60.0
    here = np.array(info.position_enu_m)
    plans.put(info.uid, DeclaredPlan(np.array([1030.0]), np.array([[here[0] + 100.0, here[1], here[2]]]), None))
    [st] = monitor.update(1001.5, [info], {}, plans, bridge).values()
    assert st.source is DeclaredSource.PLAN and st.distance_m < 0  # its plan starts where it is
    monitor.store.put(info.uid, CORRIDOR.volumes, 1002.0)
    [st] = monitor.update(1002.0, [info], {}, plans, bridge).values()
    assert st.source is DeclaredSource.OPERATIONAL_INTENT and st.state is ConformanceState.NONCONFORMING  # 40 m north of the strip
    assert monitor.store.delete(info.uid) and not monitor.store.delete(info.uid)


def test_the_thresholds_are_settings_checked_at_start_up() -> None:
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    base = {"auth": False}
    policy = ServiceSettings(**base, conformance_lookahead_s=12.0, conformance_enter_out_m=2.5, conformance_confirm_cycles=3).conformance_policy()
    assert (policy.lookahead_s, policy.enter_out_m, policy.confirm_cycles) == (12.0, 2.5, 3)
    assert ServiceSettings(**base).conformance_policy() == ConformancePolicy()  # the defaults are the policy's own
    for name, bad in (("conformance_lookahead_s", 0.0), ("conformance_leave_s", -1.0), ("conformance_confirm_cycles", 0)):
        with pytest.raises(ValidationError, match=name):
            ServiceSettings(**base, **{name: bad})
