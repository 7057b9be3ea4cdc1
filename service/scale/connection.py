"""The Redis client of a replica: plain Redis (``redis://``, ``rediss://``, ``unix://``) or a Redis
Cluster, with the password and TLS files of the settings, every command bounded by a timeout. redis-py's
asyncio client does the protocol (with hiredis's parser when installed)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from typing import Any

import redis.asyncio as aioredis
from redis.asyncio.cluster import RedisCluster
from redis.exceptions import RedisClusterException, RedisError

from service.scale.config import ScaleConfig
from trajcast.errors import UnavailableError

log = logging.getLogger(__name__)

Client = aioredis.Redis | RedisCluster
# what a Redis call can raise when Redis is away or refuses: redis-py's errors (its cluster errors are
# not RedisErrors), and the socket's
REDIS_ERRORS: tuple[type[BaseException], ...] = (RedisError, RedisClusterException, OSError)


class RedisUnavailableError(UnavailableError):
    """Redis cannot be reached or answered with an error; the same request may succeed later (503)."""

    retry_after_s = 2


def client_options(cfg: ScaleConfig) -> dict[str, Any]:
    """What redis-py is given besides the URL."""
    opts: dict[str, Any] = {
        "socket_timeout": cfg.timeout_s,
        "socket_connect_timeout": cfg.timeout_s,
        "health_check_interval": 5,
        "client_name": f"trajcast-{cfg.replica_id}",
    }
    if cfg.username is not None:
        opts["username"] = cfg.username
    if cfg.password is not None:
        opts["password"] = cfg.password
    if cfg.tls:
        opts["ssl_cert_reqs"] = "required"
        if cfg.tls_ca_file is not None:
            opts["ssl_ca_certs"] = str(cfg.tls_ca_file)
        if cfg.tls_cert_file is not None and cfg.tls_key_file is not None:
            opts["ssl_certfile"] = str(cfg.tls_cert_file)
            opts["ssl_keyfile"] = str(cfg.tls_key_file)
    return opts


def make_client(cfg: ScaleConfig) -> Client:
    """A client for the configured Redis (nothing is sent until it is used)."""
    opts = client_options(cfg)
    if cfg.cluster:
        opts.pop("health_check_interval")
        return RedisCluster.from_url(cfg.url, **opts)
    return aioredis.Redis.from_url(cfg.url, **opts)


async def check_reachable(client: Client, cfg: ScaleConfig) -> None:
    """PING once; RedisUnavailableError naming the (redacted) URL and Redis's reason."""
    try:
        await client.ping()
    except REDIS_ERRORS as err:
        raise RedisUnavailableError(f"redis_url: cannot use Redis at {cfg.redacted_url}: {err}") from err


async def subscriber(client: Client, cfg: ScaleConfig) -> aioredis.Redis:
    """A client for SUBSCRIBE: a Redis Cluster's asyncio client has no pub/sub, but a message
    published on any node reaches the subscribers of every node, so one node's own client does.
    Close it after use when it is not ``client``."""
    if not isinstance(client, RedisCluster):
        return client
    await client.initialize()
    node = client.get_default_node()
    return aioredis.Redis(host=node.host, port=node.port, ssl=cfg.tls, **client_options(cfg))


async def publish(client: Client, channel: str, message: str | bytes) -> int:
    """PUBLISH through either client: a Redis Cluster's asyncio client has no publish method, and a
    message published on any node reaches every node's subscribers."""
    if isinstance(client, RedisCluster):
        return int(await client.execute_command("PUBLISH", channel, message, target_nodes=RedisCluster.RANDOM))
    return int(await client.publish(channel, message))


async def close_subscription(client: Client, sub: aioredis.Redis, pubsub: Any) -> None:
    """Close what :func:`subscriber` gave for a subscription (its own client too, when it made one),
    whatever state Redis is in."""
    with contextlib.suppress(*REDIS_ERRORS):
        await pubsub.aclose()
    if sub is not client:
        with contextlib.suppress(*REDIS_ERRORS):
            await sub.aclose()


async def listen_channel(
    client: Client, cfg: ScaleConfig, channel: str, handle: Callable[[bytes], Awaitable[None]], what: str, subscribed: Callable[[bool], None] | None = None
) -> None:
    """Every message on ``channel`` to ``handle``, until cancelled. While Redis is away it subscribes
    again every second; ``subscribed`` is told when the subscription holds and when it is lost (what
    came meanwhile is missed: the callers read the state itself then). ``what`` names it in the log."""
    while True:
        try:
            sub = await subscriber(client, cfg)
        except REDIS_ERRORS as err:
            raise_if_cancelled()
            log.debug("%s: %s", what, err)
            await asyncio.sleep(1.0)
            continue
        pubsub = sub.pubsub()
        try:
            await pubsub.subscribe(channel)
            if subscribed is not None:
                subscribed(True)
            while True:
                msg = await pubsub.get_message(ignore_subscribe_messages=True, timeout=1.0)
                if msg is not None:
                    data = msg.get("data")
                    await handle(data if isinstance(data, bytes) else str(data).encode())
        except REDIS_ERRORS as err:
            raise_if_cancelled()
            log.debug("%s: %s", what, err)
            await asyncio.sleep(1.0)
        except Exception:  # a bug must not end the listener; the traceback is for the log
            raise_if_cancelled()
            log.exception("%s: the listener failed; subscribing again in 1 s", what)
            await asyncio.sleep(1.0)
        finally:
            if subscribed is not None:
                subscribed(False)
            await close_subscription(client, sub, pubsub)


def raise_if_cancelled() -> None:
    """In a retry loop's error handler: raise CancelledError when the task is being cancelled. A client
    library may turn a cancellation into one of its own errors (redis-py's cluster client can), which
    the loop would otherwise retry for ever, and shutdown would wait on it."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError
