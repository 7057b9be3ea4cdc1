"""Predictions of whole flights for the CLI and the service, with their intervals, and the PRED CSV.

PRED CSV: ``t,x,y,z`` (ENU metres, the flight's frame and time base at the model's step) and, when
the model is calibrated, ``x_lo,x_hi,y_lo,y_hi,z_lo,z_hi``: the bounds of its 90 % (or the
calibrated level's) prediction interval. One row per input row; a log split at gaps gives its
segments one after another, each predicted from its own first position. ``t`` has 6 decimals (the
flight CSV's time format, :data:`sim.flight.CSV_TIME_FORMAT`), the rest 9 significant digits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.base import FlightBatch, Mode, predict
from models.envelope import guard
from models.pipeline import TrainedModel
from sim.flight import Flight, csv_formats
from trajcast.errors import ModelError


@dataclass
class FlightPrediction:
    flight: Flight
    pos_m: NDArray[np.float64]  # (N, 3)
    half_width_m: NDArray[np.float64] | None  # (N, 3)
    outside_envelope: bool = False  # open loop: inputs beyond the training envelope, interval widened
    fallback: bool = False  # open loop: the model diverged, the rest is the delayed setpoint


def predict_flights(tm: TrainedModel, flights: Sequence[Flight], mode: Mode) -> list[FlightPrediction]:
    """Each flight predicted whole; open loop through the envelope guard (models/envelope.py)."""
    out = []
    for f in flights:
        x = FlightBatch.from_flights([f]).x
        pred = predict(tm.model, x, mode)[0].double().numpy()
        hw = tm.calibration.half_width_m(mode, f.n_samples) if tm.calibration is not None else None
        if mode is Mode.OPEN_LOOP:
            g = guard(tm.envelope, x.double().numpy(), pred[None], hw, 1, tm.dt_s)
            out.append(FlightPrediction(f, g.pos_m[0], None if g.half_width_m is None else g.half_width_m[0], bool(g.outside[0]), bool(g.fallback[0])))
        else:
            out.append(FlightPrediction(f, pred, hw))
    return out


def write_prediction_csv(path: str | Path, preds: Sequence[FlightPrediction], with_intervals: bool) -> int:
    cols = ["t", "x", "y", "z"]
    blocks = []
    for p in preds:
        block = [p.flight.t_s[:, None], p.pos_m]
        if with_intervals and p.half_width_m is not None:
            lo, hi = p.pos_m - p.half_width_m, p.pos_m + p.half_width_m
            block += [np.column_stack([lo[:, i], hi[:, i]]) for i in range(3)]
        blocks.append(np.hstack(block))
    if with_intervals:
        cols += ["x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi"]
    table = np.vstack(blocks)
    try:
        np.savetxt(path, table, delimiter=",", header=",".join(cols), comments="", fmt=csv_formats(table.shape[1]))
    except OSError as err:
        raise ModelError(f"cannot write {path}: {err}") from err
    return int(table.shape[0])
