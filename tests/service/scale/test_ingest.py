"""Samples between replicas through a real redis-server: what one bridge accepted reaches another
bridge through the cell streams; hostile values never reach Redis; a vehicle heard by two replicas
is applied once (its frames' duplicates dropped); a bad entry in a stream is skipped, not a crash."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import make_client
from service.scale.dedup import FrameDedup
from service.scale.ingest import IngestCounters, Mirror, Relay
from service.scale.keys import Keys
from tests.conftest import RedisServer
from tests.service.bridge.test_bridge import ADDR, REF, Vehicle, e7

SETTINGS = BridgeSettings(reference=REF)


class SeqVehicle(Vehicle):
    """A vehicle whose frames carry increasing sequence numbers, as a real one's do (two heartbeats
    are then two frames)."""

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        out = super().pack(msg)
        self.mav.seq = (self.mav.seq + 1) % 256
        return out


def _replica(name: str, url: str, prefix: str, cell: Cell | None) -> tuple[Bridge, Relay, Mirror, IngestCounters, ScaleConfig]:
    cfg = ScaleConfig(url=url, replica_id=name, key_prefix=prefix)
    bridge = Bridge(SETTINGS, clock=time.time)
    bridge.screen = FrameDedup()
    counters = IngestCounters()
    client = make_client(cfg)
    keys = Keys(prefix)
    relay = Relay(client, keys, cfg, lambda uid: cell, counters)
    bridge.relay = relay
    return bridge, relay, Mirror(client, keys, cfg, bridge, counters), counters, cfg


def _flight(v: Vehicle, n: int) -> list[bytes]:
    """A homed vehicle's datagrams: home, then n local positions (0.1 s apart) with heartbeats."""
    out = [v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0))]
    for k in range(n):
        out.append(v.heartbeat() + v.local(1000 + 100 * k, (float(k), 2.0, -10.0), (10.0, 0.0, 0.0)))
    return out


def test_frames_reach_the_other_replica_once(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, relay_a, _, ca, _ = _replica("a", redis_server.url, redis_prefix, Cell(0, 0))
        c, relay_c, _, cc, _ = _replica("c", redis_server.url, redis_prefix, Cell(0, 0))
        b, _, mirror_b, cb, _ = _replica("b", redis_server.url, redis_prefix, None)
        v = SeqVehicle(7)
        datagrams = _flight(v, 20)
        a.ingest(datagrams, [ADDR] * len(datagrams))  # two ground links hear the same frames
        c.ingest(datagrams, [ADDR] * len(datagrams))
        assert await relay_a.flush() == await relay_c.flush() == 41  # home + 20 x (heartbeat, local)
        got = 0
        for _ in range(5):
            got += await mirror_b.read_once()
        assert got == 82  # both copies arrive ...
        assert b.screen is not None and b.screen.dropped == 41  # ... and one of them is dropped
        (info,) = b.vehicles()
        (mine,) = a.vehicles()
        assert info.uid == mine.uid == f"7:1@{ADDR[0]}:{ADDR[1]}"
        np.testing.assert_allclose(info.position_enu_m, mine.position_enu_m, atol=1e-6)
        assert b.store.counts[0, 0] == a.store.counts[0, 0] == 20  # every local position once, in both
        assert cb.mirrored_frames == 82 and ca.relayed_frames == cc.relayed_frames == 41

    asyncio.run(main())


def test_hostile_values_stop_at_the_replica_that_heard_them(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, relay_a, _, _, _ = _replica("a", redis_server.url, redis_prefix, Cell(1, 0))
        b, _, mirror_b, _, _ = _replica("b", redis_server.url, redis_prefix, None)
        v = SeqVehicle(3)
        good = _flight(v, 3)
        hostile = [v.local(5000, (math.nan, 0.0, 0.0)), v.local(5100, (1e9, 0.0, 0.0)), b"\xfd\x09garbage" * 5]
        a.ingest(good + hostile, [ADDR] * (len(good) + len(hostile)))
        assert await relay_a.flush() == 7  # home + 3 x 2; neither bad position, nor the garbage
        assert sum(a.rejected_totals().values()) >= 2
        for _ in range(3):
            await mirror_b.read_once()
        assert sum(b.rejected_totals().values()) == 0
        assert len(b.vehicles()) == 1

    asyncio.run(main())


def test_a_bad_entry_is_skipped(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, relay_a, _, _, cfg = _replica("a", redis_server.url, redis_prefix, None)
        b, _, mirror_b, cb, _ = _replica("b", redis_server.url, redis_prefix, None)
        client = make_client(cfg)
        key = Keys(redis_prefix).lobby_stream
        await client.xadd(key, {"r": "x", "t": "1", "d": b"abc", "s": b"\x09\x00", "v": b"\x00\x00", "a": "[]"})
        await client.xadd(key, {"junk": "1"})
        datagrams = _flight(SeqVehicle(9), 2)
        a.ingest(datagrams, [ADDR] * len(datagrams))
        await relay_a.flush()
        for _ in range(3):
            await mirror_b.read_once()
        assert cb.bad_entries == 2
        assert [i.uid for i in b.vehicles()] == [f"9:1@{ADDR[0]}:{ADDR[1]}"]
        await client.aclose()

    asyncio.run(main())


@pytest.mark.parametrize("window_s", [1.0])
def test_dedup_forgets_after_its_window(window_s: float) -> None:
    bridge = Bridge(SETTINGS, clock=time.time)
    dedup = FrameDedup(window_s)
    bridge.screen = dedup
    v = SeqVehicle(4)
    hb = v.heartbeat()
    bridge.ingest([hb], [ADDR], now_s=100.0)
    bridge.ingest([hb], [ADDR], now_s=100.3)
    assert dedup.dropped == 1
    bridge.ingest([hb], [ADDR], now_s=101.2)  # two half-windows later: a new frame as far as it knows
    assert dedup.dropped == 1
