"""Live conflicts: separation minima per vehicle type (a pair takes the larger of its two)."""

from __future__ import annotations

import numpy as np
import pytest

from service.bridge.view import LinkState, VehicleInfo
from service.conflicts.alerts import AlertTracker
from service.forecast import Forecast
from service.live.conflicts import ConflictMode, Minima, find_live_conflicts, live_conflicts
from service.live.cycle import CycleResult, assess
from service.live.forecasts import LiveSnapshot
from service.settings import ServiceSettings
from sim.fleet.px4 import LandedState

NOW_S = 100.0


def vehicle(uid: str, vehicle_type: str, x_m: float) -> VehicleInfo:
    return VehicleInfo(
        uid=uid, sysid=1, compid=1, address="127.0.0.1:1", vehicle_type=vehicle_type, link_state=LinkState.LIVE, armed=True, mode="OFFBOARD",
        landed_state=LandedState.IN_AIR, mav_type=2, autopilot=12, position_enu_m=(x_m, 0.0, 30.0), velocity_enu_m_s=(0.0, 0.0, 0.0), position_t_s=NOW_S,
        setpoint_enu_m=None, setpoint_velocity_enu_m_s=None, setpoint_yaw_rad=None, wind_enu_m_s=None, last_heartbeat_age_s=0.1,
        data_age_s=0.0, messages=1, reboots=0, out_of_order=0, position_source="local",
    )  # fmt: skip


def hovering(x_m: float) -> Forecast:
    t = NOW_S + np.arange(1.0, 61.0)
    pos = np.tile([x_m, 0.0, 30.0], (t.size, 1))
    return Forecast(t, pos, None, pos.copy(), "test@1", None)


@pytest.fixture
def snap() -> LiveSnapshot:
    """Three hovering vehicles on a line: a (small) at 0 m, b (small) at 30 m, c (big) at 70 m."""
    types = {"a": "small", "b": "small", "c": "big"}
    xs = {"a": 0.0, "b": 30.0, "c": 70.0}
    return LiveSnapshot(NOW_S, {u: hovering(x) for u, x in xs.items()}, [vehicle(u, t, xs[u]) for u, t in types.items()])


def pairs(snap: LiveSnapshot, minima: Minima) -> set[tuple[str, str]]:
    return {(c.a, c.b) for c in live_conflicts(snap, ConflictMode.FORECAST, 60.0, minima)}


def test_default_minima_apply_to_every_type(snap: LiveSnapshot) -> None:
    assert pairs(snap, Minima(50.0, 15.0)) == {("a", "b"), ("b", "c")}  # 30 m and 40 m apart; a-c 70 m


def test_minima_per_type_and_the_larger_for_a_pair(snap: LiveSnapshot) -> None:
    minima = Minima(50.0, 15.0, {"small": (20.0, 10.0), "big": (80.0, 20.0)})
    # a-b: both small, 30 m > 20 m; b-c: 40 m < 80 (big's); a-c: 70 m < 80
    assert pairs(snap, minima) == {("a", "c"), ("b", "c")}
    [c] = [c for c in live_conflicts(snap, ConflictMode.STATE, 60.0, minima) if (c.a, c.b) == ("a", "c")]
    assert (c.conflict.h_sep_m, c.conflict.v_sep_m) == (80.0, 20.0)


def test_settings_declare_minima_per_type() -> None:
    s = ServiceSettings(auth=False, separation_by_type={"bebop-like": {"h_sep_m": 30.0, "v_sep_m": 10.0}})
    m = s.minima()
    assert m.of("bebop-like") == (30.0, 10.0) and m.of("paper-quadrotor") == (s.h_sep_m, s.v_sep_m) == (50.0, 15.0)
    with pytest.raises(ValueError, match="h_sep_m"):
        ServiceSettings(auth=False, separation_by_type={"x": {"h_sep_m": -1.0, "v_sep_m": 10.0}})


def test_the_cycles_own_conflicts_answer_the_same_query_only(snap: LiveSnapshot) -> None:
    """GET /v1/conflicts reuses what the live cycle found (same horizon, minima, at most as many),
    value for value; any other query is computed anew. The cycle's pairs are tracked."""
    minima = Minima(50.0, 15.0)
    assert CycleResult().cached(60.0, minima, 10) is None  # no cycle yet
    result = assess(snap, AlertTracker(), 60.0, minima, 10)
    fresh = find_live_conflicts(snap, ConflictMode.FORECAST, 60.0, Minima(50.0, 15.0), 10)
    assert len(fresh.conflicts) == 2  # a-b at 30 m and b-c at 40 m
    assert result.conflicts == fresh and set(result.levels) == {("a", "b"), ("b", "c")}
    assert result.cached(60.0, Minima(50.0, 15.0), 10) == fresh  # equal minima, a new object
    one = result.cached(60.0, minima, 1)
    assert one is not None and one.conflicts == fresh.conflicts[:1] and one.truncated and one.total_at_least == 2
    assert result.cached(30.0, minima, 10) is None  # another horizon
    assert result.cached(60.0, Minima(80.0, 15.0), 10) is None  # other minima
    assert result.cached(60.0, minima, 11) is None  # more than the cycle kept
