"""``trajcast serve``: the REST service under uvicorn, with the MAVLink bridge when asked."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from trajcast.argtypes import int_in
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import ConfigError

log = logging.getLogger(__name__)


def add_service_commands(sub: Any, bench_sub: Any) -> None:
    bc = bench_sub.add_parser("conflicts", help="conflict detection: forecast-based and state-based vs all-pairs references")
    bc.add_argument("--json", action="store_true", help="print JSON instead of a table")
    bc.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    bh = bench_sub.add_parser("forecast-http", help="the REST service under HTTP load on loopback beside the in-process engine, and the live cycle")
    bh.add_argument("--json", action="store_true", help="print JSON instead of a table")
    bh.add_argument("--quick", action="store_true", help="small sizes and short runs (a smoke run)")
    bh.add_argument("--registry", type=Path, default=None, help="model registry (default: a temporary one with the built-in models only)")
    bh.add_argument("--vehicle-type", default=DEFAULT_VEHICLE_TYPE, help="the vehicle type whose model serves (default: %(default)s)")
    sv = sub.add_parser("serve", help="the REST service (forecasts, vehicles, conflicts, models)")
    sv.add_argument("--host", default=None, help="bind address (default: $TRAJCAST_HOST or 127.0.0.1)")
    sv.add_argument("--port", type=int_in(0, 65535), default=None, help="port (default: $TRAJCAST_PORT or 8000)")
    sv.add_argument("--mavlink", action="append", default=None, metavar="udpin:HOST:PORT", help="MAVLink listen address, repeatable")
    sv.add_argument("--no-auth", action="store_true", help="turn authentication off (local demo only; the service says so)")
    sv.add_argument("--env-file", type=Path, default=None, help="settings file (KEY=VALUE lines, TRAJCAST_* names)")
    sv.add_argument("--registry", type=Path, default=None, help="model registry directory")


def cmd_bench_conflicts(args: argparse.Namespace) -> int:
    import json

    from service.conflicts.bench import bench_conflicts, print_rows

    rows = bench_conflicts(quick=args.quick)
    if args.json:
        print(json.dumps({"rows": rows}, indent=2))
    else:
        print_rows(rows)
    return 0


def cmd_bench_forecast_http(args: argparse.Namespace) -> int:
    import json
    import math

    from service.bench_http import bench_forecast_http, print_rows, targets
    from trajcast.cli_models import configure_torch

    configure_torch()  # as `trajcast serve`, so that the in-process rows run the engine as the service does
    rows = bench_forecast_http(quick=args.quick, registry=args.registry, vehicle_type=args.vehicle_type)
    if args.json:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]
        print(json.dumps({"rows": clean, "targets": targets(rows)}, indent=2))
    else:
        print_rows(rows)
    return 0


def load_settings(args: argparse.Namespace) -> Any:
    """ServiceSettings from the environment / env file, then the command line; one error line if invalid."""
    from service.settings import load_settings

    overrides: dict[str, Any] = {}
    for name in ("host", "port", "mavlink", "registry"):
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    if args.no_auth:
        overrides["auth"] = False
    if args.env_file is not None and not args.env_file.is_file():
        raise ConfigError(f"--env-file: no such file: {args.env_file}")
    return load_settings(args.env_file, **overrides)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    _Server = _server_class()
    from service.app import AUTH_OFF_NOTICE, create_app

    settings = load_settings(args)
    app = create_app(settings)
    if not settings.auth:
        print(f"trajcast serve: {AUTH_OFF_NOTICE}", flush=True)
    where = f"http://{settings.host}:{settings.port}"
    print(f"trajcast serve: {where}  (docs {where}/docs)" + (f"; MAVLink on {', '.join(settings.mavlink)}" if settings.mavlink else ""), flush=True)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", lifespan="on")
    _Server(config).run()
    print("trajcast serve: stopped", flush=True)
    return 0


def _server_class() -> type:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server, but a SIGINT or SIGTERM ends in a clean exit 0 after the graceful
        shutdown (uvicorn re-raises the signal, which makes the exit status -15)."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            previous = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    return Server
