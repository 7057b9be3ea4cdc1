"""``trajcast demo`` as a user runs it: a real subprocess (the service under uvicorn and its own
``trajcast fleet`` subprocess over loopback UDP), its printed URLs and curl calls used as printed,
and its stop on SIGTERM and SIGINT with no process left behind."""

from __future__ import annotations

import json
import os
import queue
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.conftest import free_udp_port

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "trajcast.cli"]
START_TIMEOUT_S = 120.0  # two interpreters' imports (torch, numba), the model, on a busy 2-core machine
VEHICLES_TIMEOUT_S = 60.0  # from the banner until every vehicle is tracked with a position
STOP_TIMEOUT_S = 30.0  # fleet SIGTERM (10 s at most before SIGKILL) + uvicorn's graceful shutdown (5 s)
HTTP_TIMEOUT = httpx.Timeout(30.0)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def processes_with(needle: str) -> list[int]:
    """Pids of live processes whose command line contains ``needle`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if needle in cmdline:
            found.append(int(entry.name))
    return found


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@dataclass
class Demo:
    proc: subprocess.Popen[str]
    mavlink_port: int
    stderr_path: Path
    started_at: float
    lines: list[str] = field(default_factory=list)
    _queue: queue.Queue[str | None] = field(default_factory=queue.Queue)
    base: str = ""
    fleet_pid: int = 0

    def next_line(self, deadline: float) -> str | None:
        """The next stdout line, or None at EOF; fails at the deadline."""
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"timed out waiting for output; so far: {self.lines}; stderr: {self.stderr()}")
        try:
            line = self._queue.get(timeout=remaining)
        except queue.Empty as err:
            raise AssertionError(f"timed out waiting for output; so far: {self.lines}; stderr: {self.stderr()}") from err
        if line is not None:
            self.lines.append(line)
        return line

    def wait_banner(self) -> None:
        """Reads until the banner's last line; sets base and fleet_pid from it."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while (line := self.next_line(deadline)) is not None:
            if m := re.match(r"trajcast demo: serving on (http://127\.0\.0\.1:\d+)$", line):
                self.base = m.group(1)
            if m := re.search(r"simulated vehicles \(pid (\d+)\)", line):
                self.fleet_pid = int(m.group(1))
            if line == "Ctrl-C to stop.":
                assert self.base and self.fleet_pid, self.lines
                return
        raise AssertionError(f"the demo ended before its banner (exit {self.proc.wait()}): {self.lines}; stderr: {self.stderr()}")

    def rest_of_output(self) -> str:
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while self.next_line(deadline) is not None:
            pass
        return "\n".join(self.lines)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace") if self.stderr_path.exists() else ""

    def curl_calls(self) -> list[list[str]]:
        return [shlex.split(line) for line in self.lines if line.startswith("  curl ")]

    def wait_vehicles(self, n: int) -> tuple[list[dict[str, object]], float]:
        """The vehicle list once it has n vehicles with positions, and the seconds since the process started."""
        deadline = time.monotonic() + VEHICLES_TIMEOUT_S
        vehicles: list[dict[str, object]] = []
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.stderr()
            vehicles = httpx.get(f"{self.base}/v1/vehicles", timeout=HTTP_TIMEOUT).json()["vehicles"]
            if len(vehicles) == n and all(v["position_enu_m"] for v in vehicles):
                return vehicles, time.monotonic() - self.started_at
            time.sleep(0.2)
        raise AssertionError(f"{n} vehicles with positions not seen within {VEHICLES_TIMEOUT_S} s: {vehicles}")

    def stop(self, sig: signal.Signals) -> tuple[int, str]:
        self.proc.send_signal(sig)
        code = self.proc.wait(timeout=STOP_TIMEOUT_S)
        return code, self.rest_of_output()


@pytest.fixture
def demo(tmp_path: Path) -> Iterator[Callable[..., Demo]]:
    """demo(*args) -> a started ``trajcast demo --mavlink-port P --dir TMP *args`` (killed at teardown if still running)."""
    started: list[Demo] = []

    def start(*args: str) -> Demo:
        mport = free_udp_port()
        err = tmp_path / f"stderr{len(started)}"
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        argv = [*CLI, "demo", "--mavlink-port", str(mport), "--dir", str(tmp_path / "demo"), *args]
        with err.open("w") as err_file:
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err_file, text=True, cwd=REPO, env=env)
        d = Demo(proc, mport, err, time.monotonic())

        def read() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                d._queue.put(line.rstrip("\n"))
            d._queue.put(None)

        threading.Thread(target=read, daemon=True).start()
        started.append(d)
        return d

    yield start
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait(timeout=STOP_TIMEOUT_S)
        for pid in processes_with(f"udp:127.0.0.1:{d.mavlink_port}"):
            os.kill(pid, signal.SIGKILL)


def assert_nothing_left(d: Demo) -> None:
    assert not pid_alive(d.fleet_pid), f"the fleet (pid {d.fleet_pid}) is still running"
    assert processes_with(f"udp:127.0.0.1:{d.mavlink_port}") == [], "a fleet of this demo is still running"


def assert_clean_stop(code: int, out: str, d: Demo) -> None:
    assert code == 0, (code, d.stderr())
    assert out.rstrip().endswith("trajcast demo: stopped"), out[-500:]
    assert "Traceback" not in d.stderr(), d.stderr()
    assert_nothing_left(d)


def run_printed_curl(argv: list[str]) -> dict[str, object]:
    """A printed call as printed (curl when installed; otherwise the same request with httpx)."""
    assert argv[0] == "curl"
    if shutil.which("curl"):
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60, check=False)
        assert r.returncode == 0, (argv, r.stderr)
        return json.loads(r.stdout)
    method, headers, data, url = "GET", {}, None, None
    it = iter(argv[1:])
    for a in it:
        if a == "-X":
            method = next(it)
        elif a == "-H":
            k, _, v = next(it).partition(":")
            headers[k.strip()] = v.strip()
        elif a == "-d":
            data, method = next(it), "POST" if method == "GET" else method
        elif a != "-s":
            url = a
    assert url is not None, argv
    r = httpx.request(method, url, headers=headers, content=data, timeout=HTTP_TIMEOUT)
    assert r.status_code == 200, (argv, r.text)
    return r.json()


def test_demo_serves_three_vehicles_its_curl_calls_work_and_sigterm_stops_it(demo: Callable[..., Demo], tmp_path: Path) -> None:
    d = demo("--port", "0", "--vehicles", "3")
    d.wait_banner()
    banner = "\n".join(d.lines)
    assert "*  AUTH IS OFF: every request is allowed. Use this only for a local demo.  *" in banner
    assert f"  web view   {d.base}/" in banner and f"  API docs   {d.base}/docs" in banner
    assert not d.base.endswith(":0")  # --port 0: the real port is printed
    assert pid_alive(d.fleet_pid) and "fleet" in Path(f"/proc/{d.fleet_pid}/cmdline").read_text()
    vehicles, seconds = d.wait_vehicles(3)
    print(f"trajcast demo: {seconds:.1f} s from process start to /v1/vehicles listing 3 vehicles with positions")
    assert sorted(v["sysid"] for v in vehicles) == [1, 2, 3]
    deadline = time.monotonic() + VEHICLES_TIMEOUT_S  # EXTENDED_SYS_STATE (5 Hz) may come after the first positions (50 Hz)
    while {v["landed_state"] for v in vehicles} != {"in_air"} and time.monotonic() < deadline:
        time.sleep(0.2)
        vehicles = httpx.get(f"{d.base}/v1/vehicles", timeout=HTTP_TIMEOUT).json()["vehicles"]
    assert {v["landed_state"] for v in vehicles} == {"in_air"}, vehicles  # --skip 30 (the default): all airborne
    health = httpx.get(f"{d.base}/healthz", timeout=HTTP_TIMEOUT).json()
    assert health["auth"].startswith("OFF") and health["vehicles"] == 3
    assert httpx.get(f"{d.base}/docs", timeout=HTTP_TIMEOUT).status_code == 200
    page = httpx.get(f"{d.base}/", timeout=HTTP_TIMEOUT)  # the web view
    assert page.status_code == 200 and "html" in page.headers["content-type"]

    calls = d.curl_calls()
    assert len(calls) == 4, d.lines
    listed, conflicts, live_fc, posted = (run_printed_curl(c) for c in calls)
    assert len(listed["vehicles"]) == 3  # type: ignore[arg-type]
    assert isinstance(conflicts["conflicts"], list) and conflicts["horizon_s"] == 60.0
    assert len(live_fc["positions_m"]) == 30 and live_fc["model"] == "paper-quadrotor@1"  # type: ignore[arg-type]
    assert len(posted["positions_m"]) == 10 and abs(posted["positions_m"][-1][0] - 50.0) < 1.0  # type: ignore[index]

    code, out = d.stop(signal.SIGTERM)
    assert_clean_stop(code, out, d)
    assert (tmp_path / "demo" / "flights.sqlite").is_file()


def test_demo_on_the_given_port_stops_on_sigint(demo: Callable[..., Demo]) -> None:
    port = free_tcp_port()
    d = demo("--port", str(port))  # --vehicles 2, the converging pair, by default
    d.wait_banner()
    assert d.base == f"http://127.0.0.1:{port}"
    vehicles, _ = d.wait_vehicles(2)
    assert sorted(v["sysid"] for v in vehicles) == [1, 2]
    code, out = d.stop(signal.SIGINT)
    assert_clean_stop(code, out, d)


def test_demo_exits_non_zero_when_its_fleet_dies(demo: Callable[..., Demo]) -> None:
    d = demo("--port", "0")
    d.wait_banner()
    os.kill(d.fleet_pid, signal.SIGKILL)
    code = d.proc.wait(timeout=STOP_TIMEOUT_S)
    out = d.rest_of_output()
    assert code == 1
    assert "the simulated fleet exited unexpectedly (exit code -9)" in d.stderr()
    assert out.rstrip().endswith("trajcast demo: stopped") and "Traceback" not in d.stderr()
    assert_nothing_left(d)


def one_line_exit_2(r: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def _run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([*CLI, "demo", "--dir", str(tmp_path / "demo"), *args], capture_output=True, text=True, timeout=120, cwd=REPO, env=env, check=False)


def test_fewer_than_two_vehicles_is_one_line_and_exit_2(tmp_path: Path) -> None:
    one_line_exit_2(_run(tmp_path, "--vehicles", "1"), "--vehicles", "2..255")


def test_busy_ports_are_one_line_and_no_fleet_is_left(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        mport = free_udp_port()
        one_line_exit_2(_run(tmp_path, "--port", str(port), "--mavlink-port", str(mport)), "--port", "in use")
        assert processes_with(f"udp:127.0.0.1:{mport}") == []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy_udp:
        busy_udp.bind(("127.0.0.1", 0))
        mport = busy_udp.getsockname()[1]
        one_line_exit_2(_run(tmp_path, "--port", "0", "--mavlink-port", str(mport)), "--mavlink-port", "in use")
    assert processes_with(f"udp:127.0.0.1:{mport}") == []
