"""The paper's standard NN (section III.A, eq. 2): 10 inputs -> 10 ReLU units -> 3 outputs.

    Y(t+1) = W2 [ f(W1 X(t) + b1) ] + b2,   X(t), Y(t+1) min-max scaled (eq. 4)

Inputs are the absolute, min-max scaled X(t); the output is the absolute, scaled next position, with
the position columns' scaling. Faithful to the paper, so it inherits the formulation's weakness: the
scaling pins the model to the region of space (and the speeds) it was trained on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from models.base import N_INPUTS, POS
from models.scaling import MinMaxScaler


@dataclass(frozen=True)
class PaperMLPConfig:
    hidden: int = 10
    dt_s: float = 0.01


class PaperMLP(nn.Module):
    family: ClassVar[str] = "paper-mlp"

    def __init__(self, config: PaperMLPConfig = PaperMLPConfig()) -> None:
        super().__init__()
        self.config = config
        self.history = 1
        self.dt_s = config.dt_s
        self.scaler = MinMaxScaler(N_INPUTS)
        self.net = nn.Sequential(nn.Linear(N_INPUTS, config.hidden), nn.ReLU(), nn.Linear(config.hidden, 3))

    def hparams(self) -> dict[str, Any]:
        return asdict(self.config)

    def fit_normalisation(self, xs: list[torch.Tensor]) -> None:
        """xs: each training flight's raw rows, (N_i, 10)."""
        self.scaler.fit(torch.cat(xs))

    def forward(self, window_scaled: torch.Tensor) -> torch.Tensor:
        # window_scaled (B, 1, 10) -> (B, 3) scaled next position
        return self.net(window_scaled[:, -1])

    def targets(self, window: torch.Tensor, next_pos: torch.Tensor) -> torch.Tensor:
        """The training target in the model's output space: scaled next position (B, 3)."""
        return (next_pos - self.scaler.lo[POS]) / self.scaler.span[POS]

    def scale(self, window: torch.Tensor) -> torch.Tensor:
        return self.scaler(window)

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, 1, 10) raw -> (B, 3) metres
        y = self.forward(self.scaler(window))
        return y * self.scaler.span[POS] + self.scaler.lo[POS]
