"""The ``trajcast`` command line: the parser, made of one module per command group, and the dispatch.

Every command module has ``register(sub)``, which adds its parsers to the top-level subparsers and
gives each runnable one ``func`` (the handler, ``args -> exit code``) and, where it needs them,
``needs_torch`` (torch's threads configured first) and ``passive_omp``. Bad input ends with one
line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from trajcast import __version__
from trajcast.cli import bench, calibrate, demo, flights, live, models, serve, simulate
from trajcast.errors import TrajcastError

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
COMMAND_GROUPS = (simulate, bench, calibrate, models, flights, live, serve, demo)  # in the order of `trajcast --help`


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        sys.stderr.write(f"trajcast: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="trajcast", description="Trajectory forecasts for small quadrotors.")
    parser.add_argument("--version", action="version", version=f"trajcast {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    parser.set_defaults(needs_torch=False, passive_omp=False)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)  # nested subparsers inherit _Parser
    for group in COMMAND_GROUPS:
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # Commands that serve requests beside other work (passive_omp): numba's parallel kernels run on
    # OpenMP (libgomp), whose idle threads spin after each parallel call. Measured in the forecast
    # engine (batches of 20): 0.51 ms of CPU per forecast spinning, 0.29 ms passive, the same wall
    # time; the spin took the core that uvicorn and the clients need. Long batch jobs (bench sim,
    # training) keep the default: there waking sleeping threads on every call cost up to 30 %
    # (bench sim, B = 100).
    if args.passive_omp:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads, at the first parallel call
    try:
        if args.needs_torch:
            from models.runtime import configure_torch

            configure_torch()
        return int(args.func(args))
    except TrajcastError as err:
        sys.stderr.write(f"trajcast: error: {err}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("trajcast: interrupted\n")
        return EXIT_INTERRUPTED
