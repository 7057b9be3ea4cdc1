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
model's own (:func:`intent_half_width_m`): per axis, ``sqrt(model^2 + (k(h) * max(speed, 1 m/s))^2)``
horizontally and ``sqrt(model^2 + k_z(h)^2)`` vertically, with ``k`` per source and lead time ``h``
fitted so that 90 % intervals cover 90 % of the flown positions on simulated smooth-turn flights
(``trajcast bench intent`` measures the table, :data:`SPREAD_FILE`, and checks coverage on other
flights). The table is of the simulated fleet (paper-quadrotor, 4 m/s smooth turns); for other
vehicles and traffic it is a stated assumption, not a measurement.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class SpreadTable:
    """k per source at lead times (s): horizontal (per m/s of speed) and vertical (m)."""

    lead_s: NDArray[np.float64]  # (L,)
    k_h: dict[IntentSource, NDArray[np.float64]]  # (L,) per source
    k_z: dict[IntentSource, NDArray[np.float64]]
    provenance: dict[str, object]

    def at(self, source: IntentSource, lead_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(k_h, k_z) at the lead times, linear between the table's, extrapolated in proportion beyond."""
        if source not in self.k_h:
            return np.zeros(lead_s.shape), np.zeros(lead_s.shape)
        return _interp_lead(lead_s, self.lead_s, self.k_h[source]), _interp_lead(lead_s, self.lead_s, self.k_z[source])

    def to_json(self) -> dict[str, object]:
        return {
            "lead_s": self.lead_s.tolist(),
            "k_h": {s.value: v.tolist() for s, v in self.k_h.items()},
            "k_z": {s.value: v.tolist() for s, v in self.k_z.items()},
            "provenance": self.provenance,
        }

    @classmethod
    def from_json(cls, d: dict[str, object]) -> SpreadTable:
        lead = np.asarray(d["lead_s"], dtype=float)
        k_h = {IntentSource(s): np.asarray(v, dtype=float) for s, v in dict(d["k_h"]).items()}  # type: ignore[call-overload]
        k_z = {IntentSource(s): np.asarray(v, dtype=float) for s, v in dict(d["k_z"]).items()}  # type: ignore[call-overload]
        return cls(lead, k_h, k_z, dict(d.get("provenance", {})))  # type: ignore[call-overload]


def _interp_lead(x: NDArray[np.float64], xp: NDArray[np.float64], fp: NDArray[np.float64]) -> NDArray[np.float64]:
    inside = np.interp(x, xp, fp)
    beyond = x > xp[-1]
    if np.any(beyond):
        inside[beyond] = fp[-1] * x[beyond] / xp[-1]
    return inside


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
    table: SpreadTable | None,
) -> NDArray[np.float64] | None:
    """(M, 3) half-widths with the intent spread of ``source`` in ``table`` added to the model's
    (unchanged without a table or a model interval)."""
    if model_hw_m is None or table is None:
        return model_hw_m
    k_h, k_z = table.at(source, lead_s)
    s = max(speed_m_s, MIN_SPEED_M_S) if math.isfinite(speed_m_s) else MIN_SPEED_M_S
    spread = np.column_stack([k_h * s, k_h * s, k_z])
    return np.sqrt(model_hw_m**2 + spread**2)
