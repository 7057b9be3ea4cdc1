"""The models themselves: training, scaling, the two prediction modes, the delta model's fast rollout,
translation invariance, the baselines and the split-conformal intervals."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import numpy as np
import pytest
import torch

from models import families
from models.base import POS, POS_D, FlightBatch, GenericLoop, Mode, flight_inputs, predict_one_step, predict_open_loop, windows
from models.delta import DeltaMLP
from models.evaluate import BASELINES, baseline, calibrate, coverage, error_stats, evaluate
from models.families import FAMILIES, TRAINABLE
from models.scaling import MinMaxScaler, Standardizer
from models.train import PRESETS, Preset, split_flights, train, validation_mse
from sim.flight import Flight
from trajcast.errors import ModelError

FAMILY_NAMES = sorted(FAMILIES)
SHIFT_M = (250.0, -130.0, 40.0)  # a translation of a whole flight, ENU metres


def _shifted(flight: Flight, shift: np.ndarray) -> Flight:
    """The same flight moved in space: setpoints and positions, not the wind or the yaw."""
    return Flight(flight.t_s.copy(), flight.pos_d_m + shift, flight.psi_d_rad.copy(), flight.pos_m + shift, flight.wind_m_s.copy(), dict(flight.meta))


def _inputs(flights: list[Flight]) -> list[torch.Tensor]:
    return [torch.from_numpy(flight_inputs(f)).float() for f in flights]


# --- training: every family can overfit a tiny dataset ------------------------------------------------


@pytest.fixture(scope="module")
def overfit_preset() -> Preset:
    """One-step epochs only, every window every epoch, no validation, no early stop, no time limit."""
    return dataclasses.replace(
        PRESETS["quick"],
        name="overfit",
        epochs=20,
        batch_size=32,
        val_fraction=0.0,
        patience=0,
        samples_per_epoch=None,
        rollout_horizons=(),
        rollout_iters=0,
        max_seconds=math.inf,
    )


@pytest.mark.parametrize("family", TRAINABLE)
def test_training_loss_falls_on_a_tiny_dataset(family: str, tiny_flights: list[Flight], overfit_preset: Preset) -> None:
    flights = tiny_flights[:2]  # 2 x 3 s
    torch.manual_seed(0)
    model = families.build(family)
    before = validation_mse(model, flights, open_loop=False)  # one-step MSE (m^2) on the training flights
    report = train(model, flights, overfit_preset, seed=0)
    after = validation_mse(model, flights, open_loop=False)
    assert after < 0.01 * before, (before, after)
    losses = [e["train_loss"] for e in report.history if "train_loss" in e]
    assert report.epochs == overfit_preset.epochs == len(losses)
    assert report.stopped == "finished"
    assert all(math.isfinite(v) for v in losses)
    assert report.train_loss == losses[-1]
    if hasattr(model, "refit_linear"):
        # a linear core solved in closed form (the delta model) starts at the one-step least squares:
        # the epochs only refine the residual on top of it
        assert losses[-1] < losses[0], losses
    else:
        assert losses[-1] < 0.1 * losses[0], losses
        assert max(losses[-3:]) < 0.2 * losses[0], losses


# --- scalers --------------------------------------------------------------------------------------------


def _data_with_a_constant_column(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    data = torch.randn(500, 4, generator=g) * torch.tensor([3.0, 50.0, 0.01, 1.0]) + torch.tensor([1.0, -20.0, 5.0, 0.0])
    data[:, 3] = 0.5  # constant, as psi_d is throughout the paper's dataset
    return data


def test_min_max_scaler_fits_round_trips_and_survives_a_constant_column() -> None:
    data = _data_with_a_constant_column()
    scaler = MinMaxScaler(4).fit(data)
    lo, hi = data.min(dim=0).values, data.max(dim=0).values
    torch.testing.assert_close(scaler.lo, lo)
    torch.testing.assert_close(scaler.span[:3], (hi - lo)[:3])
    assert scaler.span[3] == 1.0  # no range: u - u_min, not a division by zero
    scaled = scaler(data)
    assert torch.isfinite(scaled).all()
    torch.testing.assert_close(scaled[:, :3].min(dim=0).values, torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(scaled[:, :3].max(dim=0).values, torch.ones(3), atol=1e-6, rtol=0)
    assert torch.equal(scaled[:, 3], torch.zeros(500))
    torch.testing.assert_close(scaler.inverse(scaled), data, rtol=1e-6, atol=1e-5)
    # values outside the fitted range are mapped linearly, not clipped
    outside = torch.tensor([[lo[0] - 1.0, hi[1] + 10.0, 5.0, 2.0]])
    torch.testing.assert_close(scaler.inverse(scaler(outside)), outside, rtol=1e-6, atol=1e-5)
    assert scaler.to_json() == {"kind": "min-max", "min": scaler.lo.tolist(), "span": scaler.span.tolist()}


def test_standardizer_fits_round_trips_and_survives_a_constant_column() -> None:
    data = _data_with_a_constant_column(1)
    scaler = Standardizer(4).fit(data)
    d64 = data.double()
    torch.testing.assert_close(scaler.mean, d64.mean(dim=0).float())
    torch.testing.assert_close(scaler.std[:3], d64.std(dim=0)[:3].float())
    assert scaler.std[3] == 1.0
    scaled = scaler(data)
    assert torch.isfinite(scaled).all()
    torch.testing.assert_close(scaled[:, :3].mean(dim=0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(scaled[:, :3].std(dim=0), torch.ones(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(scaled[:, 3], torch.zeros(500), atol=1e-6, rtol=0)
    torch.testing.assert_close(scaler.inverse(scaled), data, rtol=1e-5, atol=1e-4)
    assert scaler.to_json() == {"kind": "z-score", "mean": scaler.mean.tolist(), "std": scaler.std.tolist()}


@pytest.mark.parametrize(("cls", "buffers"), [(MinMaxScaler, ("lo", "span")), (Standardizer, ("mean", "std"))])
def test_scalers_live_in_the_state_dict_and_are_restored(cls: type, buffers: tuple[str, str]) -> None:
    data = _data_with_a_constant_column(2)
    fitted = cls(4).fit(data)
    state = fitted.state_dict()
    assert set(state) == set(buffers)
    fresh = cls(4)
    assert not torch.equal(fresh(data), fitted(data))
    fresh.load_state_dict(state, strict=True)
    assert torch.equal(fresh(data), fitted(data))
    assert torch.equal(fresh.inverse(fitted(data)), fitted.inverse(fitted(data)))


@pytest.fixture(scope="module")
def outlier_fits(tiny_flights: list[Flight], tiny_preset: Preset) -> tuple[dict[str, Any], list[Flight], list[Flight]]:
    """Every family fitted on ``tiny_flights`` with the flight that validation holds out moved 1 km
    away and flown in five times the wind: ({family: TrainedModel}, training split, held-out split)."""
    from models import pipeline

    _, held = split_flights(tiny_flights, tiny_preset.val_fraction, seed=0)
    assert held, "the tiny preset holds flights out for validation"
    held_ids = {id(f) for f in held}
    flights = [
        Flight(f.t_s, f.pos_d_m + 1000.0, f.psi_d_rad, f.pos_m + 1000.0, 5.0 * f.wind_m_s, dict(f.meta)) if id(f) in held_ids else f for f in tiny_flights
    ]
    train_split, val_split = split_flights(flights, tiny_preset.val_fraction, seed=0)
    assert all(float(f.pos_m.min()) > 900.0 for f in val_split)
    return {family: pipeline.fit(family, flights, tiny_preset, seed=0) for family in TRAINABLE}, train_split, val_split


@pytest.mark.parametrize("family", ["paper-mlp", "paper-lstm"])
def test_paper_families_min_max_scale_on_their_training_split(family: str, outlier_fits: tuple[dict[str, Any], list[Flight], list[Flight]]) -> None:
    fits, train_split, _ = outlier_fits
    model = fits[family].model
    rows = np.concatenate([flight_inputs(f) for f in train_split])
    torch.testing.assert_close(model.scaler.lo, torch.from_numpy(rows.min(axis=0)).float())
    span = rows.max(axis=0) - rows.min(axis=0)
    torch.testing.assert_close(model.scaler.span, torch.from_numpy(np.where(span > 1e-6, span, 1.0)).float())
    assert np.ptp(rows[:, 9]) == 0.0 and model.scaler.span[9] == 1.0  # psi_d is constant in the data
    assert float((model.scaler.lo + model.scaler.span)[3:6].max()) < 900.0  # the held-out flight is not in it
    state = model.state_dict()
    assert torch.equal(state["scaler.lo"], model.scaler.lo) and torch.equal(state["scaler.span"], model.scaler.span)
    assert fits[family].metadata["scaler"]["scaler"] == model.scaler.to_json()


def test_delta_model_z_scores_on_its_training_split(outlier_fits: tuple[dict[str, Any], list[Flight], list[Flight]]) -> None:
    fits, train_split, _ = outlier_fits
    model = fits["delta-mlp"].model
    w = torch.cat([windows(x[None], model.history)[0, :-1] for x in _inputs(train_split)])
    with torch.no_grad():
        feats = model.features(w).double()
    torch.testing.assert_close(model.in_norm.mean, feats.mean(dim=0).float(), rtol=1e-4, atol=1e-5)
    std = feats.std(dim=0)
    torch.testing.assert_close(model.in_norm.std, torch.where(std > 1e-6, std, torch.ones_like(std)).float(), rtol=1e-4, atol=1e-6)
    state = model.state_dict()
    for key in ("in_norm.mean", "in_norm.std", "out_norm.mean", "out_norm.std"):
        assert key in state
    rebuilt = families.build("delta-mlp", model.hparams())
    rebuilt.load_state_dict(state, strict=True)
    assert torch.equal(rebuilt.in_norm.mean, model.in_norm.mean) and torch.equal(rebuilt.out_norm.std, model.out_norm.std)
    assert fits["delta-mlp"].metadata["scaler"]["in_norm"] == model.in_norm.to_json()


# --- one-step vs open loop -------------------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_open_loop_and_one_step_agree_at_the_first_step_then_differ(family: str, trained: dict, tiny_flights: list[Flight]) -> None:
    model = trained[family].model
    x = FlightBatch.from_flights(tiny_flights[:2]).x
    one = predict_one_step(model, x)
    ol = predict_open_loop(model, x)
    assert one.shape == ol.shape == (2, x.shape[1], 3)
    true = x[..., POS]
    assert torch.equal(one[:, 0], true[:, 0]) and torch.equal(ol[:, 0], true[:, 0])
    # the first prediction sees the same (true) initial position in both modes; the physics model
    # also interpolates the setpoint toward the next row, which only the open loop has (a mm here)
    atol = 2e-3 if family in ("physics", "physics-residual") else 1e-4
    torch.testing.assert_close(ol[:, 1], one[:, 1], rtol=0, atol=atol)
    if family == "delayed-setpoint":  # the baseline never looks at positions: both modes are the same
        torch.testing.assert_close(ol, one)
    else:
        assert float((ol[:, 2:] - one[:, 2:]).abs().max()) > 1e-3


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_open_loop_ignores_the_true_positions_after_the_known_ones(family: str, trained: dict, tiny_flights: list[Flight]) -> None:
    model = trained[family].model
    x = FlightBatch.from_flights(tiny_flights[2:4]).x
    g = torch.Generator().manual_seed(5)
    moved = x.clone()
    moved[:, 3:, POS] += torch.randn(moved[:, 3:, POS].shape, generator=g)
    for n_known in (1, 3):
        a, b = predict_open_loop(model, x, n_known), predict_open_loop(model, moved, n_known)
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)
        assert torch.equal(a[:, :n_known], x[:, :n_known, POS])
    # one-step predictions follow the true positions (the delayed-setpoint baseline looks at none)
    if family != "delayed-setpoint":
        assert not torch.equal(predict_one_step(model, x)[:, 4:], predict_one_step(model, moved)[:, 4:])
    with pytest.raises(ModelError, match="n_known"):
        predict_open_loop(model, x, 0)


# --- the delta model's fast open-loop path --------------------------------------------------------------


def _delta_with_active_residual(flights: list[Flight], layers: int, seed: int = 0) -> DeltaMLP:
    """A delta model that is deterministic and stable in open loop, with its MLP residual switched on:
    the scalings fitted on ``flights``, the linear core their least squares with a small ridge
    toward zero (well-posed, unlike the plain fit of collinear features), the residual's output layer
    small random weights (it starts at zero), and its pre-activation clamp set when the model has one."""
    torch.manual_seed(seed)
    model = families.build("delta-mlp", {"layers": layers})
    xs = _inputs(flights)
    model.fit_normalisation(xs)
    with torch.no_grad():
        model.linear.weight.zero_()
        model.linear.bias.zero_()
    model.refit_linear(xs, 1e-6)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        out = model.net[-1]
        out.weight.copy_(0.05 * torch.randn(out.weight.shape, generator=g))
        out.bias.copy_(0.01 * torch.randn(out.bias.shape, generator=g))
    if hasattr(model, "fit_bounds"):
        model.fit_bounds(xs)
    return model.eval()


@pytest.fixture(scope="module")
def stable_deltas(sim_flights: list[Flight]) -> dict[int, DeltaMLP]:
    """{layers: model}: one hidden layer takes the fused numba loop, two the torch block loop."""
    return {layers: _delta_with_active_residual(sim_flights, layers) for layers in (1, 2)}


def _reference_open_loop(model: DeltaMLP, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
    """The generic loop of models.base in float64: the reference both float32 paths are held to."""
    return predict_open_loop(GenericLoop(copy.deepcopy(model).double()), x.double(), n_known).float()


@pytest.mark.parametrize("layers", [1, 2])
@pytest.mark.parametrize("n_known", [1, 25])
def test_delta_fast_rollout_matches_the_generic_loop(layers: int, n_known: int, stable_deltas: dict[int, DeltaMLP], heldout_flights: list[Flight]) -> None:
    model = stable_deltas[layers]
    assert callable(getattr(model, "rollout_fast", None)) and getattr(GenericLoop(model), "rollout_fast", None) is None
    x = FlightBatch.from_flights(heldout_flights).x  # 8 flights x 3 s at 100 Hz
    fast = predict_open_loop(model, x, n_known)
    ref = _reference_open_loop(model, x, n_known)
    generic32 = predict_open_loop(GenericLoop(model), x, n_known)
    assert fast.shape == ref.shape == (len(heldout_flights), x.shape[1], 3)
    assert torch.isfinite(ref).all()
    # the model moves: the comparison is not between two vehicles standing still
    assert float((ref[:, -1] - ref[:, 0]).norm(dim=-1).min()) > 1.0
    # ... and it is sane: open loop stays within metres of the truth over 3 s
    assert error_stats(ref, x[..., POS]).max_m < 10.0
    assert torch.equal(fast[:, :n_known], x[:, :n_known, POS])
    assert float((fast - ref).abs().max()) < 1e-3
    assert float((generic32 - ref).abs().max()) < 1e-2  # float32 in absolute coordinates: looser
    # a few vehicles take the one-by-one kernel, many the blocked one (models.delta_kernel): both
    few = predict_open_loop(model, x[:2], n_known)
    assert float((few - ref[:2]).abs().max()) < 1e-3


def test_delta_fast_rollout_is_per_vehicle(stable_deltas: dict[int, DeltaMLP], heldout_flights: list[Flight]) -> None:
    model = stable_deltas[1]
    x = FlightBatch.from_flights(heldout_flights).x
    batch = predict_open_loop(model, x)
    single = torch.cat([predict_open_loop(model, x[i : i + 1]) for i in (0, 5)])
    # BLAS blocks the product differently for 1 and 8 vehicles, so float32 sums round differently and
    # open loop carries that over 300 steps (measured: < 0.3 mm); a vehicle leaking into another's
    # rollout would move it by metres
    torch.testing.assert_close(single, batch[[0, 5]], rtol=0, atol=1e-3)
    assert not torch.allclose(predict_open_loop(model, x[[1, 5]])[0], batch[0], rtol=0, atol=1e-3)  # it can fail


# --- translation invariance ---------------------------------------------------------------------------------


def test_delta_model_is_translation_invariant(trained: dict, stable_deltas: dict[int, DeltaMLP], tiny_flights: list[Flight]) -> None:
    shift = np.asarray(SHIFT_M)
    v = torch.tensor(SHIFT_M)
    flights = tiny_flights[:3]
    x = FlightBatch.from_flights(flights).x
    xs = FlightBatch.from_flights([_shifted(f, shift) for f in flights]).x
    for model in (trained["delta-mlp"].model, stable_deltas[1], stable_deltas[2]):
        one, one_s = predict_one_step(model, x), predict_one_step(model, xs)
        torch.testing.assert_close(one_s - v, one, rtol=0, atol=1e-3)
    for model in stable_deltas.values():
        ol, ol_s = predict_open_loop(model, x), predict_open_loop(model, xs)
        torch.testing.assert_close(ol_s - v, ol, rtol=0, atol=1e-3)


def test_paper_mlp_is_not_translation_invariant(trained: dict, tiny_flights: list[Flight]) -> None:
    model = trained["paper-mlp"].model
    shift = np.asarray(SHIFT_M)
    flights = tiny_flights[:3]
    x = FlightBatch.from_flights(flights).x
    xs = FlightBatch.from_flights([_shifted(f, shift) for f in flights]).x
    for predict in (predict_one_step, predict_open_loop):
        moved_back = predict(model, xs) - torch.tensor(SHIFT_M)
        deviation = (moved_back - predict(model, x))[:, 1:].norm(dim=-1)
        assert float(deviation.mean()) > 1.0  # metres: its inputs are absolute, min-max scaled positions


# --- baselines ------------------------------------------------------------------------------------------------


def _hand_built_batch() -> torch.Tensor:
    """Two flights of five rows: positions on a parabola (vehicle 0) and a line (vehicle 1), setpoints
    elsewhere, some wind and yaw. (B, N, 10)."""
    t = torch.arange(5, dtype=torch.float32)
    x = torch.zeros(2, 5, 10)
    x[0, :, 3] = t**2
    x[0, :, 4] = -t
    x[0, :, 5] = 10.0
    x[1, :, 3:6] = torch.tensor([1.0, 2.0, 3.0]) + t[:, None] * torch.tensor([0.5, 0.0, -0.25])
    x[..., 0:3] = x[..., 3:6] + torch.tensor([0.3, -0.2, 0.1])  # setpoints: an offset from the positions
    x[..., 6:9] = 2.0
    x[..., 9] = 0.5
    return x


def test_tracking_baseline_is_the_setpoint() -> None:
    x = _hand_built_batch()
    for mode in Mode:
        assert torch.equal(baseline("tracking", x, mode), x[..., POS_D])


def test_persistence_baseline() -> None:
    x = _hand_built_batch()
    p = x[..., POS]
    one = baseline("persistence", x, Mode.ONE_STEP)
    ol = baseline("persistence", x, Mode.OPEN_LOOP)
    for t in range(5):
        assert torch.equal(one[:, t], p[:, max(t - 1, 0)])
        assert torch.equal(ol[:, t], p[:, 0])


def test_constant_velocity_baseline() -> None:
    x = _hand_built_batch()
    p = x[..., POS]
    one = baseline("constant-velocity", x, Mode.ONE_STEP)
    ol = baseline("constant-velocity", x, Mode.OPEN_LOOP)
    assert torch.equal(one[:, :2], p[:, [0, 0]])
    for t in range(2, 5):
        assert torch.equal(one[:, t], p[:, t - 1] + (p[:, t - 1] - p[:, t - 2]))
    for t in range(5):
        torch.testing.assert_close(ol[:, t], p[:, 0] + t * (p[:, 1] - p[:, 0]))
    # exact on the straight line (vehicle 1), off on the parabola (vehicle 0)
    torch.testing.assert_close(ol[1], p[1])
    torch.testing.assert_close(one[1, 2:], p[1, 2:])
    assert float((ol[0, 2:] - p[0, 2:]).norm(dim=-1).min()) > 0.5
    # a flight of one sample has no velocity: it stays where it is
    assert torch.equal(baseline("constant-velocity", x[:, :1], Mode.OPEN_LOOP), p[:, :1])


def test_unknown_baseline_is_a_model_error() -> None:
    with pytest.raises(ModelError, match="'oracle'"):
        baseline("oracle", _hand_built_batch(), Mode.ONE_STEP)


def test_error_stats_on_known_errors() -> None:
    true = torch.zeros(1, 4, 3)
    pred = true.clone()
    pred[0, 1:, 0] = torch.tensor([3.0, 0.0, 0.0])
    pred[0, 1:, 1] = torch.tensor([4.0, 0.0, 2.0])
    pred[0, 0] = 100.0  # row 0 is given in both modes: not counted
    s = error_stats(pred, true)
    errors = np.array([5.0, 0.0, 2.0])
    assert s.n == 3
    assert s.max_m == pytest.approx(errors.max())
    assert s.mean_m == pytest.approx(errors.mean())
    assert s.mse_m2 == pytest.approx((errors**2).mean())
    assert s.rmse_m == pytest.approx(math.sqrt((errors**2).mean()))
    with pytest.raises(ModelError):
        error_stats(pred[:, :1], true[:, :1])


def test_evaluate_reports_the_model_and_every_baseline_in_both_modes(trained: dict, tiny_flights: list[Flight]) -> None:
    tm = trained["paper-lstm"]
    flights = tiny_flights[:3]
    result = evaluate(tm.model, flights, tm.calibration)
    x = FlightBatch.from_flights(flights).x
    assert result["n_flights"] == 3
    assert result["duration_s"] == pytest.approx(sum(f.duration_s for f in flights))
    for mode in Mode:
        entry = result[mode.value]
        assert set(entry["baselines"]) == set(BASELINES)
        for name in BASELINES:
            steps = result["delayed_setpoint"]["delay_s"] / tm.dt_s
            expected = error_stats(baseline(name, x, mode, delay_steps=steps), x[..., POS])
            assert entry["baselines"][name]["rmse_m"] == pytest.approx(expected.rmse_m)
            assert entry["baselines"][name]["n"] == expected.n
        pred = predict_one_step(tm.model, x) if mode is Mode.ONE_STEP else predict_open_loop(tm.model, x)
        assert entry["model"]["rmse_m"] == pytest.approx(error_stats(pred, x[..., POS]).rmse_m, rel=1e-6)
        assert 0.0 <= entry["interval_coverage"] <= 1.0
    with pytest.raises(ModelError):
        evaluate(tm.model, [])


# --- split-conformal intervals ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def conformal_flights(quad: Any) -> tuple[list[Flight], list[Flight]]:
    """Two disjoint sets of 20 flights x 2 s that no model was trained on: calibrate on one, test on the other."""
    from sim.dataset import generate

    return generate(quad, 20, duration_s=2.0, seed=21).flights(), generate(quad, 20, duration_s=2.0, seed=22).flights()


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_split_conformal_coverage_on_held_out_flights_is_near_the_level(
    family: str, trained: dict, conformal_flights: tuple[list[Flight], list[Flight]]
) -> None:
    model = trained[family].model
    cal_flights, test_flights = conformal_flights
    cal = calibrate(model, cal_flights, level=0.9)
    assert cal.level == 0.9 and cal.dt_s == model.dt_s
    assert all(math.isfinite(v) and v > 0 for v in cal.one_step_m)
    table = np.asarray(cal.open_loop_m)
    assert table.shape == (math.ceil(2.0 / cal.bin_s), 3)
    assert np.all(np.diff(table, axis=0) >= 0)  # non-decreasing with the horizon
    narrow = calibrate(model, cal_flights, level=0.5)
    for mode in Mode:
        hit = coverage(model, test_flights, mode, cal)
        assert 0.6 <= hit <= 1.0, (mode, hit)
        assert coverage(model, test_flights, mode, narrow) < hit
    with pytest.raises(ModelError, match="level"):
        calibrate(model, cal_flights, level=1.0)


def test_interval_half_widths_follow_the_horizon(trained: dict, conformal_flights: tuple[list[Flight], list[Flight]]) -> None:
    model = trained["paper-mlp"].model
    cal = calibrate(model, conformal_flights[0])
    n = 400  # 4 s: past the 2 s calibrated
    one = cal.half_width_m(Mode.ONE_STEP, n)
    assert np.all(one[0] == 0) and np.all(one[1:] == np.asarray(cal.one_step_m))
    ol = cal.half_width_m(Mode.OPEN_LOOP, n)
    assert np.all(ol[0] == 0) and np.all(np.diff(ol, axis=0) >= -1e-12)
    steps_per_bin = round(cal.bin_s / model.dt_s)
    assert np.array_equal(ol[1], np.asarray(cal.open_loop_m[0]))
    assert np.array_equal(ol[steps_per_bin + 1], np.asarray(cal.open_loop_m[1]))
    t_last = len(cal.open_loop_m) * cal.bin_s
    np.testing.assert_allclose(ol[-1], np.asarray(cal.open_loop_m[-1]) * ((n - 1) * model.dt_s / t_last))
    known = cal.half_width_m(Mode.OPEN_LOOP, n, n_known=10)
    assert np.all(known[:10] == 0) and np.array_equal(known[10], np.asarray(cal.open_loop_m[0]))


def test_delta_fast_rollout_without_a_residual_skips_it_exactly(stable_deltas: dict[int, DeltaMLP], heldout_flights: list[Flight]) -> None:
    """An MLP residual whose output weights are all zero adds nothing: the fused loop then drops the
    hidden layer, and must still equal the generic loop (which computes it)."""
    model = copy.deepcopy(stable_deltas[1])
    with torch.no_grad():
        model.net[2].weight.zero_()
    x = FlightBatch.from_flights(heldout_flights).x
    fast = predict_open_loop(model, x)
    ref = _reference_open_loop(model, x)
    assert float((ref[:, -1] - ref[:, 0]).norm(dim=-1).min()) > 1.0
    assert float((fast - ref).abs().max()) < 1e-3
    active = predict_open_loop(stable_deltas[1], x)  # not vacuous: the active residual does change the rollout
    assert float((active - fast).abs().max()) > 1e-4
