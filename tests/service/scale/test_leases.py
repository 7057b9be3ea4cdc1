"""Cell leases on a real redis-server: replicas share the cells fairly and stably, a lease not renewed
passes on, a replica gives back what it no longer needs."""

from __future__ import annotations

import asyncio

from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import make_client
from service.scale.keys import Keys
from service.scale.leases import Leases
from tests.conftest import RedisServer

CELLS = {Cell(x, y) for x in range(3) for y in range(2)}


def _leases(url: str, prefix: str, name: str, lease_s: float = 0.5) -> Leases:
    cfg = ScaleConfig(url=url, replica_id=name, key_prefix=prefix, lease_s=lease_s)
    return Leases(make_client(cfg), Keys(prefix), cfg)


def test_cells_are_shared_and_pass_on(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, b, c = (_leases(redis_server.url, redis_prefix, n) for n in ("a", "b", "c"))
        for _ in range(3):  # each sees the others only after their first heartbeat: a few rounds settle it
            for node in (a, b, c):
                await node.cycle(CELLS)
        owned = [a.owned, b.owned, c.owned]
        assert [len(o) for o in owned] == [2, 2, 2]
        assert set().union(*owned) == CELLS
        before = {cell: name for name, o in zip("abc", owned, strict=True) for cell in o}
        # c stops renewing (killed): after its lease, a and b (renewing theirs) take its cells between them
        for _ in range(6):
            await asyncio.sleep(0.15)
            for node in (a, b):
                await node.cycle(CELLS)
        assert a.owned | b.owned == CELLS and not a.owned & b.owned
        # cells a and b held before stay where they were (only c's moved)
        for cell, name in before.items():
            if name == "a":
                assert cell in a.owned
            if name == "b":
                assert cell in b.owned
        # a cell without vehicles is given back
        await a.cycle(CELLS - set(a.owned))
        assert not a.owned
        for node in (a, b, c):
            await node.client.aclose()

    asyncio.run(main())


def test_a_lease_lost_to_another_is_dropped(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a = _leases(redis_server.url, redis_prefix, "a")
        one = {Cell(5, 5)}
        await a.cycle(one)
        assert a.owned == one
        await a.client.set(Keys(redis_prefix).cell_lease(Cell(5, 5)), "intruder", px=5000)
        await a.cycle(one)
        assert not a.owned and a.counters.lost == 1
        await a.client.aclose()

    asyncio.run(main())
