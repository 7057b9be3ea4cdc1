"""Intent sources: the guess for a vehicle with none, the spread it adds, and where the live cycle gets them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.registry import Registry
from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.forecast import ForecastEngine, ForecastInput
from service.intent import (
    LAG_S,
    IntentSource,
    SpreadTable,
    guess_setpoints,
    history_turn_rate_rad_s,
    intent_half_width_m,
    path_turn_rate_rad_s,
    spread_table,
    turn_rate_rad_s,
)
from service.live.forecasts import forecast_input
from service.live.plans import DeclaredPlan
from tests.service.bridge.test_bridge import REF, FakeClock, homed


def test_with_no_intent_the_setpoints_lead_the_motion_by_the_lag_and_move_on_at_its_velocity() -> None:
    t = np.arange(21) * 0.1
    vel = np.array([4.0, -2.0, 0.5])
    pos = np.array([10.0, 20.0, 30.0]) + t[:, None] * vel
    hist, future = guess_setpoints(t, pos, t[-1] + np.array([1.0, 10.0]))
    np.testing.assert_allclose(hist, pos + LAG_S * vel, atol=1e-9)
    np.testing.assert_allclose(future, pos[-1] + np.array([[1.0 + LAG_S], [10.0 + LAG_S]]) * vel, atol=1e-9)


def test_the_shipped_spread_table_has_every_source_and_grows_with_lead_without_intent() -> None:
    table = spread_table()
    assert table is not None and set(table.cells) == set(IntentSource) and table.lead_s[0] == 1.0 and table.lead_s[-1] == 60.0
    for src in IntentSource:
        c = table.cells[src]
        assert np.all(np.isfinite(c)) and np.all(c >= 0) and np.all(c[..., [0, 2]] <= 1.0)  # a model interval is only ever scaled down
    lead = np.array([10.0, 30.0, 60.0])
    model = np.full((3, 3), 0.5)
    for turn in (0.0, 0.3):
        none = intent_half_width_m(model, IntentSource.NONE, lead, 4.0, turn, table)
        plan = intent_half_width_m(model, IntentSource.DECLARED_PLAN, lead, 4.0, turn, table)
        assert none is not None and plan is not None
        assert np.all(none >= model) and np.all(np.diff(none[:, 0]) > 0)  # wider the further ahead
        assert np.all(none[:, :2] > 10 * plan[:, :2])  # knowing the plan is worth an order of magnitude
    assert intent_half_width_m(model, IntentSource.NONE, lead, 4.0, 0.0, None) is model  # no table: the model's own
    round_trip = SpreadTable.from_json(table.to_json())
    for src in IntentSource:
        np.testing.assert_allclose(round_trip.cells[src], table.cells[src], atol=1e-6)


def test_a_spread_table_with_cells_of_the_wrong_shape_or_sign_is_refused() -> None:
    table = spread_table()
    assert table is not None
    d = table.to_json()
    d["cells"]["none"] = d["cells"]["none"][:-1]  # type: ignore[index]
    with pytest.raises(ValueError, match="none cells have shape"):
        SpreadTable.from_json(d)
    d = table.to_json()
    d["cells"]["mission"][0][0][0][1] = -1.0  # type: ignore[index]
    with pytest.raises(ValueError, match="mission cells"):
        SpreadTable.from_json(d)


def test_the_turn_rate_of_a_history_and_of_a_planned_path() -> None:
    t = np.arange(21) * 0.1
    omega, speed = 0.2, 4.0
    arc = np.column_stack([speed / omega * np.sin(omega * t), speed / omega * (1 - np.cos(omega * t)), np.full_like(t, 20.0)])
    line = np.column_stack([speed * t, np.zeros_like(t), np.full_like(t, 20.0)])
    assert history_turn_rate_rad_s(t, arc) == pytest.approx(omega, rel=0.02)
    assert history_turn_rate_rad_s(t, line) == pytest.approx(0.0, abs=1e-9)
    hover = np.tile([1.0, 2.0, 20.0], (t.size, 1)) + 0.01 * np.random.default_rng(0).standard_normal((t.size, 3))
    assert history_turn_rate_rad_s(t, hover) == 0.0  # a heading at rest is noise, not a turn
    tf = 2.0 + np.arange(1.0, 61.0)
    corner = np.array([[4.0 * min(k, 30), 4.0 * max(k - 30, 0), 20.0] for k in range(1, 61)])  # a right angle half way
    assert path_turn_rate_rad_s(tf, corner) == pytest.approx((np.pi / 2) / 59.0, rel=0.05)
    # the planned path counts for a plan or a mission only: streamed setpoints are moved on straight
    assert turn_rate_rad_s(IntentSource.DECLARED_PLAN, t, line, tf, corner) == pytest.approx(path_turn_rate_rad_s(tf, corner))
    assert turn_rate_rad_s(IntentSource.SETPOINTS, t, line, tf, corner) == 0.0


def test_a_turning_vehicle_without_intent_gets_its_own_class_of_spread() -> None:
    table = spread_table()
    assert table is not None
    assert table.cell(4.0, 0.0) != table.cell(4.0, 0.3) and table.cell(0.5, 0.0) != table.cell(4.0, 0.0)
    assert table.cell(float("nan"), float("nan")) == table.cell(0.0, 0.0)
    lead = np.array([30.0])
    straight, turning = (intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, 4.0, w, table) for w in (0.0, 0.3))
    assert straight is not None and turning is not None and straight[0, 0] != turning[0, 0]


def test_a_forecast_without_intent_ignores_the_setpoints_it_was_given() -> None:
    engine = ForecastEngine(Registry(Path("/nonexistent-trajcast-test-root")))
    spec = engine.resolve_spec("paper-quadrotor")
    t = np.arange(21) * 0.1
    pos = np.column_stack([4.0 * t, np.zeros_like(t), np.full_like(t, 20.0)])
    far = pos + 1000.0
    a, b = (engine.forecast_many(spec, [ForecastInput(t, pos, sp, horizon_s=10.0, step_s=1.0, intent=IntentSource.NONE)])[0] for sp in (pos, far))
    np.testing.assert_allclose(a.pos_m, b.pos_m)
    assert a.intent is IntentSource.NONE and abs(a.pos_m[-1, 0] - (pos[-1, 0] + 40.0)) < 3.0  # it flies on at 4 m/s


def test_the_live_forecast_says_where_its_setpoints_came_from() -> None:
    clock = FakeClock(1000.0)
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    v = homed(bridge)
    for k in range(20):
        bridge.ingest([v.heartbeat(), v.local(1000 + 100 * k, (0.4 * k, 0.0, -20.0))], [("10.0.0.1", 14550)] * 2, now_s=1000.0 + 0.1 * k)
    info = bridge.vehicles()[0]
    assert forecast_input(bridge, info, None, 10.0, 1.0, 0.1).intent is IntentSource.NONE
    bridge.ingest([v.setpoint(3000, (8.0, 0.0, -20.0), (4.0, 0.0, 0.0))], [("10.0.0.1", 14550)], now_s=1002.0)
    bridge.ingest([v.local(3000, (8.0, 0.0, -20.0))], [("10.0.0.1", 14550)], now_s=1002.0)
    info = bridge.vehicles()[0]
    assert forecast_input(bridge, info, None, 10.0, 1.0, 0.1).intent is IntentSource.SETPOINTS
    plan = DeclaredPlan(np.array([1010.0]), np.array([[50.0, 0.0, 20.0]]), None)
    assert forecast_input(bridge, info, plan, 10.0, 1.0, 0.1).intent is IntentSource.DECLARED_PLAN


@pytest.mark.parametrize("speed", [6.0, 20.0])
def test_in_a_speed_class_the_spread_scales_with_speed(speed: float) -> None:
    table = spread_table()
    assert table is not None
    lead = np.array([10.0])
    hw = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, speed, 0.0, table)
    base = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, 10.0, 0.0, table)  # 6, 10 and 20 m/s are all "fast"
    assert hw is not None and base is not None
    assert hw[0, 0] == pytest.approx(speed / 10.0 * base[0, 0]) and hw[0, 2] == pytest.approx(base[0, 2])


@pytest.mark.parametrize("speed", [0.0, float("nan")])
def test_a_stopped_vehicle_gets_the_spread_of_one_metre_per_second_of_its_class(speed: float) -> None:
    table = spread_table()
    assert table is not None
    lead = np.array([10.0])
    hw = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, speed, 0.0, table)
    base = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, 1.0, 0.0, table)
    assert hw is not None and base is not None and hw[0, 0] == pytest.approx(base[0, 0]) and hw[0, 0] > 0
