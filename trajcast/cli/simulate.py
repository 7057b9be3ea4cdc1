"""``trajcast simulate`` (a dataset of simulated flights) and ``trajcast plot flight`` (Figure 4)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from trajcast.cli.argtypes import float_in, int_in
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

_positive_int = int_in(1)
_seconds = float_in(0.0, what="a positive number of seconds", lo_open=True)


def register(sub: argparse._SubParsersAction) -> None:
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
    sim.set_defaults(func=cmd_simulate)

    plot = sub.add_parser("plot", help="draw figures")
    plot_sub = plot.add_subparsers(dest="what", required=True)
    pf = plot_sub.add_parser("flight", help="desired vs actual, tracking error and wind of one flight (Figure 4)")
    pf.add_argument("file", type=Path, help="a flight CSV, or a dataset directory / flights.npz")
    pf.add_argument("--flight", type=int, default=0, help="flight index within a dataset (default: 0)")
    pf.add_argument("--out", required=True, type=Path, help="output PNG")
    pf.set_defaults(func=cmd_plot_flight)


def cmd_simulate(args: argparse.Namespace) -> int:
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


def cmd_plot_flight(args: argparse.Namespace) -> int:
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
