"""Fixtures of the interop tests: `trajcast fleet` run as a subprocess, and free UDP ports.

The fleet's CLI contract: ``trajcast fleet --vehicles N --profile P --target udp:HOST:PORT
[--scenario FILE|NAME] [--speedup X]``. Vehicle i is MAVLink system i+1, component 1; it sends to
the target and answers whoever sends it commands.

A clean stop means: SIGTERM makes the fleet exit **with code 0** within ``STOP_TIMEOUT_S``. Exit code
-15 means the fleet did not handle SIGTERM (Python's default action killed it), and that fails the
test at teardown, as does any other non-zero code or a fleet that must be killed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.conftest import free_udp_port

REPO = Path(__file__).resolve().parents[2]
STOP_TIMEOUT_S = 10.0
DEFAULT_PROFILE = "paper-quadrotor"


@dataclass
class FleetRun:
    """One ``trajcast fleet`` subprocess; its stdout and stderr go to files (no pipe to fill up)."""

    proc: subprocess.Popen[bytes]
    args: list[str]
    port: int
    stdout: Path
    stderr: Path
    stopped: bool = field(default=False)

    def output(self, tail_chars: int = 3000) -> str:
        """The end of what the fleet printed so far (for failure messages)."""
        parts = []
        for name, path in (("stdout", self.stdout), ("stderr", self.stderr)):
            text = path.read_text(errors="replace") if path.exists() else ""
            parts.append(f"--- fleet {name} ---\n{text[-tail_chars:]}")
        return "\n".join(parts)

    def check_alive(self) -> None:
        """Fail now, with the fleet's output, if it has exited."""
        code = self.proc.poll()
        if code is not None:
            pytest.fail(f"`trajcast {' '.join(self.args)}` exited early with code {code}\n{self.output()}")

    def stop(self) -> int:
        """SIGTERM, then wait up to STOP_TIMEOUT_S; returns the exit code. A fleet that hangs is
        killed and an AssertionError raised."""
        if self.stopped:
            return self.proc.returncode
        self.stopped = True
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=STOP_TIMEOUT_S)
                raise AssertionError(f"the fleet did not exit within {STOP_TIMEOUT_S} s of SIGTERM; killed\n{self.output()}") from None
        return self.proc.returncode


@pytest.fixture
def udp_port() -> int:
    """A free UDP port for this test (instead of 14540, so tests and a real SITL don't clash)."""
    return free_udp_port()


@pytest.fixture(scope="session")
def free_port() -> Callable[[], int]:
    """:func:`free_udp_port`, for tests that need more than one port."""
    return free_udp_port


class FleetStarter:
    """Starts ``trajcast fleet`` subprocesses into a folder, and stops them all in :meth:`close`."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.runs: list[FleetRun] = []

    def __call__(
        self,
        port: int,
        vehicles: int = 1,
        speedup: float | None = None,
        profile: str = DEFAULT_PROFILE,
        scenario: str | None = None,
        host: str = "127.0.0.1",
    ) -> FleetRun:
        args = ["fleet", "--vehicles", str(vehicles), "--profile", profile, "--target", f"udp:{host}:{port}"]
        if scenario is not None:
            args += ["--scenario", scenario]
        if speedup is not None:
            args += ["--speedup", f"{speedup:g}"]
        n = len(self.runs)
        stdout, stderr = self.folder / f"fleet{n}.stdout", self.folder / f"fleet{n}.stderr"
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        with stdout.open("wb") as out, stderr.open("wb") as err:
            proc = subprocess.Popen([sys.executable, "-m", "trajcast.cli", *args], stdout=out, stderr=err, cwd=REPO, env=env)
        run = FleetRun(proc, args, port, stdout, stderr)
        self.runs.append(run)
        return run

    def close(self) -> None:
        """Stop every fleet; fail if one did not exit with code 0 after SIGTERM."""
        problems = []
        for run in self.runs:
            try:
                code = run.stop()
            except AssertionError as exc:
                problems.append(str(exc))
                continue
            if code != 0:
                why = " (SIGTERM not handled: killed by the signal)" if code == -signal.SIGTERM else ""
                problems.append(f"`trajcast {' '.join(run.args)}` exited with code {code} after SIGTERM, expected 0{why}\n{run.output()}")
        if problems:
            pytest.fail("\n\n".join(problems))


@pytest.fixture
def start_fleet(tmp_path: Path) -> Iterator[FleetStarter]:
    """Factory: ``start_fleet(port, vehicles=1, speedup=None, profile=..., scenario=None)`` starts
    ``trajcast fleet ... --target udp:127.0.0.1:PORT`` and returns its :class:`FleetRun`.

    Start the client (the listener on PORT) first when you can, as a ground station usually is; the
    fleet must cope either way. Every fleet started is stopped at teardown with SIGTERM, and must
    exit 0 (see the module docstring)."""
    starter = FleetStarter(tmp_path)
    yield starter
    starter.close()


@pytest.fixture(scope="module")
def start_fleet_module(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetStarter]:
    """:func:`start_fleet` for a fleet shared by the tests of one module (stopped after the last)."""
    starter = FleetStarter(tmp_path_factory.mktemp("fleet"))
    yield starter
    starter.close()


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05, fleet: FleetRun | None = None) -> None:
    """Poll ``predicate`` until it is true; fail with ``what`` after ``timeout_s`` (or as soon as the
    fleet, if given, has died)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return
        if fleet is not None:
            fleet.check_alive()
        if time.monotonic() > deadline:
            extra = f"\n{fleet.output()}" if fleet is not None else ""
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}{extra}")
        time.sleep(poll_s)


@pytest.fixture(scope="session")
def wait_for() -> Callable[..., None]:
    """:func:`wait_until`, for the test modules (they cannot import this conftest)."""
    return wait_until
