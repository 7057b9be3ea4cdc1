"""Defaults every package shares: the vehicle type assumed when none is named, and where trajcast
keeps its data on this machine."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_VEHICLE_TYPE = "paper-quadrotor"  # the paper's quadrotor: a profile in sim/profiles, a shipped model


def data_dir() -> Path:
    """``$XDG_DATA_HOME/trajcast``, else ``~/.local/share/trajcast``.

    The XDG base-directory spec says to ignore a relative ``XDG_DATA_HOME``; so does this."""
    xdg = os.environ.get("XDG_DATA_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "share"
    return base / "trajcast"
