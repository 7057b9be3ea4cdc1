"""The paper's LSTM model (section III.B): T LSTM cells over X(t-T+1..t), then a fully connected head.

    H(t), C(t) = LSTM(X(t-T+1), ..., X(t)),   H(t-T) = C(t-T) = 0
    Y(t+1)     = W_y H(t) + b_y                              # min-max scaled, as the standard NN

The cell equations are torch's nn.LSTM (the same f, i, D, o gates as the paper). T = 22 is the
paper's choice (Figure 5); the hidden size is not given in the paper, 32 is ours.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from models.base import N_INPUTS, POS
from models.scaling import MinMaxScaler
from trajcast.errors import ModelError


@dataclass(frozen=True)
class PaperLSTMConfig:
    window: int = 22  # T
    hidden: int = 32
    layers: int = 1
    dt_s: float = 0.01

    def __post_init__(self) -> None:
        if self.window < 1 or self.hidden < 1 or self.layers < 1:
            raise ModelError(f"LSTM window, hidden and layers must be >= 1, got {self.window}, {self.hidden}, {self.layers}")


class PaperLSTM(nn.Module):
    family: ClassVar[str] = "paper-lstm"

    def __init__(self, config: PaperLSTMConfig = PaperLSTMConfig()) -> None:
        super().__init__()
        self.config = config
        self.history = config.window
        self.dt_s = config.dt_s
        self.scaler = MinMaxScaler(N_INPUTS)
        self.lstm = nn.LSTM(N_INPUTS, config.hidden, num_layers=config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, 3)

    def hparams(self) -> dict[str, Any]:
        return asdict(self.config)

    def fit_normalisation(self, xs: list[torch.Tensor]) -> None:
        """xs: each training flight's raw rows, (N_i, 10)."""
        self.scaler.fit(torch.cat(xs))

    def forward(self, window_scaled: torch.Tensor) -> torch.Tensor:
        # window_scaled (B, T, 10) -> H (B, T, hidden) -> last step (B, hidden) -> (B, 3)
        h, _ = self.lstm(window_scaled)
        return self.head(h[:, -1])

    def scale(self, window: torch.Tensor) -> torch.Tensor:
        return self.scaler(window)

    def targets(self, window: torch.Tensor, next_pos: torch.Tensor) -> torch.Tensor:
        return (next_pos - self.scaler.lo[POS]) / self.scaler.span[POS]

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, T, 10) raw -> (B, 3) metres
        y = self.forward(self.scaler(window))
        return y * self.scaler.span[POS] + self.scaler.lo[POS]
