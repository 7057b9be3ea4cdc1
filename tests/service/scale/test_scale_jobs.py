"""Fine-tune jobs across replicas: a job submitted on one replica is worked by whichever replica's
worker takes it from the queue (a Redis Stream), its record seen alike on every replica as it runs; a replica killed (SIGKILL) while it
runs a job hands it on once its lease expires, and the job is run again to success; a job whose
replica died too often is marked failed; records that are not ones are never served; a Redis outage is
a 503 with Retry-After. Real replicas (uvicorn on loopback, real fine-tunes with the quick preset), a
real redis-server."""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
import redis

from models.registry import open_registry
from service.finetune_run import Job, JobState
from service.forecast import ForecastEngine
from service.scale.config import ScaleConfig
from service.scale.connection import make_client
from service.scale.job_records import RedisJobRecords, dump_record
from service.scale.jobs import MAX_ATTEMPTS, UPLOADS_DIR, SharedJobManager
from service.scale.keys import Keys
from tests.conftest import RedisServer, free_tcp_port
from tests.service.routers.test_models_jobs import flight_csv
from tests.service.scale.models_replicas import ADMIN_KEY, READ_KEY, Replica, start_in_thread, start_process

JOB_TIMEOUT_S = 240.0  # a quick fine-tune on a busy 2-core machine, maybe twice: a wait, not what is tested
LEASE_S = 3.0  # the replicas' job lease here (15 s in service)
READ = {"X-API-Key": READ_KEY}


def submit(base: str, body: bytes, **query: str) -> str:
    params = {"base": "paper-quadrotor@1", "format": "csv", **query}
    headers = {"X-API-Key": ADMIN_KEY, "content-type": "text/csv"}
    r = httpx.post(f"{base}/v1/models/paper-quadrotor/finetune", params=params, content=body, headers=headers, timeout=30)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def get_job(base: str, job_id: str) -> dict[str, object]:
    r = httpx.get(f"{base}/v1/jobs/{job_id}", headers=READ, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def record(url: str, prefix: str, job_id: str) -> dict[str, object]:
    """The job's record as Redis holds it (with the replica running it and the attempt)."""
    with redis.Redis.from_url(url) as r:
        raw = r.hget(Keys(prefix).job_records, job_id)
    assert raw is not None
    return json.loads(raw)  # type: ignore[no-any-return]


def until(check: Callable[[], bool], timeout_s: float, what: str) -> float:
    t0 = time.monotonic()
    while not check():
        assert time.monotonic() - t0 < timeout_s, f"{what}: not within {timeout_s} s"
        time.sleep(0.05)
    return time.monotonic() - t0


def forecast_model(base: str) -> str:
    history = {"t_s": [0.0, 0.5, 1.0], "positions_m": [[0.0, 0.0, 10.0]] * 3, "setpoints_m": [[0.0, 0.0, 10.0]] * 3}
    r = httpx.post(f"{base}/v1/forecasts", json={"vehicle_type": "paper-quadrotor", "history": history, "horizon_s": 4.0}, headers=READ, timeout=30)
    assert r.status_code == 200, r.text
    return str(r.json()["model"])


@pytest.fixture
def stopping() -> Iterator[list[Replica]]:
    started: list[Replica] = []
    yield started
    for r in started:
        r.stop()


def test_a_job_submitted_on_one_replica_is_seen_running_on_the_other_and_its_activation_serves_everywhere(
    tmp_path: Path, redis_server: RedisServer, redis_prefix: str, stopping: list[Replica]
) -> None:
    root = tmp_path / "registry"
    a, b = (start_in_thread(root, redis_server.url, redis_prefix, name) for name in ("a", "b"))
    stopping += [a, b]
    assert forecast_model(b.base) == "paper-quadrotor@1"
    job_id = submit(a.base, flight_csv(tmp_path), activate="true")
    assert (root / UPLOADS_DIR / job_id).is_dir()  # the data waits on the shared volume
    seen: list[tuple[str, float]] = []

    def finished_on_b() -> bool:
        job = get_job(b.base, job_id)
        seen.append((str(job["state"]), float(job["progress"])))  # type: ignore[arg-type]
        return job["state"] in ("succeeded", "failed")

    until(finished_on_b, JOB_TIMEOUT_S, "job finished")
    job = get_job(b.base, job_id)
    assert job == get_job(a.base, job_id)
    assert job["state"] == "succeeded" and job["result"] == "paper-quadrotor@2", job
    assert ("running", 0.2) in seen  # B saw it train, wherever it ran
    assert record(redis_server.url, redis_prefix, job_id)["replica"] in ("a", "b")
    assert [j["id"] for j in httpx.get(f"{b.base}/v1/jobs", headers=READ, timeout=30).json()["jobs"]] == [job_id]
    for r in (a, b):
        until(lambda r=r: forecast_model(r.base) == "paper-quadrotor@2", 1.0, "activation served")  # type: ignore[misc]
    assert not (root / UPLOADS_DIR / job_id).exists()  # removed once the job ended
    metrics = httpx.get(f"{a.base}/metrics", timeout=30).text
    assert 'trajcast_jobs{state="succeeded"} 1.0' in metrics


def test_a_job_whose_replica_is_killed_is_run_again_by_another_replica(
    tmp_path: Path, redis_server: RedisServer, redis_prefix: str, stopping: list[Replica], record_property: Callable[[str, object], None]
) -> None:
    root = tmp_path / "registry"
    open_registry(root)
    replicas: dict[str, Replica] = {}
    for name in ("p", "q"):  # two processes, started one after the other (each loads torch and the model)
        replicas[name] = start_process(root, redis_server.url, redis_prefix, name, free_tcp_port(), tmp_path / f"{name}.log", lease_s=LEASE_S)
        stopping.append(replicas[name])
    job_id = submit(replicas["p"].base, flight_csv(tmp_path))
    until(lambda: record(redis_server.url, redis_prefix, job_id)["state"] == "running", JOB_TIMEOUT_S, "job running")
    first = record(redis_server.url, redis_prefix, job_id)
    victim = str(first["replica"])
    survivor = next(n for n in replicas if n != victim)
    proc = replicas[victim].proc
    assert proc is not None
    proc.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    proc.wait(timeout=10)

    def running_again() -> bool:
        rec = record(redis_server.url, redis_prefix, job_id)
        return rec["replica"] == survivor and rec["attempt"] == 2 and rec["state"] != "queued"

    until(running_again, LEASE_S + 10.0, "job handed on")
    record_property("job_handed_on_after_kill_s", round(time.monotonic() - killed, 2))
    base = replicas[survivor].base
    until(lambda: get_job(base, job_id)["state"] in ("succeeded", "failed"), JOB_TIMEOUT_S, "job finished")
    job = get_job(base, job_id)
    assert job["state"] == "succeeded" and job["result"] == "paper-quadrotor@2", job
    assert str(job["message"]).startswith("run again (attempt 2) after the replica running it stopped; "), job
    assert record(redis_server.url, redis_prefix, job_id)["attempt"] == 2
    assert open_registry(root).versions("paper-quadrotor") == [1, 2]  # the killed run saved nothing


def test_a_replica_shut_down_cleanly_hands_its_running_job_on_at_once(
    tmp_path: Path, redis_server: RedisServer, redis_prefix: str, stopping: list[Replica], record_property: Callable[[str, object], None]
) -> None:
    """Its worker is cancelled in the lifespan's shutdown: it queues the job again without waiting
    for the lease, and the training thread left behind saves nothing."""
    root = tmp_path / "registry"
    replicas = {name: start_in_thread(root, redis_server.url, redis_prefix, name) for name in ("a", "b")}
    stopping += list(replicas.values())
    job_id = submit(replicas["a"].base, flight_csv(tmp_path))
    until(lambda: record(redis_server.url, redis_prefix, job_id)["state"] == "running", JOB_TIMEOUT_S, "job running")
    leaving = str(record(redis_server.url, redis_prefix, job_id)["replica"])
    staying = next(n for n in replicas if n != leaving)
    stopped = time.monotonic()
    server = replicas[leaving].server
    assert server is not None
    server.should_exit = True

    def running_again() -> bool:
        rec = record(redis_server.url, redis_prefix, job_id)
        return rec["replica"] == staying and rec["attempt"] == 2 and rec["state"] != "queued"

    until(running_again, 10.0, "job handed on")
    record_property("job_handed_on_after_shutdown_s", round(time.monotonic() - stopped, 2))
    base = replicas[staying].base
    until(lambda: get_job(base, job_id)["state"] in ("succeeded", "failed"), JOB_TIMEOUT_S, "job finished")
    job = get_job(base, job_id)
    assert job["state"] == "succeeded" and job["result"] == "paper-quadrotor@2", job
    replicas[leaving].stop()  # its lifespan is over once the abandoned training thread has ended
    assert open_registry(root).versions("paper-quadrotor") == [1, 2]  # the abandoned run saved nothing


def _manager(tmp_path: Path, url: str, prefix: str) -> tuple[SharedJobManager, RedisJobRecords]:
    cfg = ScaleConfig(url=url, key_prefix=prefix, replica_id="t")
    registry = open_registry(tmp_path / "registry")
    manager = SharedJobManager(ForecastEngine(registry), make_client(cfg), Keys(prefix), cfg)
    return manager, manager.records


def test_a_job_whose_replica_died_too_often_fails_and_records_that_are_not_ones_are_not_served(
    tmp_path: Path, redis_server: RedisServer, redis_prefix: str
) -> None:
    async def run() -> None:
        manager, records = _manager(tmp_path, redis_server.url, redis_prefix)
        job = Job("0123456789ab", "paper-quadrotor", "paper-quadrotor@1", state=JobState.RUNNING, stage="training", progress=0.2)
        await records.add(job)
        (manager.uploads / job.id).mkdir(parents=True)
        await manager.work(job.id, MAX_ATTEMPTS + 1)
        failed = await manager.get(job.id)
        assert failed is not None and failed.state is JobState.FAILED and f"{MAX_ATTEMPTS} times" in str(failed.message)
        assert not (manager.uploads / job.id).exists()
        client = records.client
        keys = Keys(redis_prefix)
        hostile = {
            "garbage": "not json",
            "array": "[1, 2]",
            "nan": dump_record(job).replace('"progress": 0.2', '"progress": NaN'),
            "state": dump_record(job).replace('"running"', '"exploded"'),
            "activate": dump_record(job).replace('"activate": false', '"activate": "yes"'),
        }
        for k, v in hostile.items():
            await client.hset(keys.job_records, k, v)
            await client.zadd(keys.jobs_by_created, {k: time.time()})
        for k in hostile:
            assert await manager.get(k) is None
        assert [j.id for j in await manager.list()] == [job.id]
        assert await manager.counts() == {"queued": 0, "running": 0, "succeeded": 0, "failed": 1}
        await client.aclose()

    asyncio.run(run())


def test_a_redis_outage_is_a_503_with_retry_after_and_the_replica_recovers(tmp_path: Path, redis_prefix: str, stopping: list[Replica]) -> None:
    (tmp_path / "redis").mkdir()
    server = RedisServer(tmp_path / "redis").start()
    try:
        r = start_in_thread(tmp_path / "registry", server.url, redis_prefix, "a")
        stopping.append(r)
        assert httpx.get(f"{r.base}/v1/jobs", headers=READ, timeout=30).json() == {"jobs": []}
        server.stop()
        down = httpx.get(f"{r.base}/v1/jobs", headers=READ, timeout=30)
        assert down.status_code == 503 and down.headers.get("retry-after"), down.text
        assert httpx.get(f"{r.base}/v1/jobs/0123456789ab", headers=READ, timeout=30).status_code == 503
        server.start()
        until(lambda: httpx.get(f"{r.base}/v1/jobs", headers=READ, timeout=30).status_code == 200, 15.0, "jobs answered again")
        job_id = submit(r.base, b"t,x\n1,2\n")  # the worker polls again: a bad file fails, but it runs
        until(lambda: get_job(r.base, job_id)["state"] == "failed", 60.0, "job worked after the outage")
    finally:
        server.stop()
