"""Helpers of the UTM tests."""

from __future__ import annotations

import re

from sim.frames import M_PER_NMI


def limit_of(name: str) -> float:
    """The upper limit (m, m/s) of an F3411 accuracy class, read from its name: HA3m, HA005NM (0.05 NM), VA150m, SA03mps (0.3 m/s)."""
    m = re.fullmatch(r"[HVS]A(\d+)(m|NM|mps)", name)
    assert m, name
    digits, unit = m.groups()
    value = float(digits) / 10 ** (len(digits) - 1) if digits.startswith("0") else float(digits)
    return value * (M_PER_NMI if unit == "NM" else 1.0)
