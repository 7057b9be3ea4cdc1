"""Shared fixtures: profiles, the CLI runner, the shared real-flight folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.params import VehicleParams, load_profile

REPO = Path(__file__).resolve().parents[1]
SHARED_FLIGHTS = REPO.parent / "shared" / "flights"


@pytest.fixture(scope="session")
def quad() -> VehicleParams:
    return load_profile("paper-quadrotor")


@pytest.fixture(scope="session")
def table1() -> VehicleParams:
    return load_profile("paper-table1")


@pytest.fixture(scope="session")
def bebop() -> VehicleParams:
    return load_profile("bebop-like")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def shared_flights() -> Path:
    if not SHARED_FLIGHTS.is_dir():
        pytest.skip(f"real flights not available: {SHARED_FLIGHTS} is absent")
    return SHARED_FLIGHTS


def run_cli(*args: str, cwd: Path | None = None, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    """Run ``trajcast`` in a fresh interpreter, as a user would."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "trajcast.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=cwd or REPO, env=env, check=False)


@pytest.fixture(scope="session")
def cli():
    return run_cli
