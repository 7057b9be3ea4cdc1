"""ServiceSettings: the objects built from them (authentication) are checked with them, and
load_settings, the command line's way to build them, names the setting at fault."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from service.auth import AuthMode, Scope
from service.settings import ServiceSettings, load_settings
from trajcast.errors import ConfigError

KEY = "dev-key-0123456789abcdef"


@pytest.fixture(autouse=True)
def _no_trajcast_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in [n for n in os.environ if n.startswith("TRAJCAST_")]:
        monkeypatch.delenv(name)


def test_auth_config_comes_from_the_settings() -> None:
    assert ServiceSettings(auth=False).auth_config().mode is AuthMode.OFF
    config = ServiceSettings(api_keys={KEY: "trajcast.read trajcast.write"}).auth_config()
    assert config.mode is AuthMode.JWT and config.api_keys == {KEY: frozenset({Scope.READ, Scope.WRITE})}
    config = ServiceSettings(jwks_url="https://idp.example.test/jwks", jwt_audience="trajcast", jwt_issuer="https://idp.example.test").auth_config()
    assert (config.jwks_url, config.audience, config.issuer) == ("https://idp.example.test/jwks", "trajcast", "https://idp.example.test")


@pytest.mark.parametrize(
    ("values", "says"),
    [
        ({"api_keys": {KEY: "trajcast.fly"}}, "api_keys (key #1): scopes"),
        ({"api_keys": {"short": "trajcast.read"}}, "api_keys (key #1): a key must be"),
        ({"jwks_url": "file:///etc/jwks.json", "jwt_audience": "trajcast"}, "jwks_url"),
        ({}, "auth is on but no JWKS"),
        ({"jwks_url": "https://idp.example.test/jwks"}, "jwt_audience is required"),
    ],
)
def test_bad_auth_settings_are_refused_with_the_settings(values: dict[str, object], says: str) -> None:
    """Every rule of the authentication settings applies when the settings are validated (an unknown
    scope used to pass them and stop create_app with a ValueError)."""
    with pytest.raises(ValidationError) as info:
        ServiceSettings(**values)  # type: ignore[arg-type]
    assert says in str(info.value)
    assert "short" not in str(info.value)  # a key is never echoed


def test_load_settings_names_the_setting(tmp_path: Path) -> None:
    env_file = tmp_path / "service.env"
    env_file.write_text("TRAJCAST_AUTH=false\nTRAJCAST_PORT=9001\n")
    assert load_settings(env_file, host="0.0.0.0").port == 9001
    with pytest.raises(ConfigError, match=r"^invalid setting max_horizon_s: Input should be greater than 0$"):
        load_settings(env_file, max_horizon_s=-5)
    with pytest.raises(ConfigError, match=r"^invalid setting port \(from the environment\?\): "):
        load_settings(hint=" (from the environment?)", auth=False, port=70_000)
    with pytest.raises(ConfigError, match=r"^invalid setting settings: Value error, auth is on but no JWKS"):
        load_settings()
