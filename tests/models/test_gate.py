"""The gate (models/gate.py), the gated fine-tune (models/finetune.py) and the envelope guard
(models/envelope.py): what a user is served is never worse than what they could compute."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import torch

from models import gate, sysid
from models.base import FlightBatch, Mode, predict_open_loop
from models.envelope import Envelope, delayed_rows, guard
from models.finetune import Method, finetune_gated
from models.logs import resample
from models.predict import predict_flights
from models.train import get_preset
from sim.dataset import generate
from sim.flight import Flight
from sim.params import VehicleParams


@pytest.fixture(scope="module")
def bebop_flights(bebop: VehicleParams) -> list[Flight]:
    """Two 15 s smooth-turn flights of bebop-like (lags, drag, latency, noise) at the simulator's step."""
    ds = generate(dataclasses.replace(bebop, position_noise_std_m=0.0), 2, duration_s=15.0, seed=4)
    return ds.flights()


def test_the_split_holds_out_the_middle_with_context(bebop_flights: list[Flight]) -> None:
    hold = gate.split(bebop_flights, sysid.SIM_DT_S)
    assert len(hold.train) == 4 and len(hold.held_out) == 2  # each flight: before and after the held-out block
    for f, k in zip(hold.held_out, hold.n_known, strict=True):
        assert k == round(gate.CONTEXT_S / sysid.SIM_DT_S) + 1
        assert f.t_s[0] > 0.3 * 15 and f.t_s[-1] < 0.7 * 15
    first = [f for f in hold.train if f.meta["flight"] == 0]
    train_times = np.concatenate([f.t_s for f in first])
    held0, k = hold.held_out[0], hold.n_known[0]
    assert not np.any((train_times >= held0.t_s[k - 1]) & (train_times <= held0.t_s[-1]))  # nothing held out is trained on


def test_calibrated_fine_tune_serves_the_best_and_says_so(bebop_flights: list[Flight], quad: VehicleParams) -> None:
    t0 = time.perf_counter()
    result = finetune_gated(bebop_flights, name="bebop", method=Method.CALIBRATED, base_profile=quad, preset=get_preset("fast"))
    seconds = time.perf_counter() - t0
    scores = result.gate.rmse_m
    assert set(scores) >= {"physics", "delayed-setpoint", "tracking"}
    assert result.gate.chosen == min(scores, key=lambda k: scores[k])
    assert scores[result.gate.chosen] < scores["delayed-setpoint"]  # a calibrated bebop beats the one-parameter baseline
    assert result.served.family in ("physics", "physics-residual")
    assert result.served.metadata["gate"]["chosen"] == result.gate.chosen
    assert result.gate.reason and result.gate.held_out.startswith("the middle")
    assert result.served.calibration is not None and result.served.metadata["calibrated_on"] == "the held-out part of the real flights"
    assert seconds < 120  # the benchmark's figure is in docs/models.md; this only catches a runaway


def test_a_model_that_loses_is_not_served(bebop_flights: list[Flight], trained: dict, quad: VehicleParams) -> None:
    """The paper-quadrotor LSTM trained on 18 s of another vehicle, judged on bebop-like: it loses to
    the calibrated physics, and the physics is what the gate returns."""
    result = finetune_gated(bebop_flights, name="bebop", method=Method.PAPER, base=trained["paper-lstm"], base_profile=quad, preset=get_preset("quick"))
    assert result.gate.new_model == "fine-tuned"
    assert not result.gate.new_model_serves
    assert result.served.family != "paper-lstm"
    assert "loses to" in result.gate.reason and result.gate.chosen in result.gate.reason


def test_the_baseline_serves_when_it_is_best(bebop_flights: list[Flight], trained: dict) -> None:
    """judge() with only a bad candidate: the delayed setpoint wins and is served as a model."""
    hold = gate.split([resample(f, 0.01)[0] for f in bebop_flights], 0.01)
    result = gate.judge("bad", {"bad": trained["paper-mlp"].model}, hold, delay_s=0.3)
    assert result.chosen in ("delayed-setpoint", "tracking")
    assert result.rmse_m[result.chosen] < result.rmse_m["bad"]


def test_the_guard_falls_back_where_a_model_diverges(trained: dict, tiny_flights: list[Flight]) -> None:
    """Inputs far outside the training data (a flight 5 km away, in 25 m/s wind, twice as fast):
    the paper's NN, scaled to its training positions, is kilometres off; the guarded forecast is not."""
    tm = trained["paper-mlp"]
    f = tiny_flights[0]
    t = f.t_s
    far = Flight(t, 2 * f.pos_d_m + 5000.0, f.psi_d_rad, 2 * f.pos_m + 5000.0, f.wind_m_s + 25.0, {"source": "far"})
    x = FlightBatch.from_flights([far]).x
    raw = predict_open_loop(tm.model, x)[0].double().numpy()
    track = float(np.sqrt(np.mean(np.sum((far.pos_d_m - far.pos_m) ** 2, -1))))
    raw_err = float(np.sqrt(np.mean(np.sum((raw - far.pos_m) ** 2, -1))))
    assert raw_err > 10 * track  # it does diverge unguarded
    (pred,) = predict_flights(tm, [far], Mode.OPEN_LOOP)
    assert pred.fallback and pred.outside_envelope
    err = float(np.sqrt(np.mean(np.sum((pred.pos_m - far.pos_m) ** 2, -1))))
    assert err < 1.1 * track + 0.05  # never far worse than "at the setpoint"


def test_the_guard_widens_the_interval_outside_the_envelope(trained: dict, tiny_flights: list[Flight]) -> None:
    tm = trained["physics"]
    env = tm.envelope
    assert env is not None and env.speed_m_s > 0
    f = tiny_flights[1]
    x = FlightBatch.from_flights([f]).x.double().numpy()
    windy = x.copy()
    windy[..., 6:9] += 3.0 * env.wind_m_s + 10.0
    pred = predict_open_loop(tm.model, torch.from_numpy(windy).float())[0].double().numpy()[None]
    hw = tm.calibration.half_width_m(Mode.OPEN_LOOP, f.n_samples)
    inside = guard(env, x, pred, hw, 1, tm.dt_s)
    outside = guard(env, windy, pred, hw, 1, tm.dt_s)
    assert not inside.outside[0] and outside.outside[0]
    base = delayed_rows(windy, env.delay_s, tm.dt_s)
    assert np.all(outside.half_width_m[0, 1:] >= np.abs(outside.pos_m[0, 1:] - base[0, 1:]) - 1e-12)
    assert np.all(outside.half_width_m >= inside.half_width_m)


def test_an_artifact_records_its_envelope(trained: dict) -> None:
    for family in ("delta-mlp", "physics"):
        env = Envelope.from_json(trained[family].metadata["training_envelope"])
        assert env is not None and env.stray_m >= 0 and env.delay_s >= 0


def test_the_learned_correction_learns_what_the_physics_misses(quad: VehicleParams) -> None:
    """Flights whose vehicle sits 0.3 s of setpoint velocity ahead of where the physics puts it:
    the correction, fitted on some, is non-zero, bounded, and removes most of that on the others."""
    from models.hybrid import HybridConfig, HybridModel, fit_residual, residual_set

    ds = generate(quad, 8, duration_s=12.0, seed=9).flights()
    shifted = []
    for f in ds:
        g = resample(f, 0.1)[0]
        v = np.gradient(g.pos_d_m, g.t_s, axis=0)
        shifted.append(dataclasses.replace(g, pos_m=g.pos_m + 0.3 * v))
    model = HybridModel(HybridConfig(quad.to_dict(), 0.1))
    train, val = residual_set(model, shifted[:5]), residual_set(model, shifted[5:])
    report = fit_residual(model, train, None, val, iterations=300)
    assert report.correction_rms_m > 0.01 and torch.count_nonzero(model.out.weight) > 0
    assert report.val_rmse_m < 0.5 * report.physics_val_rmse_m, report
    with torch.no_grad():
        far = model.correction(1e3 * torch.randn(256, train.features.shape[1]))
    assert bool((far.abs() <= model.out_clip + 1e-6).all())  # bounded far outside its data
    x = FlightBatch.from_flights([shifted[6]]).x
    hybrid = predict_open_loop(model, x)[0].double().numpy()
    physics = predict_open_loop(model.physics, x)[0].double().numpy()
    true = shifted[6].pos_m
    assert np.sqrt(np.mean(np.sum((hybrid - true) ** 2, -1))) < 0.7 * np.sqrt(np.mean(np.sum((physics - true) ** 2, -1)))
