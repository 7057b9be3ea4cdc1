"""The paper's claims about its physical model, and the known problem with Table 1."""

import numpy as np

from sim import dynamics
from sim.dataset import flight_rngs, generate
from sim.mobility import DesiredTrajectory
from sim.params import VehicleParams
from sim.scenarios import FIG4_SCHEDULE_S
from sim.simulator import DT_S, fly
from sim.wind import DrydenWind


def test_table1_verbatim_diverges_on_a_1m_step(table1: VehicleParams) -> None:
    n = 1000  # 10 s
    t = np.arange(n) * DT_S
    target = np.broadcast_to([1.0, 1.0, 11.0], (1, n, 3)).copy()
    z = np.zeros((1, n, 3))
    traj = DesiredTrajectory(t, target, z, z.copy(), np.full((1, n), 0.5), np.zeros((1, n)))
    state0 = np.array([dynamics.hover_state([0.0, 0.0, 10.0], 0.5, table1)])
    res = fly(traj, DrydenWind.calm(1), [table1], state0=state0)
    horizontal = np.linalg.norm(res.pos_true_m[0, :, :2] - [1.0, 1.0], axis=1)
    assert horizontal[-1] > 100.0, f"ran away by only {horizontal[-1]:.1f} m"
    assert np.all(np.isfinite(res.pos_true_m))


def test_quadrotor_tracks_in_calm_air(quad: VehicleParams) -> None:
    ds = generate(quad, 20, 10.0, seed=3)
    calm = ds.wind_params["static_m_s"][:, 0, 0] == 0.0
    err = np.linalg.norm(ds.pos_m - ds.pos_d_m, axis=2)
    assert calm.any()
    assert err[calm].mean() < 0.3, "close tracking in calm air"


def test_tracking_error_grows_with_static_wind(quad: VehicleParams) -> None:
    ds = generate(quad, 100, 10.0, seed=0)
    ws = ds.wind_params["static_m_s"][:, 0, 0]
    err = np.linalg.norm(ds.pos_m - ds.pos_d_m, axis=2).mean(axis=1)
    means = [err[ws == v].mean() for v in np.unique(ws)]
    assert len(means) >= 8
    assert np.all(np.diff(means) > 0), means


def test_figure4_error_grows_with_each_wind_segment(quad: VehicleParams) -> None:
    for seed in (1, 4, 9):
        f = generate(quad, 1, scenario="paper-fig4", seed=seed).flight(0)
        err = f.tracking_error_m()
        seg = np.searchsorted(np.asarray(FIG4_SCHEDULE_S), f.t_s, side="right") - 1
        seg_means = [err[seg == j].mean() for j in range(3)]
        assert seg_means[0] < 0.3
        assert seg_means[0] < seg_means[1] < seg_means[2], seg_means
        assert np.mean(f.wind_m_s[seg == 2, 0]) > np.mean(f.wind_m_s[seg == 1, 0]) > np.mean(f.wind_m_s[seg == 0, 0])


def test_bebop_like_differs_from_the_paper_vehicle(quad: VehicleParams, bebop: VehicleParams) -> None:
    a = generate(quad, 5, 10.0, seed=2, scenario="paper-field1").flight(0)
    b = generate(bebop, 5, 10.0, seed=2, scenario="paper-field1").flight(0)
    gap = np.linalg.norm(a.pos_m - b.pos_m, axis=1)
    assert gap.max() > 0.005, "lags, latency and noise change the response"
    assert b.tracking_error_m().mean() < 0.2


def test_field_scenarios_are_calm_and_flight_rngs_are_independent(bebop: VehicleParams) -> None:
    ds = generate(bebop, 2, 5.0, scenario="paper-field2", seed=0)
    assert np.all(ds.wind_m_s == 0.0)
    assert not np.array_equal(ds.pos_m[0], ds.pos_m[1]), "position noise differs per flight"
    np.testing.assert_array_equal(ds.pos_d_m[0], ds.pos_d_m[1])
    assert len({tuple(r.integers(0, 1 << 30, 3)) for r in flight_rngs(0, 5)}) == 5
