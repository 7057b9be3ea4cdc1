"""Datasets on disk and the standard flight CSV."""

import json
from pathlib import Path

import numpy as np
import pytest

from sim.dataset import Dataset, DatasetFormat, generate
from sim.flight import CSV_COLUMNS, Flight
from sim.params import VehicleParams
from trajcast.errors import ConfigError, DatasetError, ScenarioError


def test_npz_round_trip_and_metadata(tmp_path: Path, quad: VehicleParams) -> None:
    ds = generate(quad, 4, 1.5, seed=5)
    ds.save(tmp_path / "d")
    back = Dataset.load(tmp_path / "d")
    for name in ("t_s", "pos_d_m", "psi_d_rad", "pos_m", "wind_m_s"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name))
    meta = json.loads((tmp_path / "d" / "metadata.json").read_text())
    assert meta["profile"]["name"] == "paper-quadrotor" and meta["seed"] == 5
    assert meta["wind"]["w20_m_s"] == 2.0 and meta["wind"]["n_sinusoids"] == 5
    assert meta["trajcast_version"] and meta["dt_s"] == 0.01
    assert back.wind_params["omega_rad_s"].shape == (4, 3, 5)
    assert ds.t_s.shape == (150,) and np.all(ds.psi_d_rad == 0.5)


def test_same_seed_same_data_other_seed_other_data(quad: VehicleParams) -> None:
    a, b, c = generate(quad, 3, 1.0, seed=1), generate(quad, 3, 1.0, seed=1), generate(quad, 3, 1.0, seed=2)
    np.testing.assert_array_equal(a.pos_m, b.pos_m)
    assert not np.array_equal(a.pos_m, c.pos_m)
    # flight i depends on (seed, i) only
    np.testing.assert_array_equal(generate(quad, 5, 1.0, seed=1).pos_m[:3], a.pos_m)


def test_csv_export_is_the_standard_flight_format(tmp_path: Path, bebop: VehicleParams) -> None:
    ds = generate(bebop, 2, 1.0, seed=0, scenario="paper-fig4")
    ds.save(tmp_path, DatasetFormat.CSV)
    files = sorted(tmp_path.glob("flight_*.csv"))
    assert [f.name for f in files] == ["flight_0000.csv", "flight_0001.csv"]
    assert files[0].read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    f = Flight.from_csv(files[1])
    ref = ds.flight(1)
    for name in ("t_s", "pos_d_m", "psi_d_rad", "pos_m", "wind_m_s"):
        np.testing.assert_allclose(getattr(f, name), getattr(ref, name), atol=1e-6)


def test_reads_the_shared_real_flights(shared_flights: Path) -> None:
    """The thirteen real Crazyflie flights of ../shared/flights (README there): 20-40 s at 100 Hz, no
    yaw setpoint, no wind measured, tracked within decimetres (the fast ones lag their setpoint more)."""
    files = sorted(shared_flights.glob("*/*.csv"))
    assert len(files) == 13
    for path in files:
        f = Flight.from_csv(path)
        assert f.n_samples > 2000 and 20.0 < f.duration_s < 40.0, path.name
        assert np.all(f.psi_d_rad == 0.0) and np.all(f.wind_m_s == 0.0)
        assert np.median(f.tracking_error_m()) < 0.7, path.name


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("t,x_d,y_d,x,y,z\n0,0,0,0,0,0\n", "missing column 'z_d'"),
        ("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0.1,0,0,abc,0,0,0\n", ":3: not a number"),
        ("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0,0,0,0,0,0,0\n", "'t' must increase"),
        ("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0.1,0,0,0,0,nan,0\n", "non-finite"),
        ("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n0.1,0,0,0\n", "fields, header has"),
        ("", "empty file"),
        ("t,x_d,y_d,z_d,x,y,z\n0,0,0,0,0,0,0\n", "at least 2 samples"),
    ],
)
def test_bad_flight_csv_is_a_clear_error(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "f.csv"
    p.write_text(text)
    with pytest.raises(DatasetError, match=needle):
        Flight.from_csv(p)


def test_bad_generation_requests(quad: VehicleParams, tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="unknown scenario 'mars'"):
        generate(quad, 1, 1.0, scenario="mars")
    with pytest.raises(ConfigError, match="duration"):
        generate(quad, 1, -1.0)
    with pytest.raises(ConfigError, match="flights"):
        generate(quad, 0, 1.0)
    with pytest.raises(DatasetError, match=r"no flights\.npz"):
        Dataset.load(tmp_path)
    with pytest.raises(DatasetError, match="out of range"):
        generate(quad, 1, 0.5).flight(3)
