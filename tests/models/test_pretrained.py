"""The models shipped in models/pretrained: a fresh install forecasts at once."""

from __future__ import annotations

from pathlib import Path

import torch

from models import pipeline
from models.base import FlightBatch, Mode, predict
from models.evaluate import evaluate
from models.registry import BUILTIN_DIR, Registry
from sim.dataset import generate
from sim.params import load_profile

SHIPPED = ("paper-quadrotor", "bebop-like")


def test_shipped_models_are_listed_readable_and_chained(tmp_path: Path) -> None:
    reg = Registry(tmp_path / "empty-user-root", builtin=BUILTIN_DIR)
    infos = {i.vehicle_type: i for i in reg.list()}
    for name in SHIPPED:
        assert name in infos, f"{name} is not shipped in {BUILTIN_DIR}"
        assert infos[name].ok, infos[name].problem
        assert infos[name].source == "builtin"
    # the fine-tuned one names a parent that exists among the shipped ones
    parent = infos["bebop-like"].metadata["parent"]
    assert reg.resolve(parent).vehicle_type == "paper-quadrotor"
    assert infos["paper-quadrotor"].metadata["metrics"]["val_open_loop_mse_m2"] is not None


def test_shipped_model_forecasts_better_than_the_setpoint(tmp_path: Path) -> None:
    reg = Registry(tmp_path / "empty-user-root", builtin=BUILTIN_DIR)
    tm = pipeline.load(reg, "paper-quadrotor")
    sim_flight = generate(load_profile("paper-quadrotor"), 1, 5.0, seed=123, scenario="paper-fig4").flight(0)
    [flight] = pipeline.at_step([sim_flight], tm.dt_s)  # the simulator's 0.01 s onto the model's step
    pred = predict(tm.model, FlightBatch.from_flights([flight]).x, Mode.OPEN_LOOP)
    assert pred.shape == (1, flight.n_samples, 3)
    assert torch.isfinite(pred).all()
    result = evaluate(tm.model, [flight], tm.calibration)
    assert result["open-loop"]["model"]["rmse_m"] < 0.5 * result["open-loop"]["baselines"]["tracking"]["rmse_m"]
    assert evaluate(tm.model, [sim_flight], tm.calibration) == result  # evaluate resamples by itself
