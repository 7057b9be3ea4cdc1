"""`trajcast serve`: bad settings end with one line and exit 2; it serves, and stops on SIGTERM."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import httpx

CLI = [sys.executable, "-m", "trajcast.cli"]


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], check=False, capture_output=True, text=True, timeout=60, env={**os.environ, **(env or {})})


def test_auth_on_without_credentials_is_refused_at_start_up() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRAJCAST_")}
    r = subprocess.run([*CLI, "serve", "--port", "0"], check=False, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "auth is on but no JWKS" in r.stderr


def test_bad_settings_name_the_field() -> None:
    r = _run("serve", "--no-auth", "--mavlink", "tcp:1.2.3.4:5")
    assert r.returncode == 2 and "mavlink" in r.stderr and r.stderr.count("\n") == 1
    r = _run("serve", "--no-auth", env={"TRAJCAST_MAX_HORIZON_S": "-5"})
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
