"""docker/compose.scale.yaml kept honest without a Docker engine: Redis and three replicas and a fleet,
every TRAJCAST_* variable a real setting and each replica's settings valid in Redis mode (the URL, the
password, its own replica id and MAVLink port, the required reference), one registry volume shared by
the replicas (and the user's from the start), health checks the replicas wait for, and no secret in
the file. docker/compose.yaml stays the single-process default."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import yaml

from tests.docker.test_docker_files import (
    COMPOSE,
    DOCKERFILE,
    REPO,
    TEST_API_KEY,
    ComposeVariableError,
    Instruction,
    env_of,
    image_cmd,
    interpolated,
    one,
    parse_dockerfile,
    settings_from,
    stages,
    trajcast_args,
)

SCALE = REPO / "docker" / "compose.scale.yaml"
TEST_REDIS_PASSWORD = "compose-redis-password-0123"
REPLICAS = ("trajcast-1", "trajcast-2", "trajcast-3")
ENV = {"TRAJCAST_API_KEY": TEST_API_KEY, "TRAJCAST_REDIS_PASSWORD": TEST_REDIS_PASSWORD}


@pytest.fixture(scope="module")
def raw() -> dict[str, Any]:
    return yaml.safe_load(SCALE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def scale(raw: dict[str, Any]) -> dict[str, Any]:
    """The file as ``docker compose`` runs it with the two secrets exported and nothing else."""
    return interpolated(raw, ENV)


@pytest.fixture(scope="module")
def final() -> list[Instruction]:
    return stages(parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8")))[-1]


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No TRAJCAST_* variable of this process's environment leaks into the settings read."""
    for key in [k for k in os.environ if k.startswith("TRAJCAST_")]:
        monkeypatch.delenv(key)
    return monkeypatch


def replica_env(final: list[Instruction], svc: dict[str, Any]) -> dict[str, str]:
    env = {k: v for k, v in env_of(final).items() if k.startswith("TRAJCAST_")}
    env.update({k: str(v) for k, v in svc["environment"].items()})
    return env


def mounts(svc: dict[str, Any]) -> dict[str, str]:
    """container path -> named volume."""
    out = {}
    for m in svc["volumes"]:
        source, target = m.split(":")[:2]
        out[target] = source
    return out


def test_redis_three_replicas_and_a_fleet_from_one_image(scale: dict[str, Any]) -> None:
    services = scale["services"]
    assert set(services) == {"redis", *REPLICAS, "fleet"}
    images = {services[n]["image"] for n in (*REPLICAS, "fleet")}
    assert images == {"trajcast:latest"}
    for name in (*REPLICAS, "fleet"):
        build = services[name]["build"]
        assert (SCALE.parent / build["context"]).resolve() == REPO
        assert (REPO / build["dockerfile"]).resolve() == DOCKERFILE
    assert re.fullmatch(r"redis:\d+(\.\d+)*-alpine", services["redis"]["image"]), "the official redis image, pinned to a release"


def test_every_replica_setting_is_real_and_validates_in_redis_mode(final: list[Instruction], scale: dict[str, Any], clean_env: pytest.MonkeyPatch) -> None:
    from service.app import create_app
    from service.settings import ServiceSettings

    fields = {ServiceSettings.model_config["env_prefix"] + name.upper() for name in ServiceSettings.model_fields}
    seen_ids, seen_ports = set(), set()
    for name in REPLICAS:
        svc = scale["services"][name]
        env = replica_env(final, svc)
        named = {k for k in env if k.startswith("TRAJCAST_")}
        assert named - fields == set(), f"{name}: not ServiceSettings fields: {sorted(named - fields)}"
        s = settings_from(env, svc["command"], clean_env)
        cfg = s.scale_config()  # Redis mode: the reference and a MAVLink listener are required, the cells checked
        assert cfg.url == "redis://redis:6379/0" and cfg.password == TEST_REDIS_PASSWORD and cfg.key_prefix == "trajcast"
        assert cfg.replica_id == name, "the replica id is the service's name"
        assert s.reference == (47.397742, 8.545594, 488.0)
        assert s.api_keys == {TEST_API_KEY: "trajcast.read trajcast.write trajcast.admin"}
        assert s.auth and s.host == "0.0.0.0" and s.port == 8000
        [listen] = trajcast_args(svc["command"]).mavlink
        seen_ids.add(cfg.replica_id)
        seen_ports.add(listen)
        create_app(s)
        for key in env:  # one replica's settings at a time
            clean_env.delenv(key, raising=False)
    assert len(seen_ids) == len(REPLICAS) and len(seen_ports) == len(REPLICAS), "each replica its own id and MAVLink port"


def test_the_replicas_share_one_registry_volume_and_keep_their_own_data(final: list[Instruction], scale: dict[str, Any]) -> None:
    [volume] = one(final, "VOLUME").args.split()
    registry = {replica_env(final, scale["services"][n])["TRAJCAST_REGISTRY"] for n in REPLICAS}
    assert len(registry) == 1
    [registry_path] = registry
    shared = {mounts(scale["services"][n])[registry_path] for n in REPLICAS}
    assert len(shared) == 1 and shared <= set(scale["volumes"]), "one named volume at the registry on every replica"
    own = [mounts(scale["services"][n])[volume] for n in REPLICAS]
    assert len(set(own)) == len(REPLICAS) and set(own) <= set(scale["volumes"]) and not shared & set(own)
    for n in REPLICAS:
        flights = PurePosixPath(replica_env(final, scale["services"][n])["TRAJCAST_FLIGHTS_DB"])
        assert flights.is_relative_to(volume) and not flights.is_relative_to(registry_path), "a replica's flights are its own"
    # the image makes the registry's mount point the user's: a new volume mounted there takes its owner
    uid = one(final, "USER").args
    prep = [i for i in final if i.keyword == "RUN" and "mkdir -p" in i.args]
    assert prep and registry_path in prep[0].args.split() and f"chown {uid}" in prep[0].args
    assert registry_path in prep[0].args.split("chown", 1)[1].split()


def test_redis_is_healthy_before_the_replicas_and_needs_the_password(raw: dict[str, Any], scale: dict[str, Any]) -> None:
    redis = scale["services"]["redis"]
    assert "ports" not in redis, "Redis is for the compose network only"
    test = redis["healthcheck"]["test"]
    assert test[0] == "CMD-SHELL" and "redis-cli ping" in test[1] and "PONG" in test[1]
    assert "REDISCLI_AUTH=" in test[1], "the check authenticates"
    assert redis["environment"]["REDIS_PASSWORD"] == TEST_REDIS_PASSWORD
    command = " ".join(redis["command"])
    assert '--requirepass "$REDIS_PASSWORD"' in command and TEST_REDIS_PASSWORD not in command  # from the environment, not the file
    assert mounts(redis)["/data"] in scale["volumes"] and "--appendonly yes" in command  # the job queue survives a restart
    for name in REPLICAS:
        svc = scale["services"][name]
        assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
        assert "healthcheck" not in svc, "the image's check (GET /healthz) is the replicas'"
    raw_redis = raw["services"]["redis"]
    assert "$$REDIS_PASSWORD" in " ".join(raw_redis["command"]), "escaped: the container's shell expands it, not compose"


def test_the_published_ports_are_the_replicas_own_on_loopback_unless_told(raw: dict[str, Any], scale: dict[str, Any]) -> None:
    published = [p for n in REPLICAS for p in scale["services"][n]["ports"]]
    host_ports = [p.split(":")[1] for p in published]
    assert all(p.startswith("127.0.0.1:") for p in published) and all(p.endswith(":8000") for p in published)
    assert len(set(host_ports)) == len(REPLICAS)
    opened = interpolated(raw["services"]["trajcast-1"]["ports"], {**ENV, "TRAJCAST_PUBLISH_HOST": "0.0.0.0"})
    assert opened == ["0.0.0.0:8001:8000"]


def test_the_file_ships_no_secret_and_stops_without_both(raw: dict[str, Any]) -> None:
    for missing in ("TRAJCAST_API_KEY", "TRAJCAST_REDIS_PASSWORD"):
        with pytest.raises(ComposeVariableError, match=missing):
            interpolated(raw, {k: v for k, v in ENV.items() if k != missing})
    text = SCALE.read_text(encoding="utf-8")
    assert not re.search(r"requirepass [A-Za-z0-9]", text) and not re.search(r"X-API-Key: [A-Za-z0-9-]{16,}", text)
    keys = json.loads(interpolated(raw, ENV)["services"]["trajcast-2"]["environment"]["TRAJCAST_API_KEYS"])
    assert list(keys) == [TEST_API_KEY]


def test_the_fleet_flies_to_a_replicas_mavlink_port(scale: dict[str, Any]) -> None:
    from service.bridge.config import parse_listen
    from sim.fleet.scenario import list_scenarios

    fleet = scale["services"]["fleet"]
    args = trajcast_args(fleet["command"])
    assert args.command == "fleet" and args.scenario in list_scenarios()
    host, port = args.target
    assert host in REPLICAS
    assert port in [parse_listen(x)[1] for x in trajcast_args(scale["services"][host]["command"]).mavlink]
    assert fleet["depends_on"][host]["condition"] == "service_healthy"
    assert fleet["healthcheck"] == {"disable": True}
    assert not {k for k in fleet.get("environment", {}) if k.startswith("TRAJCAST_")}


def test_the_default_compose_file_stays_one_process_without_redis(final: list[Instruction]) -> None:
    default = interpolated(yaml.safe_load(COMPOSE.read_text(encoding="utf-8")), {"TRAJCAST_API_KEY": TEST_API_KEY})
    assert set(default["services"]) == {"trajcast", "fleet"}
    for svc in default["services"].values():
        assert not {k for k in svc.get("environment", {}) if k.startswith("TRAJCAST_REDIS")}
    assert image_cmd(final)[:2] == ["trajcast", "serve"]
    assert not Path(REPO / "docker" / "compose.override.yaml").exists(), "an override file would change the default"
