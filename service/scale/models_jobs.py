"""Models and fine-tune jobs shared by the replicas of a Redis deployment: the one call the app's
lifespan makes for them (:func:`start_shared_models`)."""

from __future__ import annotations

import asyncio
import logging
from typing import TYPE_CHECKING

from service.scale.activation import SharedActiveVersions, announcer, listen_activations
from service.scale.config import ScaleConfig
from service.scale.connection import Client
from service.scale.jobs import LEASE_S, SharedJobManager, clean_stale_uploads
from service.scale.keys import Keys

if TYPE_CHECKING:
    from service.state import Services

log = logging.getLogger(__name__)

ACTIVE_NAME = "active.json"


async def start_shared_models(services: Services, client: Client, keys: Keys, cfg: ScaleConfig, lease_s: float = LEASE_S) -> list[asyncio.Task[None]]:
    """Share models and fine-tune jobs with the other replicas; call it from the lifespan in Redis
    mode, once ``services`` is built (engine, jobs) and Redis is reachable, before the app serves.

    - ``services.engine.active`` becomes a :class:`~service.scale.activation.SharedActiveVersions`
      on the same ``active.json`` (writes locked across replicas and announced on Redis);
    - ``services.jobs`` is shut down (the embedded manager: it has run nothing yet) and replaced by a
      :class:`~service.scale.jobs.SharedJobManager` (records in Redis, jobs on a Redis Stream);
    - stale job data folders on the shared registry volume are removed.

    Returns the tasks to cancel (and await) at shutdown, before ``services.jobs.shutdown()``: the
    listener of activations and this replica's job worker (cancelling it hands a running job back
    to the queue). The registry (``TRAJCAST_REGISTRY``) must be the
    directory every replica shares. ``lease_s``: how long a dead replica's running job waits before
    another replica runs it again (:data:`service.scale.jobs.LEASE_S`)."""
    engine = services.engine
    path = engine.active.path or engine.registry.root / ACTIVE_NAME
    engine.active = SharedActiveVersions(path, announcer(client, keys, cfg.replica_id, asyncio.get_running_loop()))
    services.jobs.shutdown()
    manager = SharedJobManager(engine, client, keys, cfg, preset=services.settings.finetune_preset, lease_s=lease_s)
    services.jobs = manager
    await asyncio.to_thread(clean_stale_uploads, engine.registry.root)
    return [
        asyncio.create_task(listen_activations(engine, client, keys, cfg), name="model-activations"),
        asyncio.create_task(manager.run_worker(), name="finetune-worker"),
    ]
