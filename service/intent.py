"""What a forecast assumes the vehicle will be asked to do, and how unsure that makes it.

A trajectory model answers "where will the vehicle be, given its setpoints"; a forecast must also
guess the setpoints it has not been sent yet. Where they come from is the forecast's **intent
source** (:class:`IntentSource`): a declared 4-D plan, the vehicle's mission, only the setpoints it
streamed so far (the last one moved on with its velocity feed-forward), or nothing at all. With
nothing, the setpoints are guessed from the vehicle's own motion (:func:`guess_setpoints`): where it
is, led by the controller's lag, moving on at its velocity.

Why not a velocity that decays: on the smooth-turn flights a decay of 8 s fits best of 2-30 s
(RMSE 26, 69, 95 m at 10, 30, 60 s, against constant velocity's 28, 118, 257 m), but it predicts a vehicle flying a straight leg, as
UTM traffic does, 30 % short at 10 s, and that delays conflict alerts (two vehicles converging at
5 m/s: time to loss predicted 29.5 s for a true 7.1 s). The point forecast stays constant velocity;
the turns it cannot know are in the interval.

The guess is the larger error far ahead, so a forecast's interval adds an intent spread to the
model's own (:func:`intent_half_width_m`): per axis, ``sqrt((a * model)^2 + (k_h * max(speed, 1 m/s))^2)``
horizontally and ``sqrt((a_z * model)^2 + k_z^2)`` vertically. ``a`` <= 1 scales down a model
interval that alone holds more than 90 % (a declared plan, far ahead); ``k`` is the spread of the
guess. Both are per source, lead time, and class of the vehicle's motion when the forecast is made:
its horizontal speed (nearly stopped, cruising, fast: one nearly stopped may be about to speed up) and
its turn rate (straight, turning: a vehicle flying smooth turns strays otherwise than one on a
mission's straight legs), :class:`SpreadTable`. They are fitted so that the 90 % interval holds all
three axes of 90 % of the flown positions, on simulated smooth-turn flights and missions pooled
(``trajcast bench intent --write``, :data:`SPREAD_FILE`, with its provenance), and checked on other
flights and missions (``trajcast bench intent``, ``trajcast bench missions``). The table is of the
simulated fleet (paper-quadrotor); for other vehicles and traffic it is a stated assumption, not a
measurement.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

SPREAD_FILE = Path(__file__).with_name("intent_spread.json")
LAG_S = 0.5  # a vehicle trails its setpoint by about this (the delayed-setpoint baseline's delay, the Crazyflie's 0.52 s)
MIN_SPEED_M_S = 1.0  # the intent spread scales with the speed, but never below this


class IntentSource(enum.StrEnum):
    """Where a forecast's future setpoints come from."""

    DECLARED_PLAN = "declared_plan"  # a 4-D plan declared for the vehicle (REST plan, or a request's plan)
    MISSION = "mission"  # the vehicle's own mission, flown with a PX4-like trajectory
    SETPOINTS = "setpoints"  # only the setpoints it streamed: the last one moves on with its velocity
    NONE = "none"  # nothing: guessed from its motion (guess_setpoints)


def guess_setpoints(t_s: NDArray[np.float64], pos_m: NDArray[np.float64], future_t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Setpoints for a vehicle whose intent is unknown: at each history time its position led by
    LAG_S at its velocity, and ahead ``p + v * (dt + LAG_S)``, with ``v`` its velocity over the last
    second of history. Returns (history (H, 3), future (F, 3)) setpoints."""
    vel = history_velocity_m_s(t_s, pos_m)
    lead = (np.maximum(future_t_s - t_s[-1], 0.0) + LAG_S)[:, None]
    return pos_m + LAG_S * vel, pos_m[-1] + lead * vel


def history_velocity_m_s(t_s: NDArray[np.float64], pos_m: NDArray[np.float64], span_s: float = 1.0) -> NDArray[np.float64]:
    """(3,) the mean velocity over the last ``span_s`` of a history (0 with one sample)."""
    k = int(np.searchsorted(t_s, t_s[-1] - span_s, side="left"))
    k = min(k, t_s.size - 2)
    if k < 0 or t_s[-1] <= t_s[k]:
        return np.zeros(3)
    return (pos_m[-1] - pos_m[k]) / (t_s[-1] - t_s[k])


SPEED_EDGES_M_S = (2.5, 5.5)  # the spread's speed classes: nearly stopped (it may speed up), cruising, fast
TURN_EDGES_RAD_S = (0.05,)  # and its turn classes: flying straight, turning
TURN_MIN_SPEED_M_S = 0.5  # slower than this the heading is noise: counted as straight


def history_turn_rate_rad_s(t_s: NDArray[np.float64], pos_m: NDArray[np.float64], span_s: float = 2.0) -> float:
    """|heading rate| (rad/s) over the last ``span_s`` of a history: the angle between the mean
    horizontal velocities of its two halves over the time between their middles (0 when either is
    slower than TURN_MIN_SPEED_M_S, or the history is too short)."""
    t_end = t_s[-1]
    k0 = int(np.searchsorted(t_s, t_end - span_s, side="left"))
    k1 = int(np.searchsorted(t_s, t_end - span_s / 2.0, side="left"))
    if not k0 < k1 < t_s.size - 1 or t_s[k1] <= t_s[k0]:
        return 0.0
    v0 = (pos_m[k1, :2] - pos_m[k0, :2]) / (t_s[k1] - t_s[k0])
    v1 = (pos_m[-1, :2] - pos_m[k1, :2]) / (t_end - t_s[k1])
    if min(float(np.hypot(*v0)), float(np.hypot(*v1))) < TURN_MIN_SPEED_M_S:
        return 0.0
    angle = math.atan2(float(v0[0] * v1[1] - v0[1] * v1[0]), float(v0 @ v1))
    rate = abs(angle) / (0.5 * (t_end - t_s[k0]))
    return rate if math.isfinite(rate) else 0.0


def path_turn_rate_rad_s(t_s: NDArray[np.float64], pos_m: NDArray[np.float64]) -> float:
    """Mean |heading rate| (rad/s) of a path sampled at ``t_s``: the heading changes between its
    successive horizontal displacements (where both are at least TURN_MIN_SPEED_M_S) over its span."""
    if t_s.size < 3 or not t_s[-1] > t_s[0]:
        return 0.0
    d = np.diff(pos_m[:, :2], axis=0)  # (N-1, 2)
    fast = np.hypot(d[:, 0], d[:, 1]) >= TURN_MIN_SPEED_M_S * np.diff(t_s)
    both = fast[1:] & fast[:-1]
    a, b = d[:-1][both], d[1:][both]
    turned = np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, axis=1)))
    rate = float(turned.sum()) / float(t_s[-1] - t_s[0])
    return rate if math.isfinite(rate) else 0.0


def turn_rate_rad_s(
    source: IntentSource, t_s: NDArray[np.float64], pos_m: NDArray[np.float64], future_t_s: NDArray[np.float64], future_sp_m: NDArray[np.float64]
) -> float:
    """The turn rate that classes a forecast (:class:`SpreadTable`): of its history, or, where a plan
    or mission gives its future setpoints, the larger of that and the planned path's."""
    rate = history_turn_rate_rad_s(t_s, pos_m)
    if source in (IntentSource.DECLARED_PLAN, IntentSource.MISSION):
        rate = max(rate, path_turn_rate_rad_s(future_t_s, future_sp_m))
    return rate


CONFIDENCES = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.975, 0.99, 0.995, 0.999)  # where the box's scale for other confidences is measured

# the four numbers of a spread cell, per lead time: half-width = sqrt((a * model)^2 + spread^2)
A_H, K_H, A_Z, K_Z = range(4)  # model's scale east/north, k_h (m per m/s of speed), model's scale up, k_z (m)


@dataclass(frozen=True)
class SpreadTable:
    """Per source, lead time, speed class and turn class: how the model's own 90 % interval is
    scaled (``a`` <= 1 where it alone holds more than 90 %) and what intent spread is added."""

    lead_s: NDArray[np.float64]  # (L,)
    speed_edges_m_s: tuple[float, ...]  # inner edges: S = len + 1 speed classes
    turn_edges_rad_s: tuple[float, ...]  # inner edges: T = len + 1 turn classes
    cells: dict[IntentSource, NDArray[np.float64]]  # (L, S, T, 4) per source: A_H, K_H, A_Z, K_Z
    provenance: dict[str, object]
    # per source: the factor on the 90 % box that holds a share p of the flown positions, at CONFIDENCES
    confidence_scales: dict[IntentSource, NDArray[np.float64]] = dataclasses.field(default_factory=dict)

    def confidence_scale(self, source: IntentSource, confidence: float) -> float | None:
        """The measured factor on this table's box for a box at ``confidence`` (linear in ln(1 - p)
        between the measured confidences; None for a source without them or one outside their range)."""
        scales = self.confidence_scales.get(source)
        if scales is None or not CONFIDENCES[0] <= confidence <= CONFIDENCES[-1]:
            return None
        x = -np.log1p(-np.asarray(CONFIDENCES))
        return float(np.interp(-math.log1p(-confidence), x, scales))

    def cell(self, speed_m_s: float, turn_rad_s: float) -> tuple[int, int]:
        """The (speed class, turn class) of a vehicle (a non-finite speed or turn counts as 0)."""
        s = speed_m_s if math.isfinite(speed_m_s) else 0.0
        w = turn_rad_s if math.isfinite(turn_rad_s) else 0.0
        return int(np.searchsorted(self.speed_edges_m_s, s, side="right")), int(np.searchsorted(self.turn_edges_rad_s, w, side="right"))

    def at(self, source: IntentSource, lead_s: NDArray[np.float64], speed_m_s: float, turn_rad_s: float) -> NDArray[np.float64]:
        """(M, 4) the cell's numbers at the lead times: linear between the table's; beyond its last
        lead the spreads grow in proportion and the scales hold. A source not in the table: the
        model's own interval unchanged."""
        out = np.zeros((lead_s.size, 4))
        if source not in self.cells:
            out[:, A_H] = out[:, A_Z] = 1.0
            return out
        i, j = self.cell(speed_m_s, turn_rad_s)
        c = self.cells[source][:, i, j]  # (L, 4)
        for q in range(4):
            out[:, q] = np.interp(lead_s, self.lead_s, c[:, q])
        beyond = lead_s > self.lead_s[-1]
        if np.any(beyond):
            grow = lead_s[beyond] / self.lead_s[-1]
            out[beyond, K_H] = c[-1, K_H] * grow
            out[beyond, K_Z] = c[-1, K_Z] * grow
        return out

    def to_json(self) -> dict[str, object]:
        return {
            "lead_s": self.lead_s.tolist(),
            "speed_edges_m_s": list(self.speed_edges_m_s),
            "turn_edges_rad_s": list(self.turn_edges_rad_s),
            "cell_columns": ["model_scale_h", "k_h_per_m_s", "model_scale_z", "k_z_m"],
            "cells": {s.value: np.round(v, 6).tolist() for s, v in self.cells.items()},
            "confidences": list(CONFIDENCES),
            "confidence_scales": {s.value: np.round(v, 4).tolist() for s, v in self.confidence_scales.items()},
            "provenance": self.provenance,
        }

    @classmethod
    def from_json(cls, d: dict[str, object]) -> SpreadTable:
        lead = np.asarray(d["lead_s"], dtype=float)
        speed = tuple(float(x) for x in d["speed_edges_m_s"])  # type: ignore[attr-defined]
        turn = tuple(float(x) for x in d["turn_edges_rad_s"])  # type: ignore[attr-defined]
        cells = {IntentSource(s): np.asarray(v, dtype=float) for s, v in dict(d["cells"]).items()}  # type: ignore[call-overload]
        shape = (lead.size, len(speed) + 1, len(turn) + 1, 4)
        for src, v in cells.items():
            if v.shape != shape or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"intent spread: {src.value} cells have shape {v.shape}, want {shape}, finite and >= 0")
        scales = {IntentSource(s): np.asarray(v, dtype=float) for s, v in dict(d.get("confidence_scales", {})).items()}  # type: ignore[call-overload]
        if d.get("confidences", list(CONFIDENCES)) != list(CONFIDENCES):
            raise ValueError(f"intent spread: confidences {d.get('confidences')} are not {list(CONFIDENCES)}")
        for src, v in scales.items():
            if v.shape != (len(CONFIDENCES),) or not np.all(np.isfinite(v)) or np.any(np.diff(v) < 0) or np.any(v <= 0):
                raise ValueError(f"intent spread: {src.value} confidence scales must be {len(CONFIDENCES)} positive values growing with confidence")
        return cls(lead, speed, turn, cells, dict(d.get("provenance", {})), scales)  # type: ignore[call-overload]


@lru_cache(maxsize=1)
def spread_table() -> SpreadTable | None:
    """The measured table (None if the file is absent: then no intent spread is added)."""
    if not SPREAD_FILE.is_file():
        return None
    return SpreadTable.from_json(json.loads(SPREAD_FILE.read_text()))


def intent_half_width_m(
    model_hw_m: NDArray[np.float64] | None,
    source: IntentSource,
    lead_s: NDArray[np.float64],
    speed_m_s: float,
    turn_rad_s: float,
    table: SpreadTable | None,
) -> NDArray[np.float64] | None:
    """(M, 3) half-widths: the model's, scaled and with the intent spread of ``source`` for a vehicle
    at this horizontal speed and turn rate, from ``table`` (unchanged without a table or a model interval)."""
    if model_hw_m is None or table is None:
        return model_hw_m
    c = table.at(source, lead_s, speed_m_s, turn_rad_s)
    s = max(speed_m_s, MIN_SPEED_M_S) if math.isfinite(speed_m_s) else MIN_SPEED_M_S
    h = np.sqrt((c[:, A_H, None] * model_hw_m[:, :2]) ** 2 + (c[:, K_H, None] * s) ** 2)
    z = np.sqrt((c[:, A_Z] * model_hw_m[:, 2]) ** 2 + c[:, K_Z] ** 2)
    return np.column_stack([h, z])
