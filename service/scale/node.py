"""One replica's part in a Redis deployment, cycle by cycle (the app's live loop calls :meth:`ScaleNode.cycle`):

1. the cell map (``cell-of``: vehicle id -> the cell whose owner does its work) read, new vehicles
   placed by where they are (the first replica to place one wins), its vanished vehicles removed.
   One of its vehicles that left its cell by more than a margin moves in two steps: first marked
   ``moving`` to the cell it is in, whose owner then works it too (publishing it in that cell), then,
   once that cell's result holds it, moved in the map: the vehicle and its pairs are in some result
   all along, and every replica reads the cell the map names;
2. (the leases are renewed and taken by a task of their own: :mod:`service.scale.leases`)
3. the live cycle run over its own cells' vehicles, checked against the vehicles of the cells around
   them (:class:`service.live.cycle.WorkScope`);
4. its cells' results written and published (:mod:`service.scale.feed`), the shared plans and
   intents read back;
5. every cell's result (heard on the results channel, or read from its key) merged into the picture
   this replica's routes and stream show, its vehicle rows kept (:mod:`service.scale.picture`).

Samples flow on their own, between cycles (:mod:`service.scale.ingest`), from the streams of the
cells this replica owns and their neighbours (:meth:`ScaleNode.mirror_cells`). While Redis cannot be
reached, the replica works alone: it forecasts every vehicle its bridge holds (those it hears, and
what it had mirrored until they go stale), its writes of plans and intents answer 503, and it takes
part again once Redis answers (its cells' leases are new ones then; the plans it holds are put back
if Redis lost them).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from service.bridge.bridge import Bridge
from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.forecast import Forecast
from service.live.cycle import CycleResult, LiveCycle, WorkScope
from service.live.forecasts import LiveSnapshot
from service.scale.cells import Cell, cell_of, outside_by_m
from service.scale.config import MirrorScope, ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, RedisUnavailableError
from service.scale.dedup import FrameDedup
from service.scale.feed import ResultFeed
from service.scale.ingest import IngestCounters, Mirror, Relay
from service.scale.keys import Keys
from service.scale.leases import Leases
from service.scale.picture import Picture
from service.scale.results import CellResult, Merged, merge, pack, shifted
from service.scale.shared import INTENTS, PLANS, SharedIntents, SharedPlans, SharedTable, listen

log = logging.getLogger(__name__)

HAND_OVER_SHARE = 0.02  # a vehicle is handed on once outside its cell by this share of a cell (10 m at least)
# a cell's result outlives its cycle by its lease and two live periods at least (scale_state_ttl_s if
# longer): a dead or stalled owner's vehicles keep their last forecasts until the cell's next owner (who
# takes it within a lease and a third) overwrites them; a cell no vehicle is in is left out of the merge
RESULT_PERIODS = 2.0


class RedisLink(enum.StrEnum):
    UP = "up"
    DOWN = "down"  # the last cycle could not reach Redis: working alone


@dataclass
class NodeStatus:
    """What /v1/health and /metrics report of the replica's part."""

    link: RedisLink = RedisLink.DOWN
    cells_owned: int = 0
    cells_active: int = 0
    replicas: int = 0
    vehicles_own: int = 0
    vehicles_halo: int = 0
    cycles: int = 0
    alone_cycles: int = 0
    held: int = 0  # forecasts shown from an earlier cycle while a vehicle's work passed between owners
    redis_errors: int = 0
    last_error: str | None = None
    cycle_redis_s: float = 0.0  # the Redis part of the last cycle
    cycle_redis_total_s: float = 0.0  # the Redis parts of every cycle so far
    owner_of: dict[str, str] = field(default_factory=dict)  # vehicle id -> replica, in the merged picture
    worked_t_s: dict[str, float] = field(default_factory=dict)  # vehicle id -> when its owner last did its work


def _cells_of(raw: dict[bytes, bytes]) -> dict[str, Cell]:
    """A hash of vehicle id -> cell tag, read (entries that are not are left out)."""
    out: dict[str, Cell] = {}
    for k, v in raw.items():
        with contextlib.suppress(ValueError, UnicodeDecodeError):
            out[k.decode()] = Cell.parse(v.decode())
    return out


class ScaleNode:
    def __init__(self, cfg: ScaleConfig, client: Client, bridge: Bridge, plans: SharedPlans, intents: SharedIntents, period_s: float) -> None:
        self.cfg = cfg
        self.client = client
        self.bridge = bridge
        self.keys = Keys(cfg.key_prefix)
        self.period_s = period_s
        self.counters = IngestCounters()
        self.status = NodeStatus()
        self.cell_map: dict[str, Cell] = {}
        self.leases = Leases(client, self.keys, cfg)
        self.relay = Relay(client, self.keys, cfg, self.cell_for, self.counters)
        self.mirror = Mirror(client, self.keys, cfg, bridge, self.counters, None if cfg.mirror is MirrorScope.ALL else self.mirror_cells)
        self.picture = Picture(period_s)
        self.feed = ResultFeed(client, self.keys, cfg, period_s)
        clock: Callable[[], float] = bridge.clock
        plans.table = SharedTable(client, self.keys.plans, self.keys.events, PLANS, plans._plans, cfg.state_ttl_s, clock)
        intents.table = SharedTable(client, self.keys.intents, self.keys.events, INTENTS, intents._intents, cfg.state_ttl_s, clock)
        self.tables = {PLANS.kind: plans.table, INTENTS.kind: intents.table}
        self.event_handlers: dict[str, Callable[[str], None]] = {}  # other announcements, by kind
        self.dedup = FrameDedup()
        self.levels: dict[tuple[str, str], AlertLevel] = {}  # the merged picture's alert levels, last cycle
        self._vehicles: list[VehicleInfo] = []  # the bridge's vehicles at this cycle's start
        self.work_cell: dict[str, Cell] = {}  # vehicle id -> the cell whose result holds it this cycle
        self.moving: dict[str, Cell] = {}  # vehicle id -> the cell it is moving to (the move not done yet)
        self._moving_since: dict[str, float] = {}  # when this replica began to move it
        self._worked_cell: dict[str, str] = {}  # vehicle id -> the cell whose result held it, at the last merge
        self._held: dict[str, tuple[float, Forecast, str]] = {}  # vehicle id -> (its now, its last merged forecast, owner)

    # --- life cycle ------------------------------------------------------------------------------------

    def start(self) -> list[asyncio.Task[None]]:
        """Hook into the bridge and start the ingest and announcement tasks (cancel them on shutdown)."""
        self.bridge.screen = self.dedup
        self.bridge.relay = self.relay
        return [
            asyncio.create_task(self.relay.run(), name="scale-relay"),
            asyncio.create_task(self.mirror.run(), name="scale-mirror"),
            asyncio.create_task(self.feed.run(), name="scale-results-feed"),
            asyncio.create_task(listen(self.client, self.cfg, self.keys.events, self.tables, self._on_event), name="scale-events"),
            asyncio.create_task(self.leases.keep(self.active_cells), name="scale-leases"),
        ]

    def active_cells(self) -> set[Cell]:
        """The cells that have vehicles, by the last cycle's cell map, and those a vehicle is moving to
        (someone must own them before the move is done)."""
        return set(self.cell_map.values()) | set(self.moving.values())

    async def stop(self) -> None:
        """Give the cells back (the others take them at once) and close the client."""
        self.bridge.relay = None
        with contextlib.suppress(*REDIS_ERRORS, asyncio.TimeoutError):
            await asyncio.wait_for(self.leases.release_all(), self.cfg.timeout_s)
        with contextlib.suppress(*REDIS_ERRORS, asyncio.TimeoutError):
            await asyncio.wait_for(self.client.aclose(), self.cfg.timeout_s)

    def _on_event(self, kind: str, rest: str) -> None:
        handler = self.event_handlers.get(kind)
        if handler is not None:
            handler(rest)

    def mirror_cells(self) -> set[Cell]:
        """The cells whose streams this replica's bridge is fed from (``scale_mirror=cells``): those it
        owns, their neighbours (its conflict checks look into them) and the cells of vehicles moving
        into either (their frames still go to the cell the map names)."""
        owned = self.leases.owned
        near = {n for c in owned for n in c.neighbourhood()} | set(owned)
        return near | {self.cell_map[uid] for uid, target in self.moving.items() if target in near and uid in self.cell_map}

    def cells_mirrored(self) -> set[Cell]:
        """The active cells whose streams this replica's bridge is fed from now."""
        return {c for c in self.active_cells() if self.mirror.reads(c)}

    def vehicles(self) -> list[VehicleInfo]:
        """Every vehicle of the picture, the fresher row of the bridge's and its owner's (:mod:`service.scale.picture`)."""
        return self.picture.vehicles(self.bridge.vehicles(), self.bridge.clock())

    def row(self, uid: str, local: VehicleInfo | None) -> VehicleInfo:
        """One vehicle's row: the fresher of the bridge's (``local``) and its owner's; UnknownVehicleError."""
        return self.picture.row(uid, local, self.bridge.clock())

    async def peek(self, uid: str) -> None:
        """A vehicle this replica does not mirror: its cell's stream read into the bridge (what Redis
        keeps of it, ``scale_track_keep_s``), for a GET that needs its track. A vehicle the cell map
        does not name (just placed, or its entry lost) is looked for in the cell its row puts it in,
        then in the lobby. Raises RedisUnavailableError."""
        cell = self.cell_map.get(uid)
        if cell is not None:
            tries: list[Cell | None] = [cell]
        else:
            row = self.picture.rows.get(uid)
            pos = None if row is None else row.position_enu_m
            tries = [cell_of(np.asarray(pos), self.cfg.cell_size_m)] if pos is not None and all(math.isfinite(x) for x in pos) else []
            tries.append(None)
        try:
            for c in tries:
                if c is not None and self.mirror.reads(c) and self.mirror.caught_up(c):
                    return  # in its bridge already (a cell it has just begun to read is not yet)
                if await self.mirror.peek(self.keys.stream(c), uid):
                    return
        except REDIS_ERRORS as err:
            raise RedisUnavailableError(f"cannot read vehicle {uid!r}'s track from Redis: {err}") from err

    async def lease_owners(self) -> dict[Cell, str | None]:
        """Every active cell's owner now, from its lease (RedisUnavailableError when Redis cannot say)."""
        cells = sorted(set(self.cell_map.values()) | set(self.moving.values()) | self.leases.owned)
        try:
            pipe = self.client.pipeline(transaction=False)
            for c in cells:
                pipe.get(self.keys.cell_lease(c))
            owners = await pipe.execute()
        except REDIS_ERRORS as err:
            raise RedisUnavailableError(f"cannot read the cells' leases from Redis: {err}") from err
        return {c: (o.decode() if o is not None else None) for c, o in zip(cells, owners, strict=True)}

    # --- where a vehicle's frames go ---------------------------------------------------------------------

    def cell_for(self, uid: str) -> Cell | None:
        """The cell whose stream a vehicle's frames go to: its cell in the map, else where it is, else None (the lobby)."""
        cell = self.cell_map.get(uid)
        if cell is not None:
            return cell
        with contextlib.suppress(Exception):  # a vehicle the bridge just dropped: the lobby
            pos = self.bridge.vehicle(uid).position_enu_m
            if pos is not None and all(math.isfinite(x) for x in pos):
                return cell_of(np.asarray(pos), self.cfg.cell_size_m)
        return None

    # --- one cycle ------------------------------------------------------------------------------------------

    async def _update_cell_map(self, positions: dict[str, tuple[float, float, float]]) -> dict[str, Cell]:
        """The cell map read and kept (see the module); also reads the moves under way (:attr:`moving`)."""
        pipe = self.client.pipeline(transaction=False)
        pipe.hgetall(self.keys.cell_of)
        pipe.hgetall(self.keys.moving)
        raw, raw_moving = await pipe.execute()
        cmap, moving = _cells_of(raw), _cells_of(raw_moving)
        owned = self.leases.owned
        margin = max(10.0, HAND_OVER_SHARE * self.cfg.cell_size_m)
        now = time.monotonic()
        pipe = self.client.pipeline(transaction=False)
        placed: list[tuple[str, Cell]] = []
        for uid, pos in positions.items():
            p = np.asarray(pos, dtype=float)
            current = cmap.get(uid)
            if current is None:
                cell = cell_of(p, self.cfg.cell_size_m)
                pipe.hsetnx(self.keys.cell_of, uid, cell.tag)
                placed.append((uid, cell))
                continue
            if current not in owned:
                continue
            target = moving.get(uid)
            if outside_by_m(p, current, self.cfg.cell_size_m) <= margin:
                if target is not None:  # back in its cell: the move is off
                    pipe.hdel(self.keys.moving, uid)
                    moving.pop(uid)
                    self._moving_since.pop(uid, None)
                continue
            cell = cell_of(p, self.cfg.cell_size_m)
            since = self._moving_since.setdefault(uid, now)
            taken = target == cell and self._worked_cell.get(uid) == cell.tag  # the target's owner has published it
            if taken or (target == cell and now - since > self._hold_s()):  # (or nobody took the cell in time)
                pipe.hset(self.keys.cell_of, uid, cell.tag)
                pipe.hdel(self.keys.moving, uid)
                cmap[uid] = cell
                moving.pop(uid)
                self._moving_since.pop(uid, None)
                log.info("%s handed over from %s to %s", uid, current.tag, cell.tag)
            elif target != cell:
                pipe.hset(self.keys.moving, uid, cell.tag)
                moving[uid] = cell
                self._moving_since[uid] = now
                log.info("%s moving from %s to %s", uid, current.tag, cell.tag)
        # gone: not in this owner's bridge, which has read all Redis keeps of the cell (a cell just taken
        # over is not yet: its vehicles are read in within a cycle or two)
        gone = [uid for uid, c in cmap.items() if c in owned and uid not in positions and self.mirror.caught_up(c)]
        if gone:
            pipe.hdel(self.keys.cell_of, *gone)
            pipe.hdel(self.keys.moving, *gone)
            for uid in gone:
                cmap.pop(uid)
                moving.pop(uid, None)
        pipe.pexpire(self.keys.cell_of, int(self.cfg.state_ttl_s * 1000))
        pipe.pexpire(self.keys.moving, int(self.cfg.state_ttl_s * 1000))
        replies = await pipe.execute()
        for (uid, cell), won in zip(placed, replies[: len(placed)], strict=True):
            if won:
                cmap[uid] = cell  # placed by this replica; otherwise another placed it first: read next cycle
        self.moving = {uid: c for uid, c in moving.items() if uid in cmap}
        return cmap

    async def cycle(self, live: LiveCycle) -> CycleResult:
        """One live cycle as one replica of several (see the module); never raises for Redis."""
        self.status.cycles += 1
        t0 = time.perf_counter()
        try:
            scope = await self._prepare()
        except REDIS_ERRORS as err:
            return await self._alone(live, err)
        t_redis = time.perf_counter() - t0
        self._adopt(live, scope)
        result = await asyncio.to_thread(live.run_once, scope, self._vehicles)
        t1 = time.perf_counter()
        try:
            merged = await self._publish_and_merge(live, result)
        except REDIS_ERRORS as err:
            self._down(err)
            return result
        self.status.cycle_redis_s = t_redis + (time.perf_counter() - t1)
        self.status.cycle_redis_total_s += self.status.cycle_redis_s
        self.status.link = RedisLink.UP
        return merged

    async def _prepare(self) -> WorkScope:
        self._vehicles = vehicles = await asyncio.to_thread(self.bridge.vehicles)  # once a cycle: ~0.2 ms a vehicle
        positions = {v.uid: v.position_enu_m for v in vehicles if v.position_enu_m is not None and all(math.isfinite(x) for x in v.position_enu_m)}
        cmap = await self._update_cell_map(positions)
        self.cell_map = cmap
        owned = set(self.leases.owned)
        # a vehicle moving between cells is worked by both owners until the move is done: the target's
        # (publishing it in the target cell) and the old one's (in the cell the map still names)
        work = dict(cmap)
        for uid, target in self.moving.items():
            if target in owned:
                work[uid] = target
        self.work_cell = work
        around = {n for c in owned for n in c.neighbourhood()} - owned
        own = frozenset(uid for uid, c in work.items() if c in owned and uid in positions)
        halo = frozenset(uid for uid, c in cmap.items() if (c in around or self.moving.get(uid) in around) and uid in positions) - own
        st = self.status
        st.cells_owned, st.cells_active, st.replicas = len(owned), len(set(cmap.values())), len(self.leases.replicas)
        st.vehicles_own, st.vehicles_halo = len(own), len(halo)
        return WorkScope(own, halo)

    async def _publish_and_merge(self, live: LiveCycle, result: CycleResult) -> CycleResult:
        snap = result.snapshot
        owned = set(self.leases.owned)
        by_cell: dict[Cell, CellResult] = {
            c: CellResult(self.cfg.replica_id, snap.t_s, self.status.cycles, snap.duration_s + result.conflicts_s, cell=c.tag) for c in owned
        }
        for v in snap.vehicles:
            cell = self.work_cell.get(v.uid)
            if cell not in by_cell:
                continue
            r = by_cell[cell]
            r.vehicles.append(v.uid)
            if v.uid in snap.forecasts:
                r.forecasts[v.uid] = snap.forecasts[v.uid]
            if v.uid in snap.errors:
                r.errors[v.uid] = snap.errors[v.uid]
            if v.uid in result.conformance:
                r.conformance[v.uid] = result.conformance[v.uid]
            r.infos[v.uid] = v
        for c in result.conflicts.conflicts:
            cell = self.work_cell.get(min(c.a, c.b))
            if cell in by_cell:
                by_cell[cell].conflicts.append(c)
        for pair, level in result.levels.items():
            cell = self.work_cell.get(min(pair))
            if cell in by_cell:
                by_cell[cell].levels[pair] = level
        await self.feed.write({cell: pack(r) for cell, r in by_cell.items()}, int(self._result_ttl_s() * 1000))
        for table in self.tables.values():
            await table.sync()
        m = merge(await self._results(by_cell), live.max_conflicts, snap.t_s)
        self._hold(m, snap.t_s)
        self._worked_cell = dict(m.worked_cell)
        self.status.owner_of, self.status.worked_t_s = m.owner_of, m.worked_t_s
        self.levels = dict(m.levels)
        self.picture.record(m.infos, snap.t_s)
        merged_snap = LiveSnapshot(snap.t_s, m.forecasts, self.picture.vehicles(self._vehicles, snap.t_s), m.duration_s, m.errors)
        return dataclasses.replace(result, snapshot=merged_snap, conflicts=m.conflicts, levels=m.levels, conformance=m.conformance)

    async def _results(self, own: dict[Cell, CellResult]) -> list[CellResult]:
        """Every cell's latest result: its own cells' as just made, the others' from the feed where it
        heard them this period, else from their keys (:mod:`service.scale.feed`)."""
        cells = set(self.cell_map.values()) | set(self.moving.values()) | set(own)  # a moving vehicle may be in either
        results = [own[c] for c in sorted(own)]
        blobs: dict[Cell, bytes] = {}
        for cell in sorted(cells - set(own)):
            blob = self.feed.fresh(cell)
            if blob is not None:
                blobs[cell] = blob
        need = sorted(cells - set(own) - set(blobs))
        if need:
            pipe = self.client.pipeline(transaction=False)
            for cell in need:
                pipe.get(self.keys.cell_result(cell))
            blobs |= {cell: blob for cell, blob in zip(need, await pipe.execute(), strict=True) if blob is not None}
        self.feed.counters.from_feed += len(cells) - len(own) - len(need)
        self.feed.counters.from_keys += len(need)
        for cell, blob in blobs.items():
            try:
                results.append(self.feed.decode(cell.tag, blob))
            except ValueError as err:
                log.warning("result of %s cannot be read, left out: %s", cell.tag, err)
        self.feed.forget({c.tag for c in cells})
        return results

    def _result_ttl_s(self) -> float:
        return max(self.cfg.lease_s + RESULT_PERIODS * self.period_s, self.cfg.state_ttl_s)

    def _hold_s(self) -> float:
        return self.cfg.lease_s + RESULT_PERIODS * self.period_s

    def _hold(self, m: Merged, now_s: float) -> None:
        """A vehicle of the cell map that no cell's result holds (its work is passing to another owner
        between their cycles) keeps its last forecast, for as long as a cell's result would have."""
        hold_s = self._hold_s()
        fresh = dict(m.forecasts)
        for uid in self.cell_map:
            if uid in m.forecasts or uid in m.errors:
                continue
            held = self._held.get(uid)
            if held is not None and now_s - held[0] <= hold_s:
                t0, f, owner = held
                m.forecasts[uid] = shifted(f, now_s - t0)
                m.owner_of[uid], m.worked_t_s[uid] = owner, m.worked_t_s.get(uid, t0)
                self.status.held += 1
        for uid, f in fresh.items():
            self._held[uid] = (now_s, f, m.owner_of.get(uid, ""))
        for uid in [u for u, (t0, _, _) in self._held.items() if now_s - t0 > hold_s]:
            del self._held[uid]

    def _adopt(self, live: LiveCycle, scope: WorkScope) -> None:
        """The alert levels of pairs this replica now reports, from the last merged picture: a cell
        taken over goes on with the pair's level instead of raising it anew."""
        for pair, level in self.levels.items():
            if scope.reports(*pair):
                live.tracker.adopt(pair, level, live.clock())

    def _down(self, err: BaseException) -> None:
        st = self.status
        if st.link is RedisLink.UP:
            log.warning("Redis cannot be reached (%s): this replica works alone until it can", err)
        st.link = RedisLink.DOWN
        st.redis_errors += 1
        st.last_error = str(err)

    async def _alone(self, live: LiveCycle, err: BaseException) -> CycleResult:
        """Redis away: every vehicle this replica's bridge holds, forecast here; the others still listed
        from the last merge, their ages growing, until as long as shared state outlives its writer."""
        self._down(err)
        self.status.alone_cycles += 1
        result = await asyncio.to_thread(live.run_once)
        snap = result.snapshot
        shown = self.picture.vehicles(snap.vehicles, snap.t_s, max_age_s=self.cfg.state_ttl_s)
        return dataclasses.replace(result, snapshot=dataclasses.replace(snap, vehicles=shown))
