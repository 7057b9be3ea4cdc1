"""``trajcast bench scale``: its arguments, and the arithmetic and parsing its figures rest on (the bench
itself runs real processes for minutes: it is run by hand, its table is in docs/scale.md)."""

from __future__ import annotations

import math

import pytest

from trajcast.bench.scale import COLUMNS, print_rows
from trajcast.bench.scale_probe import Histogram, RedisSample, fleet_groups, fleet_pace, parse_histogram, parse_info, per_vehicle_s
from trajcast.cli import build_parser, main

INFO = """# Stats
total_connections_received:12
total_commands_processed:1500
instantaneous_ops_per_sec:7
total_net_input_bytes:20480
total_net_output_bytes:4096

# CPU
used_cpu_sys:1.250000
used_cpu_user:2.500000
"""

METRICS = """# HELP trajcast_live_cycle_seconds duration of a live forecast + conflict cycle
# TYPE trajcast_live_cycle_seconds histogram
trajcast_live_cycle_seconds_bucket{le="0.1"} 2.0
trajcast_live_cycle_seconds_bucket{le="0.5"} 9.0
trajcast_live_cycle_seconds_bucket{le="1.0"} 10.0
trajcast_live_cycle_seconds_bucket{le="+Inf"} 10.0
trajcast_live_cycle_seconds_count 10.0
trajcast_live_cycle_seconds_sum 3.0
trajcast_live_cycle_seconds_created 1.7e+09
trajcast_forecast_latency_seconds_count 99.0
"""


def test_help_parses_and_names_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["bench", "scale", "--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    for option in ("--quick", "--json", "--vehicles", "--cycle-vehicles"):
        assert option in out
    args = build_parser().parse_args(["bench", "scale", "--quick", "--vehicles", "40", "--cycle-vehicles", "100", "200"])
    assert (args.quick, args.vehicles, args.cycle_vehicles, args.needs_torch) == (True, 40, [100, 200], True)


@pytest.mark.parametrize(("argv", "needle"), [(["--vehicles", "0"], "--vehicles must be in 1..2000"), (["--cycle-vehicles", "0"], "--cycle-vehicles")])
def test_bad_sizes_are_refused_before_anything_starts(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "scale", *argv]) != 0
    assert needle in capsys.readouterr().err


def test_info_lines_become_a_sample_and_samples_subtract() -> None:
    info = parse_info(INFO)
    assert info["total_commands_processed"] == "1500" and "# Stats" not in info and "" not in info
    before = RedisSample.of(info)
    assert before == RedisSample(1500, 20480, 4096, 3.75)
    after = RedisSample.of(parse_info(INFO.replace("1500", "2100").replace("20480", "30480").replace("used_cpu_user:2.5", "used_cpu_user:3.0")))
    assert after.minus(before) == RedisSample(600, 10000, 0, pytest.approx(0.5))


def test_a_sample_needs_every_field() -> None:
    with pytest.raises(KeyError):
        RedisSample.of(parse_info(INFO.replace("total_net_output_bytes:4096\n", "")))


def test_rates_are_per_vehicle_second() -> None:
    assert per_vehicle_s(600.0, 20, 10.0) == pytest.approx(3.0)
    assert per_vehicle_s(1.0, 0, 10.0) is None
    assert per_vehicle_s(math.nan, 5, 1.0) is None


def test_the_cycle_histogram_is_read_and_differenced() -> None:
    h = parse_histogram(METRICS, "trajcast_live_cycle_seconds")
    assert h.count == 10.0 and h.sum == 3.0 and h.mean == pytest.approx(0.3)
    assert dict(h.buckets) == {0.1: 2.0, 0.5: 9.0, 1.0: 10.0, math.inf: 10.0}
    assert h.quantile_bound(0.5) == 0.5 and h.quantile_bound(0.95) == 1.0 and h.quantile_bound(0.1) == 0.1
    earlier = Histogram(((0.1, 2.0), (0.5, 2.0), (1.0, 2.0), (math.inf, 2.0)), 2.0, 0.1)
    d = h.minus(earlier)
    assert (d.count, d.sum, d.quantile_bound(0.5)) == (8.0, pytest.approx(2.9), 0.5)
    assert parse_histogram("", "trajcast_live_cycle_seconds").mean is None
    assert Histogram(((1.0, 0.0), (math.inf, 4.0)), 4.0, 40.0).quantile_bound(0.95) == math.inf


def test_the_fleets_last_pace_is_read() -> None:
    out = "fleet: 25 vehicle(s) ...\nfleet: stopped after 60.0 s fleet time in 61.2 s; real-time factor 0.981, 100 messages sent\n"
    assert fleet_pace(out) == pytest.approx(0.981)
    assert fleet_pace("fleet: 25 vehicle(s)\n") is None


@pytest.mark.parametrize(("n", "per", "groups"), [(100, 25, [25, 25, 25, 25]), (20, 10, [10, 10]), (7, 3, [3, 2, 2]), (1, 25, [1])])
def test_vehicles_are_split_into_even_fleets(n: int, per: int, groups: list[int]) -> None:
    assert fleet_groups(n, per) == groups
    assert sum(groups) == n and max(groups) <= per


def test_fleet_groups_refuse_nothing_to_fly() -> None:
    with pytest.raises(ValueError):
        fleet_groups(0, 10)


def test_rows_print_as_one_table(capsys: pytest.CaptureFixture[str]) -> None:
    row = {
        "setup": "redis",
        "replicas": 2,
        "vehicles": 100,
        "fleet_pace": 0.99,
        "cpu_ms_per_vs": [1.5, 2.25],
        "cpu_ms_per_vs_total": 3.75,
        "redis_ops_per_vs": 12.0,
        "cycle_mean_ms": 120.0,
        "cycle_p95_bound_ms": 200.0,
    }
    print_rows([row, {**row, "setup": "embedded", "replicas": 1, "cpu_ms_per_vs": [1.0], "fleet_pace": None}])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and all(c[0] in lines[0] for c in COLUMNS)
    assert "redis x2" in lines[2] and "1.50-2.25" in lines[2] and "real-time 0.99" in lines[2]
    assert lines[3].startswith("embedded") and " 1.00 " in lines[3]


def test_mirror_rows_print_as_a_second_table(capsys: pytest.CaptureFixture[str]) -> None:
    from trajcast.bench.scale_mirror import MIRROR_COLUMNS

    mirror = {
        "mirror": "cells",
        "replica": "cells-2",
        "vehicles": 1000,
        "cells_read": 12,
        "cells_active": 40,
        "vehicles_held": 310,
        "frames": 123_456,
        "cpu_ms_per_vs": 0.3456,
        "redis_out_bytes_per_vs": 4321.0,
        "redis_cpu_ms_per_vs": 0.02,
        "ingest_cpu_ms_per_vs": 0.5,
        "relay_cpu_ms_per_vs": 0.8,
    }
    cycle = {
        "setup": "embedded",
        "replicas": 1,
        "vehicles": 100,
        "cpu_ms_per_vs": [1.0],
        "cpu_ms_per_vs_total": 1.0,
        "cycle_mean_ms": 1.0,
        "cycle_p95_bound_ms": 2.0,
    }
    print_rows([cycle, mirror, {**mirror, "mirror": "all", "replica": "all", "cells_read": 40}])
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 + 2 + 4 and out[3] == "" and out[4].startswith("the mirror")
    assert all(c[0] in out[5] for c in MIRROR_COLUMNS)
    assert "cells-2 of 3" in out[7] and "12 / 40" in out[7] and "0.346" in out[7]
    assert out[8].split()[1] == "all" and "40 / 40" in out[8]


def test_active_cells_split_into_blocks_of_neighbours() -> None:
    from service.scale.cells import Cell
    from trajcast.bench.scale_mirror import _blocks

    cells = [Cell(x, y) for x in range(4) for y in range(3)]
    blocks = _blocks(cells, 3)
    assert [len(b) for b in blocks] == [4, 4, 4] and set().union(*blocks) == set(cells)
    assert all(max(c.ix for c in b) - min(c.ix for c in b) <= 1 for b in blocks)  # west to east: adjacent columns
    assert _blocks(cells[:2], 3) == [{cells[0]}, {cells[1]}]  # fewer cells than replicas: a block each
