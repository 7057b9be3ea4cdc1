"""The vehicles a bridge tracks, and where their state lives in the track store.

One :class:`Track` per vehicle: a (source address, sysid, compid), found by its key (the decoder's
``source << 16 | sysid << 8 | compid``) or its uid (``SYSID:COMPID@HOST:PORT``). Each owns one slot
of the :class:`~service.bridge.tracks.TrackStore`; the slots in use are kept dense
(:meth:`TrackTable.compact`) so that the store shrinks, and its memory goes back to the system,
once vehicles are dropped. A (sysid, compid) heard from a second address is a second vehicle; the
table counts how many tracks each has, which is how such conflicts are seen.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.tracks import REJECT_REASONS, TrackStore

log = logging.getLogger(__name__)

MIN_STORE_SLOTS = 64  # the track store never shrinks below this


def vehicle_uid(sysid: int, compid: int, address: tuple[str, int]) -> str:
    """A vehicle's id: ``SYSID:COMPID@HOST:PORT`` (what it sends as, and where from)."""
    return f"{sysid}:{compid}@{address[0]}:{address[1]}"


def parse_uid(uid: str) -> tuple[int, int, tuple[str, int]] | None:
    """(sysid, compid, address) of a :func:`vehicle_uid`; None when ``uid`` is not one."""
    ids, at, address = uid.partition("@")
    sysid, _, compid = ids.partition(":")
    host, _, port = address.rpartition(":")
    if not (at and host and sysid.isdigit() and compid.isdigit() and port.isdigit()):
        return None
    return int(sysid), int(compid), (host, int(port))


@dataclass
class Track:
    """One tracked vehicle: who it is, its store slot, and the bridge's bookkeeping of it."""

    slot: int
    source: int
    sysid: int
    compid: int
    address: tuple[str, int]
    sock_index: int  # the socket it was first heard on (requests go out from it); -1: from ingest()
    recorded_t_s: float = -math.inf
    stream_requests: int = 0  # SET_MESSAGE_INTERVAL rounds sent
    version_requests: int = 0  # REQUEST_MESSAGE(AUTOPILOT_VERSION) sent
    next_request_s: float = -math.inf
    rejected_log_s: float = -math.inf  # when its rejections were last logged

    @property
    def uid(self) -> str:
        return vehicle_uid(self.sysid, self.compid, self.address)


class TrackTable:
    """The tracks by key and by uid, over a store whose slots 0..len-1 they hold (after compact).
    Not thread-safe: the bridge holds its lock around every call."""

    def __init__(self, store: TrackStore) -> None:
        self.store = store
        self.by_key: dict[int, Track] = {}  # vehicle key -> track
        self._by_uid: dict[str, Track] = {}
        self._systems: dict[tuple[int, int], int] = {}  # (sysid, compid) -> tracks with it
        self._next_slot = 0  # slots 0.._next_slot-1 are in use (compact keeps them dense)

    def __len__(self) -> int:
        return len(self.by_key)

    @property
    def slots_used(self) -> int:
        """Slots 0..slots_used-1 may hold a track (all of them do after compact)."""
        return self._next_slot

    def find(self, uid: str) -> Track | None:
        return self._by_uid.get(uid)

    def heard_elsewhere(self, sysid: int, compid: int) -> bool:
        """Whether a track with this (sysid, compid) exists already (from another address)."""
        return bool(self._systems.get((sysid, compid), 0))

    def add(self, key: int, address: tuple[str, int], sock_index: int, now_s: float) -> Track:
        """A track for vehicle ``key`` in the next free slot (reset for it)."""
        source, sysid, compid = key >> 16, (key >> 8) & 0xFF, key & 0xFF
        slot = self._next_slot
        self._next_slot += 1
        self.store.reset_slot(slot, now_s)
        track = Track(slot, source, sysid, compid, address, sock_index)
        self.by_key[key] = track
        self._by_uid[track.uid] = track
        self._systems[(sysid, compid)] = self._systems.get((sysid, compid), 0) + 1
        return track

    def remove(self, key: int) -> Track:
        """Forget vehicle ``key``; its slot is a hole until :meth:`compact`."""
        track = self.by_key.pop(key)
        self._by_uid.pop(track.uid, None)
        system = (track.sysid, track.compid)
        left = self._systems.get(system, 1) - 1
        if left > 0:
            self._systems[system] = left
        else:
            self._systems.pop(system, None)
        return track

    def rejected_by_uid(self) -> dict[str, dict[str, int]]:
        """The tracks that had messages rejected: uid -> {RejectReason value: count} (one array read)."""
        tracks = list(self.by_key.values())
        if not tracks:
            return {}
        slots = np.fromiter((t.slot for t in tracks), np.int64, len(tracks))
        counts = self.store.rejected[slots]
        return {tracks[k].uid: _reasons(counts[k]) for k in np.flatnonzero(counts.any(axis=1)).tolist()}

    def unreported_rejections(self, now_s: float, period_s: float, max_lines: int) -> tuple[list[tuple[str, dict[str, int]]], int]:
        """The rejections of each track since they were last reported, for tracks last reported at
        least period_s ago: (uid, {RejectReason value: count}) for max_lines tracks at most (now
        marked reported), and how many more tracks had some."""
        lines: list[tuple[str, dict[str, int]]] = []
        more = 0
        n = self._next_slot
        store = self.store
        fresh = store.rejected[:n] - store.rejected_logged[:n]
        rows = np.flatnonzero(fresh.any(axis=1))
        if rows.size:
            by_slot = {t.slot: t for t in self.by_key.values()}
            for s in rows.tolist():
                track = by_slot.get(s)
                if track is None or now_s - track.rejected_log_s < period_s:
                    continue
                if len(lines) >= max_lines:
                    more += 1
                    continue
                lines.append((track.uid, _reasons(fresh[s])))
                track.rejected_log_s = now_s
                store.rejected_logged[s] = store.rejected[s]
        return lines, more

    def compact(self) -> list[tuple[int, int]]:
        """Move the tracks in the highest slots into the holes removed ones left, so that slots
        0..n-1 are in use, then shrink the store when under a quarter of it is used (to the next
        power of two, at least MIN_STORE_SLOTS). Returns the moves, (from slot, to slot)."""
        n = len(self.by_key)
        used = {t.slot for t in self.by_key.values()}
        holes = [s for s in range(n) if s not in used]
        movers = sorted((t for t in self.by_key.values() if t.slot >= n), key=lambda t: t.slot)
        moves = []
        for track, dst in zip(movers, holes, strict=True):
            self.store.move(track.slot, dst)
            moves.append((track.slot, dst))
            track.slot = dst
        self._next_slot = n
        capacity = self.store.capacity
        if capacity > MIN_STORE_SLOTS and n < capacity // 4:
            self.store.resize(max(MIN_STORE_SLOTS, 1 << max(n - 1, 0).bit_length()))
            _release_free_memory()
            log.debug("track store shrunk from %d to %d slots (%d vehicles)", capacity, self.store.capacity, n)
        return moves


def _reasons(counts: NDArray[np.int64]) -> dict[str, int]:
    """{RejectReason value: count} of the reasons counted (a row of the store's rejected counts)."""
    return {REJECT_REASONS[r].value: int(c) for r, c in enumerate(counts.tolist()) if c}


def _release_free_memory() -> None:
    """Give freed heap memory back to the system (glibc's malloc_trim). Large arrays are mapped and
    unmapped on their own, but glibc raises its mapping threshold after each such free (up to 32 MiB),
    so a store that grew in steps holds some of its arrays in the heap, which only trimming returns."""
    global _malloc_trim  # noqa: PLW0603 - looked up once
    if _malloc_trim is None:
        try:
            _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim: Any = None
