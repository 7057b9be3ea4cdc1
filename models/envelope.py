"""The training envelope, and the guard that keeps a forecast from diverging outside it.

A model learned from data is only known to work on data like it. Every artifact records what its
training flights spanned (:class:`Envelope`: setpoint speed and acceleration, wind, and how far the
vehicle strayed from its delayed setpoint). :func:`guard` runs on every forecast that ``predict`` and
the service make, per vehicle:

- **Outside the envelope** (a setpoint speed or acceleration, or a wind, more than
  :data:`MARGIN` times the training maximum plus a floor): the forecast stands, but its interval is
  widened to cover the baseline as well (the model is not trusted there alone).
- **Diverging** (the forecast leaves the delayed setpoint by more than ``max(4 x stray, 3 x the
  stray seen in the vehicle's known rows, 1 m)``): from there on the forecast falls back to the
  delayed setpoint, with an interval of twice the stray at least. Measured on the issue's case (the
  sim-pretrained model on another airframe, 3 to 10 m off where "at the setpoint" is 0.3 to 2 m): a
  forecast is never far worse than the trivial answer.

The physics and baseline families need no guard (a closed loop with limits does not diverge); they
are guarded all the same, to the same rule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.base import delayed_rows
from sim.flight import Flight

MARGIN = 1.5
SPEED_FLOOR_M_S = 0.5
ACCEL_FLOOR_M_S2 = 1.0
WIND_FLOOR_M_S = 1.0
DIVERGE_STRAYS = 4.0
DIVERGE_KNOWN_STRAYS = 3.0
DIVERGE_FLOOR_M = 1.0
DEFAULT_STRAY_M = 1.0  # for artifacts that record no envelope


@dataclass(frozen=True)
class Envelope:
    speed_m_s: float  # largest setpoint speed
    accel_m_s2: float  # largest setpoint acceleration (a step of the climb rate counts: the guard's differences see it too)
    wind_m_s: float  # largest wind speed
    stray_m: float  # p99 distance of the true position from the delayed setpoint
    delay_s: float  # the delayed-setpoint baseline's delay

    def to_json(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any] | None) -> Envelope | None:
        if not d:
            return None
        try:
            return cls(*(float(d[k]) for k in ("speed_m_s", "accel_m_s2", "wind_m_s", "stray_m", "delay_s")))
        except (KeyError, TypeError, ValueError):
            return None

    @classmethod
    def from_flights(cls, flights: Sequence[Flight], delay_s: float) -> Envelope:
        speed, accel, wind, stray = [0.0], [0.0], [0.0], [0.0]
        for f in flights:
            if f.n_samples < 3:
                continue
            v = np.gradient(f.pos_d_m, f.t_s, axis=0)
            a = np.gradient(v, f.t_s, axis=0)
            speed.append(float(np.linalg.norm(v, axis=1).max()))
            accel.append(float(np.linalg.norm(a, axis=1).max()))
            wind.append(float(np.linalg.norm(f.wind_m_s, axis=1).max()))
            d = np.column_stack([np.interp(f.t_s - delay_s, f.t_s, f.pos_d_m[:, i]) for i in range(3)])
            stray.append(float(np.percentile(np.linalg.norm(f.pos_m - d, axis=1), 99)))
        return cls(max(speed), max(accel), max(wind), max(stray), float(delay_s))


@dataclass
class Guarded:
    pos_m: NDArray[np.float64]  # (B, N, 3)
    half_width_m: NDArray[np.float64] | None  # (B, N, 3)
    outside: NDArray[np.bool_]  # (B,) inputs outside the envelope: interval widened
    fallback: NDArray[np.bool_]  # (B,) diverged: fell back to the delayed setpoint


def guard(env: Envelope | None, x: NDArray[np.float64], pred: NDArray[np.float64], hw: NDArray[np.float64] | None, n_known: int, dt_s: float) -> Guarded:
    """Apply the envelope rules to B forecasts: x (B, N, 10) rows, pred (B, N, 3), hw (N, 3) or None."""
    b, n, _ = x.shape
    delay = env.delay_s if env is not None else 0.0
    stray = env.stray_m if env is not None else DEFAULT_STRAY_M
    base = delayed_rows(x, delay, dt_s)
    out = pred.copy()
    half = None if hw is None else np.broadcast_to(hw, (b, n, 3)).copy()
    k = max(n_known, 1)
    known_stray = np.linalg.norm(x[:, :k, 3:6] - base[:, :k], axis=2).max(axis=1)  # (B,)
    limit = np.maximum.reduce([np.full(b, DIVERGE_STRAYS * stray), DIVERGE_KNOWN_STRAYS * known_stray, np.full(b, DIVERGE_FLOOR_M)])
    dev = np.linalg.norm(pred - base, axis=2)  # (B, N)
    dev = np.where(np.isfinite(dev), dev, np.inf)  # a rollout that broke down (NaN, inf) has diverged
    dev[:, :k] = 0.0
    beyond = dev > limit[:, None]
    fallback = beyond.any(axis=1)
    for i in np.flatnonzero(fallback):  # the diverging few: from their first divergent row on
        first = int(np.argmax(beyond[i]))
        out[i, first:] = base[i, first:]
        if half is not None:
            half[i, first:] = np.maximum(half[i, first:], 2.0 * stray)
    outside = np.zeros(b, dtype=bool)
    if env is not None and n > 2:
        v = np.diff(x[..., 0:3], axis=1) / dt_s
        a = np.diff(v, axis=1) / dt_s
        speed = np.linalg.norm(v, axis=2).max(axis=1)
        accel = np.linalg.norm(a, axis=2).max(axis=1) if a.shape[1] else np.zeros(b)
        wind = np.linalg.norm(x[..., 6:9], axis=2).max(axis=1)
        outside = (
            (speed > MARGIN * env.speed_m_s + SPEED_FLOOR_M_S)
            | (accel > MARGIN * env.accel_m_s2 + ACCEL_FLOOR_M_S2)
            | (wind > MARGIN * env.wind_m_s + WIND_FLOOR_M_S)
        )
        if half is not None and outside.any():
            half[outside] = np.maximum(half[outside], np.abs(out[outside] - base[outside]))
    if half is not None:
        half[:, :k] = 0.0
    return Guarded(out, half, outside, fallback)
