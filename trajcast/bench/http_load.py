"""The HTTP side of ``trajcast bench forecast-http``: the service in a child process, a closed-loop
load generator in another, and the CPU accounting of both.

The server is :func:`service.app.create_app` under ``uvicorn`` (one worker, its "auto" HTTP parser
and event loop) on a loopback socket bound in the child; the load generator keeps ``concurrency``
HTTP/1.1 keep-alive connections busy with one request in flight each, with ``httpx.AsyncClient``
or a lean raw-asyncio client (each request one prebuilt buffer, the response read by its
Content-Length), and reports the requests completed in its measuring window, their latencies, and
the CPU % of the server, of itself and of the rest of the machine over that window.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing as mp
import os
import signal
import socket
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

START_TIMEOUT_S = 120.0


# --- CPU accounting -----------------------------------------------------------------------------------


def proc_cpu_s(pid: int) -> float:
    """user + system CPU seconds of a process (all its threads), from /proc; NaN where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_cpu_s() -> float:
    """Busy CPU seconds of the whole machine (all cores) since boot, from /proc/stat; NaN where unavailable."""
    try:
        first = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return math.nan
    v = [int(x) for x in first[1:9]]
    return (sum(v) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")  # all but idle and iowait


def own_cpu_s() -> float:
    return time.process_time()  # this process, all its threads (nanosecond resolution)


def percentiles_ms(seconds: Sequence[float]) -> dict[str, float]:
    if not seconds:
        return {"p50_ms": math.nan, "p90_ms": math.nan, "p99_ms": math.nan}
    p = np.percentile(np.asarray(seconds) * 1000.0, [50, 90, 99])
    return {"p50_ms": float(p[0]), "p90_ms": float(p[1]), "p99_ms": float(p[2])}


# --- the server process -------------------------------------------------------------------------------


def server_stack() -> str:
    """What uvicorn's "auto" picks here: httptools and uvloop when installed, else h11 and asyncio."""
    import importlib.util

    http = "httptools" if importlib.util.find_spec("httptools") else "h11"
    loop = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"
    return f"uvicorn {http} {loop}"


def _server_main(conn: Any, settings: dict[str, Any]) -> None:
    """Child process: the service under uvicorn on a loopback socket bound here (its port sent back)."""
    import uvicorn

    from models.runtime import configure_torch
    from service.app import create_app
    from service.settings import ServiceSettings

    configure_torch()  # as `trajcast serve`
    # IPPROTO_TCP explicitly, as uvicorn's own sockets: asyncio sets TCP_NODELAY on the accepted
    # connections only then (with proto 0 every response body waited ~40 ms for a delayed ACK)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    conn.send({"port": int(sock.getsockname()[1]), "stack": server_stack()})
    conn.close()
    app = create_app(ServiceSettings(**settings))
    uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on")).run(sockets=[sock])


class Server:
    """The service in a child process, started and stopped (SIGTERM: uvicorn's graceful shutdown)."""

    def __init__(self, settings: dict[str, Any]) -> None:
        import httpx

        ctx = mp.get_context("spawn")  # no fork of a process that has torch and numba threads
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_server_main, args=(child, settings), daemon=True)
        self.proc.start()
        child.close()
        if not parent.poll(START_TIMEOUT_S):
            self.stop()
            raise RuntimeError("the benchmark server did not start")
        try:
            hello = parent.recv()
        except EOFError as err:
            self.stop()
            raise RuntimeError("the benchmark server failed at start-up") from err
        self.base = f"http://127.0.0.1:{hello['port']}"
        self.stack = str(hello["stack"])
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"{self.base}/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if not self.proc.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the benchmark server did not become ready")
            time.sleep(0.1)

    @property
    def pid(self) -> int:
        return int(self.proc.pid or 0)

    def stop(self) -> None:
        if self.proc.is_alive() and self.proc.pid is not None:
            os.kill(self.proc.pid, signal.SIGTERM)
        self.proc.join(timeout=20)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)


# --- the load generator process -----------------------------------------------------------------------


def _load_main(conn: Any, job: dict[str, Any]) -> None:
    conn.send(asyncio.run(_drive(**job)))
    conn.close()


class RawConnection:
    """The lean client: one HTTP/1.1 keep-alive connection, each request written in one piece
    (prebuilt bytes), the response read by its Content-Length and not parsed further."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, request: bytes) -> str:
        try:
            if self.reader is None or self.writer is None:
                self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
                self.writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.writer.write(request)
            head = await self.reader.readuntil(b"\r\n\r\n")
            status = head[9:12].decode()
            lower = head.lower()
            at = lower.find(b"\r\ncontent-length:")
            if at < 0:
                raise ValueError("response without Content-Length")
            await self.reader.readexactly(int(lower[at + 17 : lower.index(b"\r\n", at + 2)]))
            if b"\r\nconnection: close" in lower:
                self.close()
            return status
        except (OSError, ValueError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as err:
            self.close()
            return type(err).__name__

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def _drive(
    base: str, path: str, bodies: list[bytes], concurrency: int, warmup_s: float, measure_s: float, server_pid: int, client: str
) -> dict[str, Any]:
    """Closed loop: ``concurrency`` keep-alive connections, one request in flight on each, with
    ``client`` "httpx" (httpx.AsyncClient) or "raw" (:class:`RawConnection`)."""
    import httpx

    host, port = base.removeprefix("http://").rsplit(":", 1)
    latencies: list[float] = []
    statuses: Counter[str] = Counter()
    marks: dict[str, tuple[float, float, float, float]] = {}

    def mark(name: str) -> None:
        marks[name] = (time.perf_counter(), own_cpu_s(), proc_cpu_s(server_pid), machine_cpu_s())

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    nodelay = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]  # as curl and browsers: no Nagle wait between headers and body
    transport = httpx.AsyncHTTPTransport(limits=limits, socket_options=nodelay)
    headers = {"content-type": "application/json"}
    head = f"POST {path} HTTP/1.1\r\nhost: {host}:{port}\r\ncontent-type: application/json\r\ncontent-length: "
    requests = [head.encode() + str(len(b)).encode() + b"\r\n\r\n" + b for b in bodies] if client == "raw" else []
    async with httpx.AsyncClient(base_url=base, transport=transport, timeout=httpx.Timeout(120.0)) as pool:

        async def post_httpx(k: int) -> str:
            try:
                return str((await pool.post(path, content=bodies[k], headers=headers)).status_code)
            except httpx.HTTPError as err:
                return type(err).__name__

        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        t0, t1 = start + warmup_s, start + warmup_s + measure_s
        loop.call_later(warmup_s, mark, "start")
        loop.call_later(warmup_s + measure_s, mark, "end")

        async def worker(k: int) -> None:
            raw = RawConnection(host, int(port)) if client == "raw" else None
            i = k
            while time.perf_counter() < t1:
                j = i % len(bodies)
                i += concurrency
                a = time.perf_counter()
                status = await (raw.post(requests[j]) if raw is not None else post_httpx(j))
                b = time.perf_counter()
                if t0 <= b <= t1:
                    statuses[status] += 1
                    if status == "200":
                        latencies.append(b - a)
            if raw is not None:
                raw.close()

        await asyncio.gather(*(worker(k) for k in range(concurrency)))
    (w0, c0, s0, m0), (w1, c1, s1, m1) = marks["start"], marks["end"]
    wall = w1 - w0
    client_pct, server_pct, machine_pct = (100.0 * (b - a) / wall for a, b in ((c0, c1), (s0, s1), (m0, m1)))
    return {
        "window_s": measure_s,
        "ok": statuses.get("200", 0),
        "statuses": dict(statuses),
        "latencies": latencies,
        "client_cpu_pct": client_pct,
        "server_cpu_pct": server_pct,
        "other_cpu_pct": machine_pct - client_pct - server_pct,
    }


def drive_load(server: Server, path: str, bodies: list[bytes], concurrency: int, client: str, warmup_s: float, measure_s: float) -> dict[str, Any]:
    """One closed-loop run against ``server`` from a fresh load-generator process: what :func:`_drive` reports."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    job = {
        "base": server.base,
        "path": path,
        "bodies": bodies,
        "concurrency": concurrency,
        "warmup_s": warmup_s,
        "measure_s": measure_s,
        "server_pid": server.pid,
        "client": client,
    }
    proc = ctx.Process(target=_load_main, args=(child, job), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(START_TIMEOUT_S + warmup_s + measure_s + 120.0):
            raise RuntimeError("the load generator did not report")
        res: dict[str, Any] = parent.recv()
    finally:
        proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    return res
