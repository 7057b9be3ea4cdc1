"""The live stream's hub: its clients and the fan-out of one frame per cycle to all of them
(:meth:`StreamHub.publish_cycle`, from any :class:`StreamCycle`: the local live loop's result, or a
picture merged from elsewhere), or idle ticks with empty lists while nothing feeds it
(:meth:`StreamHub.run_idle`). The frames are built by :mod:`service.stream.frames`, a client's
message from a frame by :mod:`service.stream.views`.

Each client is sent what changed since the picture it last received (its ``have``): a new client
starts from nothing (a full frame), a client that skipped frames gets the difference from the last
one it was actually sent, so every client converges to the current picture of its view.

Slow clients: each :class:`StreamClient` holds at most one pending frame (latest wins: a newer frame
replaces an unsent one and counts as ``skipped``) and a short bounded queue of control messages, so a
client that does not read costs the hub one frame reference (and the picture it last received)
whatever it falls behind by. The route (:mod:`service.routers.stream`) sends with a timeout and drops
a client whose send times out.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

from service.conflicts.alerts import AlertLevel
from service.live.conflicts import LiveConflict
from service.live.forecasts import LiveSnapshot
from service.live.plans import PlanStore
from service.schemas.stream import StreamFilter
from service.stream.encode import dumps
from service.stream.frames import FrameBuilder, StreamFrame
from service.stream.views import Picture, message_for
from service.utm.conformance import ConformanceStatus
from sim.frames import GeoReference
from trajcast.errors import UnavailableError

CONTROL_QUEUE = 16  # control messages (hello, errors, acknowledgements) a client may have unsent


class StreamCycle(Protocol):
    """What the hub streams from a cycle (a :class:`service.live.cycle.CycleResult` is one): its
    snapshot (vehicles, forecasts, errors), its alerts at their reported level, its conformance."""

    @property
    def snapshot(self) -> LiveSnapshot: ...

    @property
    def conformance(self) -> Mapping[str, ConformanceStatus]: ...

    def alerts(self) -> list[tuple[LiveConflict, AlertLevel]]: ...


class HubFullError(UnavailableError):
    """The hub has as many clients as it may have (the route closes with 1013, try again later)."""


class StreamClient:
    """One connection's state in the hub: its view (``filter``), the picture it was last sent, at most
    one pending frame, a few control messages."""

    def __init__(self, cid: int, flt: StreamFilter, peer: str = "") -> None:
        self.id = cid
        self.filter = flt
        self.have: Picture | None = None  # what the last frame message sent brought it to (None: nothing yet)
        self.peer = peer
        self.skipped = 0  # frames replaced before they were sent (cumulative)
        self.sent = 0  # messages the connection took (the route counts them)
        self.closed = False
        self._pending: StreamFrame | None = None
        self._control: deque[str] = deque(maxlen=CONTROL_QUEUE)
        self._wake = asyncio.Event()

    @property
    def pending_snapshots(self) -> int:
        """Frames waiting to be sent: 0 or 1, by construction."""
        return 0 if self._pending is None else 1

    @property
    def pending_control(self) -> int:
        return len(self._control)

    def offer(self, frame: StreamFrame) -> None:
        """A new frame: it replaces an unsent one (latest wins), which counts as skipped."""
        if self._pending is not None:
            self.skipped += 1
        self._pending = frame
        self._wake.set()

    def say(self, message: Mapping[str, Any]) -> None:
        """A control message (sent before any pending snapshot; the oldest is lost past CONTROL_QUEUE)."""
        self._control.append(dumps(message))
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    async def next_message(self) -> str | None:
        """The next message to send (control messages first); None once the client is closed."""
        while True:
            if self.closed:
                return None
            if self._control:
                return self._control.popleft()
            frame = self._pending
            if frame is not None:
                self._pending = None
                text, self.have = message_for(frame, self.filter, self.have, self.skipped)
                return text
            self._wake.clear()
            await self._wake.wait()


class StreamHub:
    """Stream clients, and one frame per live cycle handed to every one of them.

    :meth:`build` (worker thread or loop) and the rest (event loop) are not called concurrently with
    themselves.
    """

    def __init__(
        self,
        max_clients: int = 100,
        *,
        send_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        on_clients: Callable[[int], None] | None = None,
    ) -> None:
        if max_clients < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        if not (math.isfinite(send_timeout_s) and send_timeout_s > 0):
            raise ValueError(f"send_timeout_s must be finite and > 0, got {send_timeout_s}")
        self.max_clients = max_clients
        self.send_timeout_s = send_timeout_s
        self.clock = clock
        self._on_clients = on_clients
        self._clients: dict[int, StreamClient] = {}
        self._next_id = 1
        self.frames = FrameBuilder(clock)
        self.latest: StreamFrame | None = None
        self.closed = False
        self.fed = False  # a cycle was published: the idle ticks stop
        self.dropped = 0  # clients dropped for a send timeout

    @property
    def seq(self) -> int:
        """Frames built so far (the ``seq`` of the latest)."""
        return self.frames.seq

    def track(self, uid: str) -> list[tuple[float, float, float, float]]:
        """A vehicle's kept track points, (t_s, x, y, z), oldest first."""
        return self.frames.track(uid)

    # clients

    @property
    def clients(self) -> tuple[StreamClient, ...]:
        return tuple(self._clients.values())

    def register(self, flt: StreamFilter, peer: str = "") -> StreamClient:
        """A new client; it gets the latest frame at once. Raises HubFullError at max_clients."""
        if self.closed:
            raise HubFullError("the stream is shutting down")
        if len(self._clients) >= self.max_clients:
            raise HubFullError(f"too many stream clients ({self.max_clients}); try again later")
        client = StreamClient(self._next_id, flt, peer)
        self._next_id += 1
        self._clients[client.id] = client
        if self.latest is not None:
            client.offer(self.latest)
        self._count_changed()
        return client

    def unregister(self, client: StreamClient) -> None:
        if self._clients.pop(client.id, None) is not None:
            client.close()
            self._count_changed()

    def _count_changed(self) -> None:
        if self._on_clients is not None:
            self._on_clients(len(self._clients))

    # frames

    def build(
        self,
        snap: LiveSnapshot,
        alerts: Sequence[tuple[LiveConflict, AlertLevel]] = (),
        plans: PlanStore | None = None,
        reference: GeoReference | tuple[float, float, float] | None = None,
        *,
        force: bool = False,
        conformance: Mapping[str, ConformanceStatus] | None = None,
    ) -> StreamFrame | None:
        """One cycle's frame. The tracks are updated whether or not anyone listens; the messages are
        only built when there are clients (or ``force``), otherwise None. The messages of the clients
        as they are now are built here (in the caller's thread, before the frame is published); a
        client whose state changes meanwhile gets its own on the event loop."""
        frame = self.frames.build(snap, alerts, plans, reference, serialise=force or bool(self._clients), conformance=conformance)
        if frame is not None:
            for c in list(self._clients.values()):
                message_for(frame, c.filter, c.have, c.skipped + c.pending_snapshots)  # a pending frame will be skipped
        return frame

    def publish(self, frame: StreamFrame | None) -> None:
        """Hand a frame to every client (event loop); None (nobody listened at build time) forgets the last."""
        self.latest = frame
        if frame is None:
            return
        for client in self._clients.values():
            client.offer(frame)

    async def publish_cycle(self, result: StreamCycle, plans: PlanStore | None, reference: GeoReference | tuple[float, float, float] | None) -> None:
        """After a cycle (the live loop's, or one from elsewhere): build its frame (its forecasts, its
        alerts at their reported level) in a worker thread, then publish it."""
        self.fed = True
        self.publish(await asyncio.to_thread(self.build, result.snapshot, result.alerts(), plans, reference, conformance=result.conformance))

    async def run_idle(self, period_s: float, reference: tuple[float, float, float] | None = None) -> None:
        """While no cycle was published: an empty frame every period_s, so that clients see the stream
        is alive. Once cycles come (from anywhere) the ticks stop: an empty frame would remove every vehicle."""
        loop = asyncio.get_running_loop()
        while not self.closed:
            started = loop.time()
            if not self.fed:
                self.publish(self.build(LiveSnapshot(t_s=self.clock()), (), None, reference))
            await asyncio.sleep(max(0.0, period_s - (loop.time() - started)))

    def close(self) -> None:
        """Shutdown: no new clients; every sender ends (its route closes the socket)."""
        self.closed = True
        for client in list(self._clients.values()):
            client.close()
