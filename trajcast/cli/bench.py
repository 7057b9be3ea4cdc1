"""``trajcast bench``: the table of benchmark subcommands (name, help, arguments, run function).

Each run function imports its benchmark when it runs, so that building the parser stays cheap, and
prints the benchmark's table (or ``--json``). ``needs_torch`` and ``passive_omp`` tell
:func:`trajcast.cli.main` what to set up before the run."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import ConfigError, FleetError


@dataclass(frozen=True)
class BenchCommand:
    """One ``trajcast bench NAME``: its help line, its arguments and what runs it."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    needs_torch: bool = False  # configure torch's threads first, as the model commands do
    passive_omp: bool = False  # idle OpenMP threads sleep instead of spinning (see trajcast.cli)


def _json_and_quick(quick_help: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--json", action="store_true", help="print JSON instead of a table")
        p.add_argument("--quick", action="store_true", help=quick_help)

    return add


def _fleet_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, nargs="+", default=[10, 50, 100, 150], help="fleet sizes to run (default: 10 50 100 150)")
    p.add_argument("--seconds", type=float, default=10.0, help="wall-clock seconds per size (default: 10)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _ingest_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, nargs="+", default=[250, 500, 1000], help="simulated vehicles per run (default: 250 500 1000)")
    p.add_argument("--seconds", type=float, default=5.0, help="seconds of traffic per run (default: 5)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _forecast_http_arguments(p: argparse.ArgumentParser) -> None:
    _json_and_quick("small sizes and short runs (a smoke run)")(p)
    p.add_argument("--registry", type=Path, default=None, help="model registry (default: a temporary one with the built-in models only)")
    p.add_argument("--vehicle-type", default=DEFAULT_VEHICLE_TYPE, help="the vehicle type whose model serves (default: %(default)s)")


def _print_json(report: object) -> None:
    print(json.dumps(report, indent=2))


def run_sim(args: argparse.Namespace) -> int:
    from trajcast.bench.sim import peak_rss_mib, print_rows, rows_as_dicts, run_bench

    rows = run_bench(quick=args.quick)
    if args.json:
        _print_json({"rows": rows_as_dicts(rows), "peak_rss_mib": peak_rss_mib()})
    else:
        print_rows(rows)
    return 0


def run_train(args: argparse.Namespace) -> int:
    from trajcast.bench.models import bench_train, print_rows

    rows = bench_train(quick=args.quick)
    if args.json:
        _print_json({"rows": [r.to_json() for r in rows]})
    else:
        print_rows(rows)
    return 0


def run_rollout(args: argparse.Namespace) -> int:
    from trajcast.bench.models import bench_rollout, print_rows

    rows = bench_rollout(quick=args.quick)
    if args.json:
        _print_json({"rows": [r.to_json() for r in rows]})
    else:
        print_rows(rows)
    return 0


def run_fleet(args: argparse.Namespace) -> int:
    from trajcast.bench.fleet import bench_fleet, print_rows

    if any(not (1 <= n <= 255) for n in args.vehicles):
        raise FleetError("--vehicles: each size must be in 1..255")
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise FleetError(f"--seconds must be positive, got {args.seconds}")
    rows = bench_fleet(args.vehicles, args.seconds)
    if args.json:
        _print_json({"rows": rows})
    else:
        print_rows(rows)
    return 0


def run_ingest(args: argparse.Namespace) -> int:
    from trajcast.bench.ingest import bench_ingest, print_rows

    if any(not (1 <= n <= 2000) for n in args.vehicles):
        raise FleetError("--vehicles: each size must be in 1..2000")
    if not (0 < args.seconds <= 600):
        raise FleetError(f"--seconds must be in (0, 600], got {args.seconds}")
    rows = bench_ingest(args.vehicles, args.seconds)
    if args.json:
        _print_json({"rows": rows})
    else:
        print_rows(rows)
    return 0


def _run_rows(module: str, bench: str) -> Callable[[argparse.Namespace], int]:
    """A bench whose ``bench(quick=...)`` returns JSON-ready rows that its ``print_rows`` prints."""

    def run(args: argparse.Namespace) -> int:
        import importlib

        mod = importlib.import_module(f"trajcast.bench.{module}")
        rows = getattr(mod, bench)(quick=args.quick)
        if args.json:
            _print_json({"rows": rows})
        else:
            mod.print_rows(rows)
        return 0

    return run


def run_forecast_http(args: argparse.Namespace) -> int:
    from trajcast.bench.forecast_http import bench_forecast_http, print_rows, targets

    rows = bench_forecast_http(quick=args.quick, registry=args.registry, vehicle_type=args.vehicle_type)
    if args.json:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]
        _print_json({"rows": clean, "targets": targets(rows)})
    else:
        print_rows(rows)
    return 0


def _intents_arguments(p: argparse.ArgumentParser) -> None:
    _json_and_quick("6 flights and 4 vehicles, conformance from setpoints only (a smoke run)")(p)
    p.add_argument("--flights", type=int, default=20, help="smooth-turn flights, 3 forecasts each (default: 20)")
    p.add_argument("--vehicles", type=int, default=8, help="fleet vehicles flying random missions (default: 8)")


def run_intents(args: argparse.Namespace) -> int:
    from trajcast.bench.intents import print_report, run

    if args.flights < 1 or args.vehicles < 1:
        raise ConfigError(f"--flights and --vehicles must be at least 1, got {args.flights} and {args.vehicles}")
    report = run(args.flights, args.vehicles, quick=args.quick)
    if args.json:
        _print_json(report)
    else:
        print_report(report)
    return 0


def _real_flights_arguments(p: argparse.ArgumentParser) -> None:
    default = Path(__file__).resolve().parents[3] / "shared" / "flights" / "nanobench"
    p.add_argument("--flights", type=Path, default=default, help="folder of real flight CSVs (default: ../shared/flights/nanobench beside the checkout)")
    p.add_argument("--train", action="append", default=None, help="flight name(s) to fit on, repeatable (default: B2_circle_medium_rep1)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run_real_flights(args: argparse.Namespace) -> int:
    from trajcast.bench.real_flights import bench_real_flights, print_report

    report = bench_real_flights(args.flights, args.train or ["B2_circle_medium_rep1"])
    if args.json:
        _print_json(report)
    else:
        print_report(report)
    return 0


def _cascade_arguments(p: argparse.ArgumentParser) -> None:
    default = Path(__file__).resolve().parents[3] / "shared" / "flights" / "nanobench"
    p.add_argument("--flights", type=Path, default=default, help="folder of real flight CSVs (default: ../shared/flights/nanobench beside the checkout)")
    p.add_argument("--train", action="append", default=None, help="a flight to fit on, repeatable: one fit each (default: the circle, then the Lissajous)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(train_default=["B2_circle_medium_rep1", "B10_lissajous_fast_rep1"])


def run_cascade(args: argparse.Namespace) -> int:
    from trajcast.bench.cascade import bench_cascade, print_report

    report = bench_cascade(args.flights, args.train or args.train_default)
    if args.json:
        _print_json(report)
    else:
        print_report(report)
    return 0


def _live_intent_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=6, help="smooth-turn fleet vehicles per path (default: 6)")
    p.add_argument("--seconds", type=float, default=120.0, help="how long forecasts are asked for (default: 120)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run_live_intent(args: argparse.Namespace) -> int:
    from trajcast.bench.live_intent import bench_live_intent, print_report

    if args.vehicles < 1 or not args.seconds > 0:
        raise ConfigError(f"--vehicles must be at least 1 and --seconds positive, got {args.vehicles} and {args.seconds}")
    report = bench_live_intent(args.vehicles, args.seconds)
    if args.json:
        _print_json(report)
    else:
        print_report(report)
    return 0


def _fit_arguments(size: str, size_default: int, size_help: str, write_help: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument(f"--{size}", type=int, default=size_default, help=f"{size_help} (default: {size_default})")
        p.add_argument("--write", action="store_true", help=write_help)
        p.add_argument("--json", action="store_true", help="print JSON instead of a table")

    return add


def _run_fit(module: str, size: str, minimum: int, keyword: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        import importlib

        bench = importlib.import_module(f"trajcast.bench.{module}")
        n = getattr(args, size)
        if n < minimum:
            raise ConfigError(f"--{size} must be at least {minimum}, got {n}")
        report = bench.run(**{keyword: n}, write=args.write)
        if args.json:
            _print_json(report)
        else:
            bench.print_report(report)
        return 0

    return run


def _scale_arguments(p: argparse.ArgumentParser) -> None:
    _json_and_quick("20 fleet vehicles, short windows, a 300-vehicle cycle (a smoke run)")(p)
    p.add_argument("--vehicles", type=int, default=None, help="vehicles the fleets fly, real time (default: 50; --quick: 20)")
    p.add_argument("--cycle-vehicles", type=int, nargs="*", default=None, help="sizes of the in-process cycle rows (default: 1000 5000; --quick: 300)")


def run_scale(args: argparse.Namespace) -> int:
    from trajcast.bench.scale import bench_scale, print_rows

    if args.vehicles is not None and not (1 <= args.vehicles <= 2000):
        raise ConfigError(f"--vehicles must be in 1..2000, got {args.vehicles}")
    if args.cycle_vehicles is not None and any(not (1 <= n <= 20_000) for n in args.cycle_vehicles):
        raise ConfigError("--cycle-vehicles: each size must be in 1..20000")
    rows = bench_scale(quick=args.quick, vehicles=args.vehicles, cycle_sizes=args.cycle_vehicles)
    if args.json:
        _print_json({"rows": rows})
    else:
        print_rows(rows)
    return 0


BENCHES: tuple[BenchCommand, ...] = (
    BenchCommand("sim", "simulator throughput, batched vs per-vehicle reference", _json_and_quick("fewer steps (a smoke run)"), run_sim),
    BenchCommand(
        "train", "training and fine-tuning time per model family and preset", _json_and_quick("small sizes (a smoke run)"), run_train, needs_torch=True
    ),
    BenchCommand("rollout", "open-loop rollout and one-step speed per family", _json_and_quick("small sizes (a smoke run)"), run_rollout, needs_torch=True),
    BenchCommand(
        "real-flights",
        "calibrated physics, fine-tuned, sim-only and real-only models against the baselines on held-out real flights",
        _real_flights_arguments,
        run_real_flights,
        needs_torch=True,
    ),
    BenchCommand(
        "cascade",
        "the PID-cascade physics and the calibrated profile, each fitted on one real flight, against the baselines on every other",
        _cascade_arguments,
        run_cascade,
    ),
    BenchCommand(
        "intent",
        "forecasts by intent source (declared plan, streamed setpoints, nothing) with their interval coverage; fits the intent spread",
        _fit_arguments(
            "flights",
            400,
            "simulated flights per seed, 3 forecasts each",
            "fit the intent spread on these flights and the missions bench's, and store it as service/intent_spread.json",
        ),
        _run_fit("intent", "flights", 10, "n_flights"),
        needs_torch=True,
    ),
    BenchCommand(
        "missions",
        "forecasts of simulated vehicles flying missions: the mission known (intent: mission) or not, beside the baselines, with interval coverage",
        _fit_arguments(
            "vehicles",
            36,
            "simulated vehicles per half (fit, test), each flying its own mission",
            "fit the intent spread on these missions and the intent bench's flights, and store it",
        ),
        _run_fit("missions", "vehicles", 2, "n_vehicles"),
        needs_torch=True,
    ),
    BenchCommand(
        "live-intent",
        "live forecasts of undeclared smooth-turn fleet traffic through trajcast serve, direct and through MAVProxy: error and interval coverage",
        _live_intent_arguments,
        run_live_intent,
    ),
    BenchCommand(
        "intents",
        "operational intents drawn from forecasts: coverage at 0.9/0.95/0.99 beside fixed-buffer intents, and conformance warnings before exits",
        _intents_arguments,
        run_intents,
        needs_torch=True,
    ),
    BenchCommand("fleet", "simulated vehicles in one process: can they keep real time at PX4's default rates?", _fleet_arguments, run_fleet),
    BenchCommand("ingest", "sustained MAVLink ingest on loopback: the bridge vs plain pymavlink, loss and CPU", _ingest_arguments, run_ingest),
    BenchCommand(
        "conflicts",
        "conflict detection: forecast-based and state-based vs all-pairs references",
        _json_and_quick("small sizes (a smoke run)"),
        _run_rows("conflicts", "bench_conflicts"),
    ),
    BenchCommand(
        "stream",
        "the live stream per client: bytes/s and CPU per cycle at 200, 1,000, 10,000 vehicles, full snapshots vs deltas of a zoomed view",
        _json_and_quick("200 and 1,000 vehicles, 3 cycles (a smoke run)"),
        _run_rows("stream", "bench_stream"),
    ),
    BenchCommand(
        "forecast-http",
        "the REST service under HTTP load on loopback beside the in-process engine, and the live cycle",
        _forecast_http_arguments,
        run_forecast_http,
        # as `trajcast serve`, so that the in-process rows run the engine as the service does
        needs_torch=True,
        passive_omp=True,
    ),
    BenchCommand(
        "scale",
        "CPU, Redis operations and bytes per vehicle-second and the live cycle: one process vs 1, 2, 3 replicas on one redis-server",
        _scale_arguments,
        run_scale,
        needs_torch=True,  # the in-process cycle rows run the engine as `trajcast serve` does
        passive_omp=True,
    ),
)


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="what", required=True)
    for b in BENCHES:
        p = bench_sub.add_parser(b.name, help=b.help)
        b.add_arguments(p)
        p.set_defaults(func=b.run, needs_torch=b.needs_torch, passive_omp=b.passive_omp)
