"""Fixtures of the scale-out tests: replicas as real `trajcast serve` processes sharing a real
redis-server, fleets as real `trajcast fleet` processes sending MAVLink over UDP to two of them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import REPO, free_tcp_port, free_udp_port

API_KEY = "scale-test-key-0123456789"
HEADERS = {"X-API-Key": API_KEY}
REFERENCE = [47.397742, 8.545594, 488.0]  # the converging scenario's
START_S = 150.0  # replicas started until all answer /readyz: three interpreters, torch, numba, on 2 cores


@dataclass
class Replica:
    name: str
    http_port: int
    udp_port: int
    proc: subprocess.Popen[bytes]
    log: Path

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def get(self, path: str, timeout_s: float = 5.0) -> httpx.Response:
        return httpx.get(self.base + path, headers=HEADERS, timeout=timeout_s)

    def alive(self) -> bool:
        return self.proc.poll() is None


@dataclass
class Deployment:
    replicas: list[Replica] = field(default_factory=list)
    fleets: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def survivors(self) -> list[Replica]:
        return [r for r in self.replicas if r.alive()]

    def stop(self) -> None:
        """Fleets and replicas stopped (SIGTERM: the replicas give their cells back), killed after 20 s."""
        procs = [*self.fleets, *(r.proc for r in self.replicas)]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def replica_env(redis_url: str, prefix: str, name: str, http_port: int, udp_port: int, registry: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.update(
        {
            "TRAJCAST_REDIS_URL": redis_url,
            "TRAJCAST_REDIS_KEY_PREFIX": prefix,
            "TRAJCAST_REPLICA_ID": name,
            "TRAJCAST_PORT": str(http_port),
            "TRAJCAST_MAVLINK": json.dumps([f"udpin:127.0.0.1:{udp_port}"]),
            "TRAJCAST_REFERENCE": json.dumps(REFERENCE),
            "TRAJCAST_API_KEYS": json.dumps({API_KEY: "trajcast.read trajcast.write trajcast.admin"}),
            "TRAJCAST_REGISTRY": str(registry),
            "TRAJCAST_SCALE_CELL_SIZE_M": "300",
            "TRAJCAST_SCALE_MAX_SPEED_M_S": "5",
            "TRAJCAST_LIVE_HORIZON_S": "10",
            "TRAJCAST_LIVE_STEP_S": "0.5",
            "TRAJCAST_SCALE_LEASE_S": "1.5",
        }
    )
    env.update(extra)
    return env


def wait_for(what: str, predicate: Callable[[], Any], timeout_s: float, every_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = predicate()
        except httpx.HTTPError as err:
            last = err
        if last and not isinstance(last, Exception):
            return last
        time.sleep(every_s)
    raise AssertionError(f"{what}: not within {timeout_s:g} s (last: {last!r})")


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[Callable[..., Deployment]]:
    """deployment(redis_url, prefix, n_replicas, fleets=[(scenario_toml, [i, j]), ...]) -> replicas up, fleets sending."""
    made: list[Deployment] = []

    def start(redis_url: str, prefix: str, n: int, fleets: list[tuple[Path, list[int]]], skip_s: float, **extra: str) -> Deployment:
        d = Deployment()
        made.append(d)
        registry = tmp_path / "registry"
        for k in range(n):
            name = f"r{k + 1}"
            http_port, udp_port = free_tcp_port(), free_udp_port()
            log = tmp_path / f"{name}.log"
            env = replica_env(redis_url, prefix, name, http_port, udp_port, registry, **extra)
            with log.open("wb") as out:
                proc = subprocess.Popen([sys.executable, "-m", "trajcast.cli", "-v", "serve"], env=env, stdout=out, stderr=subprocess.STDOUT)
            d.replicas.append(Replica(name, http_port, udp_port, proc, log))
        for r in d.replicas:
            wait_for(f"{r.name} ready", lambda r=r: r.alive() and r.get("/readyz").status_code == 200, START_S, 0.5)
        for scenario, links in fleets:
            first, *also = (d.replicas[i] for i in links)
            argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", str(scenario), "--skip", str(skip_s)]
            argv += ["--target", f"udp:127.0.0.1:{first.udp_port}"]
            for r in also:
                argv += ["--also-target", f"udp:127.0.0.1:{r.udp_port}"]
            d.fleets.append(subprocess.Popen(argv, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        return d

    yield start
    for d in made:
        d.stop()
