"""`trajcast serve`: bad settings end with one line and exit 2 (processes forked from a warm interpreter,
``cli_forked`` in tests/conftest.py); it serves, and stops on SIGTERM (a fresh interpreter)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import httpx
import pytest

CLI = [sys.executable, "-m", "trajcast.cli"]


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


Run = subprocess.CompletedProcess[str]


def test_auth_on_without_credentials_is_refused_at_start_up(cli_forked: Callable[..., Run], monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [k for k in os.environ if k.startswith("TRAJCAST_")]:
        monkeypatch.delenv(name)
    r = cli_forked("serve", "--port", "0", timeout_s=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "auth is on but no JWKS" in r.stderr


def test_bad_settings_name_the_field(cli_forked: Callable[..., Run], monkeypatch: pytest.MonkeyPatch) -> None:
    r = cli_forked("serve", "--no-auth", "--mavlink", "tcp:1.2.3.4:5", timeout_s=60)
    assert r.returncode == 2 and "mavlink" in r.stderr and r.stderr.count("\n") == 1
    monkeypatch.setenv("TRAJCAST_MAX_HORIZON_S", "-5")
    r = cli_forked("serve", "--no-auth", timeout_s=60)
    assert r.returncode == 2 and "max_horizon_s" in r.stderr


def test_serves_and_stops_on_sigterm() -> None:
    port = _free_tcp_port()
    proc = subprocess.Popen([*CLI, "serve", "--no-auth", "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        health = None
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).json()
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert health is not None and health["auth"].startswith("OFF")
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert "AUTH IS OFF" in out
