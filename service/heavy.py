"""Heavy request work (conflict detection) off the event loop, bounded in time and in concurrency.

:meth:`HeavyWork.run` runs a function in one of ``max_concurrent`` worker threads of its own (not the
default executor, which the live cycle uses). A request waits at most ``timeout_s`` for it:
then :class:`WorkTimeoutError` (HTTP 503 with Retry-After) while the thread finishes in the
background, still holding its slot, so that timed-out work cannot pile threads up; with every slot
taken, :class:`BusyError` at once (503 too).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
from collections.abc import Callable
from typing import TypeVar

from trajcast.errors import UnavailableError

log = logging.getLogger(__name__)

T = TypeVar("T")


class BusyError(UnavailableError):
    """Every slot for heavy work is taken (HTTP 503, Retry-After)."""


class WorkTimeoutError(UnavailableError):
    """The work did not finish within the timeout (HTTP 503, Retry-After); it finishes in the background."""


class HeavyWork:
    def __init__(self, max_concurrent: int = 2, timeout_s: float = 10.0) -> None:
        if max_concurrent < 1:
            raise ValueError(f"max_concurrent must be >= 1, got {max_concurrent}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.max_concurrent = max_concurrent
        self.timeout_s = timeout_s
        self._slots = threading.BoundedSemaphore(max_concurrent)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max_concurrent, thread_name_prefix="heavy")
        self.timeouts = 0
        self.busy = 0

    async def run(self, fn: Callable[[], T], what: str = "the work") -> T:
        if not self._slots.acquire(blocking=False):
            self.busy += 1
            raise BusyError(f"{self.max_concurrent} heavy requests are running; try again shortly")

        def work() -> T:
            try:
                return fn()
            finally:
                self._slots.release()

        try:
            fut = asyncio.wrap_future(self._pool.submit(work))
        except BaseException:
            self._slots.release()
            raise
        try:
            return await asyncio.wait_for(asyncio.shield(fut), self.timeout_s)
        except TimeoutError:
            self.timeouts += 1
            log.warning("%s did not finish within %g s; it goes on in the background", what, self.timeout_s)
            raise WorkTimeoutError(f"{what} did not finish within {self.timeout_s:g} s; try again later or send less") from None

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
