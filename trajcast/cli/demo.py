"""``trajcast demo``: the service with built-in defaults and a simulated fleet, on loopback.

One command shows the whole system: the REST service (SQLite flight recording, a registry with the
shipped pretrained models, authentication off with a loud notice) listening for MAVLink on
127.0.0.1, and a ``trajcast fleet`` subprocess flying the ``converging`` scenario into it (plus
smooth-turn vehicles nearby with ``--vehicles N``). It prints the URLs and example ``curl`` calls,
and on Ctrl-C or SIGTERM stops the fleet, shuts the service down gracefully and exits 0. If the
fleet dies on its own, the demo says so, stops the service and exits 1.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajcast.cli.argtypes import float_in, int_in
from trajcast.defaults import DEFAULT_VEHICLE_TYPE, data_dir
from trajcast.errors import ConfigError

log = logging.getLogger(__name__)

HOST = "127.0.0.1"  # the demo never listens beyond loopback: auth is off
DEFAULT_PORT = 8000
DEFAULT_MAVLINK_PORT = 14550
DEFAULT_VEHICLES = 2  # the converging pair
# The pair loses separation at fleet t = 60.1 s. Skipping the first 30 s (take-off and the start of
# the head-on run) puts the alert about 30 s after start-up, with the vehicles already airborne.
DEFAULT_SKIP_S = 30.0
SCENARIO = "converging"
FLEET_STOP_TIMEOUT_S = 10.0  # SIGTERM, then SIGKILL after this long
GRACEFUL_SHUTDOWN_S = 5.0  # open connections (the web view's stream) get this long to finish
EXIT_FLEET_DIED = 1
EXIT_SERVICE_FAILED = 1
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def default_demo_dir() -> Path:
    """``$XDG_DATA_HOME/trajcast/demo``, else ``~/.local/share/trajcast/demo`` (the registry's base)."""
    return data_dir() / "demo"


def register(sub: argparse._SubParsersAction) -> None:
    dm = sub.add_parser("demo", help="the service and a simulated fleet on loopback, auth off: the quickest look at trajcast")
    dm.add_argument("--port", type=int_in(0, 65535), default=DEFAULT_PORT, metavar="P", help=f"HTTP port on {HOST} (default: {DEFAULT_PORT}; 0: a free one)")
    dm.add_argument(
        "--vehicles",
        type=int_in(DEFAULT_VEHICLES, 255, "an integer (vehicles)"),
        default=DEFAULT_VEHICLES,
        metavar="N",
        help="simulated vehicles: the converging pair, plus N - 2 flying smooth-turn missions nearby (default: 2)",
    )
    dm.add_argument(
        "--mavlink-port",
        type=int_in(0, 65535),
        default=DEFAULT_MAVLINK_PORT,
        metavar="P",
        help=f"UDP port the service listens on for MAVLink, on {HOST} (default: {DEFAULT_MAVLINK_PORT}; 0: a free one)",
    )
    dm.add_argument("--dir", type=Path, default=None, help="where the model registry and flights.sqlite live (default: ~/.local/share/trajcast/demo)")
    dm.add_argument(
        "--skip",
        type=float_in(0.0, 3600.0),
        default=DEFAULT_SKIP_S,
        metavar="S",
        help=f"fast-forward the fleet's first SKIP seconds; the pair loses separation at t = 60.1 s (default: {DEFAULT_SKIP_S:g})",
    )
    dm.set_defaults(func=cmd_demo, passive_omp=True)


@dataclass(frozen=True)
class Example:
    """One example call: what it does and its argv (printed shell-quoted)."""

    what: str
    argv: list[str]

    def line(self) -> str:
        return shlex.join(self.argv)


def example_calls(base: str) -> list[Example]:
    """The curl calls the demo prints (and its test runs)."""
    body = {
        "vehicle_type": DEFAULT_VEHICLE_TYPE,
        "history": {"t_s": [0.0, 0.5, 1.0], "positions_m": [[0, 0, 10]] * 3, "setpoints_m": [[0, 0, 10]] * 3},
        "plan": {"waypoints": [{"t_s": 11.0, "position_m": [50, 0, 10]}]},
        "horizon_s": 20,
        "step_s": 2,
    }
    post = ["curl", "-s", "-X", "POST", f"{base}/v1/forecasts", "-H", "Content-Type: application/json", "-d", json.dumps(body, separators=(",", ":"))]
    return [
        Example("the live vehicles", ["curl", "-s", f"{base}/v1/vehicles"]),
        Example("conflicts among their forecasts", ["curl", "-s", f"{base}/v1/conflicts"]),
        Example("vehicle 1's live forecast, 30 s ahead", ["curl", "-s", f"{base}/v1/vehicles/1/forecast?horizon_s=30"]),
        Example("a forecast from a submitted history and plan", post),
    ]


def _reserve_tcp(port: int) -> socket.socket:
    """The service's listening socket, bound now: a busy port fails here, before anything starts."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((HOST, port))
    except OSError as err:
        sock.close()
        reason = "in use" if err.errno == errno.EADDRINUSE else err.strerror
        raise ConfigError(f"--port: cannot listen on {HOST}:{port}: {reason}") from err
    return sock


def _free_udp(port: int) -> int:
    """``port`` if it is free on HOST (0: pick one); the bridge binds it moments later."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
        except OSError as err:
            reason = "in use" if err.errno == errno.EADDRINUSE else err.strerror
            raise ConfigError(f"--mavlink-port: cannot listen on udp {HOST}:{port}: {reason} (--mavlink-port 0 picks a free one)") from err
        return int(s.getsockname()[1])


def _die_with_parent(parent: int) -> Callable[[], None] | None:
    """A preexec_fn that has Linux end the fleet when the demo dies without cleaning up (SIGKILL).

    Only while the demo has no other thread (preexec_fn is unsafe with threads) and on Linux."""
    if not sys.platform.startswith("linux") or threading.active_count() > 1:
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def preexec() -> None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the demo died before prctl: nobody will signal us
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


class FleetProcess:
    """The ``trajcast fleet`` subprocess, in its own session (a terminal's Ctrl-C reaches the demo
    only, which stops the fleet itself), with a watcher that reports an unexpected exit."""

    def __init__(self, argv: list[str]) -> None:
        self.argv = argv
        self.stopping = threading.Event()
        self.died: int | None = None  # its exit code, when it ended before we stopped it
        # One numba thread unless the user chose: a demo-sized fleet steps in about 0.6 ms so, but
        # 3.5-7 ms with two threads on a 2-core machine that is busy (measured; the service and
        # the fleet share it), which made --skip 30 take 20 s instead of 2.
        env = {"NUMBA_NUM_THREADS": "1", **os.environ}
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=env, start_new_session=True, preexec_fn=_die_with_parent(os.getpid()))  # noqa: PLW1509
        self._watcher: threading.Thread | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def watch(self, on_death: Callable[[int], None]) -> None:
        def run() -> None:
            code = self.proc.wait()
            if not self.stopping.is_set():
                self.died = code
                on_death(code)

        self._watcher = threading.Thread(target=run, name="fleet-watch", daemon=True)
        self._watcher.start()

    def stop(self) -> None:
        self.stopping.set()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=FLEET_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("the fleet did not stop within %.0f s of SIGTERM: killing it", FLEET_STOP_TIMEOUT_S)
                self.proc.kill()
                self.proc.wait()


def _banner(base: str, mavlink: str, demo_dir: Path, fleet: FleetProcess, n_vehicles: int, skip_s: float, loss_t_s: float | None) -> list[str]:
    from service.app import AUTH_OFF_NOTICE

    stars = "*" * (len(AUTH_OFF_NOTICE) + 6)
    extra = n_vehicles - 2
    fleet_text = f"{n_vehicles} simulated vehicles (pid {fleet.pid}): the converging pair, sysids 1 and 2" + (
        f", and {extra} on smooth-turn missions nearby" if extra else ""
    )
    lines = [
        "",
        stars,
        f"*  {AUTH_OFF_NOTICE}  *",
        stars,
        "",
        f"trajcast demo: serving on {base}",
        f"  web view   {base}/",
        f"  API docs   {base}/docs",
        f"  MAVLink    {mavlink}  (the fleet sends here; so can your own vehicles)",
        f"  data       {demo_dir}  (model registry, flights.sqlite)",
        f"  fleet      {fleet_text}",
    ]
    if loss_t_s is not None:
        ahead = loss_t_s - skip_s
        when = f"about {ahead:.0f} s after the fleet's start" if ahead > 0 else "already behind it (--skip)"
        lines.append(f"             they lose separation at fleet time t = {loss_t_s:g} s, {when} (the first {skip_s:g} s were skipped)")
    lines += ["", "Try:"]
    for ex in example_calls(base):
        lines += [f"  # {ex.what}", f"  {ex.line()}"]
    lines += ["", "Ctrl-C to stop.", ""]
    return lines


def cmd_demo(args: argparse.Namespace) -> int:
    # A Ctrl-C or SIGTERM while the imports and the model load (seconds) is noted and honoured
    # as one later: the fleet is stopped, the exit is clean.
    stop_requested = threading.Event()
    previous = {sig: signal.signal(sig, lambda _sig, _frame: stop_requested.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _demo(args, stop_requested)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _demo(args: argparse.Namespace, stop_requested: threading.Event) -> int:
    from sim.fleet.scenario import load_scenario

    demo_dir: Path = (args.dir or default_demo_dir()).expanduser()
    try:
        demo_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--dir: cannot create {demo_dir}: {err.strerror}") from err
    scenario = load_scenario(SCENARIO, args.vehicles, DEFAULT_VEHICLE_TYPE)  # checked here, flown by the subprocess
    loss_t_s = scenario.expect_loss.t_s if scenario.expect_loss is not None else None
    http_sock = _reserve_tcp(args.port)
    port = int(http_sock.getsockname()[1])
    try:
        mavlink_port = _free_udp(args.mavlink_port)
        fleet_argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", SCENARIO, "--vehicles", str(args.vehicles)]
        fleet_argv += ["--target", f"udp:{HOST}:{mavlink_port}", "--bind", HOST, "--skip", f"{args.skip:g}"]
        # started first, so that its start-up (numba) overlaps the service's (torch, the model)
        fleet = FleetProcess(fleet_argv)
    except BaseException:
        http_sock.close()
        raise
    code = 0
    try:
        from models.runtime import configure_torch
        from service.settings import load_settings

        configure_torch()
        settings = load_settings(
            hint=" (from the environment?)",
            host=HOST,
            port=port,
            mavlink=[f"udpin:{HOST}:{mavlink_port}"],
            reference=scenario.reference,  # the API's ENU frame is the scenario's
            registry=demo_dir / "registry",
            flights_db=demo_dir / "flights.sqlite",
            auth=False,
        )
        banner = _banner(f"http://{HOST}:{port}", f"udpin:{HOST}:{mavlink_port}", demo_dir, fleet, args.vehicles, args.skip, loss_t_s)
        code = _serve(settings, http_sock, fleet, banner, stop_requested)
    finally:
        fleet.stop()
        http_sock.close()
    print("trajcast demo: stopped", flush=True)
    return code


def _serve(settings: Any, sock: socket.socket, fleet: FleetProcess, banner: list[str], stop_requested: threading.Event) -> int:
    """Run the service in this thread until a signal or the fleet's death; the exit code."""
    import uvicorn

    from service.app import create_app
    from trajcast.cli.serve import server_class

    base = server_class()

    class DemoServer(base):  # type: ignore[misc, valid-type]
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets=sockets)
            if self.started and not self.should_exit:
                print("\n".join(banner), flush=True)

    config = uvicorn.Config(create_app(settings), log_level="warning", lifespan="on", timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
    server = DemoServer(config)
    # a signal before uvicorn installs its handlers (while the app loads) stops it just the same
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, server.handle_exit)
    if stop_requested.is_set():
        return 0

    def on_fleet_death(code: int) -> None:
        sys.stderr.write(f"trajcast demo: error: the simulated fleet exited unexpectedly (exit code {code}); stopping the service\n")
        sys.stderr.flush()
        server.should_exit = True

    fleet.watch(on_fleet_death)
    try:
        server.run(sockets=[sock])
    except SystemExit as exc:  # uvicorn's start-up failure (the lifespan failed; its error is logged above)
        if fleet.died is None:
            sys.stderr.write(f"trajcast demo: error: the service did not start (exit code {exc.code})\n")
            return EXIT_SERVICE_FAILED
    return EXIT_FLEET_DIED if fleet.died is not None else 0
