"""The cells' results fanned out over Redis pub/sub: an owner publishes each cell's result on the
``results`` channel as it writes it (:meth:`ResultFeed.publish`), and every replica's feed keeps the
latest it heard of each cell. The merge (:mod:`service.scale.node`) takes a cell's result from the
feed while it is fresh and reads the cell's key only for the others (a replica just started, a
message lost while it resubscribed, an owner that died: its key expires as it would). So the picture
every replica's routes and stream clients are shown from reaches it by pub/sub, in one message per
cell and cycle, and no replica polls every cell's key every cycle.

A message is the cell's tag (text), a newline, then the result exactly as the key holds it
(:func:`service.scale.results.pack`). A message that is not one is counted and dropped.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from redis.asyncio.cluster import RedisCluster

from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import Client, listen_channel, publish
from service.scale.keys import Keys
from service.scale.results import CellResult, unpack

log = logging.getLogger(__name__)

# a result heard within this many live periods is taken as the cell's latest (the owners' cycles are
# not in step, and one may take half a period): beyond, the key is read (a message may have been lost)
FRESH_PERIODS = 2.5


@dataclass
class FeedCounters:
    heard: int = 0  # results heard on the channel
    bad: int = 0  # messages that are not a result: dropped
    from_feed: int = 0  # cells a merge took from the feed
    from_keys: int = 0  # cells a merge read from their keys


class ResultFeed:
    def __init__(self, client: Client, keys: Keys, cfg: ScaleConfig, period_s: float) -> None:
        self.client = client
        self.keys = keys
        self.cfg = cfg
        self.period_s = period_s
        self.counters = FeedCounters()
        self.subscribed = False
        self._latest: dict[str, tuple[float, bytes]] = {}  # cell tag -> (when heard, monotonic; the blob)
        self._decoded: dict[str, tuple[bytes, CellResult]] = {}  # cell tag -> the blob last decoded, and what it gave

    async def write(self, blobs: dict[Cell, bytes], ttl_ms: int) -> None:
        """This replica's cells' results written to their keys (expiring after ``ttl_ms``) and published."""
        messages = [cell.tag.encode() + b"\n" + blob for cell, blob in blobs.items()]
        pipe = self.client.pipeline(transaction=False)
        for cell, blob in blobs.items():
            pipe.set(self.keys.cell_result(cell), blob, px=ttl_ms)
        if not isinstance(self.client, RedisCluster):
            for m in messages:
                pipe.publish(self.keys.results, m)
        await pipe.execute()
        if isinstance(self.client, RedisCluster):  # its pipelines refuse PUBLISH
            for m in messages:
                await publish(self.client, self.keys.results, m)

    def hear(self, message: bytes) -> None:
        """One message off the channel (see the module)."""
        tag, sep, blob = message.partition(b"\n")
        try:
            cell = Cell.parse(tag.decode())
        except (ValueError, UnicodeDecodeError):
            self.counters.bad += 1
            return
        if not sep or not blob:
            self.counters.bad += 1
            return
        self.counters.heard += 1
        self._latest[cell.tag] = (time.monotonic(), blob)

    def fresh(self, cell: Cell) -> bytes | None:
        """The cell's result when one was heard within FRESH_PERIODS live periods (and the feed is subscribed)."""
        got = self._latest.get(cell.tag)
        if not self.subscribed or got is None or time.monotonic() - got[0] > FRESH_PERIODS * self.period_s:
            return None
        return got[1]

    def decode(self, tag: str, blob: bytes) -> CellResult:
        """A cell's result from its blob, decoded once however many merges use it (ValueError)."""
        done = self._decoded.get(tag)
        if done is not None and done[0] is blob:
            return done[1]
        result = unpack(blob)
        self._decoded[tag] = (blob, result)
        return result

    def forget(self, keep: set[str]) -> None:
        """Only the cells in ``keep`` kept (the rest are not in the picture any more)."""
        for d in (self._latest, self._decoded):
            for tag in [t for t in d if t not in keep]:
                del d[tag]

    async def run(self) -> None:
        """Listen until cancelled; while Redis is away, subscribe again every second (the merges read
        the keys meanwhile)."""

        async def handle(data: bytes) -> None:
            self.hear(data)

        def subscribed(now: bool) -> None:
            self.subscribed = now

        await listen_channel(self.client, self.cfg, self.keys.results, handle, "results feed", subscribed)
