"""The PID-cascade physics (models/cascade.py): batched like one, grounded, fitted back, and on real flights."""

from __future__ import annotations

import statistics

import numpy as np
import pytest

from models import cascade, sysid
from models.logs import read_flights
from sim.flight import Flight
from trajcast.errors import CalibrationError

TRUTH = np.array([0.08, 0.6, 0.3, 14.0, 0.8, 0.9, 0.7, 0.3, 0.06, 0.05])  # in cascade.NAMES' order


def _flight(theta: np.ndarray, duration_s: float = 18.0, radius_m: float = 1.0, seed: int = 0) -> Flight:
    """A take-off to 1 m, a circle, a landing; flown by the cascade itself with ``theta`` (plus
    1 mm of measurement noise)."""
    t = np.arange(0.0, duration_s, sysid.SIM_DT_S)
    w = 2 * np.pi / 8.0
    on = np.clip((t - 1.0) / 2.0, 0.0, 1.0) * np.clip((duration_s - 2.0 - t) / 2.0, 0.0, 1.0)  # up, fly, down
    circling = (t > 4.0) & (t < duration_s - 5.0)
    sp = np.column_stack([radius_m * np.sin(w * t) * circling, radius_m * (1 - np.cos(w * t)) * circling, 1.0 * on])
    base = Flight(t, sp, np.zeros(t.size), np.zeros_like(sp), np.zeros_like(sp), {"source": "synthetic"})
    pos = cascade.simulate_grid(theta[None], cascade.Grid.of(base))[0]
    pos += 0.001 * np.random.default_rng(seed).standard_normal(pos.shape)
    return Flight(t, sp, np.zeros(t.size), pos, np.zeros_like(sp), {"source": "synthetic"})


def test_a_batch_flies_each_candidate_as_it_flies_alone() -> None:
    f = _flight(TRUTH)
    grid = cascade.Grid.of(f)
    thetas = np.vstack([TRUTH, cascade.X0, np.clip(TRUTH * 1.3, cascade.LOWER, cascade.UPPER)])
    batch = cascade.simulate_grid(thetas, grid)
    for k in range(3):
        np.testing.assert_array_equal(batch[k], cascade.simulate_grid(thetas[k : k + 1], grid)[0])


def test_it_sits_on_the_ground_until_the_thrust_lifts_it_and_lands_there_again() -> None:
    f = _flight(TRUTH)
    pos = cascade.simulate_grid(TRUTH[None], cascade.Grid.of(f))[0]
    assert pos[:, 2].min() >= f.pos_m[0, 2] - 1e-12  # never below the ground it started on
    assert np.allclose(pos[:50], pos[0])  # still on the ground in the first half second
    assert pos[:, 2].max() == pytest.approx(1.0, abs=0.35)  # it climbed to the setpoint's metre
    assert pos[-1, 2] == pytest.approx(f.pos_m[0, 2], abs=0.02)  # and it is down again at the end


def test_the_fit_recovers_the_parameters_that_flew_the_flights() -> None:
    flights = [_flight(TRUTH, seed=0), _flight(TRUTH, radius_m=0.6, seed=1)]
    fit = cascade.fit(flights, max_nfev=30)
    assert fit.rmse_m < 0.005  # down to the 1 mm noise (3 axes)
    values = fit.parameters()
    for name in ("setpoint_latency_s", "ff_gain", "drag_per_s", "kp_vz_per_m_s", "ki_vz_per_m", "base_thrust_g"):
        i = cascade.NAMES.index(name)
        assert values[name] == pytest.approx(TRUTH[i], rel=0.1, abs=0.02), name
    assert np.all(fit.sigma > 0)
    held_out = _flight(TRUTH, duration_s=22.0, radius_m=1.3, seed=2)
    assert cascade.rmse_m(fit.predict(held_out), held_out.pos_m) < 0.01


def test_flights_that_identify_nothing_are_refused_in_one_line() -> None:
    f = _flight(TRUTH)
    hover = Flight(f.t_s, np.tile([0.0, 0.0, 1.0], (f.t_s.size, 1)), f.psi_d_rad, f.pos_m, f.wind_m_s, f.meta)
    with pytest.raises(CalibrationError, match="a hover identifies nothing"):
        cascade.fit([hover])
    bad = f.pos_m.copy()
    bad[100, 1] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        cascade.fit([Flight(f.t_s, f.pos_d_m, f.psi_d_rad, bad, f.wind_m_s, f.meta)])
    with pytest.raises(CalibrationError, match="no flights"):
        cascade.fit([])


def test_fine_tuned_on_one_real_flight_the_gate_serves_the_cascade_at_half_the_delayed_setpoints_error(shared_flights) -> None:
    """Issue 15's headline targets, through what ``trajcast finetune`` registers: fine-tuned on the
    circle, open loop over the other same-type flights, the median RMSE of the served model is
    <= 0.6x the delayed setpoint (its delay fitted on the circle) and <= 0.2x tracking, and it beats
    the sim-only model (the shipped paper-quadrotor@1) on at least 80 % of them."""
    from pathlib import Path

    from models import pipeline
    from models.base import FlightBatch, predict_open_loop
    from models.finetune import Method, finetune_gated
    from models.registry import Registry
    from models.train import get_preset
    from sim.params import load_profile

    sim_only = pipeline.load(Registry(Path("/nonexistent-trajcast-test-root")), "paper-quadrotor@1")

    nano = shared_flights / "nanobench"
    train = "B2_circle_medium_rep1"
    flights = read_flights(nano / f"{train}.csv", sysid.SIM_DT_S)
    gated = finetune_gated(flights, name="crazyflie", method=Method.CALIBRATED, base_profile=load_profile("paper-quadrotor"), preset=get_preset("fast"))
    served = gated.served
    assert served.family == "cascade" and gated.gate.chosen == "cascade", gated.gate.reason
    scores = gated.gate.rmse_m
    assert scores["cascade"] < min(v for k, v in scores.items() if k != "cascade")
    model, delayed, tracking, beats_sim_only = [], [], [], 0
    for path in sorted(nano.glob("*.csv")):
        if path.stem == train or "mell" in path.stem:
            continue
        f = read_flights(path, served.dt_s)[0]
        pred = predict_open_loop(served.model, FlightBatch.from_flights([f]).x)[0].double().numpy()
        model.append(cascade.rmse_m(pred, f.pos_m))
        delayed.append(cascade.rmse_m(sysid.delayed_setpoint(f, gated.gate.delay_s), f.pos_m))
        tracking.append(cascade.rmse_m(f.pos_d_m, f.pos_m))
        g = read_flights(path, sim_only.dt_s)[0]
        sim = predict_open_loop(sim_only.model, FlightBatch.from_flights([g]).x)[0].double().numpy()
        beats_sim_only += model[-1] < cascade.rmse_m(sim, g.pos_m)
    m, d, t = (statistics.median(v) for v in (model, delayed, tracking))
    assert len(model) == 11 and m <= 0.6 * d and m <= 0.2 * t, (m, d, t)
    assert beats_sim_only >= 0.8 * len(model)
