"""Replicas for the tests of shared models and jobs: the real app (``create_app``) whose lifespan also
makes the Redis-mode call :func:`service.scale.models_jobs.start_shared_models`, served by uvicorn in
a thread of the test (:func:`start_in_thread`) or in a process of its own (``python THIS_FILE ...``,
:func:`start_process`) that a test can SIGKILL."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import uvicorn
from fastapi import FastAPI

from service.app import create_app
from service.scale.config import ScaleConfig, check_scale_config
from service.scale.connection import check_reachable, make_client
from service.scale.keys import Keys
from service.scale.models_jobs import start_shared_models
from service.settings import ServiceSettings

REPO = Path(__file__).resolve().parents[3]
ADMIN_KEY = "admin-key-0123456789"
READ_KEY = "read-key-0123456789"
KEYS = {READ_KEY: "trajcast.read", ADMIN_KEY: "trajcast.admin"}
START_TIMEOUT_S = 120.0  # imports, the model, on a busy 2-core machine: a wait, not what is tested


def shared_app(registry: Path, redis_url: str, prefix: str, replica_id: str, lease_s: float) -> FastAPI:
    settings = ServiceSettings(api_keys=KEYS, registry=registry, port=0, finetune_preset="quick")  # type: ignore[arg-type]
    cfg = check_scale_config(ScaleConfig(url=redis_url, key_prefix=prefix, replica_id=replica_id))
    app = create_app(settings)
    inner = app.router.lifespan_context

    @contextlib.asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[None]:
        async with inner(a):
            client = make_client(cfg)
            await check_reachable(client, cfg)
            tasks = await start_shared_models(a.state.services, client, Keys(prefix), cfg, lease_s=lease_s)
            try:
                yield
            finally:
                for t in tasks:
                    t.cancel()
                for t in tasks:
                    with contextlib.suppress(asyncio.CancelledError):
                        await t
                await client.aclose()

    app.router.lifespan_context = lifespan
    return app


@dataclass
class Replica:
    base: str
    server: uvicorn.Server | None = None
    thread: threading.Thread | None = None
    proc: subprocess.Popen[bytes] | None = None

    def stop(self) -> None:
        if self.server is not None and self.thread is not None:
            self.server.should_exit = True
            self.thread.join(timeout=30)
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def start_in_thread(registry: Path, redis_url: str, prefix: str, replica_id: str, lease_s: float = 15.0) -> Replica:
    server = uvicorn.Server(uvicorn.Config(shared_app(registry, redis_url, prefix, replica_id, lease_s), host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise AssertionError(f"replica {replica_id} did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    return Replica(f"http://127.0.0.1:{port}", server=server, thread=thread)


def start_process(registry: Path, redis_url: str, prefix: str, replica_id: str, port: int, log_path: Path, lease_s: float = 15.0) -> Replica:
    argv = [sys.executable, __file__, str(registry), redis_url, prefix, replica_id, str(port), str(lease_s)]
    with log_path.open("wb") as log_file:
        proc = subprocess.Popen(argv, stdout=log_file, stderr=log_file, env={**os.environ, "PYTHONPATH": str(REPO)})
    replica = Replica(f"http://127.0.0.1:{port}", proc=proc)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{replica.base}/readyz", timeout=2).status_code == 200:
                return replica
        if proc.poll() is not None or time.monotonic() > deadline:
            replica.stop()
            raise AssertionError(f"replica {replica_id} did not start:\n{log_path.read_text(errors='replace')[-3000:]}")
        time.sleep(0.2)


def main() -> None:
    p = argparse.ArgumentParser()
    for name in ("registry", "redis_url", "prefix", "replica_id"):
        p.add_argument(name)
    p.add_argument("port", type=int)
    p.add_argument("lease_s", type=float)
    a = p.parse_args()
    app = shared_app(Path(a.registry), a.redis_url, a.prefix, a.replica_id, a.lease_s)
    uvicorn.run(app, host="127.0.0.1", port=a.port, log_level="info")


if __name__ == "__main__":
    main()
