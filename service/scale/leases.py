"""Which replica owns which cell: a lease in Redis per cell (``SET key replica NX PX``), renewed by its
owner every live cycle and lost when it is not (the owner died, hung, or lost Redis): another replica
then takes the cell at its next cycle, so a cell is without an owner for at most ``lease_s`` and a third (the
leases are kept by a task of their own, every third of a lease, apart from the live cycle).

Replicas announce themselves in a sorted set scored by their last heartbeat; each takes about its
fair share of the cells that have vehicles (ceil(cells / live replicas)), preferring free cells next
to those it owns (a territory, whose border is all it checks against others' vehicles), then the
cells that rank highest for it by rendezvous hashing (a replica's first cell, and ties). A replica
over its share gives back the cells at the edge of its territory. Every script touches one key, so it runs on a Redis Cluster as well.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, raise_if_cancelled
from service.scale.keys import Keys

log = logging.getLogger(__name__)

# KEYS[1] the lease, ARGV[1] the replica, ARGV[2] ms: renew when it is still ours
RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""
# KEYS[1] the lease, ARGV[1] the replica: give it back when it is ours
RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""


def rank(replica: str, cell: Cell) -> int:
    """Rendezvous score of a cell for a replica (higher: preferred)."""
    return int.from_bytes(hashlib.blake2b(f"{replica}|{cell.tag}".encode(), digest_size=8).digest(), "big")


@dataclass
class LeaseCounters:
    acquired: int = 0
    lost: int = 0  # renewals that found the lease gone or another's
    released: int = 0


@dataclass
class Leases:
    """This replica's leases; :meth:`cycle` once a live cycle (from the event loop)."""

    client: Client
    keys: Keys
    cfg: ScaleConfig
    owned: set[Cell] = field(default_factory=set)
    replicas: list[str] = field(default_factory=list)  # the live replicas, at the last cycle
    counters: LeaseCounters = field(default_factory=LeaseCounters)

    def __post_init__(self) -> None:
        self._renew = self.client.register_script(RENEW)
        self._release = self.client.register_script(RELEASE)

    @property
    def lease_ms(self) -> int:
        return int(self.cfg.lease_s * 1000)

    async def heartbeat(self, now_s: float | None = None) -> list[str]:
        """Announce this replica; returns the live ones (heard within a lease), sorted."""
        now = time.time() if now_s is None else now_s
        pipe = self.client.pipeline(transaction=False)
        pipe.zadd(self.keys.replicas, {self.cfg.replica_id: now})
        pipe.zremrangebyscore(self.keys.replicas, "-inf", now - self.cfg.lease_s)
        pipe.zrange(self.keys.replicas, 0, -1)
        pipe.pexpire(self.keys.replicas, int(self.cfg.state_ttl_s * 1000))
        _, _, members, _ = await pipe.execute()
        self.replicas = sorted(m.decode() for m in members)
        return self.replicas

    async def cycle(self, active: Iterable[Cell]) -> set[Cell]:
        """Renew what is ours, give back the surplus, take free cells up to the fair share; the cells owned now."""
        active_cells = set(active)
        replicas = await self.heartbeat()
        me = self.cfg.replica_id
        if self.owned:
            held = sorted(self.owned)
            results = [await self._renew(keys=[self.keys.cell_lease(c)], args=[me, self.lease_ms]) for c in held]
            for c, ok in zip(held, results, strict=True):
                if not ok:
                    self.owned.discard(c)
                    self.counters.lost += 1
                    log.info("lost the lease of %s", c.tag)
        for c in sorted(self.owned - active_cells):  # no vehicle left in it: nothing to own
            await self.release(c)
        share = math.ceil(len(active_cells) / max(len(replicas), 1)) if active_cells else 0
        while len(self.owned) > share:  # the surplus from the edge of its territory: the cells with fewest of its own around
            await self.release(min(self.owned, key=lambda c: (self._touching(c), rank(me, c))))
        free = sorted(active_cells - self.owned)
        if free and len(self.owned) < share:
            pipe = self.client.pipeline(transaction=False)
            for c in free:
                pipe.exists(self.keys.cell_lease(c))
            candidates = [c for c, exists in zip(free, await pipe.execute(), strict=True) if not exists]
            while len(self.owned) < share and candidates:
                # next to what it owns first (a territory, not scattered cells: fewer neighbours to check
                # against), then the cells that rank highest for it
                best = max(candidates, key=lambda c: (self._touching(c) > 0, rank(me, c)))
                candidates.remove(best)
                if await self.client.set(self.keys.cell_lease(best), me, nx=True, px=self.lease_ms):
                    self.owned.add(best)
                    self.counters.acquired += 1
                    log.info("took the lease of %s", best.tag)
        return set(self.owned)

    def _touching(self, cell: Cell) -> int:
        """How many of the cells around ``cell`` this replica owns."""
        return sum(1 for n in cell.neighbourhood() if n != cell and n in self.owned)

    async def keep(self, active: Callable[[], set[Cell]]) -> None:
        """:meth:`cycle` every third of a lease until cancelled, over the cells ``active`` gives: a lease
        is renewed in time however long a live cycle takes, and a cell whose owner died is taken within
        a lease and a third. While Redis is away the leases held are kept (they may still be valid) and
        tried again."""
        while True:
            try:
                await self.cycle(active())
            except REDIS_ERRORS as err:
                raise_if_cancelled()
                log.debug("leases: %s", err)
            except Exception:  # a bug must not end the leases; the traceback is for the log
                raise_if_cancelled()
                log.exception("leases: a round failed")
            await asyncio.sleep(self.cfg.lease_s / 3.0)

    async def release(self, cell: Cell) -> None:
        await self._release(keys=[self.keys.cell_lease(cell)], args=[self.cfg.replica_id])
        self.owned.discard(cell)
        self.counters.released += 1
        log.info("gave back the lease of %s", cell.tag)

    async def release_all(self) -> None:
        for c in sorted(self.owned):
            await self.release(c)
