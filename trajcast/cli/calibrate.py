"""``trajcast calibrate``: identify a vehicle type's closed-loop dynamics from flight logs.

Writes a vehicle profile (TOML, like ``sim/profiles/``) that ``trajcast simulate --profile FILE``
and ``trajcast fleet --profile FILE`` fly; with ``--vehicle-type`` also registers it as a
``physics`` model that the service serves like the learned ones. Prints each identified parameter
with its standard deviation and the fit beside the tracking and delayed-setpoint baselines.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from trajcast.defaults import DEFAULT_VEHICLE_TYPE


def register(sub: argparse._SubParsersAction) -> None:
    ca = sub.add_parser("calibrate", help="identify a vehicle's closed-loop dynamics from flight logs: a profile TOML (and a physics model)")
    ca.add_argument("--flight", type=Path, action="append", required=True, help="a flight log (.csv, .ulg, .tlog, .bin) with setpoints; repeatable")
    ca.add_argument("--out", type=Path, required=True, help="the calibrated profile to write (.toml)")
    ca.add_argument("--base", default=DEFAULT_VEHICLE_TYPE, help="profile whose unidentifiable fields (mass, limits, yaw loop) are kept (default: %(default)s)")
    ca.add_argument("--vehicle-type", default=None, help="also register the calibrated profile as a physics model of this vehicle type")
    ca.add_argument("--plot", type=Path, default=None, help="directory for one figure per flight: setpoint, measured, calibrated simulation")
    ca.add_argument("--seed", type=int, default=0, help="seed of the global search (default: 0)")
    ca.add_argument("--json", action="store_true", help="print the report as JSON")
    ca.add_argument("--registry", type=Path, default=None, help="model registry directory (default: $TRAJCAST_REGISTRY or the per-user data directory)")
    ca.set_defaults(func=cmd_calibrate, needs_torch=True)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from models import pipeline, sysid
    from models.registry import open_registry, validate_vehicle_type
    from sim.params import load_profile
    from trajcast.errors import CalibrationError

    if args.out.suffix != ".toml":
        raise CalibrationError(f"--out must name a .toml file (a vehicle profile), got {args.out}")
    if args.vehicle_type is not None:
        validate_vehicle_type(args.vehicle_type)
    base = load_profile(args.base)
    flights = pipeline.read_for_model(args.flight, sysid.SIM_DT_S)
    name = args.vehicle_type or _profile_name(args.out)
    if args.vehicle_type is not None:
        tm, cal = pipeline.fit_physics(flights, base, name=name, seed=args.seed)
    else:
        tm, cal = None, sysid.calibrate(flights, base, name=name, seed=args.seed)
    header = (
        f"{name}: calibrated by `trajcast calibrate` from {len(flights)} flight segment(s), base profile {base.name}.\n"
        f"Open-loop RMSE on those flights: {cal.rmse_m:.4f} m (tracking baseline {cal.tracking_rmse_m:.4f} m, "
        f"setpoint delayed {cal.delay_baseline_s:.2f} s: {cal.delayed_rmse_m:.4f} m).\n"
        "Identified: kp/kd of the position loop, setpoint latency, roll/pitch bandwidth, velocity feed-forward; "
        "the other fields are the base profile's (not identifiable from positions and setpoints)."
    )
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(cal.profile.to_toml(header), encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"cannot write {args.out}: {err.strerror or err}") from err
    report: dict[str, Any] = cal.to_json()
    report["profile_file"] = str(args.out)
    if tm is not None:
        info = pipeline.save(open_registry(args.registry), args.vehicle_type, tm)
        report["model"] = info.spec
    if args.plot is not None:
        report["figures"] = [str(p) for p in _plots(cal, flights, args.plot)]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    _print_report(report)
    return 0


def _profile_name(path: Path) -> str:
    return re.sub(r"[^a-z0-9._-]", "-", path.stem.lower()) or "calibrated"


def _plots(cal: Any, flights: list[Any], out_dir: Path) -> list[Path]:
    from models import sysid
    from models.figures import calibration_figure

    paths = []
    for i, f in enumerate(flights):
        sim = sysid.simulate([cal.profile], f)[0]
        delayed = sysid.delayed_setpoint(f, cal.delay_baseline_s)
        stem = Path(str(f.meta.get("source", f"flight{i}"))).stem
        name = f"{stem}-{f.meta.get('segment', 0)}.png"
        title = f"{stem}: calibrated {sysid.rmse_m(sim, f.pos_m):.3f} m, delayed setpoint {sysid.rmse_m(delayed, f.pos_m):.3f} m RMSE"
        paths.append(calibration_figure(f, sim, delayed, cal.delay_baseline_s, title, out_dir / name))
    return paths


def _print_report(r: dict[str, Any]) -> None:
    rate = f"{r['evaluations']} simulated flights, {r['evaluations_per_s']:.0f}/s"
    print(f"calibrated {r['profile']['name']} from base {r['base_profile']} in {r['seconds']:.1f} s ({rate})")
    print(f"{'parameter':<28} {'value':>10} {'std':>10}  identified")
    for name, p in r["parameters"].items():
        print(f"{name:<28} {p['value']:>10.4g} {p['std']:>10.3g}  {'yes' if p['identified'] else 'no'}")
    print(f"response lag (the setpoint delay that best matches the calibrated simulation): {r['response_lag_s']:.2f} s")
    print(f"kept from the base profile: {', '.join(r['fixed_from_base'])}")
    rm = r["rmse_m"]
    print(f"open-loop RMSE on the calibration flights: calibrated {rm['calibrated']:.4f} m, base profile {rm['base_profile']:.4f} m, ", end="")
    print(f"tracking {rm['tracking']:.4f} m, setpoint delayed {r['delay_baseline_s']:.2f} s {rm['delayed_setpoint']:.4f} m")
    for w in r["warnings"]:
        print(f"note: {w}")
    print(f"wrote {r['profile_file']}" + (f"; registered {r['model']}" if "model" in r else ""))
    for p in r.get("figures", []):
        print(f"wrote {p}")
