"""``trajcast bench fleet``: can one process fly N simulated vehicles in real time at PX4's
default stream rates? Each size flies smooth-turn missions (every vehicle airborne, the busiest
case) for a fixed wall-clock time, sending to a bound UDP socket on loopback."""

from __future__ import annotations

import socket
import time
from typing import Any

from sim.fleet.link import FleetLink, run
from sim.fleet.scenario import load_scenario
from sim.fleet.stack import Fleet
from sim.fleet.telemetry import DEFAULT_RATES_HZ
from trajcast.bench.common import print_table
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

WARMUP_S = 25.0  # fleet time flown before measuring, so that every vehicle is airborne


def bench_fleet(sizes: list[int], seconds: float) -> list[dict[str, Any]]:
    rows = []
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)  # nobody reads it: the kernel drops the excess
    sink.bind(("127.0.0.1", 0))
    target = sink.getsockname()
    try:
        for n in sizes:
            scenario = load_scenario("smooth-turn", n, DEFAULT_VEHICLE_TYPE)
            fleet = Fleet(scenario.vehicles, scenario.wind)
            link = FleetLink(fleet, [target] * n, bind_host="127.0.0.1")
            try:
                while fleet.t_s < WARMUP_S:  # as fast as possible, without sending
                    fleet.step()
                sent0, dgrams0 = link.stats.messages_sent, link.stats.datagrams_sent
                cpu0 = time.process_time()
                stats = run(fleet, link, speedup=1.0, duration_s=seconds)
                cpu = time.process_time() - cpu0
            finally:
                link.close()
            rows.append(
                {
                    "vehicles": n,
                    "wall_s": stats.wall_s,
                    "fleet_s": stats.sim_s,
                    "realtime_factor": stats.realtime_factor,
                    "late_pct": 100.0 * stats.late_periods / max(stats.periods, 1),
                    "max_lag_ms": 1000.0 * stats.max_lag_s,
                    "cpu_pct": 100.0 * cpu / stats.wall_s,
                    "msg_per_s": (link.stats.messages_sent - sent0) / stats.wall_s,
                    "expected_msg_per_s": n * sum(DEFAULT_RATES_HZ.values()),
                    "datagrams_per_s": (link.stats.datagrams_sent - dgrams0) / stats.wall_s,
                }
            )
    finally:
        sink.close()
    return rows


COLUMNS = (  # header, format spec, row key
    ("vehicles", ">", "vehicles"),
    ("wall s", ">.1f", "wall_s"),
    ("fleet s", ">.1f", "fleet_s"),
    ("real-time", ">.3f", "realtime_factor"),
    ("late %", ">.2f", "late_pct"),
    ("max lag ms", ">.1f", "max_lag_ms"),
    ("CPU %", ">.0f", "cpu_pct"),
    ("msg/s sent", ">,.0f", "msg_per_s"),
    ("expected", ">,.0f", "expected_msg_per_s"),
    ("datagrams/s", ">,.0f", "datagrams_per_s"),
)


def print_rows(rows: list[dict[str, Any]]) -> None:
    """The table of :func:`bench_fleet` (CLI output)."""
    print_table([c[0] for c in COLUMNS], [[r[c[2]] for c in COLUMNS] for r in rows], [c[1] for c in COLUMNS])
