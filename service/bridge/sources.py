"""The source addresses a bridge hears from, and what each may cost.

A source is one (ip, port) datagrams come from; a router forwarding a fleet is one source. Each has
an index (the decoder tags every message with it), the socket it was first heard on, its count of
tracked vehicles, the time of its last datagram and a message-rate budget: a token bucket, charged
for a whole batch in one compiled pass (:func:`service.bridge.tracks.charge_tokens`). Sources are
bounded in number; one with no vehicle left and silent long enough is forgotten, and its index is
reused only :data:`SOURCE_REUSE_AFTER_S` later.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
from numpy.typing import NDArray

from service.bridge.decode import META_SOURCE
from service.bridge.tracks import charge_tokens

SOURCE_REUSE_AFTER_S = 10.0  # a forgotten source address's index is reused only this much later (wall clock)


class SourceTable:
    """Source addresses by index, with per-index arrays. Not thread-safe: the bridge holds its lock
    around every call; :attr:`index` alone is read without it (one dict lookup per datagram)."""

    def __init__(self, max_sources: int, rate_msg_s: float, burst_msgs: float, capacity: int = 64) -> None:
        self.max_sources = max_sources
        self.rate_msg_s = rate_msg_s
        self.burst_msgs = burst_msgs
        self.index: dict[tuple[str, int], int] = {}  # address -> source index
        # source index -> (address, socket index; -1: ingest()), None once forgotten
        self._entries: list[tuple[tuple[str, int], int] | None] = []
        self._free: deque[tuple[float, int]] = deque()  # (wall time forgotten, index) of forgotten sources
        self.vehicles = np.zeros(capacity, dtype=np.int64)  # per source index: its tracked vehicles
        self.last_s = np.full(capacity, -math.inf)  # per source index: its last datagram (service clock)
        self._tokens = np.zeros(capacity)  # per source index: the rate budget left, messages
        self._tokens_t = np.full(capacity, -math.inf)  # when it was last topped up (-inf: full)
        self._allowed = np.zeros(capacity, dtype=np.int64)  # per source index: what the last charge let through

    def __len__(self) -> int:
        return len(self.index)

    def entry(self, src: int) -> tuple[tuple[str, int], int] | None:
        """Source src's (address, socket index), or None once it was forgotten."""
        return self._entries[src]

    def add(self, addr: tuple[str, int], sock_index: int) -> int:
        """The index of a source address, a new one if need be; -1 while max_sources are known. The
        index of a forgotten one is reused only SOURCE_REUSE_AFTER_S later, so that a batch a
        receiver read just before is not attributed to another address."""
        src = self.index.get(addr)
        if src is not None:
            return src
        if len(self.index) >= self.max_sources:
            return -1
        if self._free and time.monotonic() - self._free[0][0] >= SOURCE_REUSE_AFTER_S:
            src = self._free.popleft()[1]
            self._entries[src] = (addr, sock_index)
        else:
            src = len(self._entries)
            self._entries.append((addr, sock_index))
            if src >= self.vehicles.size:
                self._grow(2 * self.vehicles.size)
        self.vehicles[src] = 0
        self.last_s[src] = math.nan  # not heard yet: forget_idle starts its idle time when it first sees it
        self._tokens[src], self._tokens_t[src] = 0.0, -math.inf  # a full bucket
        self.index[addr] = src
        return src

    def _grow(self, n: int) -> None:
        old = self.vehicles.size

        def bigger(a: NDArray, fill: float) -> NDArray:
            out = np.full(n, fill, dtype=a.dtype)
            out[:old] = a
            return out

        self.vehicles = bigger(self.vehicles, 0)
        self.last_s = bigger(self.last_s, -math.inf)
        self._tokens = bigger(self._tokens, 0.0)
        self._tokens_t = bigger(self._tokens_t, -math.inf)
        self._allowed = bigger(self._allowed, 0)

    def charge(self, meta: NDArray[np.int64], uniq: NDArray[np.int64], per_key: NDArray[np.int64], now_s: float) -> NDArray[np.bool_] | None:
        """Charge each source's token bucket for its messages in this batch (one compiled pass over
        the sorted vehicle keys ``uniq``, ``per_key`` messages each). None when every source is
        within budget; else the mask of the messages kept: each source's first ones, as many as its
        budget allows."""
        allowed = self._allowed
        if not charge_tokens(uniq >> 16, per_key, self._tokens, self._tokens_t, now_s, self.rate_msg_s, self.burst_msgs, allowed):
            return None
        src = meta[:, META_SOURCE]
        order = np.argsort(src, kind="stable")  # each source's messages in arrival order
        _srcs, first, wanted = np.unique(src[order], return_index=True, return_counts=True)
        rank = np.empty(src.size, dtype=np.int64)
        rank[order] = np.arange(src.size) - np.repeat(first, wanted)
        keep: NDArray[np.bool_] = rank < allowed[src]
        return keep

    def forget_idle(self, now_s: float, idle_s: float) -> int:
        """Forget the sources with no vehicle left and no datagram for more than idle_s; how many."""
        forgotten = 0
        for addr, src in list(self.index.items()):
            if math.isnan(self.last_s[src]):  # added, its first datagram not applied yet (a receiver or ingest is about to)
                self.last_s[src] = now_s
                continue
            if self.vehicles[src] == 0 and now_s - self.last_s[src] > idle_s:
                del self.index[addr]
                self._entries[src] = None
                self._free.append((time.monotonic(), src))
                forgotten += 1
        return forgotten
