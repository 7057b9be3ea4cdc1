"""The gate that protects users: a new model serves only if it beats what a user could compute.

Every fine-tune (and every ``train`` on real flight logs) holds out real data: the middle
:data:`HOLDOUT_FRACTION` of each flight when there are fewer than 5 flights (the end of a flight is
its landing, its start the take-off: neither is what most forecasts are asked about; measured on
the Crazyflie circle, a held-out landing made the gate prefer the delayed setpoint that loses on
every other flight), else whole flights. On it, open loop, each candidate is scored by its RMSE over
the held-out rows after :data:`CONTEXT_S` of known history (a forecast from a moving vehicle, not
from rest):

- the new model;
- the calibrated physics (``trajcast calibrate`` on the training part);
- the PID cascade fitted on the training part (:mod:`models.cascade`);
- the setpoint delayed by the delay fitted on the training part, and the setpoint itself (tracking).

The best one is what gets registered and served: when the new model loses, the job result and the
artifact's ``gate`` record say by how much and what serves instead. Within :data:`TIE_FRACTION` of
the best is a tie, and a tie goes to the new model: a difference that small is below what a few
seconds of held-out flight can resolve (measured: a 3 s bebop-like flight's fine-tune, 4.9 mm,
against the delayed setpoint's 4.9 mm).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from models.base import POS, FlightBatch, predict_open_loop
from models.setpoint import SetpointConfig, SetpointModel
from models.train import _slice
from sim.flight import Flight

HOLDOUT_FRACTION = 0.2
CONTEXT_S = 1.0  # known history before each held-out part
MIN_HOLDOUT_ROWS = 10
WHOLE_FLIGHTS_FROM = 5
TIE_FRACTION = 0.01


@dataclass
class Holdout:
    """The training part and the held-out part (with ``n_known`` rows of context in front) of some flights."""

    train: list[Flight]
    held_out: list[Flight]
    n_known: list[int]  # per held-out flight
    how: str


def split(flights: Sequence[Flight], dt_s: float) -> Holdout:
    """Training and held-out parts (flights on a uniform step ``dt_s``)."""
    flights = list(flights)
    if len(flights) >= WHOLE_FLIGHTS_FROM:
        n_val = max(1, round(HOLDOUT_FRACTION * len(flights)))
        return Holdout(flights[:-n_val], flights[-n_val:], [1] * n_val, f"the last {n_val} of {len(flights)} flights, whole")
    ctx = max(1, round(CONTEXT_S / dt_s))
    train, held, known = [], [], []
    for f in flights:
        a = round(0.5 * (1.0 - HOLDOUT_FRACTION) * f.n_samples)  # the held-out block [a, b), centred
        b = a + round(HOLDOUT_FRACTION * f.n_samples)
        if b - a < MIN_HOLDOUT_ROWS or a - ctx < 2 or f.n_samples - b < 2:
            train.append(f)
            continue
        train += [_slice(f, 0, a), _slice(f, b, f.n_samples)]
        held.append(_slice(f, a - ctx, b))
        known.append(ctx + 1)  # the context and the row at the cut
    return Holdout(train, held, known, f"the middle {HOLDOUT_FRACTION:.0%} of each flight, after {CONTEXT_S:g} s of known history")


def _open_loop_rmse(model: Any, flights: Sequence[Flight], n_known: Sequence[int]) -> float:
    sq, n = 0.0, 0
    for f, k in zip(flights, n_known, strict=True):
        x = FlightBatch.from_flights([f]).x
        pred = predict_open_loop(model, x, k)[0].double()
        err = ((pred[k:] - x[0, k:, POS].double()) ** 2).sum(-1)
        if not bool(torch.isfinite(err).all()):
            return math.inf
        sq += float(err.sum())
        n += int(err.numel())
    return math.sqrt(sq / n) if n else math.nan


@dataclass
class GateResult:
    rmse_m: dict[str, float]  # candidate -> held-out open-loop RMSE
    chosen: str
    new_model: str
    held_out: str
    reason: str
    delay_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def new_model_serves(self) -> bool:
        return self.chosen == self.new_model

    def to_json(self) -> dict[str, Any]:
        return {
            "held_out_open_loop_rmse_m": {k: (v if math.isfinite(v) else None) for k, v in self.rmse_m.items()},
            "chosen": self.chosen,
            "new_model": self.new_model,
            "new_model_serves": self.new_model_serves,
            "held_out": self.held_out,
            "reason": self.reason,
            "delay_s": self.delay_s,
            **self.extra,
        }


def baselines(delay_s: float, dt_s: float) -> dict[str, SetpointModel]:
    return {"delayed-setpoint": SetpointModel(SetpointConfig(delay_s, dt_s)), "tracking": SetpointModel(SetpointConfig(0.0, dt_s))}


def judge(new_name: str, candidates: Mapping[str, Any], holdout: Holdout, delay_s: float) -> GateResult:
    """Score every candidate (models by name, the new one among them) and both baselines on the
    held-out part; the lowest RMSE wins (ties go to the new model, then in the order given)."""
    dt = float(candidates[new_name].dt_s)
    pool = {**candidates, **baselines(delay_s, dt)}
    if not holdout.held_out:
        return GateResult({}, new_name, new_name, "nothing held out (flights too short)", "no held-out data: the new model serves unjudged", delay_s)
    scores = {name: _open_loop_rmse(m, holdout.held_out, holdout.n_known) for name, m in pool.items()}
    order = [new_name, *[k for k in pool if k != new_name]]
    chosen = min(order, key=lambda k: (scores[k] if np.isfinite(scores[k]) else math.inf, order.index(k)))
    if chosen != new_name and np.isfinite(scores[new_name]) and scores[new_name] <= (1.0 + TIE_FRACTION) * scores[chosen]:
        chosen = new_name

    def show(name: str) -> str:
        return f"{name} {scores[name]:.4f} m" if np.isfinite(scores[name]) else f"{name} (diverged)"

    if chosen == new_name:
        others = {k: v for k, v in scores.items() if k != new_name}
        runner = min(others, key=lambda k: others[k])
        verb = "beats" if scores[new_name] < scores[runner] else f"ties (within {TIE_FRACTION:.0%}) with"
        reason = f"{show(new_name)} {verb} the best alternative, {show(runner)}, on held-out data"
    else:
        reason = f"{show(new_name)} loses to {show(chosen)} on held-out data: {chosen} serves instead"
    return GateResult(scores, chosen, new_name, holdout.how, reason, delay_s)
