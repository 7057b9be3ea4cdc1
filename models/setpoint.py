"""The one-line baselines as servable models: the family ``delayed-setpoint``.

"The vehicle is where its setpoint was ``delay_s`` ago" (``delay_s = 0``: "at the setpoint", the
tracking baseline). When a fine-tune's learned model and the calibrated physics both lose to it on
held-out real data, the gate (models/gate.py) registers this instead, so the user is served the best
answer there is, with intervals calibrated like any model's.

    window (B, L, 10) -> next_position -> (B, 3);   x (B, N, 10), n_known -> rollout_fast -> (B, N, 3)

Rows before the first are the first row (models.base's padding); the delay is interpolated between rows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from models.base import POS, OpenLoopModel, delayed_rows
from trajcast.errors import ModelError


@dataclass(frozen=True)
class SetpointConfig:
    delay_s: float = 0.0
    dt_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 10.0):
            raise ModelError(f"delayed-setpoint: delay_s must be in [0, 10] s, got {self.delay_s}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ModelError(f"delayed-setpoint: dt_s must be positive, got {self.dt_s}")


class SetpointModel(OpenLoopModel):
    family: ClassVar[str] = "delayed-setpoint"

    def __init__(self, config: SetpointConfig = SetpointConfig()) -> None:
        super().__init__()
        self.config = config
        self.dt_s = config.dt_s
        self.history = math.ceil(config.delay_s / config.dt_s) + 2
        self.register_buffer("delay_s", torch.tensor(config.delay_s, dtype=torch.float64))  # the one parameter

    def hparams(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)

    def _delayed(self, x: torch.Tensor) -> torch.Tensor:
        # x (B, N, 10) -> (B, N, 3): the setpoint delay_s before each row
        return torch.from_numpy(delayed_rows(x.detach().double().numpy(), float(self.delay_s), self.dt_s)).to(x.dtype)

    @torch.inference_mode()
    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
        if n_known < 1:
            raise ModelError(f"open-loop prediction needs at least the initial position (n_known >= 1), got {n_known}")
        out = self._delayed(x)
        out[:, :n_known] = x[:, :n_known, POS]
        return out
