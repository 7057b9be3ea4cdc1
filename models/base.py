"""What every trajectory model shares: the input layout, the Protocol, the two prediction modes.

A trajectory model answers "given the setpoints, the wind and where the vehicle has been, where is it
one model step later?". Its raw input row is the paper's X(t) (section III.A), ENU metres, m/s, rad::

    X(t) = [x_d, y_d, z_d, x, y, z, w_x, w_y, w_z, psi_d]      # (10,)

and every family maps a window of the last ``history`` rows, oldest first, to the next position::

    next_position(window)   window (B, history, 10) raw  ->  (B, 3) metres, ENU

Each family does its own scaling and feature building inside, from buffers in its state_dict, so a
model rebuilt from its artifact needs nothing else. On top of that one method the two modes of the
paper (IV.A.2) are the same code for every family:

- one-step (p_h = 1): each prediction sees the true positions up to t;
- open-loop (p_h = N): only the first ``n_known`` positions (default 1: the initial position) are
  true; every later prediction is fed back as the position input.

Windows reaching before the first sample are padded with the first row (the vehicle is taken to have
been there), so every family can predict from t = 0.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from sim.flight import Flight
from trajcast.errors import ModelError

N_INPUTS = 10  # the paper's X(t)
POS_D = slice(0, 3)
POS = slice(3, 6)
WIND = slice(6, 9)
PSI_D = 9

ONE_STEP_CHUNK = 65_536  # windows per forward pass in one-step mode: bounds memory


class Mode(enum.Enum):
    ONE_STEP = "one-step"
    OPEN_LOOP = "open-loop"


@runtime_checkable
class TrajectoryModel(Protocol):
    """The contract every model family honours (tests/models/test_protocol.py checks each one)."""

    family: ClassVar[str]
    history: int  # rows of X the model looks at, the current one included
    dt_s: float  # the model step: the sampling interval it was trained at

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        """(B, history, 10) raw rows, oldest first -> (B, 3) position one step after the last row."""
        ...

    def hparams(self) -> dict[str, Any]:
        """The family's hyperparameters (a dataclass, as a dict): enough to rebuild the module."""
        ...


def delayed_rows(x: NDArray[np.float64], delay_s: float, dt_s: float) -> NDArray[np.float64]:
    """(B, N, 10) rows -> (B, N, 3) the setpoint ``delay_s`` earlier (the delayed-setpoint baseline):
    interpolated between rows, the first row held before the start."""
    n = x.shape[1]
    rows = np.clip(np.arange(n) - delay_s / dt_s, 0.0, n - 1)
    i0 = np.minimum(np.floor(rows).astype(np.intp), max(n - 2, 0))
    w = (rows - i0)[None, :, None]
    sp = x[..., POS_D]
    return sp[:, i0] * (1.0 - w) + sp[:, np.minimum(i0 + 1, n - 1)] * w


def flight_inputs(flight: Flight) -> NDArray[np.float64]:
    """A flight as the paper's input rows, (N, 10)."""
    return np.column_stack([flight.pos_d_m, flight.pos_m, flight.wind_m_s, flight.psi_d_rad])


@dataclass
class FlightBatch:
    """Flights of equal length stacked for batched prediction: X (B, N, 10) raw, float32."""

    x: torch.Tensor

    @classmethod
    def from_flights(cls, flights: Sequence[Flight]) -> FlightBatch:
        if not flights:
            raise ModelError("no flights given")
        n = {f.n_samples for f in flights}
        if len(n) != 1:
            raise ModelError(f"flights in one batch must have equal length, got lengths {sorted(n)}")
        return cls(torch.from_numpy(np.stack([flight_inputs(f) for f in flights])).float())


def pad_front(x: torch.Tensor, rows: int) -> torch.Tensor:
    """(B, N, F) -> (B, rows + N, F), the first row repeated in front."""
    if rows == 0:
        return x
    return torch.cat([x[:, :1].expand(-1, rows, -1), x], dim=1)


def windows(x: torch.Tensor, history: int) -> torch.Tensor:
    """All windows ending at t = 0..N-1: (B, N, F) -> (B, N, history, F), a view (no copy)."""
    return pad_front(x, history - 1).unfold(1, history, 1).permute(0, 1, 3, 2)


@torch.inference_mode()
def predict_one_step(model: TrajectoryModel, x: torch.Tensor) -> torch.Tensor:
    """p_h = 1: position at t+1 from the true rows up to t. (B, N, 10) -> (B, N, 3); row 0 is the true p(0)."""
    b, n, _ = x.shape
    out = torch.empty(b, n, 3)
    out[:, 0] = x[:, 0, POS]
    win = windows(x, model.history)[:, :-1].reshape(b * (n - 1), model.history, N_INPUTS)
    flat = torch.empty(b * (n - 1), 3)
    for i in range(0, win.shape[0], ONE_STEP_CHUNK):
        flat[i : i + ONE_STEP_CHUNK] = model.next_position(win[i : i + ONE_STEP_CHUNK])
    out[:, 1:] = flat.view(b, n - 1, 3)
    return out


@torch.inference_mode()
def predict_open_loop(model: TrajectoryModel, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
    """p_h = N: positions from index n_known on are the model's own, fed back. (B, N, 10) -> (B, N, 3)."""
    if n_known < 1:
        raise ModelError(f"open-loop prediction needs at least the initial position (n_known >= 1), got {n_known}")
    fast = getattr(model, "rollout_fast", None)
    if fast is not None:
        return fast(x, n_known)
    h = model.history
    xp = pad_front(x, h - 1).clone()  # row t of the flight is row t + h - 1 here
    n = x.shape[1]
    for t in range(n_known - 1, n - 1):
        xp[:, t + h, POS] = model.next_position(xp[:, t : t + h])
    return xp[:, h - 1 :, POS].clone()


class OpenLoopModel(nn.Module):
    """A family whose open loop is primary (physics, hybrid, baselines): it implements
    ``rollout_fast`` and gets ``next_position`` from it, the window's last setpoint held one row more."""

    TRANSLATION_INVARIANT: ClassVar[bool] = True  # the same motion anywhere: forecasts run it relative to the last position

    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:  # (B, N, 10) -> (B, N, 3)
        raise NotImplementedError

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, L, 10) raw -> (B, 3): one row of the rollout
        x = torch.cat([window, window[:, -1:]], dim=1)
        return self.rollout_fast(x, window.shape[1])[:, -1]

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.next_position(window)


class GenericLoop:
    """A model seen through the TrajectoryModel protocol only: without its ``rollout_fast``,
    :func:`predict_open_loop` runs the generic loop on it (for benchmarks and tests of a fast path)."""

    def __init__(self, model: TrajectoryModel) -> None:
        self.model = model
        self.history = model.history
        self.dt_s = model.dt_s
        self.family = model.family

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        return self.model.next_position(window)

    def hparams(self) -> dict[str, Any]:
        return self.model.hparams()


def predict(model: TrajectoryModel, x: torch.Tensor, mode: Mode, n_known: int = 1) -> torch.Tensor:
    if mode is Mode.ONE_STEP:
        return predict_one_step(model, x)
    return predict_open_loop(model, x, n_known)
