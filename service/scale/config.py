"""The settings of a replica in a Redis deployment, as one frozen object built from the service's
settings (:meth:`service.settings.ServiceSettings.scale_config`) and checked with them at start-up:
a bad URL, prefix, replica id, TLS file or cell size stops the service with a message naming the
setting, as every other setting does."""

from __future__ import annotations

import enum
import os
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from trajcast.errors import ConfigError

# what a key prefix and a replica id may hold: they go into Redis keys and stream consumer names
NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
SCHEMES = ("redis", "rediss", "unix")


class MirrorScope(enum.StrEnum):
    """Which cells' sample streams a replica feeds into its own bridge."""

    CELLS = "cells"  # the cells it owns and their neighbours (and the lobby): what its work needs
    ALL = "all"  # every cell's: each replica holds every vehicle's full track (up to ~10,000 vehicles)


class ScaleSettingError(ConfigError):
    """A scale-out setting is invalid; ``name`` is the setting."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclass(frozen=True)
class ScaleConfig:
    """One replica's part in a Redis deployment; see the settings of the same names (``redis_*``, ``scale_*``)."""

    url: str = field(repr=False)
    cluster: bool = False
    key_prefix: str = "trajcast"
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls_ca_file: Path | None = None
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None
    replica_id: str = ""
    cell_size_m: float = 2000.0
    lease_s: float = 2.0
    state_ttl_s: float = 10.0
    track_keep_s: float = 10.0
    timeout_s: float = 2.0
    mirror: MirrorScope = MirrorScope.CELLS

    @property
    def tls(self) -> bool:
        return urlsplit(self.url).scheme == "rediss"

    @property
    def redacted_url(self) -> str:
        """The URL without its password, for logs and errors."""
        parts = urlsplit(self.url)
        if parts.password is None:
            return self.url
        netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
        return parts._replace(netloc=netloc).geturl()


def default_replica_id() -> str:
    """``HOST-PID``, cut to a valid name: unique among the replicas of one deployment."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "replica"
    return f"{host}-{os.getpid()}"


def check_scale_config(cfg: ScaleConfig) -> ScaleConfig:
    """``cfg`` when every value holds; ScaleSettingError naming the first that does not."""
    parts = urlsplit(cfg.url)
    if parts.scheme not in SCHEMES:
        raise ScaleSettingError("redis_url", f"give redis://HOST:PORT[/DB], rediss:// (TLS) or unix:///PATH, not {cfg.redacted_url!r}")
    if parts.scheme != "unix" and not parts.hostname:
        raise ScaleSettingError("redis_url", f"no host in {cfg.redacted_url!r}")
    try:
        _ = parts.port
    except ValueError as err:
        raise ScaleSettingError("redis_url", f"bad port in {cfg.redacted_url!r}") from err
    if cfg.cluster and parts.scheme == "unix":
        raise ScaleSettingError("redis_cluster", "a Redis Cluster is reached over TCP (redis:// or rediss://), not a unix socket")
    if not NAME_RE.fullmatch(cfg.key_prefix):
        raise ScaleSettingError("redis_key_prefix", f"1 to 64 of A-Z a-z 0-9 _ . - (it starts every key), not {cfg.key_prefix!r}")
    if not NAME_RE.fullmatch(cfg.replica_id):
        raise ScaleSettingError("replica_id", f"1 to 64 of A-Z a-z 0-9 _ . - (unique per replica), not {cfg.replica_id!r}")
    tls_files = {"redis_tls_ca_file": cfg.tls_ca_file, "redis_tls_cert_file": cfg.tls_cert_file, "redis_tls_key_file": cfg.tls_key_file}
    for name, path in tls_files.items():
        if path is None:
            continue
        if not cfg.tls:
            raise ScaleSettingError(name, "is for TLS: give a rediss:// redis_url")
        if not path.is_file():
            raise ScaleSettingError(name, f"no such file: {path}")
    if (cfg.tls_cert_file is None) != (cfg.tls_key_file is None):
        raise ScaleSettingError("redis_tls_key_file", "a client certificate needs both redis_tls_cert_file and redis_tls_key_file")
    return cfg
