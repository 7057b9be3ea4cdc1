"""Scripted missions: the setpoint tables a fleet scenario gives its vehicles (:mod:`sim.fleet.scenario`).

A :class:`SetpointTable` is one vehicle's references sampled in time; :class:`ScriptTables` packs a
fleet's tables into one padded array so that the stack (:mod:`sim.fleet.stack`) samples them for
every vehicle at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.dynamics import N_REF


@dataclass(frozen=True)
class SetpointTable:
    """A scripted mission: references sampled every ``dt_s`` from ``t0_s`` (fleet time), in the
    vehicle's local ENU frame, (K, 11) as :data:`sim.dynamics.N_REF`. Linear in between; after the
    last sample the vehicle lands."""

    t0_s: float
    dt_s: float
    refs: NDArray[np.float64]

    @property
    def end_s(self) -> float:
        return self.t0_s + (self.refs.shape[0] - 1) * self.dt_s


class ScriptTables:
    """Every vehicle's table (None: no scripted mission) in one padded (B, K, 11) array, the last
    sample repeated to the longest table's length."""

    def __init__(self, tables: Sequence[SetpointTable | None]) -> None:
        b = len(tables)
        self.length = np.array([t.refs.shape[0] if t else 1 for t in tables], dtype=np.int64)
        self.refs = np.zeros((b, int(self.length.max()), N_REF))
        self.t0_s = np.zeros(b)
        self.dt_s = np.ones(b)
        for i, t in enumerate(tables):  # set-up only
            if t is not None:
                self.refs[i, : self.length[i]] = t.refs
                self.refs[i, self.length[i] :] = t.refs[-1]
                self.t0_s[i], self.dt_s[i] = t.t0_s, t.dt_s

    def sample(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(B, 11) every table's reference at t (linear between samples), and whether it is over."""
        u = (t_s - self.t0_s) / self.dt_s
        k = np.clip(np.floor(u).astype(np.int64), 0, self.length - 1)
        k1 = np.minimum(k + 1, self.length - 1)
        frac = np.clip(u - k, 0.0, 1.0)[:, None]
        rows = np.arange(len(self.length))
        return self.refs[rows, k] * (1.0 - frac) + self.refs[rows, k1] * frac, u >= self.length - 1
