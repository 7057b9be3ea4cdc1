"""Declared plans and operational intents shared by every replica.

Each replica keeps the whole table in memory (the live cycle reads it from a worker thread, many
times a cycle); a write goes to Redis first, then to the local table, and is announced on the events
channel so that the other replicas read it within milliseconds. Every live cycle a replica also reads
the whole hash back (:meth:`SharedTable.sync`), which heals an announcement it missed. The hash holds
a marker field: when the hash is gone altogether (Redis restarted without persistence, or it expired
while no replica ran), the replicas put back what they hold, so a declared plan outlives a Redis
restart as long as one replica does. The hash expires ``state_ttl_s`` after the last plan in it ends.

A write the client was told succeeded is in Redis: when Redis cannot take it, the route answers 503
(:class:`service.scale.connection.RedisUnavailableError`) and nothing changes.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from service.live.plans import DeclaredPlan, PlanStore
from service.scale.config import ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, RedisUnavailableError, listen_channel, publish
from service.utm.declared import DeclaredIntent, DeclaredSource, IntentStore
from service.utm.volumes import Volume

log = logging.getLogger(__name__)

MARKER = "_"  # the field every table hash holds while Redis has it
V = TypeVar("V")


@dataclass(frozen=True)
class Codec(Generic[V]):
    kind: str  # its name in announcements: "plan", "intent"
    encode: Callable[[V], str]
    decode: Callable[[str], V]
    ends_s: Callable[[V], float]  # when the value stops mattering (service clock)


def _plan_json(plan: DeclaredPlan) -> str:
    yaw = None if plan.yaw_rad is None else plan.yaw_rad.tolist()
    return json.dumps({"t": plan.t_s.tolist(), "p": plan.pos_m.tolist(), "y": yaw})


def _plan_of(text: str) -> DeclaredPlan:
    d = json.loads(text)
    t = np.asarray(d["t"], dtype=float)
    p = np.asarray(d["p"], dtype=float).reshape(-1, 3)
    y = None if d["y"] is None else np.asarray(d["y"], dtype=float)
    if t.ndim != 1 or p.shape[0] != t.size or (y is not None and y.shape != t.shape) or not np.isfinite(p).all():
        raise ValueError("not a declared plan")
    return DeclaredPlan(t, p, y)


def _intent_json(intent: DeclaredIntent) -> str:
    vols = [[v.polygon_enu_m.tolist(), v.z_min_m, v.z_max_m, v.t_start_s, v.t_end_s] for v in intent.volumes]
    return json.dumps({"s": intent.source.value, "d": intent.declared_s, "v": vols})


def _intent_of(text: str) -> DeclaredIntent:
    d = json.loads(text)
    vols = tuple(Volume(np.asarray(p, dtype=float), float(z0), float(z1), float(t0), float(t1)) for p, z0, z1, t0, t1 in d["v"])
    return DeclaredIntent(DeclaredSource(d["s"]), vols, float(d["d"]))


PLANS: Codec[DeclaredPlan] = Codec("plan", _plan_json, _plan_of, lambda p: float(p.t_s[-1]))
INTENTS: Codec[DeclaredIntent] = Codec("intent", _intent_json, _intent_of, lambda i: max((v.t_end_s for v in i.volumes), default=-math.inf))


class SharedTable(Generic[V]):
    """One shared table (a Redis hash ``key``) mirrored in ``local``: a dict the owner's store reads."""

    def __init__(self, client: Client, key: str, channel: str, codec: Codec[V], local: dict[str, V], ttl_s: float, clock: Callable[[], float]) -> None:
        self.client = client
        self.key = key
        self.channel = channel
        self.codec = codec
        self.local = local
        self.ttl_s = ttl_s
        self.clock = clock
        self.rebuilt = 0  # times the hash was found gone and put back

    def _expiry_ms(self) -> int:
        last = max((self.codec.ends_s(v) for v in self.local.values()), default=-math.inf)
        return int(max(last - self.clock(), 0.0) * 1000 + self.ttl_s * 1000)

    async def put(self, uid: str, value: V) -> None:
        try:
            pipe = self.client.pipeline(transaction=False)
            pipe.hset(self.key, mapping={MARKER: "1", uid: self.codec.encode(value)})
            pipe.pexpire(self.key, max(self._expiry_ms(), int((self.codec.ends_s(value) - self.clock() + self.ttl_s) * 1000)))
            await pipe.execute()
        except REDIS_ERRORS as err:
            raise RedisUnavailableError(f"cannot store the {self.codec.kind} in Redis: {err}") from err
        self.local[uid] = value
        await self._announce(uid)

    async def delete(self, uid: str) -> bool:
        try:
            removed = await self.client.hdel(self.key, uid)
        except REDIS_ERRORS as err:
            raise RedisUnavailableError(f"cannot delete the {self.codec.kind} in Redis: {err}") from err
        had = self.local.pop(uid, None) is not None
        await self._announce(uid)
        return bool(removed) or had

    async def _announce(self, uid: str) -> None:
        """Tell the other replicas (apart from the write: a Redis Cluster pipelines no PUBLISH); one they
        miss, their next :meth:`sync` reads."""
        try:
            await publish(self.client, self.channel, f"{self.codec.kind} {uid}")
        except REDIS_ERRORS as err:
            log.info("the %s of %s is stored, but its announcement failed (the others read it at their next cycle): %s", self.codec.kind, uid, err)

    async def refresh(self, uid: str) -> None:
        """One entry read back (after an announcement)."""
        raw = await self.client.hget(self.key, uid)
        self._apply(uid, raw)

    def _apply(self, uid: str, raw: bytes | None) -> None:
        if raw is None:
            self.local.pop(uid, None)
            return
        try:
            self.local[uid] = self.codec.decode(raw.decode())
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as err:
            log.warning("shared %s of %s cannot be read, ignored: %s", self.codec.kind, uid, err)

    async def sync(self) -> None:
        """The whole hash read back; put back from here when Redis lost it; entries long past dropped."""
        raw = await self.client.hgetall(self.key)
        if not raw:
            if self.local:
                self.rebuilt += 1
                log.info("shared %ss are gone from Redis: putting back %d", self.codec.kind, len(self.local))
                mapping = {MARKER: "1", **{uid: self.codec.encode(v) for uid, v in self.local.items()}}
                pipe = self.client.pipeline(transaction=False)
                pipe.hset(self.key, mapping=mapping)
                pipe.pexpire(self.key, self._expiry_ms())
                await pipe.execute()
            return
        seen = {k.decode(): v for k, v in raw.items() if k != MARKER.encode()}
        for uid in set(self.local) - set(seen):
            self.local.pop(uid, None)
        for uid, value in seen.items():
            self._apply(uid, value)
        now = self.clock()
        past = [uid for uid, v in self.local.items() if self.codec.ends_s(v) + self.ttl_s < now]
        pipe = self.client.pipeline(transaction=False)
        if past:
            pipe.hdel(self.key, *past)
            for uid in past:
                self.local.pop(uid, None)
        pipe.pexpire(self.key, self._expiry_ms())
        await pipe.execute()


class SharedPlans(PlanStore):
    """The declared plans of every replica (reads local, writes through Redis: :meth:`aput`)."""

    def __init__(self) -> None:
        super().__init__()
        self.table: SharedTable[DeclaredPlan] | None = None

    async def aput(self, uid: str, plan: DeclaredPlan) -> None:
        assert self.table is not None
        await self.table.put(uid, plan)

    async def adelete(self, uid: str) -> bool:
        assert self.table is not None
        return await self.table.delete(uid)


class SharedIntents(IntentStore):
    """The operational intents of every replica (reads local, writes through Redis)."""

    def __init__(self) -> None:
        super().__init__()
        self.table: SharedTable[DeclaredIntent] | None = None

    async def aput(self, uid: str, volumes: Sequence[Volume], now_s: float) -> DeclaredIntent:
        assert self.table is not None
        intent = DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, tuple(volumes), now_s)
        await self.table.put(uid, intent)
        return intent

    async def adelete(self, uid: str) -> bool:
        assert self.table is not None
        return await self.table.delete(uid)


async def listen(
    client: Client, cfg: ScaleConfig, channel: str, tables: dict[str, SharedTable[Any]], on_other: Callable[[str, str], None] | None = None
) -> None:
    """Announcements on ``channel``: ``KIND UID`` reads that entry of that table back; other kinds go to
    ``on_other(kind, rest)``. Runs until cancelled; while Redis is away it subscribes again every second
    (the cycles' :meth:`SharedTable.sync` covers what it missed)."""

    async def handle(data: bytes) -> None:
        kind, _, rest = data.decode(errors="replace").partition(" ")
        table = tables.get(kind)
        if table is not None:
            await table.refresh(rest)
        elif on_other is not None:
            on_other(kind, rest)

    await listen_channel(client, cfg, channel, handle, "events")
