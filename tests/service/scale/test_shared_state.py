"""Shared state on a real redis-server: plans and intents written on one replica read on another;
put back when Redis lost them; a cell result packed and read back exactly; merging keeps each pair once."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from service.conflicts.alerts import AlertLevel
from service.conflicts.engine import Conflict
from service.forecast import Forecast, ForecastStatus
from service.intent import IntentSource
from service.live.conflicts import LiveConflict
from service.live.plans import DeclaredPlan
from service.scale.config import ScaleConfig
from service.scale.connection import RedisUnavailableError, make_client
from service.scale.keys import Keys
from service.scale.results import CellResult, merge, pack, unpack
from service.scale.shared import INTENTS, PLANS, SharedPlans, SharedTable
from service.utm.conformance import ConformanceState, ConformanceStatus
from service.utm.declared import DeclaredIntent, DeclaredSource
from service.utm.volumes import Volume
from tests.conftest import RedisServer, free_tcp_port


def _plan(t0: float) -> DeclaredPlan:
    return DeclaredPlan(np.array([t0, t0 + 10.0]), np.array([[0.0, 0.0, 10.0], [50.0, 0.0, 10.0]]), None)


def _tables(url: str, prefix: str) -> tuple[SharedTable[DeclaredPlan], dict]:
    cfg = ScaleConfig(url=url, replica_id="x", key_prefix=prefix)
    keys = Keys(prefix)
    local: dict = {}
    return SharedTable(make_client(cfg), keys.plans, keys.events, PLANS, local, 10.0, time.time), local


def test_a_plan_written_here_is_read_there_and_put_back(redis_server: RedisServer, redis_prefix: str) -> None:
    async def main() -> None:
        a, local_a = _tables(redis_server.url, redis_prefix)
        b, local_b = _tables(redis_server.url, redis_prefix)
        await a.put("1:1@h:1", _plan(time.time()))
        await b.sync()
        np.testing.assert_array_equal(local_b["1:1@h:1"].pos_m, local_a["1:1@h:1"].pos_m)
        assert 0 < await a.client.pttl(a.key) <= 21_000  # expires: the plan's end (10 s) plus the ttl (10 s)
        assert await a.delete("1:1@h:1")
        await b.refresh("1:1@h:1")
        assert "1:1@h:1" not in local_b
        await a.put("2:1@h:1", _plan(time.time()))
        await b.sync()
        await a.client.delete(a.key)  # Redis lost it (a restart without persistence)
        await b.sync()
        assert b.rebuilt == 1 and await a.client.hexists(a.key, "2:1@h:1")
        await a.client.aclose()
        await b.client.aclose()

    asyncio.run(main())


def test_a_write_redis_cannot_take_is_unavailable() -> None:
    url = f"redis://127.0.0.1:{free_tcp_port()}/0"

    async def main() -> None:
        plans = SharedPlans()
        cfg = ScaleConfig(url=url, replica_id="x", timeout_s=0.5)
        plans.table = SharedTable(make_client(cfg), "p", "e", PLANS, plans._plans, 10.0, time.time)
        with pytest.raises(RedisUnavailableError, match="cannot store the plan"):
            await plans.aput("1:1@h:1", _plan(0.0))
        assert plans.get("1:1@h:1") is None  # nothing changed

    asyncio.run(main())


def test_intent_codec_round_trip() -> None:
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    intent = DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, (Volume(square, 0.0, 30.0, 5.0, 65.0),), 4.5)
    back = INTENTS.decode(INTENTS.encode(intent))
    assert back.source is intent.source and back.declared_s == 4.5
    np.testing.assert_array_equal(back.volumes[0].polygon_enu_m, square)
    assert INTENTS.ends_s(back) == 65.0


def _forecast(x: float) -> Forecast:
    t = np.arange(1, 5) * 0.5
    pos = np.column_stack([t * 0 + x, t, t * 2])
    return Forecast(t, pos, pos * 0.1, pos + 1.0, "paper-quadrotor@3", 0.9, ForecastStatus.OUTSIDE_ENVELOPE, IntentSource.MISSION)


def _conflict(a: str, b: str, t: float) -> LiveConflict:
    return LiveConflict(a, b, Conflict(0, 1, t, t + 3.0, t + 1.0, 20.0, 2.0, 50.0, 15.0), t - 100.0, AlertLevel.CAUTION)


def test_cell_result_round_trip() -> None:
    conf = ConformanceStatus("v1", DeclaredSource.PLAN, ConformanceState.PREDICTED_NONCONFORMING, 3.0, math.inf, 0.0, None, 12.5, 3.0, 2, "leaves")
    r = CellResult(
        "r1",
        100.0,
        7,
        0.25,
        ["v1", "v2"],
        {"v1": _forecast(1.0)},
        {"v2": "no position"},
        [_conflict("v1", "v9", 104.0)],
        {("v1", "v9"): AlertLevel.WARNING},
        {"v1": conf},
    )
    back = unpack(pack(r))
    assert back.vehicles == r.vehicles and back.errors == r.errors and back.levels == r.levels
    f, g = r.forecasts["v1"], back.forecasts["v1"]
    for name in ("t_s", "pos_m", "half_width_m", "setpoint_m"):
        np.testing.assert_array_equal(getattr(g, name), getattr(f, name))
    assert (g.model, g.level, g.status, g.intent) == (f.model, f.level, f.status, f.intent)
    assert back.conflicts == r.conflicts
    assert back.conformance["v1"] == conf
    with pytest.raises(ValueError, match="not a cell result"):
        unpack(pack(r)[:-8])
    with pytest.raises(ValueError, match="not a cell result"):
        unpack(b"\xff\xff\xff\x7fjunk")


def test_merge_keeps_each_pair_once_and_the_newer_cell() -> None:
    old = CellResult("r1", 100.0, 1, 0.1, ["v1"], {"v1": _forecast(1.0)}, {}, [_conflict("v1", "v2", 105.0)])
    new = CellResult("r2", 101.0, 1, 0.2, ["v1"], {"v1": _forecast(2.0)}, {}, [_conflict("v2", "v1", 106.0), _conflict("v3", "v4", 103.0)])
    m = merge([new, old], limit=10)
    assert m.owner_of == {"v1": "r2"} and m.forecasts["v1"].pos_m[0, 0] == 2.0
    assert [(c.a, c.b) for c in m.conflicts.conflicts] == [("v3", "v4"), ("v2", "v1")]  # worst (earliest) first
    assert m.conflicts.total_at_least == 2
    assert merge([new, old], limit=1).conflicts.truncated
