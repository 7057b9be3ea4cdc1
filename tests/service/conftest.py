"""Fixtures of the service tests: the real app under uvicorn on loopback, in a thread."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from service.app import create_app
from service.settings import ServiceSettings

READ_KEY = "read-key-0123456789"
WRITE_KEY = "write-key-0123456789"
ADMIN_KEY = "admin-key-0123456789"
KEYS = {READ_KEY: "trajcast.read", WRITE_KEY: "trajcast.write", ADMIN_KEY: "trajcast.admin"}
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
BROWSER_WAIT_S = 30.0
START_TIMEOUT_S = 90.0  # the service in a thread: imports, the models, numba's cached kernels, on a busy 2-core machine
FLEET_START_S = 120.0  # `trajcast fleet` started until the service has its vehicles: an interpreter, imports, take-off; a wait, not what is tested


@dataclass
class Running:
    base: str
    settings: ServiceSettings
    server: uvicorn.Server

    def headers(self, key: str = ADMIN_KEY) -> dict[str, str]:
        return {"X-API-Key": key}


def start_converging_fleet(port: int, skip_s: float, *extra: str) -> subprocess.Popen[bytes]:
    """``trajcast fleet --scenario converging`` sending to 127.0.0.1:port, its first skip_s fast-forwarded
    (the pair loses separation at fleet time 60.1 s); the caller terminates it."""
    argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", "converging", "--target", f"udp:127.0.0.1:{port}", "--skip", str(skip_s), *extra]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[..., Running]]:
    """serve(**settings) -> a running service (stopped at teardown)."""
    started: list[tuple[uvicorn.Server, threading.Thread]] = []

    def start(**overrides: object) -> Running:
        values: dict[str, object] = {"api_keys": KEYS, "registry": tmp_path / "registry", "port": 0}
        values.update(overrides)
        settings = ServiceSettings(**values)  # type: ignore[arg-type]
        server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=0, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise AssertionError("the service did not start")
            time.sleep(0.02)
        started.append((server, thread))
        port = server.servers[0].sockets[0].getsockname()[1]
        return Running(f"http://127.0.0.1:{port}", settings, server)

    yield start
    for server, thread in started:
        server.should_exit = True
        thread.join(timeout=15)
        assert not thread.is_alive(), "the service did not stop within 15 s"


@pytest.fixture
def browser(monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    """Headless chromium through chromedriver, both from Debian; skipped without them (failed on CI)."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("the selenium package")
    if missing:
        message = f"the web view's browser test needs {', '.join(missing)} (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    monkeypatch.setenv("SE_OFFLINE", "true")  # never let Selenium Manager download anything
    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,900", "--lang=en"):
        options.add_argument(arg)
    options.binary_location = str(CHROMIUM)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(BROWSER_WAIT_S)
    try:
        yield driver
    finally:
        driver.quit()
