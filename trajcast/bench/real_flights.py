"""``trajcast bench real-flights``: the leave-shapes-out table of models/leave_out.py, printed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from models.leave_out import KEYS
from trajcast.bench.common import print_table


def bench_real_flights(folder: Path, train_names: list[str], seed: int = 0) -> dict[str, Any]:
    from models.leave_out import leave_shapes_out

    return leave_shapes_out(folder, train_names, seed)


COLUMNS = ("held-out flight", "tracking m", "delayed m", "served m", "physics m", "paper hybrid m", "sim-only m", "real-only m", "cover axes", "cover xyz")
SPECS = ("<", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f", ">.2f", ">.2f")


def print_report(report: dict[str, Any]) -> None:
    gate = report["served"]["gate"]
    print(f"fit on {', '.join(report['train'])}; open loop over each other flight; delayed-setpoint {report['delay_baseline_s']:.2f} s")
    print(f"served: {report['served']['spec_family']} ({gate['reason']})")
    rows = [[r["flight"], *(r[k] for k in KEYS)] for r in report["rows"]]
    rows.append(["median (same vehicle type)", *(report["medians_same_type"][k] for k in KEYS)])
    print_table(COLUMNS, rows, SPECS)
    n = report["n_same_type"]
    print(
        f"served / delayed {report['served_vs_delayed']:.2f}, served / tracking {report['served_vs_tracking']:.2f}; "
        f"served beats delayed on {report['served_beats_delayed_on']} of {n}, sim-only and real-only on {report['served_beats_sim_and_real_only_on']} of {n}, "
        f"worse than tracking by > 10 % on {report['served_worse_than_tracking_by_10pct_on']} of {n}"
    )
    m = report["medians_same_type"]
    print(
        f"one step ahead at the served model's {report['served_step_s']:g} s (median): served {m['served_one_step_m']:.4f} m, "
        f"persistence {m['persistence_one_step_m']:.4f} m, constant velocity {m['constant_velocity_one_step_m']:.4f} m"
    )
    s = report["seconds"]
    print(f"calibrate + fine-tune {s['calibrate_and_finetune']:.1f} s, paper fine-tune {s['paper_finetune']:.1f} s, train {s['train']:.1f} s")
