import math
from pathlib import Path

import pytest

from sim.params import VehicleParams, VelocityFeedback, list_profiles, load_profile
from trajcast.errors import ProfileError

BASE = Path(__file__).resolve().parents[2] / "sim" / "profiles" / "paper-quadrotor.toml"


def test_shipped_profiles_load_with_units_in_field_names() -> None:
    names = list_profiles()
    assert {"paper-quadrotor", "paper-table1", "bebop-like"} <= set(names)
    for name in names:
        p = load_profile(name)
        assert p.name == name
        assert p.mass_kg > 0 and len(p.inertia_kg_m2) == 3


def test_table1_is_the_paper_verbatim(table1: VehicleParams) -> None:
    assert table1.mass_kg == 1.2 and table1.gravity_m_s2 == 9.8 and table1.arm_length_m == 0.24
    assert table1.inertia_kg_m2 == (0.0085, 0.0085, 0.0158)
    assert table1.kp_pos_1_s2 == (12.88,) * 3 and table1.kd_pos_1_s == (12.88,) * 3
    assert table1.kp_att_1_s2 == (0.1, 0.4, 0.048) and table1.kd_att_1_s == (0.2, 0.4, 0.024)


def test_quadrotor_shares_the_plant_and_position_loop(quad: VehicleParams, table1: VehicleParams) -> None:
    for f in ("mass_kg", "inertia_kg_m2", "arm_length_m", "gravity_m_s2", "kp_pos_1_s2", "kd_pos_1_s"):
        assert getattr(quad, f) == getattr(table1, f), f
    assert quad.velocity_feedback is VelocityFeedback.AIR


def test_round_trip_through_dict(bebop: VehicleParams) -> None:
    assert VehicleParams.from_dict(bebop.to_dict(), name=bebop.name) == bebop


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "custom.toml"
    p.write_text(text)
    return p


def test_adding_a_profile_is_a_file(tmp_path: Path) -> None:
    text = BASE.read_text().replace("mass_kg = 1.2", "mass_kg = 2.5")
    p = load_profile(_write(tmp_path, text))
    assert p.name == "custom" and p.mass_kg == 2.5


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: t.replace("mass_kg = 1.2\n", ""), "missing field 'mass_kg'"),
        (lambda t: t.replace("mass_kg = 1.2", "mass_kg = nan"), "'mass_kg' must be finite"),
        (lambda t: t.replace("mass_kg = 1.2", "mass_kg = -1.0"), "'mass_kg' must be > 0"),
        (lambda t: t.replace("mass_kg = 1.2", 'mass_kg = "heavy"'), "'mass_kg' must be a number"),
        (lambda t: t.replace("inertia_kg_m2 = [0.0085, 0.0085, 0.0158]", "inertia_kg_m2 = [0.0085, 0.0158]"), "'inertia_kg_m2' must be a list of 3"),
        (lambda t: t.replace('velocity_feedback = "air"', 'velocity_feedback = "sideways"'), "'velocity_feedback' must be one of"),
        (lambda t: t + "\nmass_lb = 3\n", "unknown field 'mass_lb'"),
        (lambda t: t.replace("max_thrust_to_weight = 2.0", "max_thrust_to_weight = 0.9"), "must be > 1 to hover"),
        (lambda t: t + "\n[[[", "not valid TOML"),
        (lambda t: t.replace("velocity_feedforward_gain = 1.0", "velocity_feedforward_gain = 3.0"), "'velocity_feedforward_gain' must be <= 2"),
    ],
)
def test_bad_profiles_name_the_field(tmp_path: Path, edit, needle: str) -> None:
    with pytest.raises(ProfileError, match=needle.replace("[", r"\[").replace("(", r"\(")):
        load_profile(_write(tmp_path, edit(BASE.read_text())))


def test_a_profile_written_before_the_feedforward_gain_loads_as_before(tmp_path: Path) -> None:
    p = load_profile(_write(tmp_path, BASE.read_text().replace("velocity_feedforward_gain = 1.0\n", "")))
    assert p.velocity_feedforward_gain == 1.0


def test_unknown_profile_lists_the_known_ones() -> None:
    with pytest.raises(ProfileError, match=r"unknown profile 'nope'; known: .*paper-quadrotor"):
        load_profile("nope")


def test_tilt_bound_below_ninety_degrees(tmp_path: Path) -> None:
    text = BASE.read_text().replace("max_tilt_rad = 0.7", f"max_tilt_rad = {math.pi / 2}")
    with pytest.raises(ProfileError, match="max_tilt_rad"):
        load_profile(_write(tmp_path, text))
