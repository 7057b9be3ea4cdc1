"""Samples between replicas: what one replica's bridge accepted goes to the per-cell Redis Streams
(:class:`Relay`), and every replica's bridge is fed from them (:class:`Mirror`), so each holds every
vehicle's recent track and answers any GET with the same picture.

A stream entry is one batch of one replica's accepted frames for the vehicles of one cell::

    r  the replica that heard them     t  when (wall clock, s)
    d  the frames, one after another   s  each frame's length (uint16, little-endian)
    v  each frame's vehicle (uint16)   a  the vehicles' addresses, JSON [[host, port], ...]

Only frames the bridge accepted go in (valid MAVLink of a tracked vehicle, values within its checks;
:class:`service.bridge.relay.AcceptedFrames`): a hostile sender's garbage stops at the replica that
heard it. Entries older than ``track_keep_s`` are trimmed, and a stream nobody writes expires.

Each replica reads the streams of the cells it owns and of their neighbours (``scale_mirror=cells``,
the default; every stream with ``all``) through a consumer group of its own (``mirror:REPLICA``): a
cell's owner and the owners around it each get every entry of it, and a replica restarted under the
same id goes on from the last entry it acknowledged. The other vehicles it shows from their owners'
results (:mod:`service.scale.picture`); a GET that needs one's track reads its cell's stream once
(:meth:`Mirror.peek`). Its own entries it skips (its bridge applied them when it
heard them); the duplicates of a vehicle heard by two replicas are dropped by
:class:`service.scale.dedup.FrameDedup` in the bridge.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from redis.exceptions import ResponseError

from service.bridge.bridge import Bridge
from service.bridge.relay import AcceptedFrames
from service.bridge.vehicles import parse_uid
from service.scale.cells import Cell
from service.scale.config import ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, raise_if_cancelled
from service.scale.keys import Keys

log = logging.getLogger(__name__)

FLUSH_S = 0.02  # how often the relay writes what its bridge accepted
READ_S = 0.02  # how often the mirror reads when a read found nothing
READ_COUNT = 500  # entries per stream per read
MAX_QUEUED = 20_000  # accepted batches waiting for Redis; beyond, the oldest go (counted)
CELLS_REFRESH_S = 1.0  # how often the mirror looks for new cell streams
EXPIRY_REFRESH_S = 1.0  # how often the relay puts off a stream's expiry (scale_state_ttl_s, at least 1 s) while it writes it
MAX_ENTRY_FRAMES = 65_535


@dataclass
class IngestCounters:
    relayed_frames: int = 0
    relay_dropped_batches: int = 0  # queued while Redis was away, beyond MAX_QUEUED
    relay_errors: int = 0
    mirrored_frames: int = 0
    mirrored_entries: int = 0
    peeked_frames: int = 0  # read for a GET of a vehicle whose cell is not mirrored
    bad_entries: int = 0  # entries that are not what a replica writes: skipped
    read_errors: int = 0


def encode_entry(replica: str, frames: AcceptedFrames, rows: np.ndarray) -> dict[str, bytes | str]:
    """The stream entry of ``frames``' rows (one cell's)."""
    sizes = frames.sizes
    ends = np.cumsum(sizes)
    starts = ends - sizes
    data = b"".join(frames.data[a:b] for a, b in zip(starts[rows].tolist(), ends[rows].tolist(), strict=True))
    used, local = np.unique(frames.vehicle[rows], return_inverse=True)
    addresses = [list(frames.addresses[k]) for k in used.tolist()]
    return {
        "r": replica,
        "t": repr(frames.t_s),
        "d": data,
        "s": sizes[rows].astype("<u2").tobytes(),
        "v": local.astype("<u2").tobytes(),
        "a": json.dumps(addresses),
    }


def decode_entry(fields: dict[bytes, bytes]) -> tuple[str, float, list[bytes], list[tuple[str, int]]]:
    """(replica, t_s, frames, each frame's address) of an entry; ValueError when it is not one."""
    try:
        replica = fields[b"r"].decode()
        t_s = float(fields[b"t"])
        data, sizes_raw, veh_raw = fields[b"d"], fields[b"s"], fields[b"v"]
        table = json.loads(fields[b"a"])
    except (KeyError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"not a frames entry: {err}") from err
    if not math.isfinite(t_s) or len(sizes_raw) % 2 or len(sizes_raw) != len(veh_raw) or len(sizes_raw) // 2 > MAX_ENTRY_FRAMES:
        raise ValueError("frames entry: bad time or sizes")
    sizes = np.frombuffer(sizes_raw, dtype="<u2").astype(np.int64)
    veh = np.frombuffer(veh_raw, dtype="<u2").astype(np.int64)
    if int(sizes.sum()) != len(data) or not isinstance(table, list):
        raise ValueError("frames entry: sizes do not add up to its data")
    addresses: list[tuple[str, int]] = []
    for item in table:
        if not (isinstance(item, list) and len(item) == 2 and isinstance(item[0], str) and isinstance(item[1], int) and 0 <= item[1] < 65536):
            raise ValueError("frames entry: bad address")
        addresses.append((item[0], item[1]))
    if veh.size and int(veh.max()) >= len(addresses):
        raise ValueError("frames entry: a frame of no address")
    ends = np.cumsum(sizes).tolist()
    starts = [0, *ends[:-1]]
    frames = [data[a:b] for a, b in zip(starts, ends, strict=True)]
    return replica, t_s, frames, [addresses[k] for k in veh.tolist()]


def frame_sysid(frame: bytes) -> int:
    """The sender's system id of a MAVLink 1 or 2 frame (-1 when it is neither)."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[5]
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[3]
    return -1


class Relay:
    """The bridge's sink (:attr:`Bridge.relay`): accepted frames queued from the receive threads,
    written to their cells' streams by :meth:`run` every FLUSH_S."""

    def __init__(self, client: Client, keys: Keys, cfg: ScaleConfig, cell_for: Callable[[str], Cell | None], counters: IngestCounters) -> None:
        self.client = client
        self.keys = keys
        self.cfg = cfg
        self.cell_for = cell_for
        self.counters = counters
        self._queue: collections.deque[AcceptedFrames] = collections.deque()
        self._lock = threading.Lock()
        self._announced: dict[str, float] = {}  # stream key -> when it was last added to the cells set
        self._expiry_set: dict[str, float] = {}  # stream key -> when its expiry was last put off

    def __call__(self, frames: AcceptedFrames) -> None:
        with self._lock:
            self._queue.append(frames)
            if len(self._queue) > MAX_QUEUED:
                self._queue.popleft()
                self.counters.relay_dropped_batches += 1

    def _take(self) -> list[AcceptedFrames]:
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out

    async def flush(self) -> int:
        """Write what is queued; returns the frames written."""
        batches = self._take()
        if not batches:
            return 0
        keep_ms = int(self.cfg.track_keep_s * 1000)
        min_id = f"{max(int(time.time() * 1000) - keep_ms, 0)}-0"
        ttl_ms = int(self.cfg.state_ttl_s * 1000)
        pipe = self.client.pipeline(transaction=False)
        now = time.monotonic()
        n = 0
        for frames in batches:
            index: dict[Cell | None, int] = {}
            of_vehicle = np.array([index.setdefault(self.cell_for(uid), len(index)) for uid in frames.uids], dtype=np.int64)
            per_frame = of_vehicle[frames.vehicle]
            for k, cell in enumerate(index):
                rows = np.flatnonzero(per_frame == k)
                key = self.keys.stream(cell)
                pipe.xadd(key, encode_entry(self.cfg.replica_id, frames, rows), minid=min_id, approximate=True)
                if now - self._expiry_set.get(key, -math.inf) > EXPIRY_REFRESH_S:  # (not every flush: a command saved)
                    self._expiry_set[key] = now
                    pipe.pexpire(key, ttl_ms)
                if now - self._announced.get(key, -math.inf) > CELLS_REFRESH_S * 5:
                    self._announced[key] = now
                    pipe.sadd(self.keys.cells, key)
                n += int(rows.size)
        try:
            await pipe.execute()
        except REDIS_ERRORS as err:
            self.counters.relay_errors += 1
            self._announced.clear()  # Redis may have lost the cells set: announce again
            self._expiry_set.clear()
            log.debug("relay: %s", err)
            raise
        self.counters.relayed_frames += n
        return n

    async def run(self) -> None:
        """Flush every FLUSH_S until cancelled; while Redis is away, what is queued waits (bounded)."""
        while True:
            try:
                await self.flush()
            except REDIS_ERRORS:
                raise_if_cancelled()
                await asyncio.sleep(0.5)
            except Exception:  # a bug must not end the relay; the traceback is for the log
                raise_if_cancelled()
                log.exception("relay: a flush failed")
                await asyncio.sleep(0.5)
            await asyncio.sleep(FLUSH_S)


class Mirror:
    """Feeds the entries of other replicas in the cell streams it reads (every cell's, or those of its
    cells and their neighbours: ``cells``) into this replica's bridge."""

    def __init__(
        self, client: Client, keys: Keys, cfg: ScaleConfig, bridge: Bridge, counters: IngestCounters, cells: Callable[[], set[Cell]] | None = None
    ) -> None:
        self.client = client
        self.keys = keys
        self.cfg = cfg
        self.bridge = bridge
        self.counters = counters
        self.cells = cells  # the cells whose streams to read (and the lobby's); None: every stream
        self.group = f"mirror:{cfg.replica_id}"
        self._me = cfg.replica_id.encode()
        self._streams: set[str] = {keys.lobby_stream}  # every stream there is, as last refreshed
        self._reading: set[str] = {keys.lobby_stream}  # the streams the last read read
        self._joined: set[str] = set()
        self._caught_up: set[str] = set()  # read to their end since this replica last began to read them
        self._peeked: dict[tuple[str, str], bytes] = {}  # (stream key, vehicle id) -> the last entry :meth:`peek` read for it
        self._refreshed_s = -math.inf

    def reads(self, cell: Cell) -> bool:
        """Whether this replica's bridge is fed from the cell's stream."""
        return self.keys.stream(cell) in self._reading

    def caught_up(self, cell: Cell) -> bool:
        """Whether the bridge holds all Redis keeps of the cell's stream (true of a cell with none)."""
        key = self.keys.stream(cell)
        return key in self._caught_up or (key not in self._streams and self._refreshed_s > -math.inf)

    def _wanted(self) -> set[str]:
        if self.cells is None:
            return set(self._streams)
        return {self.keys.lobby_stream} | (self._streams & {self.keys.stream(c) for c in self.cells()})

    async def _refresh_streams(self) -> None:
        """The cells set read again; the streams in it that expired (nobody wrote them) taken out of it."""
        members = await self.client.smembers(self.keys.cells)
        prefix = f"{self.keys.prefix}:{{cell:"
        keys = sorted(m.decode() for m in members if m.startswith(prefix.encode()))
        pipe = self.client.pipeline(transaction=False)
        for key in keys:
            pipe.exists(key)
        exists = await pipe.execute() if keys else []
        gone = [k for k, e in zip(keys, exists, strict=True) if not e]
        if gone:
            await self.client.srem(self.keys.cells, *gone)
        self._streams = {self.keys.lobby_stream} | {k for k, e in zip(keys, exists, strict=True) if e}
        self._joined &= self._streams
        self._refreshed_s = time.monotonic()

    async def _join(self, key: str) -> None:
        """This replica's group on a stream, from its first retained entry (the stream made if need be,
        then expiring as a stream nobody writes does)."""
        with contextlib.suppress(ResponseError):  # BUSYGROUP: it exists (a restart under the same id)
            await self.client.xgroup_create(key, self.group, id="0", mkstream=True)
        await self.client.pexpire(key, int(self.cfg.state_ttl_s * 1000), nx=True)
        self._joined.add(key)

    async def read_once(self) -> int:
        """One read of every stream; returns the frames applied."""
        if time.monotonic() - self._refreshed_s >= CELLS_REFRESH_S:
            await self._refresh_streams()
        wanted = self._wanted()
        self._caught_up &= wanted
        self._reading = wanted
        for key in wanted - self._joined:
            await self._join(key)
        keys = sorted(wanted)
        pipe = self.client.pipeline(transaction=False)
        for key in keys:
            pipe.xreadgroup(self.group, self.cfg.replica_id, {key: ">"}, count=READ_COUNT)
        replies = await pipe.execute(raise_on_error=False)
        frames: list[bytes] = []
        addrs: list[tuple[str, int]] = []
        acks: dict[str, list[bytes]] = {}
        for key, reply in zip(keys, replies, strict=True):
            if isinstance(reply, ResponseError):  # NOGROUP: the stream expired or Redis restarted
                self._joined.discard(key)
                self._caught_up.discard(key)
                continue
            if isinstance(reply, Exception):
                raise reply
            if sum(len(entries) for _stream, entries in reply or []) < READ_COUNT:
                self._caught_up.add(key)
            for _stream, entries in reply or []:
                for entry_id, fields in entries:
                    acks.setdefault(key, []).append(entry_id)
                    if fields.get(b"r") == self._me:  # its own: applied when it heard them
                        self.counters.mirrored_entries += 1
                        continue
                    try:
                        replica, _t, fr, ad = decode_entry(fields)
                    except ValueError as err:
                        self.counters.bad_entries += 1
                        log.debug("%s %s: %s", key, entry_id, err)
                        continue
                    self.counters.mirrored_entries += 1
                    if replica == self.cfg.replica_id:
                        continue
                    frames += fr
                    addrs += ad
        if acks:
            pipe = self.client.pipeline(transaction=False)
            for key, ids in acks.items():
                pipe.xack(key, self.group, *ids)
            await pipe.execute(raise_on_error=False)
        if frames:
            await asyncio.to_thread(self.bridge.ingest, frames, addrs, None, relay=False)
            self.counters.mirrored_frames += len(frames)
        return len(frames)

    async def peek(self, key: str, uid: str, max_entries: int = 20 * READ_COUNT) -> int:
        """One vehicle's frames in a stream this replica does not read, since the last peek, into the
        bridge (the others' entries only); returns the frames applied. Raises for Redis."""
        parsed = parse_uid(uid)
        if parsed is None:
            return 0
        sysid, _compid, where = parsed
        start = b"(" + self._peeked[key, uid] if (key, uid) in self._peeked else b"-"
        frames: list[bytes] = []
        addrs: list[tuple[str, int]] = []
        read = 0
        while read < max_entries:
            entries = await self.client.xrange(key, min=start, max="+", count=READ_COUNT)
            if not entries:
                break
            read += len(entries)
            start = b"(" + entries[-1][0]
            self._peeked[key, uid] = entries[-1][0]
            for _entry_id, fields in entries:
                if fields.get(b"r") == self._me:
                    continue
                try:
                    _replica, _t, fr, ad = decode_entry(fields)
                except ValueError:
                    self.counters.bad_entries += 1
                    continue
                for f, a in zip(fr, ad, strict=True):
                    if a == where and frame_sysid(f) == sysid:
                        frames.append(f)
                        addrs.append(a)
            if len(entries) < READ_COUNT:
                break
        if len(self._peeked) > 4096:  # a bound: the oldest forgotten (a later peek reads its stream anew)
            self._peeked.pop(next(iter(self._peeked)))
        log.debug("peek of %s in %s: %d entries read, %d of its frames", uid, key, read, len(frames))
        if frames:
            await asyncio.to_thread(self.bridge.ingest, frames, addrs, None, relay=False)
            self.counters.peeked_frames += len(frames)
        return len(frames)

    async def run(self) -> None:
        """Read until cancelled; while Redis is away, try again every half second."""
        while True:
            try:
                got = await self.read_once()
            except REDIS_ERRORS as err:
                raise_if_cancelled()
                self.counters.read_errors += 1
                self._joined.clear()
                log.debug("mirror: %s", err)
                await asyncio.sleep(0.5)
                continue
            except Exception:  # a bug (or a client library's) must not end the mirror; the traceback is for the log
                raise_if_cancelled()
                self.counters.read_errors += 1
                self._joined.clear()
                log.exception("mirror: a read failed")
                await asyncio.sleep(0.5)
                continue
            if not got:
                await asyncio.sleep(READ_S)
