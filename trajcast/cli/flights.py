"""The ``trajcast flights`` commands: list and export the flights the MAVLink bridge recorded.

``--db`` defaults to ``$TRAJCAST_FLIGHTS_DB``, else ``trajcast-flights.sqlite`` in the current
directory. Output goes to stdout; errors are :class:`~trajcast.errors.TrajcastError` (a missing or
invalid database, an unknown flight) and become one line on stderr with exit code 2 in
:mod:`trajcast.cli`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from trajcast.cli.argtypes import int_in

DB_HELP = "flight database (default: $TRAJCAST_FLIGHTS_DB, else ./trajcast-flights.sqlite)"


_flight_id = int_in(1, what="a flight id (an integer)")


def register(sub: argparse._SubParsersAction) -> None:
    fl = sub.add_parser("flights", help="flights recorded by the MAVLink bridge")
    fl_sub = fl.add_subparsers(dest="what", required=True)
    fls = fl_sub.add_parser("list", help="list the recorded flights")
    fls.add_argument("--db", type=Path, default=None, help=DB_HELP)
    fls.add_argument("--json", action="store_true", help="print JSON")
    fls.set_defaults(func=cmd_flights_list)
    fex = fl_sub.add_parser("export", help="write one recorded flight as a standard flight CSV")
    fex.add_argument("id", type=_flight_id, help="flight id (see 'trajcast flights list')")
    fex.add_argument("--out", type=Path, required=True, help="output CSV (t,x_d,y_d,z_d,psi_d,x,y,z,w_x,w_y,w_z)")
    fex.add_argument("--db", type=Path, default=None, help=DB_HELP)
    fex.set_defaults(func=cmd_flights_export)


def _db(args: argparse.Namespace) -> Path:
    from service.bridge.flightdb import default_db_path

    return args.db if args.db is not None else default_db_path()


def cmd_flights_export(args: argparse.Namespace) -> int:
    from service.bridge.flightdb import export_flight

    flight = export_flight(_db(args), args.id, args.out)
    m = flight.meta
    print(f"wrote flight {args.id} ({m['vehicle_uid']}, {m['vehicle_type']}, {flight.n_samples} samples, {flight.duration_s:.1f} s) to {args.out}")
    return 0


def cmd_flights_list(args: argparse.Namespace) -> int:
    from service.bridge.flightdb import list_flights

    db = _db(args)
    infos = list_flights(db)
    if args.json:
        print(json.dumps([i.to_json() for i in infos], indent=2))
        return 0
    if not infos:
        print(f"no flights in {db}")
        return 0
    print(f"{'id':>6} {'vehicle':<20} {'type':<18} {'start (UTC)':<24} {'duration s':>10} {'samples':>8} {'dropped':>7} {'end':<11} export")
    for i in infos:
        print(
            f"{i.flight_id:>6} {i.vehicle_uid:<20} {i.vehicle_type:<18} {i.start_utc:<24} {i.duration_s:>10.1f} {i.n_samples:>8} {i.n_dropped:>7} "
            f"{i.end_reason or 'recording':<11} {'yes' if i.exportable else 'no (< 2 samples)'}"
        )
    return 0
