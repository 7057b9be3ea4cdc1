"""Shared fixtures: profiles, the CLI runner, the shared real-flight folder."""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sim.params import VehicleParams, load_profile

REPO = Path(__file__).resolve().parents[1]

# numba's OpenMP worker threads wait for work by sleeping, not spinning, as the service's commands
# run them (trajcast.cli sets this for serve, demo, bridge): read when libgomp loads, at the first
# parallel kernel call, in this process and in the CLI processes the tests start. Spinning, they took
# the other core from the tests and processes running beside them (measured: a 6-vehicle fleet step
# 2.5-7 ms instead of 0.4 ms); results are the same either way.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# the shared data beside the repository (../shared: real flights, real logs); TRAJCAST_SHARED_DIR
# points elsewhere (a git worktree's parent is not the main checkout's)
SHARED = Path(os.environ.get("TRAJCAST_SHARED_DIR") or REPO.parent / "shared")
SHARED_FLIGHTS = SHARED / "flights"
SHARED_LOGS = SHARED / "logs"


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


@pytest.fixture(scope="session")
def shared_logs() -> Path:
    if not SHARED_LOGS.is_dir():
        pytest.skip(f"real flight logs not available: {SHARED_LOGS} is absent (set TRAJCAST_SHARED_DIR)")
    return SHARED_LOGS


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
def cli() -> Callable[..., subprocess.CompletedProcess[str]]:
    return run_cli


# --- runs that end in an error: forked from a warm interpreter ---------------------------------------


FORKSERVER = Path(__file__).with_name("cli_forkserver.py")
FORKSERVER_START_S = 120.0  # its imports (torch, numba, scipy) on a busy 2-core machine
# What a child may have set otherwise than the server: variables trajcast reads when a command runs
# (TRAJCAST_*), and pytest's own (PYTEST_CURRENT_TEST names the test). Any other difference (PYTHON*,
# OMP_*, NUMBA_* ... are read when the interpreter or a library starts) and the run gets a fresh
# interpreter instead.
RUN_TIME_ENV = ("TRAJCAST_", "PYTEST_")


class ForkServer:
    """``trajcast ARGS`` in a process forked from tests/cli_forkserver.py (see there): a real process
    with its own pid, file descriptors, working directory, environment and exit code, without a fresh
    interpreter's seconds of importing torch, numba and scipy. For the runs that end at argument or
    input checking; every command is also run in a fresh interpreter by the tests of its happy path."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.env = dict(os.environ, PYTHONPATH=str(REPO))
        self.log = folder / "server.log"
        self.lock = threading.Lock()
        self.runs = 0
        self._buf = b""
        req_r, self._requests = os.pipe()
        self._replies, rep_w = os.pipe()
        argv = [sys.executable, "-c", FORKSERVER.read_text(), str(req_r), str(rep_w)]
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log, cwd=REPO, env=self.env, pass_fds=(req_r, rep_w))
        os.close(req_r)
        os.close(rep_w)
        ready = self._reply(time.monotonic() + FORKSERVER_START_S)
        printed = self.log.read_text(errors="replace")
        if not ready.get("ready") or printed:  # a warning at import would be a line more on a command's stderr
            self.close()
            raise RuntimeError(f"the CLI fork server did not start cleanly: {ready}\n{printed}")

    def _reply(self, deadline: float) -> dict[str, int]:
        while b"\n" not in self._buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self._replies], [], [], remaining)[0]:
                raise subprocess.TimeoutExpired("cli fork server", 0.0)
            chunk = os.read(self._replies, 65536)
            if not chunk:
                raise RuntimeError(f"the CLI fork server exited ({self.proc.poll()})\n{self.log.read_text(errors='replace')}")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return json.loads(line)

    def run(self, *args: str, cwd: Path | None = None, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
        """As :func:`run_cli`: stdout and stderr as text, the exit code; TimeoutExpired (the run killed) after timeout_s."""
        env = dict(os.environ, PYTHONPATH=str(REPO))
        differ = {k for k in env.keys() | self.env.keys() if env.get(k) != self.env.get(k)}
        if any(not k.startswith(RUN_TIME_ENV) for k in differ):
            return run_cli(*args, cwd=cwd, timeout_s=timeout_s)
        cmd = [sys.executable, "-m", "trajcast.cli", *args]
        with self.lock:
            self.runs += 1
            out, err = self.folder / f"{self.runs}.stdout", self.folder / f"{self.runs}.stderr"
            request = {"argv": list(args), "cwd": str(cwd or REPO), "env": env, "stdout": str(out), "stderr": str(err)}
            os.write(self._requests, json.dumps(request).encode() + b"\n")
            pid = self._reply(time.monotonic() + FORKSERVER_START_S)["pid"]
            try:
                code = self._reply(time.monotonic() + timeout_s)["returncode"]
            except subprocess.TimeoutExpired:
                os.kill(pid, signal.SIGKILL)
                self._reply(time.monotonic() + FORKSERVER_START_S)
                raise subprocess.TimeoutExpired(cmd, timeout_s, out.read_text(), err.read_text()) from None
        return subprocess.CompletedProcess(cmd, code, out.read_text(), err.read_text())

    def close(self) -> None:
        os.close(self._requests)  # EOF: the server ends
        try:
            self.proc.wait(timeout=30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            os.close(self._replies)


@pytest.fixture(scope="session")
def cli_forked(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., subprocess.CompletedProcess[str]]]:
    """:func:`run_cli` for runs that end in an error, each in a process forked from a warm
    interpreter (:class:`ForkServer`): the same exit code, stdout and stderr, in a fraction of the time."""
    server = ForkServer(tmp_path_factory.mktemp("cli-forkserver"))
    yield server.run
    server.close()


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
    """One small model of every family fitted on ``tiny_flights``: {family: TrainedModel}; the
    ``physics`` one calibrated on them (from paper-table1's plant: the flights were flown by
    paper-quadrotor, whose gains it must find).

    Shared by many tests: never modify these models in place (copy them first)."""
    from models import pipeline
    from models.families import TRAINABLE
    from sim.params import load_profile

    out = {family: pipeline.fit(family, tiny_flights, tiny_preset, seed=0) for family in TRAINABLE}
    out["physics"] = pipeline.fit_physics(tiny_flights, load_profile("paper-table1"), name="sim-quad", dt_s=0.01)[0]
    out["physics-residual"] = _hybrid_on(tiny_flights, out["physics"])
    out["delayed-setpoint"] = _setpoint_on(tiny_flights)
    return out


def _hybrid_on(flights: list, physics) -> object:
    """A physics-residual model on ``flights``: the calibrated physics and a correction fitted to its
    residuals (a few iterations), as models.finetune builds it."""
    from models.hybrid import HybridConfig, HybridModel, fit_residual, residual_set
    from models.pipeline import TrainedModel

    model = HybridModel(HybridConfig(physics.model.profile.to_dict(), 0.01))
    data = residual_set(model, flights[:4])
    fit_residual(model, data, None, None, iterations=30)
    model.eval()
    meta = {**physics.metadata, "family": model.family, "hparams": model.hparams(), "history": model.history}
    return TrainedModel(model, meta, physics.calibration)


def _setpoint_on(flights: list) -> object:
    from models.finetune import _setpoint_model

    return _setpoint_model(0.05, 0.01, [], flights, "delayed-setpoint")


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


# --- the order in which pytest-xdist hands out the test files ---------------------------------------
#
# `make test` runs the files on parallel workers (--dist loadfile --no-loadscope-reorder): each file
# goes whole to the next free worker, in collection order. The longest files (measured: each over
# 25 s of wall time) are collected first, longest first, so that the last files to finish are short
# ones and the workers end together; the others keep their usual order. By basename, unique in tests/.

LONGEST_FILES_FIRST = (
    "test_cli_bridge.py",
    "test_cli_models.py",
    "test_app.py",
    "test_cli.py",
    "test_fleet_stack.py",
    "test_cli_fleet.py",
    "test_pipeline.py",
    "test_models_jobs.py",
    "test_readme.py",
    "test_web.py",
    "test_openapi_fuzz.py",
    "test_cli_demo.py",
    "test_stream.py",
    "test_engine.py",
    "test_interop_mavutil.py",
    "test_cli_serve.py",
    "test_models.py",
    "test_interop_mavsdk.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return  # one process: the usual order
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order is kept


# --- `trajcast reproduce --quick`, started as soon as the tests are collected -----------------------
#
# It takes about a minute (tests/test_cli_models.py checks what it writes). Started right after
# collection, and only when a selected test uses the ``reproduce_quick`` fixture, it runs beside the
# other tests instead of after them. Under pytest-xdist every worker collects every test, so the
# first worker to claim the run's folder (one folder per test run, shared by its workers) starts it,
# the worker that runs the test waits for it through the exit code the run leaves in that folder,
# and the last worker to finish stops what is left and removes the folder.


class ReproduceProcess:
    """The reproduce run as a process of any worker: its exit code is read from the file its shell
    wrapper writes when it ends, so a worker that did not start it can wait for it too."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def returncode(self) -> int | None:
        rc = self.root / "rc"
        return int(rc.read_text()) if rc.is_file() else None

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self.returncode()) is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired("trajcast reproduce --quick", timeout or 0.0)
            time.sleep(0.2)
        return code


@dataclass
class ReproduceRun:
    proc: ReproduceProcess
    root: Path
    out: Path  # --out
    stdout: Path
    stderr: Path


_RUN_ID = uuid.uuid4().hex  # this process's, when it is not an xdist worker


def _reproduce_root() -> Path:
    """The run's folder: one per test run (xdist's run id is shared by its workers)."""
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or _RUN_ID
    return Path(tempfile.gettempdir()) / f"trajcast-reproduce-{run_id}"


def _reproduce_run(root: Path) -> ReproduceRun:
    return ReproduceRun(ReproduceProcess(root), root, root / "out", root / "stdout", root / "stderr")


_STARTED: list[subprocess.Popen[bytes]] = []  # the wrapper, in the process that started it


def _start_reproduce(root: Path) -> ReproduceRun:
    """Starts the run unless another worker of this test run claimed it first. ``--real-flights``
    names an empty folder: the real-data stage is skipped with a note, here as on any machine
    without ../shared/flights (with them it adds about 25 s)."""
    run = _reproduce_run(root)
    try:
        root.mkdir()  # the claim: atomic, so exactly one worker starts the run
    except FileExistsError:
        return run
    no_real = root / "no-real-flights"
    no_real.mkdir()
    args = ("reproduce", "--out", str(run.out), "--quick", "--real-flights", str(no_real), "--no-progress")
    # sh writes the exit code atomically once the run ends; its own session, so a stop kills the group
    wrapper = ["sh", "-c", '"$@"; echo $? > "$0.tmp" && mv "$0.tmp" "$0"', str(root / "rc"), sys.executable, "-m", "trajcast.cli", *args]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with run.stdout.open("wb") as out, run.stderr.open("wb") as err:
        proc = subprocess.Popen(wrapper, stdout=out, stderr=err, cwd=REPO, env=env, start_new_session=True)
    (root / "pgid").write_text(str(proc.pid))
    _STARTED.append(proc)
    return run


def _stop_reproduce(root: Path) -> None:
    """Kills the run if it is still going (a test failed first, or the session was cut short) and
    removes its folder."""
    pgid = root / "pgid"
    if pgid.is_file() and not (root / "rc").is_file():
        with contextlib.suppress(ProcessLookupError):
            os.killpg(int(pgid.read_text()), signal.SIGKILL)
    shutil.rmtree(root, ignore_errors=True)


def pytest_collection_finish(session: pytest.Session) -> None:
    if session.config.option.collectonly:
        return
    if any("reproduce_quick" in getattr(item, "fixturenames", ()) for item in session.items):
        _start_reproduce(_reproduce_root())


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    for proc in _STARTED:
        proc.poll()  # reaped if it has ended; left running if a test of another worker still waits for it
    root = _reproduce_root()
    if not root.is_dir():
        return
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is not None:  # the last worker to finish cleans up
        (root / f"done-{worker}").touch()
        if len(list(root.glob("done-*"))) < int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")):
            return
    _stop_reproduce(root)
    for proc in _STARTED:
        proc.wait()


@pytest.fixture(scope="session")
def reproduce_quick() -> ReproduceRun:
    """The ``trajcast reproduce --out DIR --quick`` run of this session, started at collection."""
    root = _reproduce_root()
    return _reproduce_run(root) if root.is_dir() else _start_reproduce(root)
