"""Input/output scalers, kept as buffers so they travel inside a model's state_dict.

- :class:`MinMaxScaler` is the paper's eq. (4): u' = (u - u_min) / (u_max - u_min), fitted per column
  on the training data. A column that is constant in the training data (psi_d = 0.5 throughout the
  paper's dataset) has no range; it is mapped to u - u_min (span 1) instead of dividing by zero.
- :class:`Standardizer` is the z-score our models use: u' = (u - mean) / std, std floored likewise.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

MIN_SPAN = 1e-6


class MinMaxScaler(nn.Module):
    def __init__(self, n_features: int) -> None:
        super().__init__()
        self.register_buffer("lo", torch.zeros(n_features))
        self.register_buffer("span", torch.ones(n_features))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> MinMaxScaler:
        """data (..., n_features)."""
        flat = data.reshape(-1, data.shape[-1]).float()
        lo = flat.min(dim=0).values
        span = flat.max(dim=0).values - lo
        self.lo.copy_(lo)
        self.span.copy_(torch.where(span > MIN_SPAN, span, torch.ones_like(span)))
        return self

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return (u - self.lo) / self.span

    def inverse(self, u_scaled: torch.Tensor) -> torch.Tensor:
        return u_scaled * self.span + self.lo

    def to_json(self) -> dict[str, Any]:
        return {"kind": "min-max", "min": self.lo.tolist(), "span": self.span.tolist()}


class Standardizer(nn.Module):
    def __init__(self, n_features: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> Standardizer:
        flat = data.reshape(-1, data.shape[-1]).double()
        std = flat.std(dim=0)
        self.mean.copy_(flat.mean(dim=0).float())
        self.std.copy_(torch.where(std > MIN_SPAN, std, torch.ones_like(std)).float())
        return self

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return (u - self.mean) / self.std

    def inverse(self, u_scaled: torch.Tensor) -> torch.Tensor:
        return u_scaled * self.std + self.mean

    def to_json(self) -> dict[str, Any]:
        return {"kind": "z-score", "mean": self.mean.tolist(), "std": self.std.tolist()}
