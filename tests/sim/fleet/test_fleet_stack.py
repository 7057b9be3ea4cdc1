"""The simulated fleet's flight stack (sim.fleet.stack, sim.fleet.px4), in process: no sockets, no MAVLink.

Each test builds a small :class:`~sim.fleet.Fleet` and steps it period by period (0.01 s of fleet
time, no real-time pacing), then checks what a PX4 vehicle would do: modes, landed states,
auto-disarm, offboard setpoints and the speed limiter, and a scripted scenario end to end.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numba
import numpy as np
import pytest
from numpy.typing import NDArray

from sim.fleet.px4 import PX4_DEFAULTS, FlightMode, LandedState, Px4AutoSubMode, Px4MainMode, custom_mode, split_custom_mode
from sim.fleet.scenario import FleetScenario, home_offsets_enu_m, load_scenario
from sim.fleet.stack import MASK_ACC, MASK_POS, MASK_VEL, MASK_YAW, MASK_YAW_RATE, CommandResult, Fleet, FleetVehicle
from sim.params import VehicleParams
from sim.wind import DrydenConfig, DrydenWind, StaticWindMode

HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's home
NORTH = math.pi / 2  # ENU yaw of a vehicle facing north
Z3 = np.zeros(3)
IGNORE_POS = sum(MASK_POS)
IGNORE_VEL = sum(MASK_VEL)
IGNORE_ACC = sum(MASK_ACC)
POSITION_ONLY = IGNORE_VEL | IGNORE_ACC | MASK_YAW | MASK_YAW_RATE
Setpoint = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, float, int]


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread() -> Iterator[None]:
    """One numba worker thread, as sim.fleet.link.run uses: on this shared 2-core machine a
    second thread made a 2-vehicle step ~10x slower (thread wake-ups for a tiny batch)."""
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


# --- helpers ------------------------------------------------------------------------------------------


def make_fleet(params: VehicleParams, n: int = 1, wind: DrydenWind | None = None, settings: dict[str, float] | None = None) -> Fleet:
    """n idle vehicles at PX4 SITL's home (each in its own local frame), facing north."""
    vehicles = [FleetVehicle(k + 1, params, *HOME) for k in range(n)]
    return Fleet(vehicles, wind if wind is not None else DrydenWind.calm(n), settings=settings)


@dataclass
class Trace:
    """What the fleet did, one row per period (after the step): t (K,), the rest (K, B, ...)."""

    t: NDArray[np.float64]
    pos: NDArray[np.float64]
    ref: NDArray[np.float64]
    att: NDArray[np.float64]
    vel: NDArray[np.float64]
    mode: NDArray[np.int8]
    landed: NDArray[np.int8]
    armed: NDArray[np.bool_]
    on_ground: NDArray[np.bool_]

    def first(self, mask: NDArray[np.bool_]) -> float:
        """Fleet time of the first row where mask (K,) holds; fails when it never does."""
        hits = np.flatnonzero(mask)
        assert hits.size, "the condition never held"
        return float(self.t[hits[0]])


def fly(fleet: Fleet, seconds: float, setpoint: Setpoint | None = None) -> Trace:
    """Step for ``seconds`` of fleet time; with ``setpoint``, vehicle 0 gets it before every period
    (an offboard stream at 100 Hz)."""
    rows: dict[str, list[NDArray]] = {k: [] for k in ("t", "pos", "ref", "att", "vel", "mode", "landed", "armed", "on_ground")}
    for _ in range(round(seconds / fleet.dt_s)):
        if setpoint is not None:
            fleet.set_offboard_setpoint(0, *setpoint)
        fleet.step()
        rows["t"].append(np.asarray(fleet.t_s))
        rows["pos"].append(fleet.pos_m.copy())
        rows["ref"].append(fleet.ref.copy())
        rows["att"].append(fleet.attitude_rad.copy())
        rows["vel"].append(fleet.vel_m_s.copy())
        rows["mode"].append(fleet.mode.copy())
        rows["landed"].append(fleet.landed_state.copy())
        rows["armed"].append(fleet.armed.copy())
        rows["on_ground"].append(fleet.on_ground.copy())
    return Trace(**{k: np.array(v) for k, v in rows.items()})


def airborne(params: VehicleParams, n: int = 1, settle_s: float = 4.0) -> Fleet:
    """Vehicle 0 armed, taken off to MIS_TAKEOFF_ALT and holding there."""
    fleet = make_fleet(params, n)
    assert fleet.arm(0, True) is CommandResult.ACCEPTED
    assert fleet.takeoff(0) is CommandResult.ACCEPTED
    fly(fleet, settle_s)
    assert fleet.mode[0] == FlightMode.HOLD and abs(fleet.pos_m[0, 2] - PX4_DEFAULTS["MIS_TAKEOFF_ALT"]) < 0.1
    return fleet


def slope(t: NDArray[np.float64], z: NDArray[np.float64], lo: float, hi: float) -> float:
    """Average dz/dt while z is between lo and hi (a least-squares line through those samples)."""
    inside = (z > lo) & (z < hi)
    assert inside.sum() > 10, f"too few samples between {lo} and {hi}"
    return float(np.polyfit(t[inside], z[inside], 1)[0])


def land_time_s(height_m: float) -> float:
    """PX4's landing from height_m: MPC_Z_V_AUTO_DN above MPC_LAND_ALT1 (10 m), MPC_LAND_SPEED below
    MPC_LAND_ALT2 (5 m), linear in between; the time is the integral of dz / v(z)."""
    p = PX4_DEFAULTS
    z = np.linspace(0.0, height_m, 20001)
    v = np.interp(z, [p["MPC_LAND_ALT2"], p["MPC_LAND_ALT1"]], [p["MPC_LAND_SPEED"], p["MPC_Z_V_AUTO_DN"]])
    return float(np.sum(np.diff(z) / (0.5 * (v[1:] + v[:-1]))))


def wrap(angle: NDArray[np.float64] | float) -> NDArray[np.float64]:
    return np.asarray((np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi)


def distinct(values: NDArray) -> list[int]:
    """The values with consecutive repeats removed: the sequence of states visited."""
    out: list[int] = []
    for v in values.tolist():
        if not out or out[-1] != v:
            out.append(int(v))
    return out


def strong_wind() -> DrydenWind:
    """A gale: 10 m/s east, 5 m/s south, 2 m/s up, plus Dryden turbulence (w20 = 8 m/s)."""
    wind = DrydenWind.draw(DrydenConfig(w20_m_s=8.0, static_mode=StaticWindMode.NONE, static_choices_m_s=()), [np.random.default_rng(1)])
    wind.static_m_s[:] = [10.0, -5.0, 2.0]
    return wind


# --- PX4 encodings -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mode", "value"),
    [
        (FlightMode.HOLD, 50593792),
        (FlightMode.OFFBOARD, 393216),
        (FlightMode.TAKEOFF, 33816576),
        (FlightMode.LAND, 100925440),
        (FlightMode.MISSION, 67371008),
        (FlightMode.RTL, 84148224),
        (FlightMode.POSCTL, 196608),
    ],
)
def test_custom_mode_values_are_px4s(mode: FlightMode, value: int) -> None:
    assert mode.custom_mode == value
    main, sub = split_custom_mode(value)
    assert FlightMode.from_px4(main, sub) is mode


def test_split_custom_mode_inverts_custom_mode() -> None:
    for main in Px4MainMode:
        for sub in (0, *Px4AutoSubMode):
            assert split_custom_mode(custom_mode(main, sub)) == (main, sub)
    assert split_custom_mode(custom_mode(4, 3)) == (4, 3)
    assert custom_mode(4, 3) == 50593792


@pytest.mark.parametrize(
    ("main", "sub", "expected"),
    [
        (Px4MainMode.POSCTL, 0, FlightMode.POSCTL),
        (Px4MainMode.AUTO, Px4AutoSubMode.LOITER, FlightMode.HOLD),
        (Px4MainMode.AUTO, Px4AutoSubMode.READY, FlightMode.HOLD),
        (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF, FlightMode.TAKEOFF),
        (Px4MainMode.AUTO, Px4AutoSubMode.LAND, FlightMode.LAND),
        (Px4MainMode.AUTO, Px4AutoSubMode.MISSION, FlightMode.MISSION),
        (Px4MainMode.OFFBOARD, 0, FlightMode.OFFBOARD),
        (Px4MainMode.AUTO, Px4AutoSubMode.RTL, FlightMode.RTL),
        (Px4MainMode.AUTO, 0, None),
        (Px4MainMode.AUTO, 9, None),
        (Px4MainMode.MANUAL, 0, None),
        (Px4MainMode.ALTCTL, 0, None),
        (Px4MainMode.ACRO, 0, None),
        (Px4MainMode.STABILIZED, 0, None),
        (0, 0, None),
        (9, 0, None),
        (200, 3, None),
    ],
)
def test_from_px4(main: int, sub: int, expected: FlightMode | None) -> None:
    assert FlightMode.from_px4(main, sub) is expected


# --- on the ground --------------------------------------------------------------------------------------


def test_disarmed_vehicle_is_at_rest_on_the_ground_in_a_gale(quad: VehicleParams) -> None:
    """Height, velocity, attitude and state of a disarmed vehicle ignore the wind (its horizontal
    position: see the next test)."""
    fleet = make_fleet(quad, wind=strong_wind())
    tr = fly(fleet, 5.0)
    assert np.all(tr.pos[:, 0, 2] == 0.0)
    assert np.all(tr.vel == 0.0)
    assert np.allclose(tr.att[:, 0, :2], 0.0) and np.allclose(tr.att[:, 0, 2], NORTH)
    assert np.all(tr.landed == LandedState.ON_GROUND) and not tr.armed.any() and tr.on_ground.all()
    assert np.all(tr.mode == FlightMode.HOLD)


def test_disarmed_vehicle_does_not_slide_in_a_gale(quad: VehicleParams) -> None:
    fleet = make_fleet(quad, wind=strong_wind())
    tr = fly(fleet, 5.0)
    assert np.abs(tr.pos[:, 0, :2]).max() < 0.01, f"slid to {tr.pos[-1, 0]}"


def test_takeoff_is_denied_when_disarmed(quad: VehicleParams) -> None:
    fleet = make_fleet(quad)
    assert fleet.takeoff(0) is CommandResult.DENIED
    assert fleet.takeoff(0, HOME[2] + 10.0) is CommandResult.DENIED
    assert fleet.set_mode(0, FlightMode.TAKEOFF) is CommandResult.DENIED
    tr = fly(fleet, 2.0)
    assert np.all(tr.pos[:, 0] == 0.0) and np.all(tr.mode == FlightMode.HOLD) and np.all(tr.landed == LandedState.ON_GROUND)


def test_arm_then_takeoff_climbs_to_mis_takeoff_alt_and_holds(quad: VehicleParams) -> None:
    fleet = make_fleet(quad)
    landed0 = int(fleet.landed_state[0])
    assert fleet.arm(0, True) is CommandResult.ACCEPTED
    assert fleet.armed[0] and fleet.mode[0] == FlightMode.HOLD
    assert fleet.takeoff(0) is CommandResult.ACCEPTED
    tr = fly(fleet, 8.0)
    z = tr.pos[:, 0, 2]
    alt = PX4_DEFAULTS["MIS_TAKEOFF_ALT"]
    assert alt == 2.5
    assert slope(tr.t, z, 0.5, 2.0) == pytest.approx(PX4_DEFAULTS["MPC_TKO_SPEED"], rel=0.1)
    climbing = tr.mode[1:, 0] == FlightMode.TAKEOFF
    assert np.diff(tr.ref[:, 0, 2])[climbing].max() / fleet.dt_s == pytest.approx(PX4_DEFAULTS["MPC_TKO_SPEED"])
    assert [landed0, *distinct(tr.landed[:, 0])] == [LandedState.ON_GROUND, LandedState.TAKEOFF, LandedState.IN_AIR]
    assert distinct(tr.mode[:, 0]) == [FlightMode.TAKEOFF, FlightMode.HOLD]
    assert tr.first(tr.mode[:, 0] == FlightMode.HOLD) == pytest.approx(alt / PX4_DEFAULTS["MPC_TKO_SPEED"], abs=0.3)
    hold = tr.t > 5.0
    assert np.abs(z[hold] - alt).max() < 0.05 and z.max() < alt + 0.2
    assert np.abs(tr.pos[:, 0, :2]).max() < 0.05
    assert tr.armed.all()


def test_takeoff_completes_in_a_steady_downdraft(quad: VehicleParams) -> None:
    fleet = make_fleet(quad, wind=DrydenWind.constant(np.array([[0.0, 0.0, -0.5]])))
    fleet.arm(0, True)
    fleet.takeoff(0)
    tr = fly(fleet, 10.0)
    assert tr.mode[-1, 0] == FlightMode.HOLD and tr.landed[-1, 0] == LandedState.IN_AIR, f"still in mode {tr.mode[-1, 0]} at {tr.pos[-1, 0, 2]:.2f} m"


def test_takeoff_to_an_amsl_altitude(quad: VehicleParams) -> None:
    fleet = make_fleet(quad)
    fleet.arm(0, True)
    assert fleet.takeoff(0, HOME[2] + 10.0) is CommandResult.ACCEPTED
    tr = fly(fleet, 10.0)
    assert slope(tr.t, tr.pos[:, 0, 2], 1.0, 9.0) == pytest.approx(PX4_DEFAULTS["MPC_TKO_SPEED"], rel=0.1)
    assert distinct(tr.mode[:, 0]) == [FlightMode.TAKEOFF, FlightMode.HOLD]
    assert abs(tr.pos[-1, 0, 2] - 10.0) < 0.05
    assert fleet.ref[0, 2] == pytest.approx(10.0)


@pytest.mark.parametrize("above_home_m", [0.29, 0.0, -20.0])
def test_takeoff_below_the_minimum_height_is_denied(quad: VehicleParams, above_home_m: float) -> None:
    fleet = make_fleet(quad)
    fleet.arm(0, True)
    assert fleet.takeoff(0, HOME[2] + above_home_m) is CommandResult.DENIED
    tr = fly(fleet, 1.0)
    assert np.all(tr.mode == FlightMode.HOLD) and tr.on_ground.all() and np.all(tr.pos[:, 0, 2] == 0.0)


def test_takeoff_just_above_the_minimum_height_is_accepted(quad: VehicleParams) -> None:
    fleet = make_fleet(quad)
    fleet.arm(0, True)
    assert fleet.takeoff(0, HOME[2] + 0.31) is CommandResult.ACCEPTED
    assert fleet.mode[0] == FlightMode.TAKEOFF


# --- auto-disarm and landing ---------------------------------------------------------------------------------


def test_armed_on_the_ground_disarms_after_com_disarm_prflt(quad: VehicleParams) -> None:
    fleet = make_fleet(quad)
    fly(fleet, 1.0)
    t_arm = fleet.t_s
    fleet.arm(0, True)
    tr = fly(fleet, 12.0)
    t_disarm = tr.first(~tr.armed[:, 0])
    assert t_disarm - t_arm == pytest.approx(PX4_DEFAULTS["COM_DISARM_PRFLT"], abs=0.05)
    assert PX4_DEFAULTS["COM_DISARM_PRFLT"] == 10.0
    assert tr.on_ground.all() and np.all(tr.landed == LandedState.ON_GROUND) and np.all(tr.mode == FlightMode.HOLD)


def test_land_descends_at_mpc_land_speed_then_disarms_after_com_disarm_land(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    t_land = fleet.t_s
    assert fleet.land(0) is CommandResult.ACCEPTED
    assert fleet.mode[0] == FlightMode.LAND
    tr = fly(fleet, 8.0)
    z = tr.pos[:, 0, 2]
    assert PX4_DEFAULTS["MPC_LAND_SPEED"] == 0.7
    assert slope(tr.t, z, 0.5, 2.0) == pytest.approx(-0.7, rel=0.1)
    t_down = tr.first(tr.on_ground[:, 0])
    assert np.diff(tr.ref[tr.t < t_down, 0, 2]).min() / fleet.dt_s == pytest.approx(-0.7)
    assert t_down - t_land == pytest.approx(2.5 / 0.7, abs=0.4)
    descending = tr.t < t_down - 0.05
    assert np.all(tr.landed[descending, 0] == LandedState.LANDING) and np.all(tr.mode[descending, 0] == FlightMode.LAND)
    assert distinct(tr.landed[:, 0]) == [LandedState.LANDING, LandedState.ON_GROUND]
    t_disarm = tr.first(~tr.armed[:, 0])
    assert t_disarm - t_down == pytest.approx(PX4_DEFAULTS["COM_DISARM_LAND"], abs=0.05)
    assert PX4_DEFAULTS["COM_DISARM_LAND"] == 2.0
    assert np.all(z[tr.t >= t_down] == 0.0) and fleet.mode[0] == FlightMode.HOLD


def test_disarm_in_the_air_is_denied_unless_forced(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    assert fleet.arm(0, False) is CommandResult.DENIED
    assert fleet.armed[0]
    tr = fly(fleet, 1.0)
    assert tr.armed.all() and np.abs(tr.pos[:, 0, 2] - 2.5).max() < 0.05
    assert fleet.arm(0, False, force=True) is CommandResult.ACCEPTED
    assert not fleet.armed[0]


# --- offboard -----------------------------------------------------------------------------------------------


def test_offboard_needs_a_recent_setpoint(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert fleet.mode[0] == FlightMode.HOLD
    fleet.set_offboard_setpoint(0, np.array([0.0, 0.0, 2.5]), Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    fly(fleet, 1.0)  # the setpoint is now older than COM_OF_LOSS_T
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    fleet.set_offboard_setpoint(0, np.array([0.0, 0.0, 2.5]), Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    assert fleet.mode[0] == FlightMode.OFFBOARD


def test_offboard_converges_to_a_position_then_holds_when_setpoints_stop(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    target = np.array([5.0, -3.0, 4.0])
    sp: Setpoint = (target, Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    fleet.set_offboard_setpoint(0, *sp)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    tr = fly(fleet, 6.0, sp)
    assert np.all(tr.mode == FlightMode.OFFBOARD)
    assert np.linalg.norm(tr.pos[-1, 0] - target) < 0.3
    t_last = fleet.t_s
    where = fleet.pos_m[0].copy()
    tr = fly(fleet, 4.0)  # no more setpoints
    t_hold = tr.first(tr.mode[:, 0] == FlightMode.HOLD)
    assert t_hold - t_last == pytest.approx(PX4_DEFAULTS["COM_OF_LOSS_T"], abs=0.05)
    assert np.all(tr.mode[tr.t >= t_hold, 0] == FlightMode.HOLD)
    assert np.linalg.norm(tr.pos[tr.t > t_hold, 0] - where, axis=1).max() < 0.3
    assert tr.armed.all() and np.all(tr.landed == LandedState.IN_AIR)


def test_offboard_velocity_only_setpoints_fly_the_velocity(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    vel = np.array([2.0, -1.0, 0.5])
    sp: Setpoint = (np.array([100.0, 100.0, 100.0]), vel, Z3, 0.0, 0.0, IGNORE_POS | IGNORE_ACC | MASK_YAW | MASK_YAW_RATE)
    fleet.set_offboard_setpoint(0, *sp)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    fly(fleet, 3.0, sp)
    p0, t0 = fleet.pos_m[0].copy(), fleet.t_s
    tr = fly(fleet, 2.0, sp)
    assert (tr.pos[-1, 0] - p0) / (tr.t[-1] - t0) == pytest.approx(vel, abs=0.05)
    assert np.allclose(tr.ref[:, 0, 3:6], vel)
    assert np.allclose(tr.vel[-1, 0], vel, atol=0.05)
    assert np.allclose(tr.att[:, 0, 2], NORTH, atol=1e-3)


def test_offboard_yaw(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    hover = np.array([0.0, 0.0, 2.5])
    ignored: Setpoint = (hover, Z3, Z3, -2.0, 0.0, POSITION_ONLY)
    fleet.set_offboard_setpoint(0, *ignored)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    tr = fly(fleet, 2.0, ignored)
    assert np.allclose(tr.ref[:, 0, 9], NORTH) and np.allclose(tr.att[:, 0, 2], NORTH, atol=1e-3)
    given: Setpoint = (hover, Z3, Z3, -2.0, 0.0, POSITION_ONLY & ~MASK_YAW)
    tr = fly(fleet, 3.0, given)
    assert np.allclose(tr.ref[:, 0, 9], -2.0)
    assert abs(wrap(tr.att[-1, 0, 2] + 2.0)) < 0.02


def test_offboard_acceleration_feed_forward_reaches_the_reference(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    acc = np.array([0.7, -0.4, 0.2])
    with_ff: Setpoint = (np.array([0.0, 0.0, 2.5]), Z3, acc, NORTH, 0.0, IGNORE_VEL | MASK_YAW | MASK_YAW_RATE)
    fleet.set_offboard_setpoint(0, *with_ff)
    assert fleet.set_mode(0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    tr = fly(fleet, 0.5, with_ff)
    assert np.allclose(tr.ref[:, 0, 6:9], acc)
    without: Setpoint = (with_ff[0], Z3, acc, NORTH, 0.0, POSITION_ONLY)
    tr = fly(fleet, 0.5, without)
    assert np.all(tr.ref[:, 0, 6:9] == 0.0)


# --- the limiter --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("vmax", [None, 5.0])
def test_a_100_m_step_is_flown_at_mpc_xy_vel_max(quad: VehicleParams, vmax: float | None) -> None:
    settings = None if vmax is None else {"MPC_XY_VEL_MAX": vmax}
    fleet = make_fleet(quad, settings=settings)
    fleet.arm(0, True)
    fleet.takeoff(0)
    fly(fleet, 4.0)
    limit = PX4_DEFAULTS["MPC_XY_VEL_MAX"] if vmax is None else vmax
    assert PX4_DEFAULTS["MPC_XY_VEL_MAX"] == 12.0
    sp: Setpoint = (np.array([100.0, 0.0, 2.5]), Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    fleet.set_offboard_setpoint(0, *sp)
    fleet.set_mode(0, FlightMode.OFFBOARD)
    t0 = fleet.t_s
    tr = fly(fleet, 100.0 / limit + 8.0, sp)  # the vehicle overshoots, then settles (the limiter bounds speed, not acceleration)
    ref_xy = tr.ref[:, 0, :2]
    speed = np.linalg.norm(np.diff(ref_xy, axis=0), axis=1) / fleet.dt_s
    assert speed.max() <= limit + 1e-9
    assert np.linalg.norm(tr.ref[:, 0, 3:5], axis=1).max() <= limit + 1e-9
    half = np.argmin(np.abs(tr.t - t0 - 50.0 / limit))  # at full speed all the way
    assert ref_xy[half, 0] == pytest.approx(50.0, abs=0.2) and tr.ref[half, 0, 3] == pytest.approx(limit)
    assert np.linalg.norm(tr.pos[-1, 0] - sp[0]) < 0.3


def test_climb_and_descent_are_limited(quad: VehicleParams) -> None:
    fleet = airborne(quad)
    up: Setpoint = (np.array([0.0, 0.0, 50.0]), Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    fleet.set_offboard_setpoint(0, *up)
    fleet.set_mode(0, FlightMode.OFFBOARD)
    tr = fly(fleet, 8.0, up)
    vz = np.diff(tr.ref[:, 0, 2]) / fleet.dt_s
    assert vz.max() <= PX4_DEFAULTS["MPC_Z_VEL_MAX_UP"] + 1e-9 and vz.max() == pytest.approx(3.0)
    assert tr.ref[:, 0, 5].max() == pytest.approx(3.0)
    down: Setpoint = (np.array([0.0, 0.0, 10.0]), Z3, Z3, NORTH, 0.0, POSITION_ONLY)
    tr = fly(fleet, 4.0, down)
    vz = np.diff(tr.ref[:, 0, 2]) / fleet.dt_s
    assert vz.min() >= -PX4_DEFAULTS["MPC_Z_VEL_MAX_DN"] - 1e-9 and vz.min() == pytest.approx(-1.5)


# --- a scripted scenario end to end -------------------------------------------------------------------------

CONVERGING_END_S = 178.0  # both vehicles touch down by ~174 s (from up to 35 m at PX4's landing speeds, from 145 s) and disarm 2 s later


@dataclass
class ScenarioRun:
    scenario: FleetScenario
    trace: Trace
    shared_pos: NDArray[np.float64]  # (K, B, 3) true positions in the scenario's reference frame


@pytest.fixture(scope="module")
def converging(_one_numba_thread: None) -> ScenarioRun:
    """The shipped converging scenario flown once for CONVERGING_END_S of fleet time (~15 s)."""
    scenario = load_scenario("converging", None, "paper-quadrotor")
    assert [v.sysid for v in scenario.vehicles] == [1, 2]
    fleet = Fleet(scenario.vehicles, scenario.wind, seed=0)
    trace = fly(fleet, CONVERGING_END_S)
    return ScenarioRun(scenario, trace, trace.pos + home_offsets_enu_m(scenario)[None])


def test_converging_vehicles_take_off_at_start_then_fly_their_mission(converging: ScenarioRun) -> None:
    tr = converging.trace
    for b, v in enumerate(converging.scenario.vehicles):
        assert v.start_s == 0.0
        assert tr.armed[0, b] and tr.mode[0, b] == FlightMode.TAKEOFF and tr.landed[0, b] == LandedState.TAKEOFF
        assert distinct(tr.mode[:, b]) == [FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.MISSION, FlightMode.LAND, FlightMode.HOLD]
        assert v.mission is not None
        t_mission = tr.first(tr.mode[:, b] == FlightMode.MISSION)
        assert t_mission == pytest.approx(v.mission.t0_s, abs=0.02)
        climb_to = v.mission.refs[0, 2]
        before = (tr.t > t_mission - 1.0) & (tr.t < t_mission)
        assert np.abs(tr.pos[before, b, 2] - climb_to).max() < 0.2  # climbed to the path's first point, holding there
    assert converging.scenario.vehicles[0].mission.refs[0, 2] == 30.0
    assert converging.scenario.vehicles[1].mission.refs[0, 2] == 35.0


def test_converging_vehicles_lose_separation_when_declared(converging: ScenarioRun) -> None:
    expect = converging.scenario.expect_loss
    assert expect is not None and expect.sysids == (1, 2) and expect.t_s == 60.1
    p, t = converging.shared_pos, converging.trace.t
    h = np.hypot(p[:, 0, 0] - p[:, 1, 0], p[:, 0, 1] - p[:, 1, 1])
    v = np.abs(p[:, 0, 2] - p[:, 1, 2])
    lost = (h < expect.h_sep_m) & (v < expect.v_sep_m)
    t_loss = converging.trace.first(lost)
    assert abs(t_loss - expect.t_s) <= 0.5, f"separation lost at {t_loss:.2f} s"
    assert np.abs(v[(t > 30) & (t < 140)] - 5.0).max() < 1.0  # 5 m apart in altitude all along the path
    t_regained = converging.trace.first(~lost & (t > t_loss))
    assert abs(t_regained - 69.9) <= 0.5, f"separation regained at {t_regained:.2f} s (the scenario file says 69.9 s)"


def test_converging_vehicles_land_and_disarm_after_the_path(converging: ScenarioRun) -> None:
    tr = converging.trace
    for b, v in enumerate(converging.scenario.vehicles):
        assert v.mission is not None and v.mission.end_s == pytest.approx(145.0)
        t_land = tr.first(tr.mode[:, b] == FlightMode.LAND)
        assert t_land == pytest.approx(145.0, abs=0.02)
        t_down = tr.first(tr.on_ground[:, b] & (tr.t > t_land))
        assert t_down - t_land == pytest.approx(land_time_s(v.mission.refs[-1, 2]), abs=1.0)
        descending = (tr.t > t_land) & (tr.t < t_down - 0.05)
        assert np.all(tr.landed[descending, b] == LandedState.LANDING)
        t_disarm = tr.first(~tr.armed[:, b])
        assert t_disarm - t_down == pytest.approx(PX4_DEFAULTS["COM_DISARM_LAND"], abs=0.05)
        assert tr.landed[-1, b] == LandedState.ON_GROUND and tr.pos[-1, b, 2] == 0.0


def test_converging_vehicles_stay_where_they_landed(converging: ScenarioRun) -> None:
    tr = converging.trace
    for b in range(2):
        down = np.flatnonzero(tr.on_ground[:, b] & (tr.t > 150.0))
        moved = np.linalg.norm(tr.pos[down[-1], b, :2] - tr.pos[down[0], b, :2])
        assert moved < 0.01, f"vehicle {b + 1} moved {moved:.2f} m on the ground in {tr.t[down[-1]] - tr.t[down[0]]:.1f} s"


# --- batching ---------------------------------------------------------------------------------------------


def test_vehicles_of_a_batch_are_independent(quad: VehicleParams) -> None:
    pair = make_fleet(quad, 2)
    alone = make_fleet(quad, 1)
    for fleet in (pair, alone):
        assert fleet.arm(0, True) is CommandResult.ACCEPTED
        assert fleet.takeoff(0) is CommandResult.ACCEPTED
    tr = fly(pair, 5.0)
    tr_alone = fly(alone, 5.0)
    assert abs(tr.pos[-1, 0, 2] - 2.5) < 0.05 and tr.landed[-1, 0] == LandedState.IN_AIR and tr.armed[:, 0].all()
    assert np.all(tr.pos[:, 1] == 0.0) and not tr.armed[:, 1].any()
    assert np.all(tr.landed[:, 1] == LandedState.ON_GROUND) and np.all(tr.mode[:, 1] == FlightMode.HOLD)
    np.testing.assert_allclose(tr.pos[:, 0], tr_alone.pos[:, 0], atol=1e-9)
    assert np.array_equal(tr.mode[:, 0], tr_alone.mode[:, 0])
