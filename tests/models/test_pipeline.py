"""From flights to a registered model and back (models/pipeline.py): fit, save, load, metadata,
fine-tuning's parent, resampling to the model's step, corrupt artifacts, and the hybrid framework."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from models import pipeline
from models.base import FlightBatch, Mode, flight_inputs, predict_one_step, predict_open_loop
from models.evaluate import Calibration, evaluate
from models.families import FAMILIES, TRAINABLE
from models.predict import FlightPrediction, predict_flights, write_prediction_csv
from models.registry import METADATA_FILE, WEIGHTS_FILE, Registry
from models.reproduce import quick_config
from models.train import PRESETS, Preset
from sim.flight import Flight
from trajcast.errors import RegistryError

FAMILY_NAMES = sorted(FAMILIES)


@pytest.fixture
def registry(tmp_path: Path) -> Registry:
    return Registry(tmp_path / "reg", builtin=None)


def _saved(registry: Registry, vehicle_type: str, tm: pipeline.TrainedModel) -> pipeline.TrainedModel:
    """Save a shallow copy (pipeline.save sets ``info``; the session's models are shared)."""
    tm = copy.copy(tm)
    pipeline.save(registry, vehicle_type, tm)
    return tm


def _same(a: torch.Tensor, b: torch.Tensor) -> None:
    """Bit-identical, NaN included (an unstable open loop may overflow)."""
    assert a.dtype == b.dtype and a.shape == b.shape
    torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)


def _every_other(flight: Flight) -> Flight:
    """A 100 Hz flight as a 50 Hz log would have it."""
    k = slice(None, None, 2)
    return Flight(flight.t_s[k], flight.pos_d_m[k], flight.psi_d_rad[k], flight.pos_m[k], flight.wind_m_s[k], dict(flight.meta))


# --- save / load ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_saved_then_loaded_model_predicts_identically(family: str, trained: dict, tiny_flights: list[Flight], registry: Registry) -> None:
    tm = _saved(registry, "sim-quad", trained[family])
    assert tm.spec == "sim-quad@1"
    loaded = pipeline.load(registry, "sim-quad")
    assert loaded.spec == tm.spec and loaded.family == family and loaded.dt_s == tm.dt_s
    assert type(loaded.model) is type(tm.model) and not loaded.model.training
    a, b = tm.model.state_dict(), loaded.model.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        _same(a[key], b[key])
    x = FlightBatch.from_flights(tiny_flights[:3]).x
    _same(predict_one_step(loaded.model, x), predict_one_step(tm.model, x))
    _same(predict_open_loop(loaded.model, x), predict_open_loop(tm.model, x))
    assert loaded.calibration == tm.calibration
    # what was given is what is read back (the registry adds its own keys)
    stored = json.loads(json.dumps(tm.metadata))
    assert {k: loaded.metadata[k] for k in stored} == stored
    assert loaded.metadata["vehicle_type"] == "sim-quad" and loaded.metadata["version"] == 1


@pytest.mark.parametrize("family", TRAINABLE)
def test_metadata_records_family_hparams_step_scaling_and_data(family: str, trained: dict, tiny_flights: list[Flight], tiny_preset: Preset) -> None:
    tm = trained[family]
    meta = tm.metadata
    assert meta["family"] == family
    assert meta["hparams"] == json.loads(json.dumps(tm.model.hparams()))
    assert FAMILIES[family][1](**meta["hparams"]) == tm.model.config
    step = float(np.median(np.concatenate([np.diff(f.t_s) for f in tiny_flights])))
    assert meta["dt_s"] == tm.model.dt_s == pytest.approx(step)
    assert meta["history"] == tm.model.history
    scalers = {name: m.to_json() for name, m in tm.model.named_modules() if name and hasattr(m, "to_json")}
    assert scalers and meta["scaler"] == scalers
    assert meta["preset"] == tiny_preset.name
    assert meta["parent"] is None
    data = meta["training_data"]
    h = hashlib.sha256()
    for f in tiny_flights:
        h.update(np.ascontiguousarray(flight_inputs(f), dtype=np.float64).tobytes())
    assert data["inputs_sha256"] == h.hexdigest()
    assert data["n_flights"] == len(tiny_flights)
    assert data["n_samples"] == sum(f.n_samples for f in tiny_flights)
    assert data["duration_s"] == pytest.approx(sum(f.duration_s for f in tiny_flights))
    assert Calibration.from_json(meta["calibration"]) == tm.calibration
    assert meta["calibrated_on"] == "validation split"
    assert meta["training"]["preset"] == tiny_preset.name
    json.dumps(meta, allow_nan=False)  # the registry stores strict JSON


def test_training_data_hash_changes_with_any_sample(tiny_flights: list[Flight]) -> None:
    base = pipeline.describe_data(tiny_flights)
    assert pipeline.describe_data(list(tiny_flights)) == base
    nudged = copy.deepcopy(tiny_flights)
    nudged[3].wind_m_s[100, 2] += 1e-9
    assert pipeline.describe_data(nudged)["inputs_sha256"] != base["inputs_sha256"]
    assert pipeline.describe_data(tiny_flights[::-1])["inputs_sha256"] != base["inputs_sha256"]


@pytest.mark.parametrize("family", TRAINABLE)
def test_same_data_and_seed_give_the_same_model(family: str, tiny_flights: list[Flight], tiny_preset: Preset) -> None:
    a = pipeline.fit(family, tiny_flights, tiny_preset, seed=3)
    b = pipeline.fit(family, tiny_flights, tiny_preset, seed=3)
    sa, sb = a.model.state_dict(), b.model.state_dict()
    for key in sa:
        _same(sa[key], sb[key])


def test_a_model_with_unbounded_intervals_saves_and_loads(
    tiny_flights: list[Flight], tiny_preset: Preset, registry: Registry, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An open loop that diverges on the validation flights gives infinite half-widths; JSON has no
    inf, so the metadata stores null. The model must load again, its intervals unbounded there."""
    calibrate = pipeline.calibrate

    def diverged(model: Any, flights: list[Flight]) -> Calibration:
        cal = calibrate(model, flights)
        return dataclasses.replace(cal, open_loop_m=(*cal.open_loop_m[:-1], (math.inf,) * 3))

    monkeypatch.setattr(pipeline, "calibrate", diverged)
    tm = pipeline.fit("paper-mlp", tiny_flights, tiny_preset, seed=0)
    assert tm.metadata["calibration"]["open_loop_m"][-1] == [None, None, None]
    json.dumps(tm.metadata, allow_nan=False)
    pipeline.save(registry, "sim-quad", tm)
    loaded = pipeline.load(registry, "sim-quad")
    assert loaded.calibration == tm.calibration
    hw = loaded.calibration.half_width_m(Mode.OPEN_LOOP, tiny_flights[0].n_samples)
    assert np.isfinite(hw[1]).all() and np.isinf(hw[-1]).all()


# --- fine-tuning ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", TRAINABLE)
def test_finetuned_model_records_its_parent_and_keeps_its_scaling(
    family: str, trained: dict, heldout_flights: list[Flight], tiny_preset: Preset, registry: Registry
) -> None:
    base = _saved(registry, "sim-quad", trained[family])
    before = copy.deepcopy(base.model.state_dict())
    tuned = pipeline.finetune(base, heldout_flights[:2], tiny_preset, seed=0)
    assert tuned.model is not base.model
    assert tuned.metadata["parent"] == base.spec == "sim-quad@1"
    assert tuned.metadata["family"] == family and tuned.metadata["preset"] != tiny_preset.name  # its fine-tuning variant
    assert tuned.metadata["training_data"]["n_flights"] == 2
    # the base model is untouched, and the fine-tuned one keeps its scaling (the hybrid framework)
    for key, value in base.model.state_dict().items():
        _same(value, before[key])
    assert tuned.metadata["scaler"] == base.metadata["scaler"]
    pipeline.save(registry, "bebop-like", tuned)
    loaded = pipeline.load(registry, "bebop-like@1")
    assert loaded.metadata["parent"] == "sim-quad@1"
    assert pipeline.load(registry, loaded.metadata["parent"]).spec == "sim-quad@1"


# --- flights at another rate --------------------------------------------------------------------------------


def test_flights_at_another_rate_are_resampled_to_the_model_step(trained: dict, tiny_flights: list[Flight], tmp_path: Path) -> None:
    tm = trained["paper-mlp"]
    assert tm.dt_s == pytest.approx(0.01)
    f100 = tiny_flights[0]
    f50 = _every_other(f100)
    path = tmp_path / "f50.csv"
    f50.to_csv(path)
    [seg] = pipeline.read_for_model([path], tm.dt_s)
    n = round((f50.t_s[-1] - f50.t_s[0]) / tm.dt_s) + 1
    assert seg.n_samples == n == 2 * f50.n_samples - 1
    np.testing.assert_allclose(np.diff(seg.t_s), tm.dt_s, atol=1e-9)
    assert seg.t_s[0] == f50.t_s[0]
    # the 50 Hz samples are kept, the ones between them interpolated
    np.testing.assert_allclose(seg.pos_m[::2], f50.pos_m, atol=1e-6)
    np.testing.assert_allclose(seg.pos_d_m[1::2], (f50.pos_d_m[:-1] + f50.pos_d_m[1:]) / 2, atol=1e-6)
    [in_memory] = pipeline.at_step([f50], tm.dt_s)
    np.testing.assert_allclose(in_memory.pos_m, seg.pos_m, atol=1e-6)
    # one prediction row per model step
    [pred] = predict_flights(tm, [seg], Mode.OPEN_LOOP)
    assert pred.pos_m.shape == (n, 3) and pred.half_width_m is not None and pred.half_width_m.shape == (n, 3)
    out = tmp_path / "pred.csv"
    assert write_prediction_csv(out, [pred], with_intervals=True) == n
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table.shape == (n, 10)
    np.testing.assert_allclose(table[:, 0], seg.t_s, atol=1e-6)
    # a flight already at the step passes through as it is
    [same] = pipeline.at_step([f100], tm.dt_s)
    assert np.array_equal(same.t_s, f100.t_s) and np.array_equal(same.pos_m, f100.pos_m)


def test_a_model_fitted_at_50_hz_takes_100_hz_flights_at_its_own_step(tiny_flights: list[Flight], tiny_preset: Preset) -> None:
    slow = [_every_other(f) for f in tiny_flights]
    tm = pipeline.fit("paper-mlp", slow, tiny_preset, seed=0)
    assert tm.dt_s == pytest.approx(0.02) and tm.metadata["hparams"]["dt_s"] == pytest.approx(0.02)
    [seg] = pipeline.at_step([tiny_flights[0]], tm.dt_s)
    assert seg.n_samples == (tiny_flights[0].n_samples - 1) // 2 + 1
    np.testing.assert_allclose(np.diff(seg.t_s), 0.02, atol=1e-9)
    [pred] = predict_flights(tm, [seg], Mode.ONE_STEP)
    assert pred.pos_m.shape == (seg.n_samples, 3)


# --- corrupt artifacts ------------------------------------------------------------------------------------


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


def _cut_in_half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(("damage", "needle"), [(_flip_a_byte, "corrupt or has been modified"), (_cut_in_half, "corrupt or has been modified")])
def test_a_corrupt_weights_file_is_refused(damage: Any, needle: str, trained: dict, registry: Registry) -> None:
    tm = _saved(registry, "sim-quad", trained["delta-mlp"])
    assert pipeline.load(registry, tm.spec).spec == tm.spec
    damage(tm.info.path / WEIGHTS_FILE)
    with pytest.raises(RegistryError, match=needle):
        pipeline.load(registry, tm.spec)


def test_an_artifact_that_does_not_rebuild_its_model_is_refused(trained: dict, registry: Registry) -> None:
    tm = trained["paper-mlp"]
    forged = dict(tm.metadata, family="paper-lstm", hparams={"window": 3})
    info = registry.save("sim-quad", tm.model.state_dict(), forged)  # consistent hashes, wrong model
    with pytest.raises(RegistryError, match=r"sim-quad@1 does not rebuild a model"):
        pipeline.load(registry, info.spec)
    registry.save("sim-quad", tm.model.state_dict(), dict(tm.metadata, hparams={"hidden": 11}))
    with pytest.raises(RegistryError, match=r"sim-quad@2 does not rebuild a model"):
        pipeline.load(registry, "sim-quad@2")
    assert json.loads((info.path / METADATA_FILE).read_text())["family"] == "paper-lstm"


# --- the hybrid framework, in a quick configuration ---------------------------------------------------------

HYBRID_FAMILY = "paper-lstm"  # the family for which hybrid beats real-only on every seed tried (see the report)
FIELD_FLIGHT_S = 10.0  # the short real flight: a third of quick_config's field flights


@pytest.fixture(scope="module")
def hybrid_presets() -> tuple[Preset, Preset]:
    """(pretraining, fine-tuning and real-only): the quick preset without early stopping, 8 and 12 epochs.
    Hybrid and real-only get the same budget; fine-tuning takes the preset's own fine-tuning variant."""
    quick = PRESETS["quick"]
    return dataclasses.replace(quick, epochs=8, patience=0), dataclasses.replace(quick, epochs=12, patience=0)


def test_hybrid_beats_real_only_on_bebop_like(quad: Any, bebop: Any, hybrid_presets: tuple[Preset, Preset]) -> None:
    """IV.B in small: pretrain on simulated paper-quadrotor flights, fine-tune on one short bebop-like
    flight of field trajectory 1, against a model trained on that flight alone; test on trajectory 2."""
    from sim.dataset import generate

    cfg = quick_config()
    pre_preset, real_preset = hybrid_presets
    sim_flights = generate(quad, cfg.n_train_flights, cfg.flight_s, seed=cfg.seed).flights()
    field1 = generate(bebop, 1, FIELD_FLIGHT_S, seed=cfg.seed + 2, scenario="paper-field1").flights()
    field2 = generate(bebop, 1, cfg.field_s, seed=cfg.seed + 3, scenario="paper-field2").flights()

    sim_only = pipeline.fit(HYBRID_FAMILY, sim_flights, pre_preset, seed=cfg.seed)
    hybrid = pipeline.finetune(sim_only, field1, real_preset, seed=cfg.seed)
    real_only = pipeline.fit(HYBRID_FAMILY, field1, real_preset, seed=cfg.seed)
    variants = {"hybrid": hybrid, "real-only": real_only, "sim-only": sim_only}
    rmse = {name: evaluate(tm.model, field2)["open-loop"]["model"]["rmse_m"] for name, tm in variants.items()}
    assert all(math.isfinite(v) for v in rmse.values()), rmse
    assert rmse["hybrid"] < rmse["real-only"], rmse
    assert rmse["hybrid"] < rmse["sim-only"], rmse
    # both learnt from the same real flight; only the hybrid one started from the simulation model
    assert real_only.metadata["training_data"]["n_flights"] == 1 and real_only.metadata["parent"] is None
    assert hybrid.metadata["training_data"]["inputs_sha256"] == real_only.metadata["training_data"]["inputs_sha256"]


def test_prediction_csv_keeps_distinct_epoch_times(tmp_path: Path) -> None:
    # flights on a log's own clock (about 1.7e9 s): 9 significant digits were whole seconds there
    t = 1.7e9 + 0.01 * np.arange(300)
    pos = np.column_stack([np.cos(t - 1.7e9), np.sin(t - 1.7e9), 0.1 * (t - 1.7e9)])
    flight = Flight(t, pos, np.zeros(300), pos, np.zeros((300, 3)))
    n = write_prediction_csv(tmp_path / "pred.csv", [FlightPrediction(flight, pos, np.full((300, 3), 0.1))], with_intervals=True)
    pred = np.loadtxt(tmp_path / "pred.csv", delimiter=",", skiprows=1)
    assert n == 300 and pred.shape == (300, 10) and np.all(np.diff(pred[:, 0]) > 0.0099)
    np.testing.assert_allclose(pred[:, 0] - 1.7e9, t - 1.7e9, atol=1e-6)
    np.testing.assert_allclose(pred[:, 1:4], pos, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(pred[:, 5] - pred[:, 4], 0.2, atol=1e-8)
