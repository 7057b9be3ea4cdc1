"""``trajcast serve``: the REST service under uvicorn, with the MAVLink bridge when asked."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from trajcast.cli.argtypes import int_in
from trajcast.errors import ConfigError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    sv = sub.add_parser("serve", help="the REST service (forecasts, vehicles, conflicts, models)")
    sv.add_argument("--host", default=None, help="bind address (default: $TRAJCAST_HOST or 127.0.0.1)")
    sv.add_argument("--port", type=int_in(0, 65535), default=None, help="port (default: $TRAJCAST_PORT or 8000)")
    sv.add_argument("--mavlink", action="append", default=None, metavar="udpin:HOST:PORT", help="MAVLink listen address, repeatable")
    sv.add_argument("--no-auth", action="store_true", help="turn authentication off (local demo only; the service says so)")
    sv.add_argument("--env-file", type=Path, default=None, help="settings file (KEY=VALUE lines, TRAJCAST_* names)")
    sv.add_argument("--registry", type=Path, default=None, help="model registry directory")
    sv.set_defaults(func=cmd_serve, needs_torch=True, passive_omp=True)


def settings_from_args(args: argparse.Namespace) -> Any:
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

    _Server = server_class()
    from service.app import AUTH_OFF_NOTICE, create_app

    settings = settings_from_args(args)
    app = create_app(settings)
    if not settings.auth:
        print(f"trajcast serve: {AUTH_OFF_NOTICE}", flush=True)
    where = f"http://{settings.host}:{settings.port}"
    print(f"trajcast serve: {where}  (docs {where}/docs)" + (f"; MAVLink on {', '.join(settings.mavlink)}" if settings.mavlink else ""), flush=True)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", lifespan="on")
    _Server(config).run()
    print("trajcast serve: stopped", flush=True)
    return 0


def server_class() -> type:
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
