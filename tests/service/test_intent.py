"""Intent sources: the guess for a vehicle with none, the spread it adds, and where the live cycle gets them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.registry import Registry
from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.forecast import ForecastEngine, ForecastInput
from service.intent import LAG_S, IntentSource, SpreadTable, guess_setpoints, intent_half_width_m, spread_table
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
    assert table is not None and set(table.k_h) == set(IntentSource) and table.lead_s[0] == 1.0 and table.lead_s[-1] == 60.0
    for src in IntentSource:
        assert np.all(np.isfinite(table.k_h[src])) and np.all(table.k_h[src] >= 0) and np.all(table.k_z[src] >= 0)
    lead = np.array([10.0, 30.0, 60.0])
    model = np.full((3, 3), 0.5)
    none = intent_half_width_m(model, IntentSource.NONE, lead, 4.0, table)
    plan = intent_half_width_m(model, IntentSource.DECLARED_PLAN, lead, 4.0, table)
    assert none is not None and plan is not None
    assert np.all(none >= model) and np.all(np.diff(none[:, 0]) > 0)  # wider the further ahead
    assert np.all(none[:, :2] > 10 * plan[:, :2])  # knowing the plan is worth an order of magnitude
    assert intent_half_width_m(model, IntentSource.NONE, lead, 4.0, None) is model  # no table: the model's own
    round_trip = SpreadTable.from_json(table.to_json())
    np.testing.assert_array_equal(round_trip.k_h[IntentSource.NONE], table.k_h[IntentSource.NONE])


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


@pytest.mark.parametrize("speed", [0.0, float("nan"), 20.0])
def test_the_spread_scales_with_speed_but_never_below_one_metre_per_second(speed: float) -> None:
    table = spread_table()
    assert table is not None
    lead = np.array([10.0])
    hw = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, speed, table)
    base = intent_half_width_m(np.zeros((1, 3)), IntentSource.NONE, lead, 1.0, table)
    assert hw is not None and base is not None
    expected = 20.0 if speed == 20.0 else 1.0
    assert hw[0, 0] == pytest.approx(expected * base[0, 0]) and hw[0, 2] == pytest.approx(base[0, 2])
