"""Fleet scenarios (sim.fleet.scenario): the shipped files, the built-in fleets, path tables, and
the errors a bad scenario file gets (a FleetError naming the field at fault)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim.fleet.scenario import (
    IDLE_SPACING_M,
    MISSION_SPACING_M,
    SCENARIO_DIR,
    SeparationLoss,
    home_offsets_enu_m,
    list_scenarios,
    load_scenario,
    path_table,
)
from sim.fleet.stack import Fleet
from trajcast.errors import FleetError

PROFILE = "paper-quadrotor"
ONE_VEHICLE = "[[vehicle]]\nsysid = 1\n"
TWO_POINTS = "path = [[0.0, 0.0, 0.0, 10.0], [9.0, 1.0, 0.0, 10.0]]\n"


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --- shipped and built-in fleets ---------------------------------------------------------------------------


def test_list_scenarios_names_every_shipped_file_and_the_built_in() -> None:
    names = list_scenarios()
    assert names == sorted(names)
    assert {"converging", "smooth-turn"} <= set(names)
    assert {p.stem for p in SCENARIO_DIR.glob("*.toml")} | {"smooth-turn"} == set(names)


@pytest.mark.parametrize("name", list_scenarios())
def test_every_shipped_scenario_loads_and_flies(name: str) -> None:
    scenario = load_scenario(name, 3, PROFILE)
    assert scenario.name == name
    assert len(scenario.vehicles) == 3
    assert len({v.sysid for v in scenario.vehicles}) == 3
    assert scenario.wind.n_vehicles == 3
    fleet = Fleet(scenario.vehicles, scenario.wind)
    for _ in range(10):
        fleet.step()
    assert np.all(np.isfinite(fleet.pos_m))
    own = load_scenario(name, None, PROFILE)  # with the scenario's own count
    assert own.name == name


def test_converging_declares_two_vehicles_and_the_loss_of_separation() -> None:
    scenario = load_scenario("converging", None, PROFILE)
    assert [v.sysid for v in scenario.vehicles] == [1, 2]
    assert scenario.expect_loss == SeparationLoss((1, 2), 60.1, 50.0, 15.0)
    assert scenario.reference == (47.397742, 8.545594, 488.0)
    assert "60.1" in scenario.description
    np.testing.assert_allclose(home_offsets_enu_m(scenario), [[0.0, 0.0, 0.0], [400.0, 10.0, 0.0]], atol=1e-6)
    v1, v2 = scenario.vehicles
    assert v1.start_s == v2.start_s == 0.0
    assert v1.mission is not None and v2.mission is not None
    assert (v1.mission.t0_s, v1.mission.end_s) == pytest.approx((25.0, 145.0))
    assert wrap(v1.yaw0_rad) == pytest.approx(0.0)  # heading 90 deg: facing east
    assert abs(wrap(v2.yaw0_rad)) == pytest.approx(math.pi)  # heading 270 deg: facing west
    np.testing.assert_allclose(scenario.wind.static_m_s[:, 0], [[1.0, 0.5, 0.0]] * 2)
    np.testing.assert_allclose(scenario.wind.w20_m_s, 1.0)


def test_more_vehicles_than_declared_adds_smooth_turn_vehicles() -> None:
    scenario = load_scenario("converging", 6, PROFILE)
    sysids = [v.sysid for v in scenario.vehicles]
    assert sysids[:2] == [1, 2] and len(set(sysids)) == 6 and all(1 <= s <= 255 for s in sysids)
    extra = scenario.vehicles[2:]
    assert all(v.mission is not None and v.start_s > 0 for v in extra)
    homes = home_offsets_enu_m(scenario)[2:, :2]
    gaps = np.linalg.norm(homes[:, None] - homes[None], axis=-1)[np.triu_indices(len(extra), 1)]
    assert gaps.min() == pytest.approx(MISSION_SPACING_M, abs=1e-3)
    paths = [v.mission.refs[:, :2] for v in extra if v.mission is not None]
    assert not np.allclose(paths[0], paths[1])  # each one its own mission


def test_extra_vehicles_take_the_free_system_ids(tmp_path: Path) -> None:
    text = f"[[vehicle]]\nsysid = 2\n{TWO_POINTS}[[vehicle]]\nsysid = 5\n"
    scenario = load_scenario(write(tmp_path, text), 5, PROFILE)
    assert [v.sysid for v in scenario.vehicles] == [2, 5, 1, 3, 4]


def test_fewer_vehicles_than_declared_keeps_the_first() -> None:
    scenario = load_scenario("converging", 1, PROFILE)
    assert [v.sysid for v in scenario.vehicles] == [1]


def test_an_expectation_only_names_vehicles_of_the_fleet() -> None:
    scenario = load_scenario("converging", 1, PROFILE)
    sysids = {v.sysid for v in scenario.vehicles}
    assert scenario.expect_loss is None or set(scenario.expect_loss.sysids) <= sysids


def test_smooth_turn_built_in_gives_n_mission_vehicles() -> None:
    scenario = load_scenario("smooth-turn", 4, PROFILE)
    assert scenario.name == "smooth-turn" and scenario.expect_loss is None
    assert [v.sysid for v in scenario.vehicles] == [1, 2, 3, 4]
    assert all(v.mission is not None for v in scenario.vehicles)
    homes = home_offsets_enu_m(scenario)
    assert len({tuple(np.round(h, 3)) for h in homes}) == 4
    assert np.abs(homes[:, 2]).max() < 0.01


def test_smooth_turn_without_a_count_is_not_an_empty_fleet() -> None:
    scenario = load_scenario("smooth-turn", None, PROFILE)
    assert len(scenario.vehicles) >= 1


def test_no_scenario_gives_idle_vehicles_in_a_row() -> None:
    assert len(load_scenario(None, None, PROFILE).vehicles) == 1
    scenario = load_scenario(None, 4, PROFILE)
    assert scenario.name == "idle"
    assert [v.sysid for v in scenario.vehicles] == [1, 2, 3, 4]
    assert all(v.mission is None and v.start_s == 0.0 for v in scenario.vehicles)
    expected = [[IDLE_SPACING_M * j, 0.0, 0.0] for j in range(4)]
    assert IDLE_SPACING_M == 5.0
    np.testing.assert_allclose(home_offsets_enu_m(scenario), expected, atol=1e-6)
    assert np.all(scenario.wind.static_m_s == 0.0)


def test_a_vehicle_can_name_its_profile_and_home(tmp_path: Path) -> None:
    text = '[[vehicle]]\nsysid = 9\nprofile = "bebop-like"\nhome = [47.0, 8.0, 400.0]\nyaw_deg = 180.0\n'
    (v,) = load_scenario(write(tmp_path, text), None, PROFILE).vehicles
    assert v.sysid == 9 and (v.home_lat_deg, v.home_lon_deg, v.home_alt_m) == (47.0, 8.0, 400.0)
    assert v.params.mass_kg != load_scenario(None, 1, PROFILE).vehicles[0].params.mass_kg
    assert wrap(v.yaw0_rad) == pytest.approx(-math.pi / 2)  # heading 180 deg: facing south


# --- validation ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ('colour = "red"\n' + ONE_VEHICLE, ["unknown field 'colour'"]),
        (ONE_VEHICLE + "speed = 3\n", ["vehicle[0]", "unknown field 'speed'"]),
        (ONE_VEHICLE + "path = [[0.0, 0.0, 0.0, 10.0]]\n", ["vehicle[0].path", "at least 2 points"]),
        (ONE_VEHICLE + "path = []\n", ["vehicle[0].path", "at least 2 points"]),
        (ONE_VEHICLE + "path = [[0.0, 0.0, 0.0, 10.0], [0.0, 1.0, 0.0, 10.0]]\n", ["vehicle[0].path", "increase strictly"]),
        (ONE_VEHICLE + "path = [[5.0, 0.0, 0.0, 10.0], [9.0, 1.0, 0.0, 10.0], [8.0, 2.0, 0.0, 10.0]]\n", ["vehicle[0].path", "increase strictly"]),
        (ONE_VEHICLE + "path = [[0.0, 0.0, 0.0], [9.0, 1.0, 0.0, 10.0]]\n", ["vehicle[0].path[0]", "4 numbers"]),
        (ONE_VEHICLE + TWO_POINTS + 'mission = "smooth-turn"\n', ["vehicle[0]", "not both"]),
        (ONE_VEHICLE + 'mission = "lawnmower"\n', ["vehicle[0].mission", "'lawnmower'", "smooth-turn"]),
        (ONE_VEHICLE + ONE_VEHICLE, ["system ids", "unique", "[1, 1]"]),
        ("[[vehicle]]\nsysid = 0\n", ["system ids", "1..255"]),
        ("[[vehicle]]\nsysid = 256\n", ["system ids", "1..255"]),
        ('[[vehicle]]\nsysid = "one"\n', ["vehicle[0].sysid", "'one'"]),
        (ONE_VEHICLE + "home = [91.0, 8.0, 400.0]\n", ["vehicle[0].home", "latitude", "91.0"]),
        (ONE_VEHICLE + "home = [47.0, 181.0, 400.0]\n", ["vehicle[0].home", "181.0"]),
        (ONE_VEHICLE + "home = [47.0, 8.0]\n", ["vehicle[0].home", "3 numbers"]),
        (ONE_VEHICLE + 'profile = "jumbo-jet"\n', ["vehicle[0].profile", "'jumbo-jet'"]),
        ("[wind]\ngust_m_s = 3.0\n" + ONE_VEHICLE, ["wind", "unknown field 'gust_m_s'"]),
        ("[wind]\nw20_m_s = nan\n" + ONE_VEHICLE, ["wind.w20_m_s", "nan"]),
        ("[wind]\nstatic_m_s = [1.0, 2.0]\n" + ONE_VEHICLE, ["wind.static_m_s", "3 numbers"]),
        ("reference = [47.0, 8.0]\n" + ONE_VEHICLE, ["reference", "3 numbers"]),
        ("vehicle = 3\n", ["vehicle", "[[vehicle]] tables"]),
        (ONE_VEHICLE + "[expect]\nloss_of_separation = { sysids = [1], t_s = 3.0 }\n", ["expect.loss_of_separation.sysids", "two system ids"]),
        (ONE_VEHICLE + "[expect]\nloss_of_separation = { sysids = [1, 2] }\n", ["expect.loss_of_separation.t_s"]),
        ("this is [not toml\n", ["cannot read fleet scenario", "scenario.toml"]),
    ],
)
def test_a_bad_scenario_file_is_a_fleet_error_naming_the_field(tmp_path: Path, text: str, needles: list[str]) -> None:
    with pytest.raises(FleetError) as err:
        load_scenario(write(tmp_path, text), None, PROFILE)
    for needle in needles:
        assert needle in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "text",
    [
        "reference = [95.0, 8.0, 0.0]\n" + ONE_VEHICLE,  # ValueError from LocalFrame
        "expect = 3\n" + ONE_VEHICLE,  # AttributeError: 'int' object has no attribute 'get'
        ONE_VEHICLE + "[expect]\nloss_of_separation = 3\n",  # AttributeError
        ONE_VEHICLE + '[expect]\nloss_of_separation = { sysids = ["a", "b"], t_s = 3.0 }\n',  # ValueError from int()
        "vehicle = [1, 2]\n",  # TypeError: 'int' object is not iterable
        "wind = 3\n" + ONE_VEHICLE,  # TypeError
    ],
    ids=["reference-latitude", "expect-not-a-table", "loss-not-a-table", "sysids-not-numbers", "vehicle-not-tables", "wind-not-a-table"],
)
def test_a_malformed_scenario_file_is_a_fleet_error(tmp_path: Path, text: str) -> None:
    with pytest.raises(FleetError):
        load_scenario(write(tmp_path, text), None, PROFILE)


@pytest.mark.parametrize("n", [256, 300, 1000])
def test_more_than_255_vehicles_is_a_fleet_error(n: int) -> None:
    with pytest.raises(FleetError, match="at most 255 vehicles"):
        load_scenario(None, n, PROFILE)
    with pytest.raises(FleetError, match="at most 255 vehicles"):
        load_scenario("converging", n, PROFILE)
    assert len(load_scenario(None, 255, PROFILE).vehicles) == 255


def test_an_unknown_scenario_name_lists_the_shipped_ones() -> None:
    with pytest.raises(FleetError) as err:
        load_scenario("mars", None, PROFILE)
    message = str(err.value)
    assert "'mars'" in message
    for name in list_scenarios():
        assert name in message


def test_a_missing_scenario_file_is_a_fleet_error(tmp_path: Path) -> None:
    with pytest.raises(FleetError, match=r"nowhere\.toml"):
        load_scenario(str(tmp_path / "nowhere.toml"), None, PROFILE)


def test_an_unknown_default_profile_is_a_fleet_error() -> None:
    with pytest.raises(FleetError, match=r"--profile.*'nope'"):
        load_scenario(None, 2, "nope")


# --- path tables --------------------------------------------------------------------------------------------------

POINTS = [[10.0, 0.0, 0.0, 5.0], [12.0, 4.0, -2.0, 5.0], [15.0, 4.0, 4.0, 8.0]]


def test_path_table_is_linear_between_the_waypoints() -> None:
    table = path_table(POINTS, 0.3, "test")
    assert table.t0_s == 10.0 and table.dt_s == pytest.approx(0.1)
    assert table.refs.shape == (51, 11) and table.end_s == pytest.approx(15.0)
    t = table.t0_s + table.dt_s * np.arange(table.refs.shape[0])
    pos = table.refs[:, :3]

    def at(t_s: float) -> np.ndarray:
        return pos[int(np.argmin(np.abs(t - t_s)))]

    np.testing.assert_allclose(at(10.0), [0.0, 0.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(at(11.0), [2.0, -1.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(at(12.0), [4.0, -2.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(at(13.5), [4.0, 1.0, 6.5], atol=1e-9)
    np.testing.assert_allclose(at(15.0), [4.0, 4.0, 8.0], atol=1e-9)
    for lo, hi in ((10.0, 12.0), (12.0, 15.0)):  # straight within each leg: no second differences
        leg = (t >= lo - 1e-9) & (t <= hi + 1e-9)
        assert np.abs(np.diff(pos[leg], n=2, axis=0)).max() < 1e-9


def test_path_table_feed_forward_is_the_leg_velocity() -> None:
    table = path_table(POINTS, 0.3, "test")
    t = table.t0_s + table.dt_s * np.arange(table.refs.shape[0])
    first, second = t < 12.0 - 1e-9, t > 12.0 + 1e-9
    np.testing.assert_allclose(table.refs[first, 3:6], np.tile([2.0, -1.0, 0.0], (first.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(table.refs[second, 3:6], np.tile([0.0, 2.0, 1.0], (second.sum(), 1)), atol=1e-9)
    assert np.all(table.refs[:, 6:9] == 0.0) and np.all(table.refs[:, 10] == 0.0)
    assert np.all(table.refs[:, 9] == 0.3)
    # the feed-forward is what the positions do: finite differences agree with it inside each leg
    fd = np.diff(table.refs[:, :3], axis=0) / table.dt_s
    np.testing.assert_allclose(fd[first[:-1] & first[1:]], table.refs[:-1][first[:-1] & first[1:], 3:6], atol=1e-6)


def test_path_table_ends_at_the_last_waypoint() -> None:
    table = path_table([[0.0, 0.0, 0.0, 5.0], [1.05, 10.5, 0.0, 5.0]], 0.0, "test")
    assert table.end_s >= 1.05 - 1e-9
    np.testing.assert_allclose(table.refs[-1, :3], [10.5, 0.0, 5.0], atol=1e-6)


@pytest.mark.parametrize(
    ("points", "needle"),
    [
        ([[0.0, 1.0, 2.0, 3.0]], "at least 2 points"),
        ([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]], "increase strictly"),
        ([[0.0, 0.0, 0.0, 0.0], [1.0, "x", 0.0, 0.0]], "here[1][1]"),
        ([[0.0, 0.0, 0.0, 0.0], [1.0, math.inf, 0.0, 0.0]], "finite"),
    ],
)
def test_path_table_rejects_bad_paths(points: list[list[float]], needle: str) -> None:
    with pytest.raises(FleetError) as err:
        path_table(points, 0.0, "here")
    assert needle in str(err.value) and str(err.value).startswith("here")
