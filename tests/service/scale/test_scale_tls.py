"""The Redis connection over TLS with a password, against a real redis-server that speaks only TLS:
the replica's client verifies the server with the configured CA; without TLS, with another CA or a
wrong password it is refused with a clear error."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from service.scale.config import ScaleConfig, check_scale_config
from service.scale.connection import RedisUnavailableError, check_reachable, make_client
from service.settings import load_settings
from tests.conftest import RedisServer, make_tls_files


def _try(url: str, **kw: object) -> None:
    cfg = check_scale_config(ScaleConfig(url=url, replica_id="r1", timeout_s=2.0, **kw))  # type: ignore[arg-type]

    async def main() -> None:
        client = make_client(cfg)
        try:
            await check_reachable(client, cfg)
            assert await client.set("k", "v") and await client.get("k") == b"v"
        finally:
            await client.aclose()

    asyncio.run(main())


def test_tls_and_password(tmp_path: Path) -> None:
    tls = make_tls_files(tmp_path / "tls")
    other = make_tls_files(tmp_path / "other", name="other-ca")
    server = RedisServer(tmp_path, password="pw-123", tls=tls).start()
    try:
        tls_url = f"rediss://127.0.0.1:{server.port}/0"
        _try(tls_url, password="pw-123", tls_ca_file=tls.ca)  # verified against the test CA
        with pytest.raises(RedisUnavailableError, match="certificate verify failed"):
            _try(tls_url, password="pw-123", tls_ca_file=other.ca)
        with pytest.raises(RedisUnavailableError, match="redis_url: cannot use Redis"):
            _try(f"redis://127.0.0.1:{server.port}/0", password="pw-123")  # plain to a TLS-only port
        with pytest.raises(RedisUnavailableError, match=r"(?i)password|auth"):
            _try(tls_url, password="wrong", tls_ca_file=tls.ca)
        # the same through the service's settings, as TRAJCAST_REDIS_* would give them
        s = load_settings(
            auth=False,
            mavlink=["udpin:127.0.0.1:14550"],
            reference=(47.0, 8.0, 400.0),
            redis_url=tls_url,
            redis_password="pw-123",
            redis_tls_ca_file=str(tls.ca),
        )
        cfg = s.scale_config()
        assert cfg.tls and cfg.tls_ca_file == tls.ca and cfg.password == "pw-123"
    finally:
        server.stop()
