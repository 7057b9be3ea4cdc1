"""Shared fixtures: profiles, the CLI runner, the shared real-flight folder."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass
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


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now (bound, read, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def run_cli(*args: str, cwd: Path | None = None, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    """Run ``trajcast`` in a fresh interpreter, as a user would."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "trajcast.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=cwd or REPO, env=env, check=False)


@pytest.fixture(scope="session")
def cli():
    return run_cli


# --- models: a tiny dataset and small models, built once per session ------------------------------


@pytest.fixture(autouse=True)
def _torch_one_thread() -> None:
    """torch configured as every entry point configures it (one intra-op thread), before each test.

    Before each test, not once: numba's OpenMP threading layer sets the OpenMP thread count of the
    thread that launches a parallel kernel (measured: torch.get_num_threads() 1 -> 2 after one
    numba prange kernel), so a test that flies the fleet or runs the bridge in process left torch on
    two threads, and an LSTM trained twice with the same seed on two threads differed; on a busy
    2-core machine torch's spinning worker threads also made a 0.2 s training take 13 s."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        from models.runtime import configure_torch

        configure_torch()


@pytest.fixture(scope="session")
def tiny_flights(quad: VehicleParams) -> list:
    """Six 3 s flights of the paper's quadrotor (100 Hz): small enough to train on in a second."""
    from sim.dataset import generate

    return generate(quad, 6, duration_s=3.0, seed=0).flights()


@pytest.fixture(scope="session")
def tiny_preset():
    """The quick preset cut down further: two epochs, five rollout iterations."""
    from dataclasses import replace

    from models.train import PRESETS

    return replace(PRESETS["quick"], epochs=2, rollout_iters=5, max_seconds=5.0)


@pytest.fixture(scope="session")
def trained(tiny_flights: list, tiny_preset) -> dict:
    """One small model of every family fitted on ``tiny_flights``: {family: TrainedModel}.

    Shared by many tests: never modify these models in place (copy them first)."""
    from models import pipeline
    from models.families import FAMILIES

    return {family: pipeline.fit(family, tiny_flights, tiny_preset, seed=0) for family in FAMILIES}


@pytest.fixture(scope="session")
def sim_flights(quad: VehicleParams) -> list:
    """Twelve 5 s smooth-turn flights of the paper's quadrotor (seed 0): the simulation study in small."""
    from sim.dataset import generate

    return generate(quad, 12, duration_s=5.0, seed=0).flights()


@pytest.fixture(scope="session")
def heldout_flights(quad: VehicleParams) -> list:
    """Eight 3 s flights of the paper's quadrotor from a seed no training set uses (7)."""
    from sim.dataset import generate

    return generate(quad, 8, duration_s=3.0, seed=7).flights()


def start_cli(*args: str, stdout: Path, stderr: Path, cwd: Path | None = None) -> subprocess.Popen[bytes]:
    """Start ``trajcast`` in a fresh interpreter in the background, as :func:`run_cli` runs it; its
    output goes to the files ``stdout`` and ``stderr``. The caller waits for it (or kills it)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "trajcast.cli", *args]
    with stdout.open("wb") as out, stderr.open("wb") as err:
        return subprocess.Popen(cmd, stdout=out, stderr=err, cwd=cwd or REPO, env=env)


# --- `trajcast reproduce --quick`, started as soon as the tests are collected -----------------------
#
# It takes about a minute (tests/test_cli_models.py checks what it writes). Started right after
# collection, and only when a selected test uses the ``reproduce_quick`` fixture, it runs on the
# second core beside the other tests instead of after them.


@dataclass
class ReproduceRun:
    proc: subprocess.Popen[bytes]
    root: Path
    out: Path  # --out
    stdout: Path
    stderr: Path


_REPRODUCE_RUNS: list[ReproduceRun] = []


def _start_reproduce() -> ReproduceRun:
    """``--real-flights`` names an empty folder: the real-data stage is skipped with a note, here as
    on any machine without ../shared/flights (with them it adds about 25 s)."""
    root = Path(tempfile.mkdtemp(prefix="trajcast-reproduce-"))
    out, no_real = root / "out", root / "no-real-flights"
    no_real.mkdir()
    args = ("reproduce", "--out", str(out), "--quick", "--real-flights", str(no_real), "--no-progress")
    run = ReproduceRun(start_cli(*args, stdout=root / "stdout", stderr=root / "stderr"), root, out, root / "stdout", root / "stderr")
    _REPRODUCE_RUNS.append(run)
    return run


def _stop_reproduce(run: ReproduceRun) -> None:
    if run.proc.poll() is None:  # not waited for: a test failed first, or the session was cut short
        run.proc.kill()
        run.proc.wait()
    shutil.rmtree(run.root, ignore_errors=True)


def pytest_collection_finish(session: pytest.Session) -> None:
    if session.config.option.collectonly:
        return
    if any("reproduce_quick" in getattr(item, "fixturenames", ()) for item in session.items):
        _start_reproduce()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    while _REPRODUCE_RUNS:
        _stop_reproduce(_REPRODUCE_RUNS.pop())


@pytest.fixture(scope="session")
def reproduce_quick() -> ReproduceRun:
    """The ``trajcast reproduce --out DIR --quick`` run of this session, started at collection."""
    return _REPRODUCE_RUNS[0] if _REPRODUCE_RUNS else _start_reproduce()
