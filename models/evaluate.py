"""Errors, baselines and calibrated prediction intervals.

Errors are the paper's eq. (3), ||Y(t) - Y_hat(t)|| in metres, over t = 1..N-1 (p(0) is given in
both modes). ``mse_m2`` is the mean of the squared norm, the paper's MSE of Figure 5.

Baselines, always reported beside a model:

- ``tracking``: the vehicle is where it was told to be, Y_hat(t) = Y_d(t) (the paper's tracking error);
- ``persistence``: one-step Y_hat(t+1) = Y(t); open-loop Y_hat(t) = Y(0);
- ``constant-velocity``: one-step Y(t) + (Y(t) - Y(t-1)); open-loop Y(0) + t (Y(1) - Y(0)) / dt,
  which uses one more true sample than the models get.
- ``delayed-setpoint``: Y_hat(t) = Y_d(t - d), one number d fitted on the model's training flights
  (recorded in its artifact as ``delay_baseline_s``; for older artifacts, fitted on the evaluated
  flights themselves, which flatters the baseline). What a user could compute in one line, and the
  yardstick a model must beat on real flights (../shared/flights/README.md).

All of them are computed on the flights as the model sees them, at the model's own step.

Prediction intervals are split-conformal: on held-out flights the per-axis absolute error is
collected by horizon (time since the last true position), and its ``level`` quantile per horizon bin,
made non-decreasing, is the interval's half-width. Past the calibrated horizon it grows linearly.
They are calibrated on the held-out validation flights of training; their coverage on other flights
is measured, not assumed (``coverage``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from models.base import POS, POS_D, FlightBatch, Mode, TrajectoryModel, delayed_rows, predict
from sim.flight import Flight
from trajcast.errors import ModelError

BASELINES = ("tracking", "persistence", "constant-velocity", "delayed-setpoint")
DEFAULT_LEVEL = 0.9
BIN_S = 0.25  # horizon bin of the open-loop interval table


@dataclass(frozen=True)
class ErrorStats:
    rmse_m: float
    mean_m: float
    max_m: float
    mse_m2: float
    n: int

    def to_json(self) -> dict[str, float]:
        return asdict(self)


def error_stats(pred: torch.Tensor | NDArray, true: torch.Tensor | NDArray) -> ErrorStats:
    """pred, true (..., N, 3); errors over t >= 1."""
    p = torch.as_tensor(pred, dtype=torch.float64)[..., 1:, :]
    y = torch.as_tensor(true, dtype=torch.float64)[..., 1:, :]
    e = torch.linalg.vector_norm(p - y, dim=-1)
    if e.numel() == 0:
        raise ModelError("need at least 2 samples to measure an error")
    return ErrorStats(float(torch.sqrt((e**2).mean())), float(e.mean()), float(e.max()), float((e**2).mean()), int(e.numel()))


def baseline(name: str, x: torch.Tensor, mode: Mode, *, delay_steps: float = 0.0) -> torch.Tensor:
    """x (B, N, 10) raw rows -> (B, N, 3) the baseline's prediction; ``delay_steps`` (rows, may be
    fractional) for ``delayed-setpoint``."""
    pos = x[..., POS]
    if name == "tracking":
        return x[..., POS_D].clone()
    if name == "delayed-setpoint":
        return torch.from_numpy(delayed_rows(x.double().numpy(), delay_steps, 1.0)).to(x.dtype)
    out = pos.clone()
    if name == "persistence":
        if mode is Mode.ONE_STEP:
            out[:, 1:] = pos[:, :-1]
        else:
            out[:, 1:] = pos[:, :1]
        return out
    if name == "constant-velocity":
        if mode is Mode.ONE_STEP:
            out[:, 2:] = 2 * pos[:, 1:-1] - pos[:, :-2]
            out[:, 1] = pos[:, 0]
        else:
            step = pos[:, 1:2] - pos[:, :1] if pos.shape[1] > 1 else torch.zeros_like(pos[:, :1])
            k = torch.arange(pos.shape[1], dtype=pos.dtype)[None, :, None]
            out = pos[:, :1] + k * step
        return out
    raise ModelError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")


def _groups(flights: Sequence[Flight]) -> list[FlightBatch]:
    by_len: dict[int, list[Flight]] = {}
    for f in flights:
        by_len.setdefault(f.n_samples, []).append(f)
    return [FlightBatch.from_flights(g) for g in by_len.values()]


def _pooled(model: TrajectoryModel | None, flights: Sequence[Flight], mode: Mode, which: str | None = None, delay_steps: float = 0.0) -> ErrorStats:
    sq, ab, mx, n = 0.0, 0.0, 0.0, 0
    for batch in _groups(flights):
        pred = predict(model, batch.x, mode) if which is None else baseline(which, batch.x, mode, delay_steps=delay_steps)
        s = error_stats(pred, batch.x[..., POS])
        sq += s.mse_m2 * s.n
        ab += s.mean_m * s.n
        mx = max(mx, s.max_m)
        n += s.n
    return ErrorStats(math.sqrt(sq / n), ab / n, mx, sq / n, n)


def on_model_step(model: TrajectoryModel, flights: Sequence[Flight]) -> list[Flight]:
    """Flights on the model's time step: those sampled at it pass through, others are resampled (a
    model trained at 0.1 s fed rows 0.01 s apart would take each for 0.1 s)."""
    from models.logs import resample

    dt = float(model.dt_s)
    out: list[Flight] = []
    for f in flights:
        steps = np.diff(f.t_s)
        out.extend([f] if steps.size and np.allclose(steps, dt, rtol=1e-6, atol=1e-9) else resample(f, dt))
    if not out:
        raise ModelError(f"no usable flight segment at the model's step of {dt:g} s")
    return out


def evaluate(model: TrajectoryModel, flights: Sequence[Flight], calibration: Calibration | None = None, delay_s: float | None = None) -> dict[str, Any]:
    """Errors of the model in both modes, and of the baselines, pooled over ``flights``, all at the
    model's step. ``delay_s``: the delayed-setpoint baseline's delay (from the model's training
    flights); None fits it on ``flights``."""
    from models.sysid import fit_setpoint_delay

    if not flights:
        raise ModelError("no flights to evaluate on")
    flights = on_model_step(model, flights)
    fitted_on = "the model's training flights"
    if delay_s is None:
        delay_s, fitted_on = fit_setpoint_delay(flights), "the evaluated flights (the model records none)"
    out: dict[str, Any] = {
        "n_flights": len(flights),
        "duration_s": float(sum(f.duration_s for f in flights)),
        "step_s": float(model.dt_s),
        "delayed_setpoint": {"delay_s": float(delay_s), "fitted_on": fitted_on},
    }
    steps = float(delay_s) / float(model.dt_s)
    for mode in Mode:
        entry: dict[str, Any] = {"model": _pooled(model, flights, mode).to_json()}
        entry["baselines"] = {b: _pooled(None, flights, mode, b, steps).to_json() for b in BASELINES}
        if calibration is not None:
            entry["interval_coverage"] = coverage(model, flights, mode, calibration)
        out[mode.value] = entry
    return out


# --- prediction intervals --------------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    level: float
    dt_s: float
    one_step_m: tuple[float, float, float]  # half-width per axis, one step ahead
    bin_s: float
    open_loop_m: tuple[tuple[float, float, float], ...]  # half-width per axis and horizon bin, non-decreasing

    def to_json(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "dt_s": self.dt_s,
            "one_step_m": list(self.one_step_m),
            "bin_s": self.bin_s,
            "open_loop_m": [list(r) for r in self.open_loop_m],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Calibration:
        # a half-width stored as null was not finite (JSON has no inf: models.pipeline stores it as null):
        # read back as an unbounded interval
        def width(v: Any) -> float:
            return math.inf if v is None else float(v)

        try:
            return cls(
                float(d["level"]),
                float(d["dt_s"]),
                tuple(width(v) for v in d["one_step_m"]),
                float(d["bin_s"]),
                tuple(tuple(width(v) for v in r) for r in d["open_loop_m"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(f"invalid calibration in model metadata: {err}") from err

    def half_width_m(self, mode: Mode, n: int, n_known: int = 1) -> NDArray[np.float64]:
        """(n, 3) half-width for each row of a prediction of n rows; 0 for the known rows."""
        out = np.zeros((n, 3))
        if mode is Mode.ONE_STEP:
            out[1:] = self.one_step_m
            return out
        table = np.asarray(self.open_loop_m)  # (n_bins, 3)
        horizon_s = (np.arange(n) - (n_known - 1)) * self.dt_s
        b = np.floor(horizon_s / self.bin_s).astype(int)
        inside = b < len(table)
        ahead = horizon_s > 0
        out[ahead & inside] = table[b[ahead & inside]]
        beyond = ahead & ~inside
        if beyond.any():  # linear growth past the calibrated horizon
            t_last = len(table) * self.bin_s
            out[beyond] = table[-1] * (horizon_s[beyond, None] / t_last)
        return out


def calibrate(model: TrajectoryModel, flights: Sequence[Flight], level: float = DEFAULT_LEVEL, bin_s: float = BIN_S) -> Calibration:
    """Split-conformal half-widths from the model's errors on held-out ``flights``."""
    if not 0.0 < level < 1.0:
        raise ModelError(f"interval level must be in (0, 1), got {level}")
    one: list[NDArray] = []
    by_bin: dict[int, list[NDArray]] = {}
    for batch in _groups(flights):
        true = batch.x[..., POS].numpy()
        e1 = np.abs(predict(model, batch.x, Mode.ONE_STEP).numpy() - true)[:, 1:]
        one.append(e1.reshape(-1, 3))
        en = np.abs(predict(model, batch.x, Mode.OPEN_LOOP).numpy() - true)[:, 1:]  # (B, N-1, 3)
        bins = np.floor(np.arange(1, true.shape[1]) * model.dt_s / bin_s).astype(int)
        for b in np.unique(bins):
            by_bin.setdefault(int(b), []).append(en[:, bins == b].reshape(-1, 3))
    if not one:
        raise ModelError("no flights to calibrate on")
    q1 = np.quantile(np.concatenate(one), level, axis=0)
    n_bins = max(by_bin) + 1
    table = np.zeros((n_bins, 3))
    for b in range(n_bins):
        if b in by_bin:
            table[b] = np.quantile(np.concatenate(by_bin[b]), level, axis=0)
    table = np.maximum.accumulate(table, axis=0)
    return Calibration(level, model.dt_s, tuple(float(v) for v in q1), bin_s, tuple(tuple(float(v) for v in r) for r in table))


def coverage(model: TrajectoryModel, flights: Sequence[Flight], mode: Mode, cal: Calibration) -> float:
    """Fraction of predicted coordinates (t >= 1) whose true value lies inside the interval."""
    hit, total = 0, 0
    for batch in _groups(flights):
        pred = predict(model, batch.x, mode).numpy()
        hw = cal.half_width_m(mode, pred.shape[1])
        inside = np.abs(pred - batch.x[..., POS].numpy())[:, 1:] <= hw[None, 1:]
        hit += int(inside.sum())
        total += inside.size
    return hit / max(total, 1)
