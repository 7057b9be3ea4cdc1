"""Shared fixtures: profiles, the CLI runner, the shared real-flight folder."""

from __future__ import annotations

import contextlib
import json
import os
import re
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


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (bound, read, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass(frozen=True)
class TlsFiles:
    ca: Path  # the test CA's certificate (what a client verifies the server with)
    cert: Path  # the server's certificate for 127.0.0.1, signed by the CA
    key: Path


def make_tls_files(folder: Path, name: str = "ca") -> TlsFiles:
    """A throwaway CA and a server certificate for 127.0.0.1 (the cryptography package: RSA 2048, one day)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"trajcast test {name}")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True)
    files = TlsFiles(folder / f"{name}.crt", folder / "server.crt", folder / "server.key")
    files.ca.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL, serialization.NoEncryption())
    files.key.write_bytes(pem)
    return files


class RedisServer:
    """A real redis-server (Debian's package) on a free loopback port, in a folder of its own, without
    persistence: what a restart loses, the replicas must rebuild."""

    def __init__(self, workdir: Path, password: str | None = None, tls: TlsFiles | None = None, extra: tuple[str, ...] = ()) -> None:
        self.exe = shutil.which("redis-server")
        if self.exe is None:
            pytest.skip("redis-server is not installed (Debian's redis-server package; .ci/run installs it)")
        self.workdir = workdir
        self.password = password
        self.tls = tls
        self.extra = extra
        self.port = free_tcp_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        auth = f":{self.password}@" if self.password else ""
        return f"{'rediss' if self.tls else 'redis'}://{auth}127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        args = [self.exe, "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", str(self.workdir), *self.extra]
        if self.tls is None:
            args += ["--port", str(self.port)]
        else:  # TLS only: the plain port off
            t = self.tls
            args += ["--port", "0", "--tls-port", str(self.port), "--tls-cert-file", str(t.cert), "--tls-key-file", str(t.key)]
            args += ["--tls-ca-cert-file", str(t.ca), "--tls-auth-clients", "no"]
        if self.password:
            args += ["--requirepass", self.password]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"redis-server exited with {self.proc.returncode}")
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as sock:
                if self.tls is not None:
                    return self  # it accepts connections (a TLS handshake is the client's to do)
                sock.sendall(b"PING\r\n")
                if sock.recv(64):  # +PONG, or -NOAUTH with a password: either way it answers
                    return self
            time.sleep(0.05)
        raise RuntimeError("redis-server did not answer within 10 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def restart(self, down_s: float = 0.0) -> None:
        """Killed and started again on the same port: everything it held is gone."""
        self.stop()
        time.sleep(down_s)
        self.start()


def free_cluster_port() -> int:
    """A free TCP port P on 127.0.0.1 whose cluster bus port P + 10000 (Redis Cluster's) is free too."""
    for _ in range(200):
        port = free_tcp_port()
        if port + 10000 > 65535:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind(("127.0.0.1", port + 10000))
            except OSError:
                continue
        return port
    raise RuntimeError("no free port pair for a Redis Cluster node")


class RedisClusterNodes:
    """A real Redis Cluster on loopback: three redis-server masters (no replicas), their slots assigned
    by ``redis-cli --cluster create``."""

    def __init__(self, workdir: Path, n: int = 3) -> None:
        self.nodes = []
        for k in range(n):
            folder = workdir / f"node{k}"
            folder.mkdir(parents=True, exist_ok=True)
            node = RedisServer(folder, extra=("--cluster-enabled", "yes", "--cluster-config-file", str(folder / "nodes.conf")))
            node.port = free_cluster_port()
            self.nodes.append(node)

    @property
    def url(self) -> str:
        return self.nodes[0].url

    def start(self) -> RedisClusterNodes:
        try:
            return self._start()
        except BaseException:
            self.stop()  # the nodes started before the failure
            raise

    def _start(self) -> RedisClusterNodes:
        for node in self.nodes:
            node.start()
        cli = shutil.which("redis-cli")
        if cli is None:
            pytest.skip("redis-cli is not installed (Debian's redis-tools, with redis-server)")
        hosts = [f"127.0.0.1:{node.port}" for node in self.nodes]
        subprocess.run([cli, "--cluster", "create", *hosts, "--cluster-replicas", "0", "--cluster-yes"], check=True, capture_output=True, timeout=60)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # every node must know every slot before clients use it
            out = subprocess.run([cli, "-p", str(self.nodes[0].port), "cluster", "info"], check=False, capture_output=True, text=True, timeout=10).stdout
            if "cluster_state:ok" in out:
                return self
            time.sleep(0.2)
        raise RuntimeError("the cluster did not reach cluster_state:ok within 20 s")

    def stop(self) -> None:
        for node in self.nodes:
            node.stop()


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    """One redis-server for the session; tests keep apart by key prefix (``redis_prefix``)."""
    server = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield server
    server.stop()


@pytest.fixture
def redis_prefix() -> str:
    """A key prefix of this test's own."""
    return f"t{uuid.uuid4().hex[:12]}"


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
    out["cascade"] = pipeline.fit_cascade(tiny_flights, dt_s=0.01)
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


# --- long runs started as soon as the tests are collected -------------------------------------------
#
# Runs that their tests check late in the session and that depend on no other test: `trajcast
# reproduce --quick` (about a minute; tests/test_cli_models.py checks what it writes), the model
# commands' workspace (six fresh interpreters; tests/test_cli_models.py), the README's shell
# snippets (a fine-tune and five more; tests/test_readme.py) and `trajcast bench sim --quick`
# (tests/test_cli.py; no figure of it is checked, so it may share the machine). Started right after collection, only
# those a selected test needs (by its fixture), one after the other in one background process
# (tests/background_runs.py), they run on the core a serial session leaves idle instead of on its
# critical path; their tests wait for them and check the same exit codes and output. Under
# pytest-xdist every worker collects every test, so the first worker to claim the run's folder (one
# folder per test run, shared by its workers) starts them, the worker that runs a test waits for its
# run through the files the runner leaves in that folder, and the last worker to finish stops what is
# left and removes the folder.

BACKGROUND_RUNNER = Path(__file__).with_name("background_runs.py")
README = REPO / "README.md"
README_BLOCK = re.compile(r"<!-- readme-test: (shell|demo) -->\n```sh\n(.*?)```", re.S)
README_SNIPPET_TIMEOUT_S = 300.0
CLI_TIMEOUT_S = 300.0  # as run_cli's
REPRODUCE_TIMEOUT_S = 900.0


def readme_snippets(kind: str) -> list[str]:
    """The README's snippets marked ``<!-- readme-test: KIND -->`` (shell or demo), in order."""
    return [body for k, body in README_BLOCK.findall(README.read_text(encoding="utf-8")) if k == kind]


def readme_env() -> dict[str, str]:
    """The environment a README reader's shell has: this venv's ``trajcast`` and ``python3`` on PATH
    (running this checkout), no registry chosen."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.pop("TRAJCAST_REGISTRY", None)
    return env


@dataclass(frozen=True)
class Command:
    name: str
    argv: list[str]
    cwd: Path
    env: dict[str, str]
    timeout_s: float


def _cli(name: str, *args: str, timeout_s: float = CLI_TIMEOUT_S) -> Command:
    """``trajcast ARGS`` as :func:`run_cli` runs it."""
    return Command(name, [sys.executable, "-m", "trajcast.cli", *args], REPO, dict(os.environ, PYTHONPATH=str(REPO)), timeout_s)


def _reproduce_commands(folder: Path) -> list[Command]:
    """``--real-flights`` names an empty folder: the real-data stage is skipped with a note, here as on
    any machine without ../shared/flights (with them it adds about 25 s)."""
    no_real = folder / "no-real-flights"
    no_real.mkdir(parents=True)
    args = ("reproduce", "--out", str(folder / "out"), "--quick", "--real-flights", str(no_real), "--no-progress")
    return [_cli("reproduce", *args, timeout_s=REPRODUCE_TIMEOUT_S)]


# tests/test_cli_models.py's workspace, under its run's folder
CLI_MODELS_REGISTRY, CLI_MODELS_DATASET = Path("reg"), Path("ds")
CLI_MODELS_FLIGHT = Path("flight", "flight_0000.csv")  # a 2 s paper-quadrotor flight at 100 Hz
CLI_MODELS_FIELD = Path("field", "flight_0000.csv")  # a 3 s bebop-like flight of field trajectory 1


def _cli_models_commands(folder: Path) -> list[Command]:
    """A small dataset, two flight CSVs, and three models trained through the CLI, in this order."""
    sim = ("simulate", "--no-progress", "--flights")
    field1 = ("--profile", "bebop-like", "--scenario", "paper-field1")
    quick = ("--preset", "quick", "--no-progress", "--registry", str(folder / CLI_MODELS_REGISTRY))
    dataset, flight, field = (str(folder / p) for p in (CLI_MODELS_DATASET, CLI_MODELS_FLIGHT, CLI_MODELS_FIELD))
    return [
        _cli("simulate", *sim, "4", "--duration", "2", "--seed", "0", "--out", dataset),
        _cli("simulate flight", *sim, "1", "--duration", "2", "--seed", "5", "--format", "csv", "--out", str(Path(flight).parent)),
        _cli("simulate field", *sim, "1", *field1, "--duration", "3", "--seed", "2", "--format", "csv", "--out", str(Path(field).parent)),
        _cli("train dataset", "train", "--vehicle-type", "cli-quad", "--dataset", dataset, *quick),
        _cli("train flight", "train", "--vehicle-type", "cli-csv", "--flight", flight, "--arch", "mlp", *quick),
        _cli("finetune", "finetune", "--vehicle-type", "cli-bebop", "--base", "cli-quad", "--method", "paper", "--flight", field, *quick),
    ]


def _readme_commands(folder: Path) -> list[Command]:
    """Each shell snippet as a reader runs it, in order, in the scratch directory ``folder``."""
    env = readme_env()
    argv = ["bash", "-euo", "pipefail", "-c"]
    return [Command(f"shell snippet {k + 1}", [*argv, script], folder, env, README_SNIPPET_TIMEOUT_S) for k, script in enumerate(readme_snippets("shell"))]


def _bench_sim_commands(folder: Path) -> list[Command]:
    """tests/test_cli.py's run of the simulator benchmark (it checks the rows, not the figures)."""
    return [_cli("bench sim", "bench", "sim", "--quick", "--json")]


# by the fixture that a test needs them through, in the order they run
BACKGROUND: dict[str, Callable[[Path], list[Command]]] = {
    "reproduce_quick": _reproduce_commands,
    "cli_models_runs": _cli_models_commands,
    "readme_shell_runs": _readme_commands,
    "bench_sim_run": _bench_sim_commands,
}

_RUN_ID = uuid.uuid4().hex  # this process's, when it is not an xdist worker
_STARTED: list[subprocess.Popen[bytes]] = []  # the runner, in the process that started it


def _background_root() -> Path:
    """The run's folder: one per test run (xdist's run id is shared by its workers)."""
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or _RUN_ID
    return Path(tempfile.gettempdir()) / f"trajcast-background-{run_id}"


def _step(folder: Path, commands: list[Command]) -> dict[str, object]:
    """A step of tests/background_runs.py's plan."""
    return {"dir": str(folder), "commands": [{"argv": c.argv, "cwd": str(c.cwd), "env": c.env, "timeout_s": c.timeout_s} for c in commands]}


def _start_background(root: Path, names: list[str]) -> None:
    """Starts the runs ``names`` (fixtures of BACKGROUND) unless another worker of this test run
    claimed the folder first; the runner in its own session, so that a stop kills all it started."""
    try:
        root.mkdir()  # the claim: atomic, so exactly one worker starts the runs
    except FileExistsError:
        return
    plan = []
    for name in names:
        folder = root / name
        folder.mkdir()
        commands = BACKGROUND[name](folder)
        (folder / "names.json").write_text(json.dumps([c.name for c in commands]))
        plan.append(_step(folder, commands))
    (root / "plan.json").write_text(json.dumps(plan))
    with (root / "runner.log").open("wb") as log:
        proc = subprocess.Popen([sys.executable, str(BACKGROUND_RUNNER), str(root / "plan.json")], stdout=log, stderr=log, cwd=REPO, start_new_session=True)
    (root / "pgid").write_text(str(proc.pid))
    _STARTED.append(proc)


class BackgroundRun:
    """One of the runs of BACKGROUND, as tests/background_runs.py leaves it in its folder, from any worker."""

    def __init__(self, name: str) -> None:
        root = _background_root()
        if not root.is_dir():  # not started at collection (no selected test needed it then): now
            _start_background(root, [name])
        self.root, self.name, self.folder = root, name, root / name
        if not self.folder.is_dir():  # the folder was claimed for other runs: this one in the foreground
            from tests.background_runs import run_step

            self.folder.mkdir()
            commands = BACKGROUND[name](self.folder)
            (self.folder / "names.json").write_text(json.dumps([c.name for c in commands]))
            run_step(_step(self.folder, commands))

    def returncode(self, k: int = 0) -> int | None:
        """Command k's exit code once it has ended (TimeoutExpired if it was killed after its timeout)."""
        rc = self.folder / f"{k}.rc"
        if not rc.is_file():
            return None
        text = rc.read_text()
        if text == "timeout":
            raise subprocess.TimeoutExpired(f"{self.name} command {k}", 0.0)
        return int(text)

    def wait(self, timeout_s: float) -> dict[str, subprocess.CompletedProcess[str]]:
        """Once the run has ended: {command name: its exit code and output} for the commands that ran
        (they stop at the first that fails). Fails after timeout_s, or at once if the runner died."""
        deadline = time.monotonic() + timeout_s
        while not (self.folder / "done").is_file():
            if not self.folder.is_dir():
                pytest.fail(f"the background run {self.name} was not started (its folder {self.folder} is missing)")
            if time.monotonic() > deadline or not _runner_alive(self.root):
                if (self.folder / "done").is_file():
                    break
                log = (self.root / "runner.log").read_text(errors="replace") if (self.root / "runner.log").is_file() else ""
                pytest.fail(f"the background run {self.name} did not end within {timeout_s:g} s (runner alive: {_runner_alive(self.root)})\n{log}")
            time.sleep(0.2)
        names = json.loads((self.folder / "names.json").read_text())
        done: dict[str, subprocess.CompletedProcess[str]] = {}
        for k, name in enumerate(names):
            if (code := self.returncode(k)) is None:
                break
            out, err = ((self.folder / f"{k}.{kind}").read_text(errors="replace") for kind in ("stdout", "stderr"))
            done[name] = subprocess.CompletedProcess(name, code, out, err)
        return done


def _runner_alive(root: Path) -> bool:
    try:
        os.kill(int((root / "pgid").read_text()), 0)
    except (OSError, ValueError):
        return False
    return True


def _stop_background(root: Path) -> None:
    """Kills what is still running (a test failed first, or the session was cut short) and removes the folder."""
    pgid = root / "pgid"
    unfinished = [d for d in root.iterdir() if d.is_dir() and (d / "names.json").is_file() and not (d / "done").is_file()]
    if pgid.is_file() and unfinished:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.killpg(int(pgid.read_text()), signal.SIGKILL)
    shutil.rmtree(root, ignore_errors=True)


def pytest_collection_finish(session: pytest.Session) -> None:
    if session.config.option.collectonly:
        return
    needed = [name for name in BACKGROUND if any(name in getattr(item, "fixturenames", ()) for item in session.items)]
    if needed:
        _start_background(_background_root(), needed)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    for proc in _STARTED:
        proc.poll()  # reaped if it has ended; left running if a test of another worker still waits for it
    root = _background_root()
    if not root.is_dir():
        return
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is not None:  # the last worker to finish cleans up
        (root / f"done-{worker}").touch()
        if len(list(root.glob("done-*"))) < int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")):
            return
    _stop_background(root)
    for proc in _STARTED:
        proc.wait()


class ReproduceProcess:
    """The reproduce run's process as seen from any worker: its exit code, from the runner's files."""

    def __init__(self, run: BackgroundRun) -> None:
        self.run = run

    def returncode(self) -> int | None:
        return self.run.returncode(0)

    def wait(self, timeout: float | None = None) -> int:
        self.run.wait(REPRODUCE_TIMEOUT_S if timeout is None else timeout)
        code = self.returncode()
        if code is None:
            pytest.fail(f"the reproduce run ended without an exit code\n{(self.run.root / 'runner.log').read_text(errors='replace')}")
        return code


@dataclass
class ReproduceRun:
    proc: ReproduceProcess
    root: Path
    out: Path  # --out
    stdout: Path
    stderr: Path


@pytest.fixture(scope="session")
def reproduce_quick() -> ReproduceRun:
    """The ``trajcast reproduce --out DIR --quick`` run of this session, started at collection."""
    run = BackgroundRun("reproduce_quick")
    return ReproduceRun(ReproduceProcess(run), run.folder, run.folder / "out", run.folder / "0.stdout", run.folder / "0.stderr")


@pytest.fixture(scope="session")
def cli_models_runs() -> BackgroundRun:
    """tests/test_cli_models.py's workspace commands (_cli_models_commands), started at collection."""
    return BackgroundRun("cli_models_runs")


@pytest.fixture(scope="session")
def bench_sim_run() -> BackgroundRun:
    """``trajcast bench sim --quick --json``, started at collection."""
    return BackgroundRun("bench_sim_run")


@pytest.fixture(scope="session")
def readme_shell_runs() -> BackgroundRun:
    """The README's shell snippets, run in order in a scratch directory (its folder), started at collection."""
    return BackgroundRun("readme_shell_runs")
