"""Missions, Return, reposition and position mode in the flight stack (sim.fleet.stack with
sim.fleet.mission, sim.fleet.auto, sim.fleet.trajectory), in process: no sockets, no MAVLink.

The reference generator is checked on its own (limits as norms, arrival without overshoot, from
any state) and inside the stack, where a batch of vehicles flies missions at different speeds:
the reference keeps PX4's speed, acceleration and jerk limits, and every waypoint is reported
reached only with the vehicle inside its acceptance radius.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numba
import numpy as np
import pytest
from numpy.typing import NDArray

from sim.fleet.auto import RtlPhase
from sim.fleet.mission import MissionState, NavItem, NavKind, SpeedKind
from sim.fleet.px4 import PX4_DEFAULTS, FlightMode, LandedState
from sim.fleet.stack import CommandResult, Fleet, FleetVehicle
from sim.fleet.trajectory import Limits, ReferenceGenerator
from sim.params import VehicleParams
from sim.wind import DrydenWind

HOME = (47.397742, 8.545594, 488.0)
DT_S = 0.01
TOL = 1e-9
P = PX4_DEFAULTS


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread() -> Iterator[None]:
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


def limits(k: int, speed_h: float | NDArray[np.float64] = 5.0, acc_h: float = 3.0, jerk: float = 4.0) -> Limits:
    full = lambda x: np.broadcast_to(np.asarray(x, dtype=float), (k,)).copy()  # noqa: E731
    return Limits(full(speed_h), full(acc_h), full(jerk), full(3.0), full(1.5), full(4.0), full(3.0))


def norms(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.hypot(a[..., 0], a[..., 1])


# --- the generator on its own -------------------------------------------------------------------------------


def test_from_rest_the_reference_arrives_without_overshoot_within_the_limits() -> None:
    goals = np.array([[100.0, 0.0, 0.0], [3.0, 4.0, 2.0], [-30.0, 40.0, -10.0], [0.5, 0.0, 20.0]])
    speed = np.array([12.0, 5.0, 8.0, 5.0])
    k = len(goals)
    gen, rows = ReferenceGenerator(k), np.arange(k)
    ref = np.zeros((k, 11))
    trace = []
    for _ in range(1450):
        ref[:, 0:9] = gen.step(rows, ref, goals, np.zeros((k, 3)), np.zeros(k, bool), np.zeros(k), limits(k, speed), DT_S)
        trace.append(ref[:, 0:9].copy())
    tr = np.array(trace)  # (K, k, 9)
    assert np.all(norms(tr[:, :, 3:5]) <= speed + TOL), "horizontal speed above its limit"
    assert np.all(norms(tr[:, :, 6:8]) <= 3.0 + TOL), "horizontal acceleration above MPC_ACC_HOR"
    assert np.all(norms(np.diff(tr[:, :, 6:8], axis=0)) / DT_S <= 4.0 + 1e-6), "horizontal jerk above MPC_JERK_AUTO"
    assert np.all(tr[:, :, 5] <= 3.0 + TOL) and np.all(tr[:, :, 5] >= -1.5 - TOL), "climb / descent rate"
    assert np.all(tr[:, :, 8] <= 4.0 + TOL) and np.all(tr[:, :, 8] >= -3.0 - TOL), "vertical acceleration"
    assert np.all(np.abs(np.diff(tr[:, :, 8], axis=0)) / DT_S <= 4.0 + 1e-6), "vertical jerk"
    np.testing.assert_allclose(tr[-1, :, 0:3], goals, atol=1e-6)
    assert np.all(tr[-1, :, 3:9] == 0.0), "at rest on the goal"
    # no overshoot: along the straight line from the start, never past the goal
    along = np.einsum("kbi,bi->kb", tr[:, :, 0:2], goals[:, :2]) / np.maximum(norms(goals[:, :2]) ** 2, TOL)
    assert along.max() <= 1.0 + 1e-6
    assert tr[:, 0, 3].max() == pytest.approx(12.0), "the long leg reaches its speed limit"
    t_100 = np.flatnonzero(np.abs(tr[:, 0, 0] - 100.0) < 0.01)[0] * DT_S
    assert t_100 == pytest.approx(100 / 12 + 12 / 3 + 3 / 4, abs=0.6), "100 m at 12 m/s in about the time-optimal time"


def test_from_any_state_the_reference_settles_on_the_goal() -> None:
    rng = np.random.default_rng(7)
    k = 100
    gen, rows = ReferenceGenerator(k), np.arange(k)
    ref = np.zeros((k, 11))
    ref[:, 0:3] = rng.uniform(-15.0, 15.0, (k, 3))
    ref[:, 3:5] = rng.uniform(-4.0, 4.0, (k, 2))
    ref[:, 6:8] = rng.uniform(-2.0, 2.0, (k, 2))
    acc = []
    for _ in range(2000):
        ref[:, 0:9] = gen.step(rows, ref, np.zeros((k, 3)), np.zeros((k, 3)), np.zeros(k, bool), np.zeros(k), limits(k, 10.0), DT_S)
        acc.append(ref[:, 6:8].copy())
    assert np.abs(ref[:, 0:3]).max() < 1e-3, "every reference settles on its goal"
    assert np.all(norms(np.diff(np.array(acc), axis=0)) / DT_S <= 4.0 + 1e-6)


def test_a_velocity_goal_is_reached_within_the_limits() -> None:
    goals = np.array([[3.0, 4.0, 1.0], [-10.0, 0.0, -1.5], [0.0, 0.0, 0.0]])
    k = len(goals)
    gen, rows = ReferenceGenerator(k), np.arange(k)
    ref = np.zeros((k, 11))
    for _ in range(700):
        ref[:, 0:9] = gen.step(rows, ref, np.zeros((k, 3)), goals, np.ones(k, bool), np.zeros(k), limits(k, 10.0, jerk=8.0), DT_S)
        assert norms(ref[:, 6:8]).max() <= 3.0 + TOL
    np.testing.assert_allclose(ref[:, 3:6], goals, atol=1e-3)


# --- missions in the stack ----------------------------------------------------------------------------------------


def mission(speed_m_s: float) -> list[NavItem]:
    """Take off, a square of waypoints (one held, one flown through), a speed change, land at home."""
    return [
        NavItem(NavKind.TAKEOFF, (math.nan, math.nan, 4.0)),
        NavItem(NavKind.CHANGE_SPEED, speed_kind=SpeedKind.GROUNDSPEED, speed_m_s=speed_m_s),
        NavItem(NavKind.WAYPOINT, (30.0, 0.0, 5.0), hold_s=1.0, acceptance_m=1.0),
        NavItem(NavKind.WAYPOINT, (30.0, 30.0, 5.0), acceptance_m=3.0),
        NavItem(NavKind.WAYPOINT, (0.0, 30.0, 3.0), hold_s=0.5, acceptance_m=2.0),
        NavItem(NavKind.LAND, (0.0, 0.0, math.nan)),
    ]


def test_a_batch_flies_its_missions_within_the_limits_and_the_acceptance_radii(quad: VehicleParams) -> None:
    speeds = (5.0, 8.0, 12.0)
    fast_landing = {"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 0.5}  # to keep the test short
    fleet = Fleet([FleetVehicle(k + 1, quad, *HOME) for k in range(len(speeds))], DrydenWind.calm(len(speeds)), settings=fast_landing)
    plans = [mission(v) for v in speeds]
    for i, plan in enumerate(plans):
        fleet.load_mission(i, plan)
        assert fleet.arm(i, True) is CommandResult.ACCEPTED
        assert fleet.set_mode(i, FlightMode.MISSION) is CommandResult.ACCEPTED
    reached: list[tuple[int, int, float, NDArray[np.float64]]] = []
    refs, modes, landed = [], [], []
    while fleet.armed.any() and fleet.t_s < 60.0:
        fleet.step()
        reached += [(i, seq, fleet.t_s, fleet.pos_m[i].copy()) for i, seq in fleet.missions.reached_events]
        fleet.missions.reached_events.clear()
        refs.append(fleet.ref.copy())
        modes.append(fleet.mode.copy())
        landed.append(fleet.landed_state.copy())
    assert not fleet.armed.any(), f"still flying at {fleet.t_s:.0f} s"
    ref, mode = np.array(refs), np.array(modes)
    flying = mode == FlightMode.MISSION
    fastest = [norms(ref[flying[:, i], i, 3:5]).max() for i in range(len(speeds))]
    assert fastest[0] == pytest.approx(speeds[0]) and fastest[0] < fastest[1] < fastest[2], f"top speeds {fastest} (30 m legs)"
    for i, v in enumerate(speeds):
        r = ref[flying[:, i], i]
        assert norms(r[:, 3:5]).max() <= v + TOL, f"vehicle {i}: speed limit {v}"
        assert norms(r[:, 6:8]).max() <= P["MPC_ACC_HOR"] + TOL
        jerk = norms(np.diff(r[:, 6:8], axis=0)) / DT_S
        assert np.percentile(jerk, 99.9) <= P["MPC_JERK_AUTO"] + 1e-6, f"vehicle {i}: jerk {jerk.max():.2f}"
        assert r[:, 5].max() <= P["MPC_Z_V_AUTO_UP"] + TOL and r[:, 5].min() >= -P["MPC_Z_V_AUTO_DN"] - TOL
        events = [(seq, t, pos) for j, seq, t, pos in reached if j == i]
        assert [seq for seq, _, _ in events] == list(range(len(plans[i]))), f"vehicle {i}: items reached {[s for s, _, _ in events]}"
        for seq, _, pos in events:
            item = plans[i][seq]
            if item.kind is NavKind.WAYPOINT:
                d = pos - np.array(item.pos_enu_m)
                assert math.hypot(d[0], d[1]) < item.acceptance_m, f"vehicle {i}: waypoint {seq} reached {math.hypot(d[0], d[1]):.2f} m away"
                assert abs(d[2]) < P["NAV_MC_ALT_RAD"]
        assert np.linalg.norm(fleet.pos_m[i]) < 0.2, f"vehicle {i} landed at {fleet.pos_m[i]}, not at home"
        assert fleet.missions.state(fleet.mode == FlightMode.MISSION)[i] == MissionState.COMPLETE
        assert LandedState.TAKEOFF in np.array(landed)[:, i] and LandedState.LANDING in np.array(landed)[:, i]
    done = {i: t for i, seq, t, _ in reached if seq == len(plans[i]) - 1}
    assert done[2] < done[1] < done[0], f"the faster vehicles finish first: {done}"


def test_a_mission_started_on_the_ground_climbs_first_then_holds_at_its_end(quad: VehicleParams) -> None:
    fleet = Fleet([FleetVehicle(1, quad, *HOME)], DrydenWind.calm(1))
    assert fleet.set_mode(0, FlightMode.MISSION) is CommandResult.DENIED, "Mission mode without a mission"
    fleet.load_mission(0, [NavItem(NavKind.WAYPOINT, (10.0, 0.0, 4.0), acceptance_m=1.0)])
    assert fleet.set_mode(0, FlightMode.MISSION) is CommandResult.ACCEPTED
    assert fleet.arm(0, True) is CommandResult.ACCEPTED and fleet.mode[0] == FlightMode.MISSION, "armed in Mission mode, the mission starts"
    xy = []
    for _ in range(950):
        fleet.step()
        xy.append(fleet.pos_m[0].copy())
    path = np.array(xy)
    low = path[:, 2] < 3.0
    assert np.abs(path[low, 0]).max() < 0.05, "straight up first (PX4's takeoff before the first waypoint)"
    assert fleet.missions.finished[0] and fleet.mode[0] == FlightMode.MISSION and fleet.armed[0]
    np.testing.assert_allclose(fleet.pos_m[0], [10.0, 0.0, 4.0], atol=0.05)


def test_rtl_climbs_returns_descends_waits_and_lands(quad: VehicleParams) -> None:
    settings = {"RTL_RETURN_ALT": 12.0, "RTL_DESCEND_ALT": 6.0, "RTL_LAND_DELAY": 1.0, "MPC_XY_CRUISE": 8.0, "MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 0.5}
    fleet = Fleet([FleetVehicle(1, quad, *HOME)], DrydenWind.calm(1), settings=settings)
    assert fleet.set_mode(0, FlightMode.RTL) is CommandResult.DENIED, "RTL on the ground"
    fleet.load_mission(0, [NavItem(NavKind.WAYPOINT, (25.0, 0.0, 8.0), acceptance_m=1.0), NavItem(NavKind.RETURN_TO_LAUNCH)])
    fleet.arm(0, True)
    assert fleet.set_mode(0, FlightMode.MISSION) is CommandResult.ACCEPTED
    phases, pos = [], []
    while fleet.armed[0] and fleet.t_s < 60.0:
        fleet.step()
        phases.append(int(fleet.rtl.phase[0]) if fleet.mode[0] == FlightMode.RTL else -1)
        pos.append(fleet.pos_m[0].copy())
    p, ph = np.array(pos), np.array(phases)
    seen = [int(x) for x in ph[np.r_[True, np.diff(ph) != 0]] if x >= 0]
    assert seen == [RtlPhase.CLIMB, RtlPhase.RETURN, RtlPhase.DESCEND, RtlPhase.LOITER, RtlPhase.LAND], f"phases {seen}"
    assert p[ph == RtlPhase.RETURN, 2].min() > 12.0 - P["NAV_MC_ALT_RAD"], "returns at RTL_RETURN_ALT (25 m from home: the 45 deg cone allows 25)"
    loiter_s = np.sum(ph == RtlPhase.LOITER) * DT_S
    assert loiter_s == pytest.approx(1.0, abs=0.05), "waits RTL_LAND_DELAY at RTL_DESCEND_ALT"
    assert np.abs(p[ph == RtlPhase.LOITER, 2] - 6.0).max() < P["NAV_MC_ALT_RAD"], "at RTL_DESCEND_ALT (within NAV_MC_ALT_RAD)"
    assert not fleet.armed[0] and np.linalg.norm(p[-1, :2]) < 0.5, f"landed at {p[-1]}, not at home"


def test_reposition_flies_there_in_hold_keeping_what_is_nan(quad: VehicleParams) -> None:
    fleet = Fleet([FleetVehicle(1, quad, *HOME)], DrydenWind.calm(1))
    target = np.array([24.0, -18.0, np.nan])
    assert fleet.reposition(0, target, 8.0, math.nan, True) is CommandResult.DENIED, "on the ground"
    fleet.arm(0, True)
    fleet.takeoff(0)
    for _ in range(300):
        fleet.step()
    assert fleet.mode[0] == FlightMode.HOLD
    yaw = fleet.ref[0, 9]
    fleet.set_mode(0, FlightMode.LAND)
    assert fleet.reposition(0, target, 6.0, math.nan, False) is CommandResult.DENIED, "not in Hold and no CHANGE_MODE flag"
    assert fleet.reposition(0, target, 6.0, math.nan, True) is CommandResult.ACCEPTED and fleet.mode[0] == FlightMode.HOLD
    alt = fleet.hold[0, 2]
    speed = []
    for _ in range(950):
        fleet.step()
        speed.append(norms(fleet.ref[0, 3:5]))
    assert max(speed) == pytest.approx(6.0, abs=1e-6), "param1: the speed of the reposition"
    np.testing.assert_allclose(fleet.pos_m[0], [24.0, -18.0, alt], atol=0.05)
    assert fleet.ref[0, 9] == pytest.approx(yaw), "NaN yaw: kept"


def test_position_mode_flies_the_sticks_and_returns_when_they_stop(quad: VehicleParams) -> None:
    fleet = Fleet([FleetVehicle(1, quad, *HOME)], DrydenWind.calm(1), settings={"MPC_VEL_MANUAL": 4.0})  # facing north
    assert fleet.set_mode(0, FlightMode.POSCTL) is CommandResult.TEMPORARILY_REJECTED, "no MANUAL_CONTROL yet"
    fleet.arm(0, True)
    fleet.takeoff(0)
    for _ in range(300):
        fleet.step()
    forward = np.array([1.0, 0.0, 0.5, 0.0])  # full forward, throttle centred
    fleet.set_manual_control(0, forward)
    assert fleet.set_mode(0, FlightMode.POSCTL) is CommandResult.ACCEPTED
    for _ in range(350):
        fleet.set_manual_control(0, forward)
        fleet.step()
    np.testing.assert_allclose(fleet.ref[0, 3:6], [0.0, 4.0, 0.0], atol=1e-3)  # north at MPC_VEL_MANUAL
    for _ in range(350):
        fleet.set_manual_control(0, np.array([0.05, 0.0, 0.55, 0.0]))  # inside the deadzone: centred
        fleet.step()
    assert norms(fleet.ref[0, 3:5]) < 1e-3 and abs(fleet.ref[0, 5]) < 1e-3, "centred sticks: stopped, holding"
    held = fleet.pos_m[0].copy()
    for _ in range(30):
        fleet.set_manual_control(0, np.array([0.0, 0.0, 0.5, 0.0]))
        fleet.step()
    assert np.linalg.norm(fleet.pos_m[0] - held) < 0.05
    for _ in range(round(P["COM_RC_LOSS_T"] / DT_S) + 2):  # no more sticks
        fleet.step()
    assert fleet.mode[0] == FlightMode.RTL, "manual control lost: Return (PX4's NAV_RCL_ACT)"
