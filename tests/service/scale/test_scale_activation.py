"""An activation on one replica serves on every replica within a second: two replicas (the real app
under uvicorn on loopback, with the Redis-mode lifespan call) on one registry directory and one real
redis-server; activate on A, then B lists and forecasts with the new version. Writes of two replicas
to active.json at once both stand."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from models.registry import REGISTRY_KEYS, open_registry
from tests.conftest import RedisServer
from tests.service.scale.models_replicas import ADMIN_KEY, READ_KEY, Replica, start_in_thread

PROPAGATION_S = 1.0  # what the issue asks: every replica serves the new version within a second
TYPE = "paper-quadrotor"
OTHER = "shared-quad"


def forecast_model(base: str) -> str:
    t = [0.0, 0.5, 1.0]
    history = {"t_s": t, "positions_m": [[0.0, 0.0, 10.0]] * 3, "setpoints_m": [[0.0, 0.0, 10.0]] * 3}
    body = {"vehicle_type": TYPE, "history": history, "horizon_s": 4.0, "step_s": 1.0}
    r = httpx.post(f"{base}/v1/forecasts", json=body, headers={"X-API-Key": READ_KEY}, timeout=30)
    assert r.status_code == 200, r.text
    return str(r.json()["model"])


def active_versions(base: str, vehicle_type: str = TYPE) -> list[int]:
    r = httpx.get(f"{base}/v1/models/{vehicle_type}", headers={"X-API-Key": READ_KEY}, timeout=30)
    assert r.status_code == 200, r.text
    return [m["version"] for m in r.json()["models"] if m["active"]]


def activate(base: str, version: int, vehicle_type: str = TYPE) -> None:
    r = httpx.post(f"{base}/v1/models/{vehicle_type}/activate", json={"version": version}, headers={"X-API-Key": ADMIN_KEY}, timeout=30)
    assert r.status_code == 200, r.text


def until(check: Callable[[], bool], timeout_s: float) -> float:
    """Seconds until ``check()`` held; AssertionError past the deadline."""
    t0 = time.monotonic()
    while not check():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"not within {timeout_s} s")
        time.sleep(0.01)
    return time.monotonic() - t0


@pytest.fixture
def replicas(tmp_path: Path, redis_server: RedisServer, redis_prefix: str) -> Iterator[tuple[Replica, Replica, Path]]:
    """A and B on one registry holding paper-quadrotor @1 (builtin) and @2, and shared-quad @1 and @2; @1 of each active."""
    root = tmp_path / "registry"
    registry = open_registry(root)
    weights, info = registry.load(f"{TYPE}@1")
    meta = {k: v for k, v in (info.metadata or {}).items() if k not in REGISTRY_KEYS}
    assert registry.save(TYPE, weights, meta).version == 2
    for v in (1, 2):
        assert registry.save(OTHER, weights, meta).version == v
    (root / "active.json").write_text(json.dumps({TYPE: 1, OTHER: 1}))
    started: list[Replica] = []
    try:
        for name in ("a", "b"):
            started.append(start_in_thread(root, redis_server.url, redis_prefix, name))
        yield started[0], started[1], root
    finally:
        for r in started:
            r.stop()


def test_an_activation_on_one_replica_serves_on_the_other_within_a_second(
    replicas: tuple[Replica, Replica, Path], record_property: Callable[[str, object], None]
) -> None:
    a, b, _ = replicas
    assert forecast_model(b.base) == f"{TYPE}@1" and active_versions(b.base) == [1]
    activate(a.base, 2)
    listed_s = until(lambda: active_versions(b.base) == [2], PROPAGATION_S)
    assert forecast_model(b.base) == f"{TYPE}@2"
    record_property("activation_listed_on_other_replica_s", round(listed_s, 3))
    activate(b.base, 1)  # and back, the other way round
    back_s = until(lambda: forecast_model(a.base) == f"{TYPE}@1", PROPAGATION_S)
    assert active_versions(a.base) == [1]
    record_property("activation_forecast_on_other_replica_s", round(back_s, 3))


def test_activations_on_two_replicas_at_once_both_stand(replicas: tuple[Replica, Replica, Path]) -> None:
    """A activates one type while B activates another: each write re-reads active.json under the lock,
    so neither undoes the other, on disk and on both replicas."""
    a, b, root = replicas
    for _ in range(5):
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(lambda args: activate(*args), [(a.base, 2, TYPE), (b.base, 2, OTHER)]))
        assert json.loads((root / "active.json").read_text()) == {TYPE: 2, OTHER: 2}
        for r in (a, b):
            until(lambda r=r: active_versions(r.base) == [2] and active_versions(r.base, OTHER) == [2], PROPAGATION_S)  # type: ignore[misc]
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(lambda args: activate(*args), [(a.base, 1, OTHER), (b.base, 1, TYPE)]))
        assert json.loads((root / "active.json").read_text()) == {TYPE: 1, OTHER: 1}
