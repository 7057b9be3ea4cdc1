"""The fine-tune job queue on a real redis-server: a job is taken by one worker, kept while it renews,
taken over once idle for a lease (its attempt counted), handed back at once on shutdown, and an entry
that is not a job is dropped; the queue is made again after Redis lost it."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from service.scale.config import ScaleConfig
from service.scale.connection import make_client
from service.scale.job_queue import GROUP, JobQueue
from service.scale.keys import Keys
from tests.conftest import RedisClusterNodes, RedisServer

LEASE_S = 0.4
JOB = "0123456789ab"


def _queue(url: str, prefix: str, name: str) -> JobQueue:
    cfg = ScaleConfig(url=url, replica_id=name, key_prefix=prefix, timeout_s=1.0)
    return JobQueue(make_client(cfg), Keys(prefix), cfg, LEASE_S)


def test_a_job_is_taken_once_kept_while_renewed_and_taken_over_when_left(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, b = _queue(redis_server.url, redis_prefix, "a"), _queue(redis_server.url, redis_prefix, "b")
        for q in (a, b):
            await q.ensure_group()
        await a.put(JOB)
        taken = await a.take()
        assert taken is not None and (taken.job_id, taken.attempt, taken.before) == (JOB, 1, 0)
        assert await b.take() is None  # taken, and not idle for a lease: nothing for b (it waited block_ms)
        for _ in range(3):  # a renews every third of the lease, for longer than a lease
            await asyncio.sleep(LEASE_S / 3)
            assert await a.renew(taken.entry_id)
        assert await b.take() is None
        await asyncio.sleep(LEASE_S + 0.1)  # a stops renewing (its replica died)
        again = await b.take()
        assert again is not None and again.entry_id == taken.entry_id and again.attempt == 2
        assert not await a.renew(taken.entry_id)  # a's entry is b's now: a must not save
        assert await b.renew(taken.entry_id)
        await b.done(taken.entry_id)
        assert await a.client.xlen(a.stream) == 0 and not await b.renew(taken.entry_id)
        for q in (a, b):
            await q.client.aclose()

    asyncio.run(main())


def test_a_job_handed_back_is_taken_at_once_with_its_runs_counted(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, b = _queue(redis_server.url, redis_prefix, "a"), _queue(redis_server.url, redis_prefix, "b")
        await a.ensure_group()
        await a.put(JOB)
        taken = await a.take()
        assert taken is not None
        await a.hand_back(taken)  # a shuts down
        again = await b.take()  # no lease to wait for
        assert again is not None and again.job_id == JOB and again.attempt == 2 and again.before == 1
        pending = await b.client.xpending(b.stream, GROUP)
        assert pending["pending"] == 1  # the old entry acknowledged; the new one is b's
        for q in (a, b):
            await q.client.aclose()

    asyncio.run(main())


@pytest.mark.parametrize("fields", [{"job": "../../etc"}, {"job": JOB, "before": "x"}, {"job": JOB, "before": "-1"}, {"nothing": "1"}])
def test_an_entry_that_is_not_a_job_is_dropped(redis_server: RedisServer, redis_prefix: str, fields: dict[str, str]) -> None:
    async def main() -> None:
        q = _queue(redis_server.url, redis_prefix, "a")
        await q.ensure_group()
        await q.client.xadd(q.stream, fields)
        assert await q.take() is None
        assert await q.client.xlen(q.stream) == 0 and (await q.client.xpending(q.stream, GROUP))["pending"] == 0
        await q.client.aclose()

    asyncio.run(main())


def test_the_queue_is_made_again_after_redis_lost_it(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        q = _queue(redis_server.url, redis_prefix, "a")
        await q.ensure_group()
        await q.client.delete(q.stream)  # as after a restart without persistence
        assert await q.take() is None  # NOGROUP: noticed, not raised
        await q.ensure_group()
        await q.put(JOB)
        taken = await q.take()
        assert taken is not None and taken.attempt == 1
        await q.client.aclose()

    asyncio.run(main())


def test_the_queue_works_on_a_redis_cluster(tmp_path: Path, redis_prefix: str) -> None:
    """Its keys share the {jobs} hash tag: one slot, whichever node holds it; blocking reads, claims and
    acknowledgements go to that node."""
    cluster = RedisClusterNodes(tmp_path / "cluster").start()
    try:

        async def main() -> None:
            def queue(name: str) -> JobQueue:
                cfg = ScaleConfig(url=cluster.url, cluster=True, replica_id=name, key_prefix=redis_prefix, timeout_s=1.0)
                return JobQueue(make_client(cfg), Keys(redis_prefix), cfg, LEASE_S)

            a, b = queue("a"), queue("b")
            await a.ensure_group()
            await a.put(JOB)
            taken = await a.take()
            assert taken is not None and taken.attempt == 1
            assert await a.renew(taken.entry_id)
            await asyncio.sleep(LEASE_S + 0.1)
            again = await b.take()
            assert again is not None and again.attempt == 2
            await b.hand_back(again)
            last = await a.take()
            assert last is not None and last.attempt == 3
            await a.done(last.entry_id)
            assert await a.client.xlen(a.stream) == 0
            for q in (a, b):
                await q.client.aclose()

        asyncio.run(main())
    finally:
        cluster.stop()
