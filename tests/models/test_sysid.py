"""System identification (models/sysid.py) and the physics family (models/physics.py).

The identification is checked against the simulator it did not run itself: flights flown by
``sim.simulator.fly`` with a known profile (whole-period latency, its own initial state) must give
that profile's parameters back. Real flights: the calibrated physics beats both baselines on a
held-out Crazyflie flight.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from models import pipeline, sysid
from models.base import FlightBatch, predict_open_loop
from models.logs import read_flights
from models.physics import PhysicsModel
from sim import kernel
from sim.dataset import flight_rngs
from sim.flight import Flight
from sim.mobility import SmoothTurnConfig, smooth_turn
from sim.params import VehicleParams
from sim.simulator import fly
from sim.wind import DrydenWind
from trajcast.errors import CalibrationError

TRUE_THETA = {
    "kp_xy_1_s2": 4.0,
    "kd_xy_1_s": 3.0,
    "kp_z_1_s2": 6.0,
    "kd_z_1_s": 4.5,
    "setpoint_latency_s": 0.15,
    "attitude_bandwidth_rad_s": 25.0,
    "velocity_feedforward_gain": 0.6,
}


@pytest.fixture(scope="module")
def truth(quad: VehicleParams) -> VehicleParams:
    return sysid.apply(quad, [TRUE_THETA[p.name] for p in sysid.FREE], name="truth")


@pytest.fixture(scope="module")
def flown(truth: VehicleParams) -> list[Flight]:
    """Three 8 s smooth-turn flights of the true profile, calm air, flown by sim.simulator.fly."""
    rngs = flight_rngs(11, 3)
    cfg = SmoothTurnConfig()
    traj = smooth_turn(cfg, 8.0, sysid.SIM_DT_S, rngs)
    res = fly(traj, DrydenWind.calm(3), [truth] * 3, state0=np.array([sysid.initial_state(traj.pos_m[b, 0], float(traj.yaw_rad[b, 0]), 9.8) for b in range(3)]))
    return [Flight(traj.t_s, traj.pos_m[b], traj.yaw_rad[b], res.pos_true_m[b], np.zeros((traj.t_s.size, 3)), {"source": f"sim{b}"}) for b in range(3)]


def test_pack_equals_the_kernels_packing_of_the_profile(quad: VehicleParams) -> None:
    theta = np.array([[2.0, 1.5, 3.0, 2.5, 0.2, 30.0, 0.7], [9.0, 5.0, 1.0, 1.0, 0.0, 60.0, 1.2]])
    packed = sysid.pack(quad, theta)
    for row, th in zip(packed, theta, strict=True):
        expected = kernel.pack_params([dataclasses.replace(sysid.apply(quad, th), setpoint_latency_s=0.0)], sysid.SIM_DT_S)[0]
        np.testing.assert_array_equal(row, expected)
        assert sysid.theta_of(sysid.apply(quad, th)) == pytest.approx(th)


@pytest.mark.parametrize("n", [1, 2, 7, 2000])
def test_delayed_references_are_the_rows_interpolated_bit_for_bit(n: int) -> None:
    """delay_refs against the interpolation written out in numpy: the same bits, for delays of none,
    a fraction of a row, whole rows, and longer than the flight (the first row held)."""
    rng = np.random.default_rng(n)
    refs = rng.normal(scale=50.0, size=(n, 11))
    latency = np.array([0.0, 0.004, 0.01, 0.0137, 0.15, 0.2999, 5.0 * n * sysid.SIM_DT_S, *rng.uniform(0.0, 0.4, size=20)])
    pos = np.clip(np.arange(n)[None, :] - latency[:, None] / sysid.SIM_DT_S, 0.0, n - 1)
    i0 = np.minimum(np.floor(pos).astype(np.intp), max(n - 2, 0))
    w = (pos - i0)[..., None]
    expected = refs[i0] * (1.0 - w) + refs[np.minimum(i0 + 1, n - 1)] * w
    got = sysid.delay_refs(refs, latency, sysid.SIM_DT_S)
    assert got.shape == (latency.size, n, 11)
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(got[0], refs)  # no delay: the references as they are
    np.testing.assert_array_equal(got[6], np.broadcast_to(refs[0], refs.shape))  # longer than the flight: the first row


def test_calibration_recovers_the_parameters_that_flew_the_flights(flown: list[Flight], table1: VehicleParams) -> None:
    cal = sysid.calibrate(flown, table1, name="found", seed=1)  # started from another profile's gains
    for name, value in TRUE_THETA.items():
        # the attitude bandwidth is the weakest: it trades against the latency (models/sysid.py)
        tol = 0.01 if name == "setpoint_latency_s" else (0.1 if name == "attitude_bandwidth_rad_s" else 0.05) * value
        assert cal.values[name] == pytest.approx(value, abs=tol), (name, cal.values)
        assert cal.identified[name], (name, cal.std[name])
        assert abs(cal.values[name] - value) < 3 * cal.std[name] + 0.01 * value, (name, cal.values[name], cal.std[name])  # the stated std covers the error
    assert cal.rmse_m < 0.005 < cal.delayed_rmse_m < cal.tracking_rmse_m
    assert cal.profile.mass_kg == table1.mass_kg  # not identifiable: kept from the base
    assert cal.evaluations > 1000
    for p in sysid.FREE:  # the stated uncertainty is a real number, not a placeholder
        assert math.isfinite(cal.std[p.name]) and cal.std[p.name] > 0


def test_the_profile_written_flies_as_calibrated(flown: list[Flight], table1: VehicleParams, tmp_path) -> None:
    from sim.params import load_profile

    cal = sysid.calibrate(flown[:1], table1, name="written", seed=0)
    path = tmp_path / "written.toml"
    path.write_text(cal.profile.to_toml("a header line"), encoding="utf-8")
    back = load_profile(path)
    assert back == cal.profile
    assert path.read_text().startswith("# a header line\n")


def test_a_hover_identifies_nothing(quad: VehicleParams) -> None:
    t = np.arange(0, 20.0, sysid.SIM_DT_S)
    sp = np.tile([1.0, 2.0, 10.0], (t.size, 1))
    hover = Flight(t, sp, np.zeros(t.size), sp + 0.01 * np.sin(t)[:, None], np.zeros((t.size, 3)), {"source": "hover.csv"})
    with pytest.raises(CalibrationError, match=r"hardly move.*a hover identifies nothing"):
        sysid.calibrate([hover], quad)


def test_short_flights_and_nan_are_refused(flown: list[Flight], quad: VehicleParams) -> None:
    short = dataclasses.replace(
        flown[0],
        t_s=flown[0].t_s[:200],
        pos_d_m=flown[0].pos_d_m[:200],
        psi_d_rad=flown[0].psi_d_rad[:200],
        pos_m=flown[0].pos_m[:200],
        wind_m_s=flown[0].wind_m_s[:200],
    )
    with pytest.raises(CalibrationError, match="at least 5 s"):
        sysid.calibrate([short], quad)
    bad = dataclasses.replace(flown[0], pos_m=flown[0].pos_m.copy())
    bad.pos_m[50, 1] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        sysid.calibrate([bad], quad)
    coarse = read_flights_from(flown[0], 0.1)
    with pytest.raises(CalibrationError, match="simulator's step"):
        sysid.calibrate(coarse, quad)


def read_flights_from(f: Flight, dt_s: float) -> list[Flight]:
    from models.logs import resample

    return resample(f, dt_s)


def test_a_fit_no_better_than_the_setpoint_is_refused(flown: list[Flight], quad: VehicleParams) -> None:
    """Positions that have nothing to do with the setpoints: whatever the fit, it must not be reported as good."""
    rng = np.random.default_rng(0)
    f = flown[0]
    noise = dataclasses.replace(f, pos_m=f.pos_d_m + rng.normal(0, 0.5, f.pos_d_m.shape))
    with pytest.raises(CalibrationError, match="no closer than 'at the setpoint'"):
        sysid.calibrate([noise], quad, max_generations=5)


def test_the_physics_family_flies_like_the_simulator(flown: list[Flight], truth: VehicleParams) -> None:
    """At the simulator's step the physics model's open loop is the calibration's simulation."""
    model = PhysicsModel.from_profile(truth, dt_s=sysid.SIM_DT_S)
    x = FlightBatch.from_flights(flown[:1]).x.double()
    pred = predict_open_loop(model, x)[0].numpy()
    direct = sysid.simulate([truth], flown[0])[0]
    assert np.max(np.abs(pred - direct)) < 0.02  # the same rollout; the calibration also estimates the initial velocity from the first 0.1 s
    assert sysid.rmse_m(pred, flown[0].pos_m) < 0.01


def test_the_physics_model_forecasts_from_a_moving_state(flown: list[Flight], truth: VehicleParams) -> None:
    """From the middle of a flight, with only its past known, the rollout follows the truth (the
    state estimate from the last rows: velocity and tilt), far better than constant velocity."""
    f = read_flights_from(flown[1], 0.1)[0]
    model = PhysicsModel.from_profile(truth, dt_s=0.1)
    x = FlightBatch.from_flights([f]).x
    n_known = 40
    pred = predict_open_loop(model, x, n_known)[0].double().numpy()
    true = f.pos_m
    err = np.linalg.norm(pred[n_known:] - true[n_known:], axis=1)
    v = (true[n_known - 1] - true[n_known - 2]) / 0.1
    cv = true[n_known - 1] + np.arange(1, f.n_samples - n_known + 1)[:, None] * 0.1 * v
    err_cv = np.linalg.norm(cv - true[n_known:], axis=1)
    assert float(err[:10].max()) < 0.1 and float(err.mean()) < 0.25 * float(err_cv.mean())
    assert torch.equal(torch.from_numpy(pred[:n_known]).float(), x[0, :n_known, 3:6])


def test_physics_models_are_calibrated_not_trained(tiny_flights: list[Flight], tiny_preset) -> None:
    with pytest.raises(Exception, match="identified, not trained"):
        pipeline.fit("physics", tiny_flights, tiny_preset)


def test_calibrated_physics_beats_both_baselines_on_a_held_out_real_flight(shared_flights, quad: VehicleParams) -> None:
    nano = shared_flights / "nanobench"
    train = read_flights(nano / "B2_circle_medium_rep1.csv", sysid.SIM_DT_S)
    test = read_flights(nano / "B3_figure8_slow_rep1.csv", sysid.SIM_DT_S)
    tm, cal = pipeline.fit_physics(train, quad, name="crazyflie")
    assert cal.rmse_m < cal.delayed_rmse_m < cal.tracking_rmse_m
    assert 0.3 < cal.response_lag_s < 0.7  # the Crazyflie's lag: about half a second (../shared/flights/README.md)
    sim = sysid.simulate([cal.profile], test[0])[0]
    delayed = sysid.delayed_setpoint(test[0], cal.delay_baseline_s)
    assert sysid.rmse_m(sim, test[0].pos_m) < 0.9 * sysid.rmse_m(delayed, test[0].pos_m)
    assert tm.metadata["delay_baseline_s"] == cal.delay_baseline_s
