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
from trajcast.errors import FleetError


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
    from trajcast.bench.sim import peak_rss_mib, rows_as_dicts, run_bench

    rows = run_bench(quick=args.quick)
    if args.json:
        _print_json({"rows": rows_as_dicts(rows), "peak_rss_mib": peak_rss_mib()})
        return 0
    header = f"{'case':<40} {'implementation':<22} {'vehicles':>8} {'steps':>7} {'seconds':>9} {'vehicle-steps/s':>16} {'peak MiB':>9}"
    print(header)
    print("-" * len(header))
    for r in rows:
        rate = f"{r.vehicle_steps_per_s:,.0f}" if r.vehicle_steps_per_s else "-"
        print(f"{r.case:<40} {r.implementation:<22} {r.vehicles:>8} {r.steps:>7} {r.seconds:>9.4f} {rate:>16} {r.peak_traced_mib:>9.1f}")
    by_b: dict[int, dict[str, float]] = {}
    for r in rows:
        if r.case.startswith("step"):
            by_b.setdefault(r.vehicles, {})[r.implementation] = r.vehicle_steps_per_s
    for b, v in sorted(by_b.items()):
        if len(v) == 2:
            print(f"B={b}: batched / reference = {v['batched kernel'] / v['per-vehicle reference']:,.0f}x")
    print(f"process peak RSS {peak_rss_mib():.0f} MiB")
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
    from trajcast.bench.fleet import bench_fleet

    if any(not (1 <= n <= 255) for n in args.vehicles):
        raise FleetError("--vehicles: each size must be in 1..255")
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise FleetError(f"--seconds must be positive, got {args.seconds}")
    rows = bench_fleet(args.vehicles, args.seconds)
    if args.json:
        _print_json({"rows": rows})
        return 0
    header = (
        f"{'vehicles':>8} {'wall s':>7} {'fleet s':>8} {'real-time':>9} {'late %':>7} {'max lag ms':>10} "
        f"{'CPU %':>6} {'msg/s sent':>11} {'expected':>9} {'datagrams/s':>11}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['vehicles']:>8} {r['wall_s']:>7.1f} {r['fleet_s']:>8.1f} {r['realtime_factor']:>9.3f} {r['late_pct']:>7.2f} {r['max_lag_ms']:>10.1f} "
            f"{r['cpu_pct']:>6.0f} {r['msg_per_s']:>11,.0f} {r['expected_msg_per_s']:>9,.0f} {r['datagrams_per_s']:>11,.0f}"
        )
    return 0


def run_ingest(args: argparse.Namespace) -> int:
    from trajcast.bench.ingest import bench_ingest

    if any(not (1 <= n <= 2000) for n in args.vehicles):
        raise FleetError("--vehicles: each size must be in 1..2000")
    if not (0 < args.seconds <= 600):
        raise FleetError(f"--seconds must be in (0, 600], got {args.seconds}")
    rows = bench_ingest(args.vehicles, args.seconds)
    if args.json:
        _print_json({"rows": rows})
        return 0
    header = (
        f"{'implementation':<10} {'vehicles':>8} {'offered msg/s':>13} {'sent msg/s':>11} {'received msg/s':>14} {'applied msg/s':>13} {'loss %':>7} "
        f"{'kernel drops':>12} {'tracked':>7} {'rx CPU %':>8} {'tx CPU %':>8} {'datagrams/s':>11}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['implementation']:<10} {r['vehicles']:>8} {r['offered_msg_per_s']:>13,.0f} {r['sent_msg_per_s']:>11,.0f} {r['received_msg_per_s']:>14,.0f} "
            f"{r['applied_msg_per_s']:>13,.0f} {r['loss_pct']:>7.2f} {r['kernel_drops']:>12} {r['vehicles_tracked']:>7} "
            f"{r['receiver_cpu_pct']:>8.0f} {r['sender_cpu_pct']:>8.0f} "
            f"{r['datagrams_per_s']:>11,.0f}"
        )
    return 0


def run_conflicts(args: argparse.Namespace) -> int:
    from trajcast.bench.conflicts import bench_conflicts, print_rows

    rows = bench_conflicts(quick=args.quick)
    if args.json:
        _print_json({"rows": rows})
    else:
        print_rows(rows)
    return 0


def run_forecast_http(args: argparse.Namespace) -> int:
    from trajcast.bench.forecast_http import bench_forecast_http, print_rows, targets

    rows = bench_forecast_http(quick=args.quick, registry=args.registry, vehicle_type=args.vehicle_type)
    if args.json:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]
        _print_json({"rows": clean, "targets": targets(rows)})
    else:
        print_rows(rows)
    return 0


BENCHES: tuple[BenchCommand, ...] = (
    BenchCommand("sim", "simulator throughput, batched vs per-vehicle reference", _json_and_quick("fewer steps (a smoke run)"), run_sim),
    BenchCommand(
        "train", "training and fine-tuning time per model family and preset", _json_and_quick("small sizes (a smoke run)"), run_train, needs_torch=True
    ),
    BenchCommand("rollout", "open-loop rollout and one-step speed per family", _json_and_quick("small sizes (a smoke run)"), run_rollout, needs_torch=True),
    BenchCommand("fleet", "simulated vehicles in one process: can they keep real time at PX4's default rates?", _fleet_arguments, run_fleet),
    BenchCommand("ingest", "sustained MAVLink ingest on loopback: the bridge vs plain pymavlink, loss and CPU", _ingest_arguments, run_ingest),
    BenchCommand(
        "conflicts",
        "conflict detection: forecast-based and state-based vs all-pairs references",
        _json_and_quick("small sizes (a smoke run)"),
        run_conflicts,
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
)


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="what", required=True)
    for b in BENCHES:
        p = bench_sub.add_parser(b.name, help=b.help)
        b.add_arguments(p)
        p.set_defaults(func=b.run, needs_torch=b.needs_torch, passive_omp=b.passive_omp)
