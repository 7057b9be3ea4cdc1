"""Which model version serves, across replicas: ``active.json`` on the registry volume that every
replica shares, written by any of them and announced over Redis pub/sub so that all serve the same.

- :class:`SharedActiveVersions` is the engine's :class:`~service.forecast.ActiveVersions` of a
  replica: each write (an activation, a fine-tune job's pin) takes an exclusive ``flock`` on
  ``active.json.lock`` beside it, re-reads the file, applies its change and writes (so two replicas
  activating two types at once both stand), then publishes the entries on :attr:`Keys.models`.
- :func:`listen_activations` runs in every replica: on each announcement it re-reads the file, loads
  the newly active models (off the event loop) and forgets the cached ones no longer served. Pub/sub
  keeps nothing for a subscriber that was away, so the file is re-read on every (re)subscription and
  every :data:`RECHECK_S` without a message too: an announcement lost in a Redis restart is late by
  at most that, never lost.

The registry's own writes are atomic and durable (:mod:`models.registry`); a version saved on one
replica is seen by the others at their next listing, since the registry reads the directory.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from service.forecast import ActiveVersions, ForecastEngine
from service.scale.config import ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, close_subscription, publish, raise_if_cancelled, subscriber
from service.scale.keys import Keys
from trajcast.errors import RegistryStorageError, TrajcastError

try:  # POSIX; without it (Windows) writes of two replicas are not serialised
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

RECHECK_S = 5.0  # re-read active.json this often when no announcement came
RETRY_S = 1.0  # wait before subscribing again after Redis failed


Announce = Callable[[dict[str, int]], None]


class SharedActiveVersions(ActiveVersions):
    """``active.json`` written by several processes: see the module's docstring. ``announce`` is
    called with the entries after each write (from any thread)."""

    def __init__(self, path: Path, announce: Announce) -> None:
        super().__init__(path)
        self._announce = announce

    @property
    def lock_path(self) -> Path:
        assert self.path is not None
        return self.path.with_name(self.path.name + ".lock")

    @contextlib.contextmanager
    def _file_lock(self) -> Iterator[None]:
        if fcntl is None:
            yield
            return
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise RegistryStorageError(f"cannot open lock file {self.lock_path}: {err.strerror or err}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # a write of another replica takes milliseconds
            yield
        finally:
            os.close(fd)  # releases the flock

    def reload(self) -> tuple[dict[str, int], dict[str, int]]:
        """Re-read the file (another replica may have written it): the entries before and after. A
        file unusable now is handled as at start (a warning; the last good copy serves)."""
        assert self.path is not None
        with self._lock:
            before = dict(self._active)
            self.warnings = []
            self._load(self.path)
            return before, dict(self._active)

    def set(self, vehicle_type: str, version: int) -> None:
        with self._file_lock():
            self.reload()
            super().set(vehicle_type, version)
        self._announce(self.as_dict())

    def pin(self, vehicle_type: str, version: int) -> bool:
        with self._file_lock():
            self.reload()
            wrote = super().pin(vehicle_type, version)
        if wrote:
            self._announce(self.as_dict())
        return wrote


def announcer(client: Client, keys: Keys, replica_id: str, loop: asyncio.AbstractEventLoop) -> Announce:
    """An :data:`Announce` that publishes on ``loop`` (callable from any thread, it does not wait);
    a failed publish is logged: the other replicas then see the change at their next re-read."""

    def announce(active: dict[str, int]) -> None:
        payload = json.dumps({"replica": replica_id, "active": active}, sort_keys=True)
        future = asyncio.run_coroutine_threadsafe(publish(client, keys.models, payload), loop)

        def done(f: object) -> None:
            err = future.exception()
            if err is not None:
                log.warning("cannot announce the active versions on Redis (the other replicas re-read them within %g s): %s", RECHECK_S, err)

        future.add_done_callback(done)

    return announce


async def refresh(engine: ForecastEngine) -> list[str]:
    """Re-read the active versions; load each newly active model, forget the one it replaces. The
    specs now served that changed."""
    active = engine.active
    if not isinstance(active, SharedActiveVersions):
        return []
    before, after = await asyncio.to_thread(active.reload)
    changed = [f"{t}@{v}" for t, v in sorted(after.items()) if before.get(t) != v]
    for spec in changed:
        try:
            await asyncio.to_thread(engine.model, spec)  # before it is asked for, off the loop
        except TrajcastError as err:  # the forecast asking for it answers the 404 then
            log.warning("active version %s cannot be loaded: %s", spec, err)
    for t, v in before.items():
        if after.get(t) != v and engine.forget(f"{t}@{v}"):
            log.info("forgot cached model %s@%d: no longer active", t, v)
    if changed:
        log.info("active versions changed by another replica: %s", ", ".join(changed))
    return changed


async def listen_activations(engine: ForecastEngine, client: Client, keys: Keys, cfg: ScaleConfig, recheck_s: float = RECHECK_S) -> None:
    """Follow the announcements on :attr:`Keys.models` until cancelled (see the module's docstring);
    Redis failures are logged and the subscription is made again."""
    while True:
        sub = await subscriber(client, cfg)
        pubsub = sub.pubsub(ignore_subscribe_messages=True)
        try:
            await pubsub.subscribe(keys.models)
            await refresh(engine)  # what was announced while this replica was not listening
            while True:
                await pubsub.get_message(timeout=recheck_s)  # an announcement, or the periodic re-read
                await refresh(engine)
        except REDIS_ERRORS as err:
            raise_if_cancelled()
            log.warning("activation announcements: Redis failed (%s); subscribing again in %g s", err, RETRY_S)
        except Exception:  # a bug must not end the listener; the traceback is for the log
            raise_if_cancelled()
            log.exception("activation announcements: listener failed; subscribing again in %g s", RETRY_S)
        finally:
            await close_subscription(client, sub, pubsub)
        await asyncio.sleep(RETRY_S)
