"""The ``trajcast`` command line. Bad input ends with one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from trajcast import __version__
from trajcast.argtypes import float_in, int_in
from trajcast.cli_demo import add_demo_command, cmd_demo
from trajcast.cli_flights import add_flight_commands, cmd_flights
from trajcast.cli_live import add_live_commands, cmd_bench_fleet, cmd_bench_ingest, cmd_bridge, cmd_fleet
from trajcast.cli_models import add_model_commands, cmd_evaluate, cmd_finetune, cmd_models, cmd_predict, cmd_reproduce, cmd_train, configure_torch
from trajcast.cli_service import add_service_commands, cmd_bench_conflicts, cmd_bench_forecast_http, cmd_serve
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import TrajcastError

log = logging.getLogger("trajcast")

EXIT_USAGE = 2
# Commands that serve requests beside other work: numba's parallel kernels run on OpenMP (libgomp),
# whose idle threads spin after each parallel call. Measured in the forecast engine (batches of 20):
# 0.51 ms of CPU per forecast spinning, 0.29 ms passive, the same wall time; the spin took the core
# that uvicorn and the clients need. Long batch jobs (bench sim, training) keep the default: there
# waking sleeping threads on every call cost up to 30 % (bench sim, B = 100).
PASSIVE_OMP_COMMANDS = frozenset({"serve", "demo", "bridge"})
MODEL_COMMANDS = frozenset({"train", "finetune", "predict", "evaluate", "models", "reproduce"})


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        sys.stderr.write(f"trajcast: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


_positive_int = int_in(1)
_seconds = float_in(0.0, what="a positive number of seconds", lo_open=True)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="trajcast", description="Trajectory forecasts for small quadrotors.")
    parser.add_argument("--version", action="version", version=f"trajcast {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser("simulate", help="generate a dataset of simulated flights")
    sim.add_argument("--profile", default=DEFAULT_VEHICLE_TYPE, help="vehicle profile name or .toml path (default: %(default)s)")
    sim.add_argument("--flights", type=_positive_int, default=100, help="number of flights (default: 100)")
    sim.add_argument("--duration", type=_seconds, default=None, help="seconds per flight (default: the scenario's)")
    sim.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    sim.add_argument("--scenario", default="smooth-turn", help="scenario name (default: smooth-turn, the paper's dataset)")
    sim.add_argument("--substeps", type=_positive_int, default=1, help="plant substeps per 0.01 s control period")
    sim.add_argument("--format", choices=("npz", "csv"), default="npz", help="npz arrays, or one standard flight CSV per flight")
    sim.add_argument("--out", required=True, type=Path, help="output directory")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")

    plot = sub.add_parser("plot", help="draw figures")
    plot_sub = plot.add_subparsers(dest="what", required=True, parser_class=_Parser)
    pf = plot_sub.add_parser("flight", help="desired vs actual, tracking error and wind of one flight (Figure 4)")
    pf.add_argument("file", type=Path, help="a flight CSV, or a dataset directory / flights.npz")
    pf.add_argument("--flight", type=int, default=0, help="flight index within a dataset (default: 0)")
    pf.add_argument("--out", required=True, type=Path, help="output PNG")

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="what", required=True, parser_class=_Parser)
    bs = bench_sub.add_parser("sim", help="simulator throughput, batched vs per-vehicle reference")
    bs.add_argument("--json", action="store_true", help="print JSON instead of a table")
    bs.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    model_benches = {"train": "training and fine-tuning time per model family and preset", "rollout": "open-loop rollout and one-step speed per family"}
    for what, text in model_benches.items():
        bm = bench_sub.add_parser(what, help=text)
        bm.add_argument("--json", action="store_true", help="print JSON instead of a table")
        bm.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    add_model_commands(sub, _Parser)
    add_flight_commands(sub, _Parser)
    add_live_commands(sub, _Parser, bench_sub)
    add_service_commands(sub, bench_sub)
    add_demo_command(sub)
    return parser


def _cmd_simulate(args: argparse.Namespace) -> int:
    from sim.dataset import DatasetFormat, generate
    from sim.params import load_profile
    from sim.simulator import SimConfig

    profile = load_profile(args.profile)
    dataset = generate(
        profile,
        args.flights,
        args.duration,
        seed=args.seed,
        scenario=args.scenario,
        config=SimConfig(substeps=args.substeps),
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    out = dataset.save(args.out, DatasetFormat(args.format))
    err = [f.tracking_error_m().mean() for f in dataset.flights()]
    print(f"wrote {dataset.n_flights} flights x {dataset.t_s.size} samples ({args.scenario}, {profile.name}) to {out}")
    print(f"mean tracking error {sum(err) / len(err):.3f} m")
    return 0


def _cmd_plot_flight(args: argparse.Namespace) -> int:
    from sim.dataset import Dataset
    from sim.flight import Flight
    from sim.plot import plot_flight

    path: Path = args.file
    if path.suffix.lower() == ".csv":
        flight = Flight.from_csv(path)
        title = f"{path.name}"
    else:
        flight = Dataset.load(path).flight(args.flight)
        title = f"{path} flight {args.flight}"
    out = plot_flight(flight, args.out, title=f"{title}: desired vs actual, tracking error, wind")
    print(f"wrote {out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "sim":
        return _cmd_bench_sim(args)
    if args.what == "fleet":
        return cmd_bench_fleet(args)
    if args.what == "ingest":
        return cmd_bench_ingest(args)
    if args.what == "conflicts":
        return cmd_bench_conflicts(args)
    if args.what == "forecast-http":
        return cmd_bench_forecast_http(args)
    from models.bench import bench_rollout, bench_train, print_rows

    rows = bench_train(quick=args.quick) if args.what == "train" else bench_rollout(quick=args.quick)
    if args.json:
        print(json.dumps({"rows": [r.to_json() for r in rows]}, indent=2))
    else:
        print_rows(rows)
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from sim.bench import peak_rss_mib, rows_as_dicts, run_bench

    rows = run_bench(quick=args.quick)
    if args.json:
        print(json.dumps({"rows": rows_as_dicts(rows), "peak_rss_mib": peak_rss_mib()}, indent=2))
        return 0
    header = f"{'case':<40} {'implementation':<22} {'vehicles':>8} {'steps':>7} {'seconds':>9} {'vehicle-steps/s':>16} {'peak MiB':>9}"
    print(header)
    print("-" * len(header))
    for r in rows:
        rate = f"{r.vehicle_steps_per_s:,.0f}" if r.vehicle_steps_per_s else "-"
        print(f"{r.case:<40} {r.implementation:<22} {r.vehicles:>8} {r.steps:>7} {r.seconds:>9.4f} {rate:>16} {r.peak_traced_mib:>9.1f}")
    by_b = {}
    for r in rows:
        if r.case.startswith("step"):
            by_b.setdefault(r.vehicles, {})[r.implementation] = r.vehicle_steps_per_s
    for b, v in sorted(by_b.items()):
        if len(v) == 2:
            print(f"B={b}: batched / reference = {v['batched kernel'] / v['per-vehicle reference']:,.0f}x")
    print(f"process peak RSS {peak_rss_mib():.0f} MiB")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    handlers = {
        "simulate": _cmd_simulate,
        "plot": _cmd_plot_flight,
        "bench": _cmd_bench,
        "train": cmd_train,
        "finetune": cmd_finetune,
        "predict": cmd_predict,
        "evaluate": cmd_evaluate,
        "models": cmd_models,
        "reproduce": cmd_reproduce,
        "flights": cmd_flights,
        "fleet": cmd_fleet,
        "bridge": cmd_bridge,
        "serve": cmd_serve,
        "demo": cmd_demo,
    }
    if args.command in PASSIVE_OMP_COMMANDS or (args.command == "bench" and args.what == "forecast-http"):
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads, at the first parallel call
    try:
        if args.command in MODEL_COMMANDS or args.command == "serve" or (args.command == "bench" and args.what in ("train", "rollout")):
            configure_torch()
        return handlers[args.command](args)
    except TrajcastError as err:
        sys.stderr.write(f"trajcast: error: {err}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("trajcast: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
