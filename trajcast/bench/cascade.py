"""``trajcast bench cascade``: the PID-cascade physics (models/cascade.py) against the baselines and
the calibrated profile (models/sysid.py), each fitted on one real flight, open loop over every other.

Per held-out flight, 3-D RMSE over the whole flight (take-off to landing): "at the setpoint"
(tracking), the setpoint delayed by the one number fitted on the training flight, the calibrated
profile of ``trajcast calibrate``, and the cascade. The Mellinger-controller flight is another
vehicle type: listed, not in the medians.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

from trajcast.bench.common import print_table

OTHER_TYPE = "mell"
KEYS = ("tracking_m", "delayed_m", "profile_m", "cascade_m")


def bench_cascade(folder: Path, train_names: list[str]) -> dict[str, Any]:
    from models import cascade, sysid
    from models.logs import read_flights
    from sim.params import load_profile
    from trajcast.defaults import DEFAULT_VEHICLE_TYPE
    from trajcast.errors import ModelError

    files = {p.stem: p for p in sorted(folder.glob("*.csv"))}
    if not files:
        raise ModelError(f"no flight CSVs in {folder}")
    unknown = [n for n in train_names if n not in files]
    if unknown:
        raise ModelError(f"--train {unknown[0]!r} is not a flight in {folder}; known: {', '.join(files)}")
    flights = {n: read_flights(p, sysid.SIM_DT_S)[0] for n, p in files.items()}
    fits = []
    for train in train_names:
        t0 = time.perf_counter()
        fit = cascade.fit([flights[train]])
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        cal = sysid.calibrate([flights[train]], load_profile(DEFAULT_VEHICLE_TYPE))
        cal_s = time.perf_counter() - t0
        delay = sysid.fit_setpoint_delay([flights[train]])
        rows = []
        for name, f in flights.items():
            if name == train:
                continue
            rmse = cascade.rmse_m
            rows.append(
                {
                    "flight": name,
                    "tracking_m": rmse(f.pos_d_m, f.pos_m),
                    "delayed_m": rmse(sysid.delayed_setpoint(f, delay), f.pos_m),
                    "profile_m": rmse(sysid.simulate([cal.profile], f)[0], f.pos_m),
                    "cascade_m": rmse(fit.predict(f), f.pos_m),
                }
            )
        same = [r for r in rows if OTHER_TYPE not in r["flight"]]
        medians = {k: statistics.median(r[k] for r in same) for k in KEYS}
        fits.append(
            {
                "train": train,
                "delay_s": delay,
                "rows": rows,
                "medians": medians,
                "cascade_vs_delayed": medians["cascade_m"] / medians["delayed_m"],
                "cascade_vs_tracking": medians["cascade_m"] / medians["tracking_m"],
                "profile_vs_delayed": medians["profile_m"] / medians["delayed_m"],
                "cascade_beats_delayed_on": sum(r["cascade_m"] < r["delayed_m"] for r in same),
                "n_same_type": len(same),
                "cascade": fit.to_json(),
                "seconds": {"cascade_fit": fit_s, "calibrate": cal_s},
            }
        )
    return {"fits": fits}


COLUMNS = ("held-out flight", "tracking m", "delayed m", "profile m", "cascade m", "cascade / delayed")
SPECS = ("<", ">.3f", ">.3f", ">.3f", ">.3f", ">.2f")


def print_report(report: dict[str, Any]) -> None:
    for fit in report["fits"]:
        s = fit["seconds"]
        print(f"\nfit on {fit['train']} (cascade {s['cascade_fit']:.1f} s, profile {s['calibrate']:.1f} s); delayed setpoint {fit['delay_s']:.2f} s")
        rows = [[r["flight"], *(r[k] for k in KEYS), r["cascade_m"] / r["delayed_m"]] for r in fit["rows"]]
        m = fit["medians"]
        rows.append(["median (same vehicle type)", *(m[k] for k in KEYS), fit["cascade_vs_delayed"]])
        print_table(COLUMNS, rows, SPECS)
        print(
            f"cascade / delayed {fit['cascade_vs_delayed']:.2f}, cascade / tracking {fit['cascade_vs_tracking']:.2f}, "
            f"profile / delayed {fit['profile_vs_delayed']:.2f}; "
            f"the cascade beats the delayed setpoint on {fit['cascade_beats_delayed_on']} of {fit['n_same_type']}"
        )
        fitted = ", ".join(
            f"{k} {v:.3g}" + (f" ± {sd:.2g}" if sd is not None else " (at a bound or unseen)")
            for (k, v), sd in zip(fit["cascade"]["fitted"].items(), fit["cascade"]["sigma"].values(), strict=True)
        )
        print(f"fitted: {fitted}")
