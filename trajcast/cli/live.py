"""Live MAVLink commands: ``trajcast fleet`` (simulated vehicles) and ``trajcast bridge`` (listen, track, record)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import threading
from typing import Any

from trajcast.cli.argtypes import float_in, int_in
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import FleetError

log = logging.getLogger(__name__)
SIGNING_KEYS_ENV = "TRAJCAST_MAVLINK_SIGNING_KEYS"  # as trajcast serve reads it


_speedup = float_in(0.01, 1000.0)
_vehicles = int_in(1, 255, "an integer (vehicles, one MAVLink system id each)")


def _target(text: str) -> tuple[str, int]:
    from sim.fleet.link import parse_udp_target

    try:
        return parse_udp_target(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def resolve_target(host: str, port: int) -> str:
    """The IPv4 address of ``--target``'s host, looked up once (a name such as a compose service's):
    the vehicles then send to an address, and replies from it are recognised as the target's."""
    try:
        return str(socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0])
    except (socket.gaierror, UnicodeError) as err:
        raise FleetError(f"--target: cannot resolve host {host!r}: {getattr(err, 'strerror', None) or err}") from err


def register(sub: argparse._SubParsersAction) -> None:
    fl = sub.add_parser("fleet", help="simulated PX4-like quadrotors speaking MAVLink 2 over UDP")
    fl.add_argument("--vehicles", type=_vehicles, default=None, help="number of vehicles (default: the scenario's, or 1)")
    fl.add_argument("--profile", default=DEFAULT_VEHICLE_TYPE, help="vehicle profile for vehicles that do not name one (default: %(default)s)")
    fl.add_argument("--target", type=_target, default=("127.0.0.1", 14550), help="where the vehicles send: udp:HOST:PORT (default: udp:127.0.0.1:14550)")
    fl.add_argument(
        "--also-target",
        type=_target,
        action="append",
        default=[],
        help="another ground link every vehicle also sends to, udp:HOST:PORT (repeatable): one vehicle heard by several replicas",
    )
    fl.add_argument("--port-per-vehicle", action="store_true", help="the i-th vehicle (system i by default) sends to PORT + i - 1 (PX4 SITL: 14540, 14541 ...)")
    fl.add_argument("--scenario", default=None, help="a shipped scenario name (converging, smooth-turn) or a .toml file; default: idle vehicles")
    fl.add_argument("--speedup", type=_speedup, default=1.0, help="fleet time per wall-clock time (default: 1, real time)")
    fl.add_argument("--duration", type=float, default=None, help="stop after this many seconds of fleet time (default: run until stopped)")
    fl.add_argument("--bind", default="0.0.0.0", help="address the vehicles' sockets bind to (default: 0.0.0.0)")
    fl.add_argument("--seed", type=int, default=0, help="random seed of position noise (default: 0)")
    fl.add_argument("--skip", type=float_in(0.0, 3600.0), default=0.0, help="fly the first SKIP seconds of the scenario at once, silently (default: 0)")
    fl.set_defaults(func=cmd_fleet)

    br = sub.add_parser("bridge", help="listen for MAVLink vehicles, track them and record their flights")
    br.add_argument("--listen", action="append", default=None, help="udpin:HOST:PORT, repeatable (default: udpin:0.0.0.0:14550)")
    br.add_argument("--db", default=None, help="flight database (default: $TRAJCAST_FLIGHTS_DB, else ./trajcast-flights.sqlite)")
    br.add_argument("--no-record", action="store_true", help="do not record flights")
    br.add_argument("--reference", default=None, help="LAT,LON,ALT of the shared ENU frame's origin (default: the first vehicle's home)")
    br.add_argument(
        "--vehicle-type",
        action="append",
        default=[],
        metavar="RULE",
        help=(
            "registry vehicle type by rule, repeatable, first match wins: SYSID=TYPE, or FIELD:VALUE[,FIELD:VALUE]=TYPE with FIELD one of "
            "sysid, mav_type, autopilot (HEARTBEAT; numbers or names such as quadrotor, px4, ardupilotmega), vendor_id, product_id (AUTOPILOT_VERSION)"
        ),
    )
    br.add_argument("--default-vehicle-type", default=DEFAULT_VEHICLE_TYPE, help="vehicle type of the others (default: %(default)s)")
    br.add_argument(
        "--drop-after",
        type=float_in(3.0, 86_400.0, what="seconds", lo_open=True),
        default=60.0,
        help="forget a vehicle silent this long, seconds (default: 60; stale after 3)",
    )
    br.add_argument("--request-streams", action="store_true", help="ask each new vehicle for the streams the forecasts need (SET_MESSAGE_INTERVAL)")
    br.add_argument(
        "--signing",
        choices=["off", "verify", "require"],
        default="off",
        help="MAVLink 2 signing: verify signed frames that have a key, or require signatures from the systems with keys (default: off)",
    )
    br.add_argument(
        "--signing-key",
        action="append",
        default=[],
        metavar="SCOPE=KEY",
        help=(
            "signing key, repeatable: SCOPE is a system id, * (any system) or udpin:HOST:PORT (a listen address); "
            "KEY is hex:<64 hex digits>, base64:<...> or passphrase:<text> (as MAVProxy's signing setup). Keys are read first from "
            "$TRAJCAST_MAVLINK_SIGNING_KEYS (a JSON object SCOPE -> KEY), which other users cannot see as they can a command line"
        ),
    )
    br.add_argument("--max-vehicles", type=int_in(1, 100_000), default=2000, help="vehicles tracked at once; more new ones are refused (default: 2000)")
    br.add_argument("--max-vehicles-per-source", type=int_in(1, 100_000), default=256, help="vehicles per source address IP:PORT (default: 256)")
    br.add_argument(
        "--rate-per-source",
        type=float_in(1.0, 1e9, what="messages/s"),
        default=20_000.0,
        help="messages per second per source address, as much again at once; more are dropped and counted (default: 20000)",
    )
    br.add_argument("--status-every", type=float_in(0.1, 3600.0), default=5.0, help="seconds between status tables (default: 5)")
    br.add_argument("--duration", type=float_in(0.0, what="seconds", lo_open=True), default=None, help="stop after this many seconds")
    br.set_defaults(func=cmd_bridge, passive_omp=True)


# The option behind each value of BridgeSettings.from_values: what a bridge error names.
BRIDGE_OPTION_NAMES = {
    "listen": "--listen",
    "reference": "--reference",
    "type_rules": "--vehicle-type",
    "drop_after_s": "--drop-after",
    "signing_mode": "--signing",
    "signing_keys": f"--signing-key / ${SIGNING_KEYS_ENV}",
    "max_vehicles": "--max-vehicles",
    "max_vehicles_per_source": "--max-vehicles-per-source",
    "rate_per_source_msg_s": "--rate-per-source",
    "burst_per_source_msgs": "--rate-per-source",
}


def bridge_settings_from_args(args: argparse.Namespace) -> Any:
    """BridgeSettings from the ``trajcast bridge`` options, built and checked as ``trajcast serve``
    builds its own (BridgeSettings.from_values; a bad value named by its option)."""
    from service.bridge.config import DEFAULT_LISTEN, BridgeSettings
    from service.bridge.flightdb import default_db_path
    from trajcast.errors import BridgeError

    reference = None
    if args.reference is not None:
        try:
            lat, lon, alt = (float(x) for x in args.reference.split(","))
        except ValueError as err:
            raise BridgeError(f"--reference must be LAT,LON,ALT, got {args.reference!r}") from err
        reference = (lat, lon, alt)
    return BridgeSettings.from_values(
        listen=args.listen or [DEFAULT_LISTEN],
        reference=reference,
        type_rules=args.vehicle_type,
        default_vehicle_type=args.default_vehicle_type,
        drop_after_s=args.drop_after,
        request_streams=args.request_streams,
        record_db=None if args.no_record else str(args.db or default_db_path()),
        signing_mode=args.signing,
        signing_keys=_signing_keys_from_args(args),
        max_vehicles=args.max_vehicles,
        max_vehicles_per_source=min(args.max_vehicles_per_source, args.max_vehicles),
        rate_per_source_msg_s=args.rate_per_source,
        burst_per_source_msgs=args.rate_per_source,
        names=BRIDGE_OPTION_NAMES,
    )


def _signing_keys_from_args(args: argparse.Namespace) -> dict[str, str]:
    """{scope: key text} from $TRAJCAST_MAVLINK_SIGNING_KEYS, then --signing-key SCOPE=KEY (BridgeError naming the option)."""
    from trajcast.errors import BridgeError

    keys: dict[str, str] = {}
    env = os.environ.get(SIGNING_KEYS_ENV)
    if env:
        try:
            loaded = json.loads(env)
        except json.JSONDecodeError as err:
            raise BridgeError(f"${SIGNING_KEYS_ENV}: not valid JSON ({err.msg})") from None
        if not isinstance(loaded, dict) or not all(isinstance(v, str) for v in loaded.values()):
            raise BridgeError(f"${SIGNING_KEYS_ENV} must be a JSON object of SCOPE -> KEY strings")
        keys.update(loaded)
    for item in args.signing_key:
        scope, sep, key = item.partition("=")
        if not sep or not scope.strip():
            raise BridgeError("--signing-key must be SCOPE=KEY, e.g. 7=passphrase:... or *=hex:...")
        keys[scope.strip()] = key
    return keys


def cmd_bridge(args: argparse.Namespace) -> int:
    import time

    from service.bridge.bridge import Bridge

    bridge = Bridge(bridge_settings_from_args(args))
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    bridge.start()
    where = ", ".join(f"udpin:{h}:{p}" for h, p in bridge.listen_addresses)
    record = bridge.settings.record_db or "off"
    print(f"bridge: listening on {where}; recording flights: {record}; Ctrl-C to stop", flush=True)
    t0 = time.monotonic()
    end = math.inf if args.duration is None else t0 + args.duration
    next_status = t0 + args.status_every
    try:
        while not stop.wait(max(0.0, min(next_status, end) - time.monotonic())):
            now = time.monotonic()
            if now >= next_status or now >= end:
                _print_vehicles(bridge)
                next_status = now + args.status_every
            if now >= end:
                break
    finally:
        bridge.stop()
    st = bridge.stats()
    print(f"bridge: stopped; {st['decoder']['frames_ok']} messages, {st['bridge']['vehicles_seen']} vehicles seen", flush=True)
    return 0


def _print_vehicles(bridge: Any) -> None:
    vehicles = bridge.vehicles()
    print(f"{'vehicle':<28} {'type':<16} {'link':<12} {'mode':<9} {'armed':<5} {'east m':>9} {'north m':>9} {'up m':>7} {'age s':>6}")
    for v in vehicles:
        p = v.position_enu_m or (math.nan, math.nan, math.nan)
        armed = "yes" if v.armed else "no"
        print(f"{v.uid:<28} {v.vehicle_type:<16} {v.link_state.value:<12} {v.mode:<9} {armed:<5} {p[0]:>9.1f} {p[1]:>9.1f} {p[2]:>7.1f} {v.data_age_s:>6.1f}")
    print(f"({len(vehicles)} vehicles)", flush=True)


def cmd_fleet(args: argparse.Namespace) -> int:
    from sim.fleet.link import KEPT_UP_FRACTION, FleetLink, run
    from sim.fleet.scenario import load_scenario
    from sim.fleet.stack import Fleet

    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise FleetError(f"--duration must be a positive number of seconds, got {args.duration}")
    scenario = load_scenario(args.scenario, args.vehicles, args.profile)
    host, port = args.target
    address = resolve_target(host, port)
    targets = [(address, port + k if args.port_per_vehicle else port) for k in range(len(scenario.vehicles))]
    if any(p > 65535 for _, p in targets):
        raise FleetError(f"--port-per-vehicle: port {targets[-1][1]} out of range")
    fleet = Fleet(scenario.vehicles, scenario.wind, seed=args.seed)
    try:
        also = [(resolve_target(h, p), p) for h, p in args.also_target]
        link = FleetLink(fleet, targets, bind_host=args.bind, also=also)
    except OSError as err:
        raise FleetError(f"cannot open the vehicles' UDP sockets on {args.bind}: {err}") from err
    while fleet.t_s < args.skip - 1e-9:  # fast-forward: physics only, nothing sent
        fleet.step()
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping the fleet", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    sysids = [v.sysid for v in scenario.vehicles]
    where = f"udp:{host}:{port}" + (f"..{port + len(sysids) - 1}" if args.port_per_vehicle else "") + (f" ({address})" if address != host else "")
    ids = f"sysids {sysids[0]}..{sysids[-1]}"
    print(f"fleet: {len(sysids)} vehicle(s), scenario {scenario.name}, {ids}, sending to {where}, speed-up {args.speedup:g}", flush=True)
    if scenario.expect_loss is not None:
        e = scenario.expect_loss
        print(f"fleet: expect sysids {e.sysids[0]} and {e.sysids[1]} to lose separation ({e.h_sep_m:g} m / {e.v_sep_m:g} m) at t = {e.t_s:g} s", flush=True)
    try:
        stats = run(fleet, link, speedup=args.speedup, duration_s=args.duration, should_stop=stop.is_set)
    finally:
        link.close()
    pace = stats.pace(args.speedup)  # slipped time counts: a fleet that cannot keep up says so
    print(
        f"fleet: stopped after {stats.sim_s:.1f} s fleet time in {stats.wall_s:.1f} s; real-time factor {pace:.3f}, "
        f"{link.stats.messages_sent} messages sent, {link.stats.commands} commands, {stats.late_periods} late periods, {stats.slipped_s:.1f} s slipped",
        flush=True,
    )
    if pace < KEPT_UP_FRACTION:
        log.warning(
            "fleet: did not keep up: real-time factor %.3f (below %.2f) at speed-up %g with %d vehicle(s); use fewer vehicles or a lower --speedup",
            pace,
            KEPT_UP_FRACTION,
            args.speedup,
            len(sysids),
        )
    return 0
