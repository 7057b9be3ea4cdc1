"""The model families by name: build any of them from (family, hparams), as the registry stores them."""

from __future__ import annotations

import dataclasses
from typing import Any

from torch import nn

from models.cascade import CascadeConfig, CascadeModel
from models.delta import DeltaConfig, DeltaMLP
from models.hybrid import HybridConfig, HybridModel
from models.paper_lstm import PaperLSTM, PaperLSTMConfig
from models.paper_mlp import PaperMLP, PaperMLPConfig
from models.physics import PhysicsConfig, PhysicsModel
from models.setpoint import SetpointConfig, SetpointModel
from trajcast.errors import ModelError

FAMILIES: dict[str, tuple[type[nn.Module], type]] = {
    PaperMLP.family: (PaperMLP, PaperMLPConfig),
    PaperLSTM.family: (PaperLSTM, PaperLSTMConfig),
    DeltaMLP.family: (DeltaMLP, DeltaConfig),
    PhysicsModel.family: (PhysicsModel, PhysicsConfig),  # identified by models.sysid, not trained
    CascadeModel.family: (CascadeModel, CascadeConfig),  # a PID cascade fitted to flights (models.cascade), not trained
    HybridModel.family: (HybridModel, HybridConfig),  # calibrated physics + learned correction (models.finetune)
    SetpointModel.family: (SetpointModel, SetpointConfig),  # the delayed-setpoint baseline, when the gate picks it
}
# short names accepted by the CLI's --arch
ARCH_ALIASES = {"mlp": PaperMLP.family, "lstm": PaperLSTM.family, "delta": DeltaMLP.family}
TRAINABLE = (PaperMLP.family, PaperLSTM.family, DeltaMLP.family)
DEFAULT_FAMILY = DeltaMLP.family


def resolve_family(name: str) -> str:
    family = ARCH_ALIASES.get(name, name)
    if family not in FAMILIES:
        known = ", ".join(sorted([*FAMILIES, *ARCH_ALIASES]))
        raise ModelError(f"unknown model architecture {name!r}; known: {known}")
    return family


def build(family: str, hparams: dict[str, Any] | None = None) -> nn.Module:
    """A fresh (untrained) model of a family; hparams are the config dataclass's fields."""
    cls, config_cls = FAMILIES[resolve_family(family)]
    fields = {f.name for f in dataclasses.fields(config_cls)}
    hparams = dict(hparams or {})
    unknown = sorted(set(hparams) - fields)
    if unknown:
        raise ModelError(f"unknown hyperparameter {unknown[0]!r} for {family}; known: {', '.join(sorted(fields))}")
    try:
        config = config_cls(**hparams)
    except TypeError as err:
        raise ModelError(f"bad hyperparameters for {family}: {err}") from err
    return cls(config)
