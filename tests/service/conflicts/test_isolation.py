"""Issue 13: one vehicle with bad data never stops conflict detection for the others, and N vehicles
at one spot cost bounded memory.

The live cycle runs on a real bridge fed with pymavlink frames (a fake clock, no sockets) and the real
built-in models; the hostile vehicles send a NaN, a 1e38 or a -2 km position beside a pair that is in
conflict. Whatever the bridge does with such values (accepts them, or marks the vehicle invalid itself),
the hostile vehicle gets no forecast and the pair's conflict is still found.
"""

from __future__ import annotations

import dataclasses
import math
import tracemalloc
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from models.registry import open_registry
from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.bridge.view import LinkState, VehicleInfo
from service.forecast import ActiveVersions, Forecast, ForecastEngine, ForecastInput
from service.live.checks import LiveLimits, VehicleState, check_forecast, check_input, check_vehicle
from service.live.conflicts import ConflictMode, Minima, find_live_conflicts, live_conflicts
from service.live.cycle import LiveCycle
from service.live.forecasts import LiveSnapshot
from service.live.plans import PlanStore
from sim.fleet.px4 import LandedState
from tests.service.bridge.test_bridge import REF, FakeClock, Vehicle, e7

ADDR_BASE = ("10.0.0.1", 14550)
MINIMA = Minima(50.0, 15.0)


def engine(tmp_path: Path) -> ForecastEngine:
    registry = open_registry(tmp_path / "registry")
    return ForecastEngine(registry, ActiveVersions(None))


def fly(bridge: Bridge, clock: FakeClock, positions_ned: dict[int, tuple[float, float, float]], seconds: float = 2.5) -> None:
    """Every vehicle (sysid -> NED position, held) homed at the reference, heartbeats and 10 Hz positions for ``seconds``."""
    vehicles = {sysid: Vehicle(sysid) for sysid in positions_ned}
    addr = {sysid: (ADDR_BASE[0], ADDR_BASE[1] + sysid) for sysid in positions_ned}
    for sysid, v in vehicles.items():
        bridge.ingest([v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0))], [addr[sysid]], now_s=clock.t_s)
    for k in range(int(seconds * 10) + 1):
        clock.t_s += 0.1
        for sysid, v in vehicles.items():
            frames = [v.local(1000 + 100 * k, positions_ned[sysid])]
            if k % 5 == 0:
                frames.append(v.heartbeat())
            bridge.ingest(frames, [addr[sysid]] * len(frames), now_s=clock.t_s)


def uid_of(bridge: Bridge, sysid: int) -> str:
    [v] = [v for v in bridge.vehicles() if v.sysid == sysid]
    return v.uid


@pytest.fixture
def hostile(tmp_path: Path) -> tuple[Bridge, FakeClock, ForecastEngine]:
    """Vehicles 1 and 2 hover 20 m apart at 30 m (in conflict); 3 sends x = NaN, 4 x = 1e38, 5 a height of -2 km."""
    clock = FakeClock(1000.0)
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    fly(bridge, clock, {1: (0.0, 0.0, -30.0), 2: (20.0, 0.0, -30.0), 3: (float("nan"), 0.0, -30.0), 4: (1e38, 0.0, -30.0), 5: (0.0, 40.0, 2000.0)})
    return bridge, clock, engine(tmp_path)


def test_a_hostile_vehicle_is_marked_and_the_pair_beside_it_still_conflicts(hostile: tuple[Bridge, FakeClock, ForecastEngine]) -> None:
    bridge, clock, eng = hostile
    cycle = LiveCycle(bridge, eng, PlanStore(), 60.0, 1.0, clock=clock, minima=MINIMA)
    result = cycle.run_once()
    snap = result.snapshot
    a, b = uid_of(bridge, 1), uid_of(bridge, 2)
    assert set(snap.forecasts) == {a, b}, snap.errors
    assert [(c.a, c.b) for c in result.conflicts.conflicts] == [tuple(sorted((a, b)))]  # the cycle's own conflicts
    assert snap.state(a) is snap.state(b) is VehicleState.OK
    for sysid in (3, 4, 5):
        info = [v for v in bridge.vehicles() if v.sysid == sysid]
        if info and info[0].position_enu_m is not None:  # the bridge kept a position: the live side must have refused it
            assert snap.state(info[0].uid) is VehicleState.INVALID and snap.errors[info[0].uid], (sysid, snap.errors)
    by_uid = {v.uid: v for v in bridge.vehicles()}
    reasons = " ".join(snap.errors.values())

    def reached_the_live_side(sysid: int) -> bool:  # the bridge kept its position (its edge checks did not reject it)
        v = by_uid.get(uid_of(bridge, sysid))
        return v is not None and v.invalid_reason is None and v.position_enu_m is not None

    if reached_the_live_side(4):
        assert "farther than" in reasons  # 1e38 m from the reference
    else:  # the bridge rejected every position it sent: counted, nothing to forecast
        assert by_uid[uid_of(bridge, 4)].rejected.get("out_of_range", 0) > 0
    if reached_the_live_side(5):
        assert "height outside" in reasons  # 2 km below the reference
    for mode in ConflictMode:
        found = live_conflicts(snap, mode, 60.0, MINIMA, 10)
        assert [(c.a, c.b) for c in found] == [tuple(sorted((a, b)))], mode
        assert found[0].conflict.h_dist_cpa_m == pytest.approx(20.0, abs=1.0)


class _GroupFails(ForecastEngine):
    """The real engine, except that a rollout including a vehicle east of 4 km raises (as a model might on odd input)."""

    def forecast_many(self, spec: str, inputs: Sequence[ForecastInput]) -> list[Forecast]:
        if any(inp.pos_m[-1, 0] > 4000.0 for inp in inputs):
            raise RuntimeError("rollout blew up")
        return super().forecast_many(spec, inputs)


def test_a_failing_rollout_loses_only_its_vehicle(tmp_path: Path) -> None:
    clock = FakeClock(1000.0)
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    fly(bridge, clock, {1: (0.0, 0.0, -30.0), 2: (20.0, 0.0, -30.0), 3: (0.0, 5000.0, -30.0)})  # 3: 5 km east (NED y)
    registry = open_registry(tmp_path / "registry")
    cycle = LiveCycle(bridge, _GroupFails(registry, ActiveVersions(None)), PlanStore(), 60.0, 1.0, clock=clock)
    snap = cycle.run_once().snapshot
    a, b, c = (uid_of(bridge, k) for k in (1, 2, 3))
    assert set(snap.forecasts) == {a, b}
    assert snap.state(c) is VehicleState.INVALID and "rollout blew up" in snap.errors[c]
    assert [(x.a, x.b) for x in live_conflicts(snap, ConflictMode.FORECAST, 60.0, MINIMA, 10)] == [tuple(sorted((a, b)))]


class _BridgeSaysInvalid(Bridge):
    """A bridge that has judged vehicle 2 itself (the bridge's own checks set invalid_reason)."""

    def vehicles(self) -> list[VehicleInfo]:
        return [dataclasses.replace(v, invalid_reason="LOCAL_POSITION_NED.x: not finite") if v.sysid == 2 else v for v in super().vehicles()]


def test_the_bridges_verdict_is_taken(tmp_path: Path) -> None:
    clock = FakeClock(1000.0)
    bridge = _BridgeSaysInvalid(BridgeSettings(reference=REF), clock=clock)
    fly(bridge, clock, {1: (0.0, 0.0, -30.0), 2: (20.0, 0.0, -30.0)})
    snap = LiveCycle(bridge, engine(tmp_path), PlanStore(), 60.0, 1.0, clock=clock).run_once().snapshot
    uid2 = uid_of(bridge, 2)
    assert list(snap.forecasts) == [uid_of(bridge, 1)]
    assert snap.errors[uid2] == "LOCAL_POSITION_NED.x: not finite"


def _info(uid: str, **changes: object) -> VehicleInfo:
    base = VehicleInfo(
        uid=uid, sysid=1, compid=1, address="127.0.0.1:1", vehicle_type="paper-quadrotor", link_state=LinkState.LIVE, armed=True, mode="MISSION",
        landed_state=LandedState.IN_AIR, mav_type=2, autopilot=12, position_enu_m=(0.0, 0.0, 30.0), velocity_enu_m_s=(1.0, 0.0, 0.0), position_t_s=100.0,
        setpoint_enu_m=(float("nan"), 0.0, 30.0), setpoint_velocity_enu_m_s=None, setpoint_yaw_rad=0.0, wind_enu_m_s=None, last_heartbeat_age_s=0.1,
        data_age_s=0.0, messages=1, reboots=0, out_of_order=0, position_source="local",
    )  # fmt: skip
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({}, None),
        ({"position_enu_m": (math.nan, 0.0, 30.0)}, "position_enu_m: non-finite"),
        ({"position_enu_m": (1e38, 0.0, 30.0)}, "position_enu_m: farther than"),
        ({"position_enu_m": (0.0, 0.0, -2000.0)}, "position_enu_m: height outside"),
        ({"velocity_enu_m_s": (400.0, 0.0, 0.0)}, "velocity_enu_m_s: faster than"),
        ({"wind_enu_m_s": (math.nan, 0.0, 0.0)}, "wind_enu_m_s: non-finite"),
        ({"setpoint_enu_m": (math.inf, 0.0, 0.0)}, "setpoint_enu_m: non-finite"),
        ({"invalid_reason": "from the bridge"}, "from the bridge"),
    ],
)
def test_check_vehicle_names_the_value(changes: dict[str, object], says: str | None) -> None:
    why = check_vehicle(_info("v", **changes), LiveLimits())
    assert (why is None) if says is None else (why is not None and why.startswith(says)), why


def test_check_input_and_forecast() -> None:
    t = 100.0 + 0.1 * np.arange(20)
    pos = np.tile([0.0, 0.0, 30.0], (20, 1))
    inp = ForecastInput(t, pos, pos.copy(), None, None)
    assert check_input(inp, LiveLimits()) is None
    windy = dataclasses.replace(inp, wind_m_s=np.full((20, 3), np.nan))
    assert check_input(windy, LiveLimits()) == "history wind: non-finite value"
    fc_t = t[-1] + np.arange(1.0, 61.0)
    still = np.tile([0.0, 0.0, 30.0], (60, 1))
    assert check_forecast(Forecast(fc_t, still, None, still, "m@1", None), inp, LiveLimits()) is None
    jump = still.copy()
    jump[0] = [5000.0, 0.0, 30.0]  # 5 km in 1 s
    assert "faster than" in (check_forecast(Forecast(fc_t, jump, None, still, "m@1", None), inp, LiveLimits()) or "")
    nan = still.copy()
    nan[3, 2] = np.nan
    assert "non-finite" in (check_forecast(Forecast(fc_t, nan, None, still, "m@1", None), inp, LiveLimits()) or "")


# --- N vehicles at one spot ------------------------------------------------------------------------------------

SPOT_N = 300  # 44,850 pairs in conflict
LIMIT = 1000
PEAK_BOUND_MIB = 64.0  # the old live_conflicts traced 346 MiB here (forecast, uncertainty); in state mode 26 MiB, where the limit and truncated fail instead


def _spot_snapshot(n: int) -> LiveSnapshot:
    now = 100.0
    t = now + np.arange(1.0, 61.0)
    forecasts = {}
    infos = []
    for k in range(n):
        pos = np.tile([0.01 * k, 0.0, 30.0], (t.size, 1))  # within 3 m of one another: every pair in loss from the first sample
        forecasts[f"v{k:03d}"] = Forecast(t, pos, None, pos.copy(), "m@1", None)
        infos.append(_info(f"v{k:03d}", position_enu_m=(0.01 * k, 0.0, 30.0), velocity_enu_m_s=(0.0, 0.0, 0.0)))
    return LiveSnapshot(now, forecasts, infos)


@pytest.mark.parametrize("mode", list(ConflictMode))
def test_many_vehicles_at_one_spot_bounded_worst_first(mode: ConflictMode) -> None:
    snap = _spot_snapshot(SPOT_N)
    find_live_conflicts(snap, mode, 60.0, MINIMA, 10)  # warm-up: imports, caches
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        found = find_live_conflicts(snap, mode, 60.0, MINIMA, LIMIT)
        peak_mib = (tracemalloc.get_traced_memory()[1] - base) / 2**20
    finally:
        tracemalloc.stop()
    assert len(found.conflicts) == LIMIT and found.truncated
    assert LIMIT < found.total_at_least <= SPOT_N * (SPOT_N - 1) // 2
    order = [(c.conflict.t_first_loss_s, c.conflict.h_dist_cpa_m) for c in found.conflicts]
    assert order == sorted(order)  # worst first
    # the closest pairs are the nearest neighbours (0.01 m apart): they come first
    assert found.conflicts[0].conflict.h_dist_cpa_m == pytest.approx(0.01, abs=1e-6)
    assert peak_mib < PEAK_BOUND_MIB, peak_mib
