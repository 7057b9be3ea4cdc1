"""The cells' results over pub/sub on a real redis-server: what one replica writes reaches the other's
feed and its key alike, is fresh for a period and a half only, is decoded once however often it is
used, and a message that is not a result is dropped and counted."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest

from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import make_client
from service.scale.feed import FRESH_PERIODS, ResultFeed
from service.scale.keys import Keys
from service.scale.results import CellResult, pack, unpack
from tests.conftest import RedisServer

PERIOD_S = 0.2


def _feed(url: str, prefix: str, name: str) -> ResultFeed:
    cfg = ScaleConfig(url=url, replica_id=name, key_prefix=prefix)
    return ResultFeed(make_client(cfg), Keys(prefix), cfg, PERIOD_S)


async def _until(what: str, done, timeout_s: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, what
        await asyncio.sleep(0.01)


def test_a_result_written_by_one_replica_is_heard_by_the_other(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, b = _feed(redis_server.url, redis_prefix, "a"), _feed(redis_server.url, redis_prefix, "b")
        task = asyncio.create_task(b.run())
        try:
            await _until("b subscribed", lambda: b.subscribed)
            cell = Cell(2, -3)
            blob = pack(CellResult("a", 10.0, 1, 0.01, vehicles=["7:1@h:1"], cell=cell.tag))
            assert b.fresh(cell) is None
            await a.write({cell: blob}, 5000)
            await _until("b heard it", lambda: b.fresh(cell) is not None)
            assert b.fresh(cell) == blob and b.counters.heard == 1
            assert await a.client.get(a.keys.cell_result(cell)) == blob  # the key holds it too, expiring
            assert 0 < await a.client.pttl(a.keys.cell_result(cell)) <= 5000
            first = b.decode(cell.tag, b.fresh(cell) or b"")
            assert b.decode(cell.tag, b.fresh(cell) or b"") is first  # the same blob: decoded once
            assert first.vehicles == ["7:1@h:1"]
            await asyncio.sleep(FRESH_PERIODS * PERIOD_S + 0.05)
            assert b.fresh(cell) is None  # not heard this period: the merge reads the key
            b.forget(set())
            assert b._latest == {} and b._decoded == {}
            await a.client.publish(a.keys.results, b"not a cell\nxx")
            await a.client.publish(a.keys.results, b"cell:1:1")
            await _until("both counted", lambda: b.counters.bad == 2)
            assert unpack(blob).cell == cell.tag
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            assert not b.subscribed
            await a.client.aclose()
            await b.client.aclose()

    asyncio.run(main())


def test_a_feed_not_subscribed_has_nothing_fresh() -> None:
    f = ResultFeed(None, Keys("p"), ScaleConfig(url="redis://127.0.0.1:1", replica_id="x"), PERIOD_S)  # type: ignore[arg-type]
    f.hear(b"cell:0:0\n" + pack(CellResult("x", 1.0, 1, 0.0)))
    assert f.counters.heard == 1
    assert f.fresh(Cell(0, 0)) is None  # heard, but a feed that is not subscribed may have missed newer ones
    f.subscribed = True
    assert f.fresh(Cell(0, 0)) is not None


@pytest.mark.parametrize("message", [b"", b"\n", b"cell:0:0\n", b"\xff\xfe\nabc", b"cell:x:0\nabc"])
def test_messages_that_are_not_results_are_dropped(message: bytes) -> None:
    f = ResultFeed(None, Keys("p"), ScaleConfig(url="redis://127.0.0.1:1", replica_id="x"), PERIOD_S)  # type: ignore[arg-type]
    f.subscribed = True
    f.hear(message)
    assert f.counters.bad == 1 and f.counters.heard == 0
