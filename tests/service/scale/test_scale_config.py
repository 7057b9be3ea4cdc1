"""The scale-out settings: checked at start-up, the setting named; the client reaches a real
redis-server, with its password, and refuses a wrong one with a clear error."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from service.scale.cells import Cell
from service.scale.config import ScaleConfig, ScaleSettingError, check_scale_config
from service.scale.connection import RedisUnavailableError, check_reachable, make_client
from service.scale.keys import Keys
from service.settings import load_settings
from tests.conftest import RedisServer
from trajcast.errors import ConfigError

BASE = {"auth": False, "mavlink": ["udpin:127.0.0.1:14550"], "reference": (47.0, 8.0, 400.0)}


def test_default_is_one_process() -> None:
    s = load_settings(auth=False)
    assert s.redis_url is None
    with pytest.raises(ScaleSettingError, match="redis_url"):
        s.scale_config()


@pytest.mark.parametrize(
    ("values", "setting"),
    [
        ({"redis_url": "http://127.0.0.1:6379"}, "redis_url"),
        ({"redis_url": "redis://"}, "redis_url"),
        ({"redis_url": "redis://127.0.0.1:99999"}, "redis_url"),
        ({"redis_url": "redis://127.0.0.1:6379", "redis_key_prefix": "a b"}, "redis_key_prefix"),
        ({"redis_url": "redis://127.0.0.1:6379", "redis_key_prefix": "x" * 65}, "redis_key_prefix"),
        ({"redis_url": "redis://127.0.0.1:6379", "replica_id": "r/1"}, "replica_id"),
        ({"redis_url": "redis://127.0.0.1:6379", "redis_tls_ca_file": "/etc/hostname"}, "redis_tls_ca_file"),
        ({"redis_url": "rediss://127.0.0.1:6379", "redis_tls_ca_file": "/no/such/file"}, "redis_tls_ca_file"),
        ({"redis_url": "unix:///tmp/redis.sock", "redis_cluster": True}, "redis_cluster"),
        ({"redis_url": "redis://127.0.0.1:6379", "scale_cell_size_m": 100.0}, "scale_cell_size_m"),
        ({"redis_url": "redis://127.0.0.1:6379", "reference": None}, "reference"),
        ({"redis_url": "redis://127.0.0.1:6379", "mavlink": []}, "mavlink"),
    ],
)
def test_bad_settings_name_the_setting(values: dict, setting: str) -> None:
    with pytest.raises(ConfigError, match=f"invalid setting {setting}"):
        load_settings(**{**BASE, **values})


def test_password_stays_out_of_reprs_and_errors() -> None:
    s = load_settings(**BASE, redis_url="redis://:hunter2@127.0.0.1:6379", redis_password="hunter3")
    cfg = s.scale_config()
    assert "hunter" not in repr(s) and "hunter" not in repr(cfg)
    assert cfg.redacted_url == "redis://:***@127.0.0.1:6379"
    assert cfg.password == "hunter3"
    with pytest.raises(ConfigError) as info:
        load_settings(**BASE, redis_url="http://:hunter2@127.0.0.1:6379")
    assert "hunter2" not in str(info.value)


def test_keys_are_prefixed_and_hash_tagged() -> None:
    k = Keys("dep1")
    c = Cell(-3, 12)
    assert k.cell_stream(c) == "dep1:{cell:-3:12}:in"
    assert k.cell_lease(c).startswith("dep1:{cell:-3:12}:")
    assert k.plans.startswith("dep1:{g}:")
    assert Cell.parse(c.tag) == c
    with pytest.raises(ValueError):
        Cell.parse("cell:1:2}:x")


def _cfg(url: str, **kw: object) -> ScaleConfig:
    return check_scale_config(ScaleConfig(url=url, replica_id="r1", **kw))  # type: ignore[arg-type]


def test_client_reaches_real_redis_with_password(tmp_path: Path) -> None:
    server = RedisServer(tmp_path, password="s3cret").start()
    try:

        async def main() -> None:
            good = make_client(_cfg(f"redis://127.0.0.1:{server.port}/0", password="s3cret"))
            await check_reachable(good, _cfg(server.url))
            assert await good.set("k", "v") and await good.get("k") == b"v"
            await good.aclose()
            bad = make_client(_cfg(f"redis://127.0.0.1:{server.port}/0", password="wrong"))
            with pytest.raises(RedisUnavailableError, match=r"cannot use Redis at redis://127\.0\.0\.1"):
                await check_reachable(bad, _cfg(f"redis://127.0.0.1:{server.port}/0"))
            await bad.aclose()

        asyncio.run(main())
    finally:
        server.stop()


def test_unreachable_redis_is_unavailable() -> None:
    from tests.conftest import free_tcp_port

    url = f"redis://127.0.0.1:{free_tcp_port()}/0"

    async def main() -> None:
        client = make_client(_cfg(url, timeout_s=0.5))
        with pytest.raises(RedisUnavailableError, match="redis_url"):
            await check_reachable(client, _cfg(url))
        await client.aclose()

    asyncio.run(main())
