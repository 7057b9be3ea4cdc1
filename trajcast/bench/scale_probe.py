"""What ``trajcast bench scale`` reads and runs: a redis-server, ``trajcast serve`` and ``trajcast fleet``
processes, and the figures taken from them (CPU from /proc, Redis INFO, the service's /metrics and
GET /v1/deployment), with the arithmetic that turns two samples into rates per vehicle-second.

The helpers at the top are pure (text or numbers in, numbers out); the classes below them start and
stop real processes on loopback."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trajcast.bench.http_load import proc_cpu_s
from trajcast.errors import ConfigError

REFERENCE = (47.397742, 8.545594, 488.0)  # PX4 SITL's home: the service's reference and the fleets' origin
API_KEY = "bench-scale-key-0123456789"
HEADERS = {"X-API-Key": API_KEY}
GET_TIMEOUT_S = 30.0  # a busy replica's answer (its first cycles compile the models, holding the GIL)
START_S = 180.0  # a service process started until it answers /readyz (torch, numba, on 2 busy cores)
CYCLE_METRIC = "trajcast_live_cycle_seconds"
REDIS_FIELDS = ("total_commands_processed", "total_net_input_bytes", "total_net_output_bytes", "used_cpu_sys", "used_cpu_user")
_PACE = re.compile(r"real-time factor ([0-9.]+)")


# --- pure helpers ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RedisSample:
    """The counters of Redis INFO that the bench takes differences of."""

    commands: int
    net_in_bytes: int
    net_out_bytes: int
    cpu_s: float  # redis-server's own user + system CPU

    @classmethod
    def of(cls, info: Mapping[str, Any]) -> RedisSample:
        """From INFO's fields (redis-py's ``info("all")`` dict, or :func:`parse_info`); KeyError when one is missing."""
        return cls(
            int(info["total_commands_processed"]),
            int(info["total_net_input_bytes"]),
            int(info["total_net_output_bytes"]),
            float(info["used_cpu_sys"]) + float(info["used_cpu_user"]),
        )

    def minus(self, before: RedisSample) -> RedisSample:
        return RedisSample(
            self.commands - before.commands, self.net_in_bytes - before.net_in_bytes, self.net_out_bytes - before.net_out_bytes, self.cpu_s - before.cpu_s
        )


def parse_info(text: str) -> dict[str, str]:
    """The ``key:value`` lines of a Redis INFO reply (sections, comments and blank lines skipped)."""
    out: dict[str, str] = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        out[key] = value
    return out


def per_vehicle_s(amount: float, vehicles: int, seconds: float) -> float | None:
    """``amount`` per vehicle-second (None when there were no vehicle-seconds)."""
    vs = vehicles * seconds
    return amount / vs if vs > 0 and math.isfinite(amount) else None


@dataclass(frozen=True)
class Histogram:
    """One Prometheus histogram's cumulative buckets (upper bound -> count), count and sum."""

    buckets: tuple[tuple[float, float], ...]
    count: float
    sum: float

    def minus(self, before: Histogram) -> Histogram:
        old = dict(before.buckets)
        return Histogram(tuple((le, c - old.get(le, 0.0)) for le, c in self.buckets), self.count - before.count, self.sum - before.sum)

    @property
    def mean(self) -> float | None:
        return self.sum / self.count if self.count > 0 else None

    def quantile_bound(self, q: float) -> float | None:
        """The upper bound of the bucket that holds quantile ``q`` (inf: beyond the last bound)."""
        if self.count <= 0:
            return None
        for le, c in sorted(self.buckets):
            if c >= q * self.count:
                return le
        return math.inf


def parse_histogram(text: str, name: str) -> Histogram:
    """Histogram ``name`` of a Prometheus text exposition (no labels beyond ``le``); empty when absent."""
    buckets: list[tuple[float, float]] = []
    count = total = 0.0
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        key, _, value = line.rpartition(" ")
        if key.startswith(f"{name}_bucket{{"):
            le = re.search(r'le="([^"]+)"', key)
            if le is not None:
                buckets.append((float(le.group(1)), float(value)))  # float("+Inf") is inf
        elif key == f"{name}_count":
            count = float(value)
        elif key == f"{name}_sum":
            total = float(value)
    return Histogram(tuple(buckets), count, total)


def fleet_pace(output: str) -> float | None:
    """The real-time factor a ``trajcast fleet`` printed when it stopped (None when it did not say)."""
    found = _PACE.findall(output)
    return float(found[-1]) if found else None


def fleet_groups(n_vehicles: int, per_fleet: int) -> list[int]:
    """The vehicles of each fleet process: ``n_vehicles`` in as few fleets of at most ``per_fleet`` as can
    hold them, as even as can be."""
    if n_vehicles < 1 or per_fleet < 1:
        raise ValueError(f"need at least one vehicle and one per fleet, got {n_vehicles} and {per_fleet}")
    k = -(-n_vehicles // per_fleet)
    return [n_vehicles // k + (1 if g < n_vehicles % k else 0) for g in range(k)]


# --- processes ------------------------------------------------------------------------------------------


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


class RedisProcess:
    """Debian's redis-server on a free loopback port, without persistence, in a folder of its own."""

    def __init__(self, workdir: Path) -> None:
        exe = shutil.which("redis-server")
        if exe is None:
            raise ConfigError("redis-server is not installed (Debian: apt-get install redis-server)")
        self.port = free_port(socket.SOCK_STREAM)
        args = [exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", str(workdir)]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        import redis

        self.client = redis.Redis(port=self.port, socket_timeout=5.0)
        deadline = time.monotonic() + 10.0
        while True:
            with contextlib.suppress(redis.RedisError):
                if self.client.ping():
                    return
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise ConfigError("redis-server did not start")
            time.sleep(0.05)

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def sample(self) -> RedisSample:
        return RedisSample.of(self.client.info("all"))

    def stop(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _env(extra: Mapping[str, str]) -> dict[str, str]:
    root = str(Path(__file__).resolve().parents[2])
    path = os.environ.get("PYTHONPATH")
    return dict(os.environ, PYTHONPATH=root if not path else f"{root}{os.pathsep}{path}") | dict(extra)


@dataclass
class ServiceProcess:
    """A ``trajcast serve`` on loopback: HTTP on a free TCP port, MAVLink on a free UDP port."""

    name: str
    settings: dict[str, str]
    http_port: int = field(default_factory=lambda: free_port(socket.SOCK_STREAM))
    udp_port: int = field(default_factory=lambda: free_port(socket.SOCK_DGRAM))
    proc: subprocess.Popen[bytes] | None = None
    log: Path | None = None

    def start(self, registry: Path) -> ServiceProcess:
        """Started (not yet ready: :meth:`wait_ready`); its output goes to NAME.log beside ``registry``."""
        env = {
            "TRAJCAST_PORT": str(self.http_port),
            "TRAJCAST_MAVLINK": json.dumps([f"udpin:127.0.0.1:{self.udp_port}"]),
            "TRAJCAST_REFERENCE": json.dumps(list(REFERENCE)),
            "TRAJCAST_API_KEYS": json.dumps({API_KEY: "trajcast.read"}),
            "TRAJCAST_REGISTRY": str(registry),
            "TRAJCAST_LOG_LEVEL": "WARNING",
        } | self.settings
        self.log = registry.parent / f"{self.name}.log"
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "trajcast.cli", "serve"], env=_env(env), stdout=out, stderr=subprocess.STDOUT)
        return self

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def get(self, path: str) -> Any:
        import httpx

        r = httpx.get(self.base + path, headers=HEADERS, timeout=GET_TIMEOUT_S)
        r.raise_for_status()
        return r.json() if path != "/metrics" else r.text

    def wait_ready(self, deadline: float) -> None:
        import httpx

        assert self.proc is not None
        while True:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.base + "/readyz", timeout=2.0).status_code == 200:
                    return
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise ConfigError(f"{self.name} did not start: {self.output()[-2000:]}")
            time.sleep(0.5)

    def cpu_s(self) -> float:
        return proc_cpu_s(self.proc.pid) if self.proc is not None else math.nan

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log is not None and self.log.exists() else ""

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc)


class FleetProcess:
    """A ``trajcast fleet`` of ``n`` smooth-turn vehicles around ``origin`` (its own scenario file, so that
    fleets fly apart), each vehicle sending to every port in ``ports`` from one socket."""

    def __init__(self, n: int, origin: Sequence[float], ports: Sequence[int], workdir: Path, skip_s: float) -> None:
        scenario = workdir / f"fleet-{origin[0]:.5f}-{origin[1]:.5f}.toml"
        scenario.write_text(f'description = "bench scale"\nreference = [{origin[0]!r}, {origin[1]!r}, {origin[2]!r}]\n', encoding="utf-8")
        argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", str(scenario), "--vehicles", str(n), "--skip", str(skip_s)]
        argv += ["--bind", "127.0.0.1", "--target", f"udp:127.0.0.1:{ports[0]}"]
        for p in ports[1:]:
            argv += ["--also-target", f"udp:127.0.0.1:{p}"]
        self.n = n
        self.log = scenario.with_suffix(".log")
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(argv, env=_env({}), stdout=out, stderr=subprocess.STDOUT)

    def cpu_s(self) -> float:
        return proc_cpu_s(self.proc.pid)

    def stop(self) -> float | None:
        """Stopped; the real-time factor it kept."""
        _stop(self.proc)
        return fleet_pace(self.log.read_text(errors="replace"))
