"""Every model family honours the TrajectoryModel contract of models/base.py."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from models import families
from models.base import N_INPUTS, FlightBatch, TrajectoryModel, windows
from models.families import FAMILIES
from trajcast.errors import ModelError

FAMILY_NAMES = sorted(FAMILIES)


def _raw_windows(batch: int, history: int, seed: int = 0) -> torch.Tensor:
    """Plausible raw rows (B, history, 10): positions and setpoints of tens of metres, wind, yaw."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, history, N_INPUTS, generator=g)
    x[..., 0:6] *= 20.0
    x[..., 6:9] *= 3.0
    return x


def _non_default_hparams(family: str) -> dict:
    """The family's default hyperparameters with every numeric field changed a little."""
    _, config_cls = FAMILIES[family]
    hp = dataclasses.asdict(config_cls())
    for key, value in hp.items():
        if key == "dt_s":
            hp[key] = 0.02
        elif isinstance(value, int) and not isinstance(value, bool):
            hp[key] = value + 1
    return hp


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_untrained_model_is_a_trajectory_model(family: str) -> None:
    model = families.build(family)
    assert isinstance(model, TrajectoryModel)
    assert type(model).family == family == model.family
    assert isinstance(model.history, int) and model.history >= 1
    assert isinstance(model.dt_s, float) and model.dt_s > 0
    assert model.dt_s == model.hparams()["dt_s"]


@pytest.mark.parametrize("family", FAMILY_NAMES)
@pytest.mark.parametrize("batch", [1, 7])
def test_next_position_maps_windows_to_positions(family: str, batch: int) -> None:
    model = families.build(family, _non_default_hparams(family))
    model.eval()
    window = _raw_windows(batch, model.history)
    before = window.clone()
    with torch.no_grad():
        out = model.next_position(window)
    assert out.shape == (batch, 3)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert torch.equal(window, before), "next_position must not modify its input"


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_trained_next_position_on_real_windows(family: str, trained: dict, tiny_flights: list) -> None:
    model = trained[family].model
    assert isinstance(model, TrajectoryModel)
    x = FlightBatch.from_flights(tiny_flights[:2]).x  # (2, N, 10)
    win = windows(x, model.history).reshape(-1, model.history, N_INPUTS)
    with torch.no_grad():
        out = model.next_position(win)
        # each window is predicted on its own: a batch is only a batch
        single = torch.cat([model.next_position(win[i : i + 1]) for i in (0, 5, win.shape[0] - 1)])
    assert out.shape == (win.shape[0], 3)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(single, out[[0, 5, win.shape[0] - 1]], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_hparams_rebuild_an_equal_config(family: str) -> None:
    hp = _non_default_hparams(family)
    model = families.build(family, hp)
    assert model.hparams() == hp
    stored = json.loads(json.dumps(model.hparams()))  # the registry keeps them as JSON
    rebuilt = families.build(family, stored)
    assert type(rebuilt) is type(model)
    assert rebuilt.config == model.config
    assert rebuilt.hparams() == model.hparams()
    assert rebuilt.history == model.history and rebuilt.dt_s == model.dt_s == 0.02
    a, b = model.state_dict(), rebuilt.state_dict()
    assert a.keys() == b.keys()
    assert all(a[k].shape == b[k].shape for k in a)


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_hparams_and_state_dict_rebuild_the_trained_model(family: str, trained: dict) -> None:
    model = trained[family].model
    rebuilt = families.build(family, model.hparams())
    rebuilt.load_state_dict(model.state_dict(), strict=True)
    rebuilt.eval()
    window = _raw_windows(16, model.history, seed=3)
    with torch.no_grad():
        assert torch.equal(rebuilt.next_position(window), model.next_position(window))


@pytest.mark.parametrize(("alias", "family"), [("mlp", "paper-mlp"), ("lstm", "paper-lstm"), ("delta", "delta-mlp"), ("delta-mlp", "delta-mlp")])
def test_resolve_family_aliases(alias: str, family: str) -> None:
    assert families.resolve_family(alias) == family
    assert families.build(alias).family == family


def test_unknown_family_and_hyperparameter_are_model_errors() -> None:
    with pytest.raises(ModelError, match="'nosuch'"):
        families.resolve_family("nosuch")
    with pytest.raises(ModelError, match="'nosuch'"):
        families.build("nosuch")
    with pytest.raises(ModelError, match="'widht'"):
        families.build("paper-mlp", {"widht": 3})
    with pytest.raises(ModelError):
        families.build("delta-mlp", {"history_points": 1})
    with pytest.raises(ModelError):
        families.build("paper-lstm", {"window": 0})


INVARIANT = [f for f in FAMILY_NAMES if getattr(FAMILIES[f][0], "TRANSLATION_INVARIANT", False)]


def test_the_scaled_paper_families_do_not_claim_translation_invariance() -> None:
    assert sorted(set(FAMILY_NAMES) - set(INVARIANT)) == ["paper-lstm", "paper-mlp"]  # min-max scaled absolute positions


@pytest.mark.parametrize("family", INVARIANT)
def test_a_family_that_claims_translation_invariance_has_it(family: str) -> None:
    """The forecast engine runs TRANSLATION_INVARIANT models relative to the vehicle's last position
    (float64 to the model's edge): the claim must hold, the same motion 150 m away."""
    from models.base import predict_open_loop

    model = families.build(family)
    model.eval()
    x = _raw_windows(3, int(getattr(model, "history", 1)) + 5)  # a few steps: an untrained model may grow fast
    offset = torch.tensor([150.0, -90.0, 30.0])
    moved = x.clone()
    moved[..., 0:3] += offset
    moved[..., 3:6] += offset
    n_known = int(getattr(model, "history", 1))
    with torch.inference_mode():
        a = predict_open_loop(model, x, n_known)
        b = predict_open_loop(model, moved, n_known)
    torch.testing.assert_close(b - offset, a, atol=2e-3, rtol=0)
