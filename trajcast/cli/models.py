"""The model commands of the CLI: train, finetune, predict, evaluate, reproduce, models list/show.

Output goes to stdout; errors are :class:`~trajcast.errors.TrajcastError` and become one line on
stderr with exit code 2 in :mod:`trajcast.cli`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from trajcast.cli.argtypes import hparam
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

MODES = ("open-loop", "one-step")


def register(sub: argparse._SubParsersAction) -> None:
    def registry_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--registry", type=Path, default=None, help="model registry directory (default: $TRAJCAST_REGISTRY or the per-user data directory)")

    tr = sub.add_parser("train", help="train a model for a vehicle type and register it")
    tr.add_argument("--vehicle-type", required=True, help="vehicle type name to register the model under")
    src = tr.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", type=Path, help="a dataset directory written by 'trajcast simulate'")
    src.add_argument("--flight", type=Path, action="append", help="a flight log (.csv, .ulg, .tlog, .bin); repeatable")
    tr.add_argument("--arch", default="delta", help="model architecture: delta (ours, default), mlp, lstm (the paper's)")
    tr.add_argument("--preset", default="fast", help="training preset: fast (default), paper, quick")
    tr.add_argument(
        "--hparam",
        type=hparam,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a hyperparameter of the architecture's config, repeatable; dt_s=0.1 trains at 10 Hz (flights are resampled; default: their own step)",
    )
    tr.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--no-gate", action="store_true", help="with --flight: save the trained model even if it loses on held-out data to the baselines")
    tr.add_argument(
        "--base-profile", default=DEFAULT_VEHICLE_TYPE, help="with --flight: the profile the gate's calibrated physics starts from (default: %(default)s)"
    )
    registry_arg(tr)
    tr.set_defaults(func=cmd_train, needs_torch=True)

    ft = sub.add_parser("finetune", help="fine-tune a registered model on a few flights of a vehicle type (the hybrid framework)")
    ft.add_argument("--vehicle-type", required=True, help="vehicle type name to register the fine-tuned model under")
    ft.add_argument("--base", default=DEFAULT_VEHICLE_TYPE, help="base model TYPE[@VERSION] (default: %(default)s)")
    ft.add_argument("--flight", type=Path, action="append", required=True, help="a flight log (.csv, .ulg, .tlog, .bin); repeatable")
    ft.add_argument("--preset", default="fast", help="preset whose fine-tuning variant to use: fast (default), paper, quick")
    ft.add_argument(
        "--method",
        choices=("calibrated", "paper"),
        default="calibrated",
        help="calibrated (default): calibrate the physics on the flights and learn its correction; paper: fine-tune --base (the earlier default)",
    )
    ft.add_argument("--base-profile", default=None, help="profile a calibration keeps mass and limits from (default: the base model's, else paper-quadrotor)")
    ft.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    ft.add_argument("--no-progress", action="store_true", help="no progress bar")
    registry_arg(ft)
    ft.set_defaults(func=cmd_finetune, needs_torch=True)

    pr = sub.add_parser("predict", help="predict a flight's positions from its setpoints (and wind)")
    pr.add_argument("--vehicle-type", required=True, help="model TYPE[@VERSION]")
    pr.add_argument("--flight", type=Path, required=True, help="a flight log (.csv, .ulg, .tlog, .bin)")
    pr.add_argument("--mode", required=True, choices=MODES, help="open-loop (only the initial position is known) or one-step")
    pr.add_argument("--out", type=Path, required=True, help="output CSV: t,x,y,z and interval columns when the model has them")
    registry_arg(pr)
    pr.set_defaults(func=cmd_predict, needs_torch=True)

    ev = sub.add_parser("evaluate", help="errors of a model on a flight in both modes, beside the baselines")
    ev.add_argument("--vehicle-type", required=True, help="model TYPE[@VERSION]")
    ev.add_argument("--flight", type=Path, required=True, action="append", help="a flight log (.csv, .ulg, .tlog, .bin); repeatable")
    ev.add_argument("--json", action="store_true", help="print JSON instead of a table")
    registry_arg(ev)
    ev.set_defaults(func=cmd_evaluate, needs_torch=True)

    rp = sub.add_parser("reproduce", help="the paper's experiments end to end: dataset, training, figures 5, 6, 9-11 and a results table")
    rp.add_argument("--out", type=Path, required=True, help="output directory for results.json, results.md and the PNG figures")
    rp.add_argument("--quick", action="store_true", help="a small configuration that runs in about a minute")
    rp.add_argument("--real-flights", type=Path, default=None, help="folder of the real flights (default: ../shared/flights/nanobench next to the checkout)")
    rp.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp.set_defaults(func=cmd_reproduce, needs_torch=True)

    mo = sub.add_parser("models", help="registered models")
    mo_sub = mo.add_subparsers(dest="what", required=True)
    ml = mo_sub.add_parser("list", help="list every registered model")
    ml.add_argument("--json", action="store_true", help="print JSON")
    registry_arg(ml)
    ml.set_defaults(func=cmd_models_list, needs_torch=True)
    ms = mo_sub.add_parser("show", help="show one model's metadata")
    ms.add_argument("spec", help="TYPE[@VERSION]")
    registry_arg(ms)
    ms.set_defaults(func=cmd_models_show, needs_torch=True)


# --- handlers -------------------------------------------------------------------------------------


def _registry(args: argparse.Namespace) -> Any:
    from models.registry import open_registry

    return open_registry(args.registry)


def _progress(args: argparse.Namespace) -> bool:
    return not getattr(args, "no_progress", False) and sys.stderr.isatty()


def _summary(tm: Any) -> str:
    m = tm.metadata["metrics"]
    parts = [f"{tm.spec} ({tm.family}, preset {tm.metadata['preset']}, step {tm.dt_s:g} s)"]
    if m.get("val_one_step_mse_m2") is not None:
        parts.append(f"validation RMSE one-step {m['val_one_step_mse_m2'] ** 0.5:.4f} m, open-loop {m['val_open_loop_mse_m2'] ** 0.5:.4f} m")
    parts.append(f"trained in {tm.metadata['training']['seconds']:.1f} s")
    return "; ".join(parts)


def cmd_train(args: argparse.Namespace) -> int:
    from models import pipeline
    from models.families import resolve_family
    from models.registry import validate_vehicle_type
    from models.train import get_preset
    from sim.dataset import Dataset

    validate_vehicle_type(args.vehicle_type)
    family = resolve_family(args.arch)
    preset = get_preset(args.preset)
    if args.dataset is not None:
        ds = Dataset.load(args.dataset)
        flights = ds.flights()
        for f in flights:
            f.meta["source"] = str(args.dataset)
        extra = {
            "dataset": {
                "path": str(args.dataset),
                "profile": ds.metadata.get("profile", {}).get("name"),
                "scenario": ds.metadata.get("scenario"),
                "seed": ds.metadata.get("seed"),
            }
        }
    else:
        from models import sysid
        from models.finetune import train_gated
        from models.logs import read_log
        from sim.params import load_profile

        flights = [read_log(p) for p in args.flight]
        if not args.no_gate:  # real flight logs: the gate decides what is saved (models/gate.py)
            hp = dict(args.hparam)
            hp.setdefault("dt_s", round(pipeline.flights_step_s(flights), 9))
            sim_flights = pipeline.read_for_model(args.flight, sysid.SIM_DT_S)
            profile = load_profile(args.base_profile)
            gated = train_gated(family, sim_flights, preset, base_profile=profile, hparams=hp, seed=args.seed, progress=_progress(args))
            pipeline.save(_registry(args), args.vehicle_type, gated.served)
            print(f"saved {_summary(gated.served)}")
            _print_gate(gated.gate.to_json())
            return 0
        extra = {}
    tm = pipeline.fit(family, flights, preset, hparams=dict(args.hparam), seed=args.seed, progress=_progress(args), extra=extra)
    pipeline.save(_registry(args), args.vehicle_type, tm)
    print(f"saved {_summary(tm)}")
    return 0


def cmd_finetune(args: argparse.Namespace) -> int:
    from models import pipeline, sysid
    from models.families import TRAINABLE
    from models.finetune import Method, base_profile_of, finetune_gated
    from models.registry import validate_vehicle_type
    from models.train import get_preset
    from sim.params import load_profile

    validate_vehicle_type(args.vehicle_type)
    preset = get_preset(args.preset)
    reg = _registry(args)
    base = pipeline.load(reg, args.base)
    profile = load_profile(args.base_profile) if args.base_profile else base_profile_of(base)
    flights = pipeline.read_for_model(args.flight, sysid.SIM_DT_S)
    method = Method(args.method)
    gated = finetune_gated(
        flights, name=args.vehicle_type, method=method, base=base, base_profile=profile, preset=preset, seed=args.seed, progress=_progress(args)
    )
    tm = gated.served
    pipeline.save(reg, args.vehicle_type, tm)
    origin = f"fine-tuned from {base.spec}" if tm.family in TRAINABLE and method is Method.PAPER else f"{method.value} method"
    print(f"saved {_summary(tm)}, {origin}")
    _print_gate(gated.gate.to_json())
    return 0


def _print_gate(gate: dict[str, Any]) -> None:
    print(f"gate, open-loop RMSE on {gate['held_out']}:")
    for name, rmse in gate["held_out_open_loop_rmse_m"].items():
        mark = "  <- saved" if name == gate["chosen"] else ""
        value = "diverged" if rmse is None else f"{rmse:.4f} m"
        print(f"  {name:<20} {value:>10}{mark}")
    print(f"  {gate['reason']}")


def cmd_predict(args: argparse.Namespace) -> int:
    from models import pipeline
    from models.predict import predict_flights, write_prediction_csv

    tm = pipeline.load(_registry(args), args.vehicle_type)
    flights = pipeline.read_for_model([args.flight], tm.dt_s)
    from models.base import Mode

    preds = predict_flights(tm, flights, Mode(args.mode))
    rows = write_prediction_csv(args.out, preds, with_intervals=tm.calibration is not None)
    print(f"wrote {rows} rows ({args.mode}, {tm.spec}, step {tm.dt_s:g} s, {len(flights)} segment(s)) to {args.out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from models import pipeline
    from models.evaluate import evaluate

    tm = pipeline.load(_registry(args), args.vehicle_type)
    flights = pipeline.read_for_model(args.flight, tm.dt_s)
    result = evaluate(tm.model, flights, tm.calibration, tm.metadata.get("delay_baseline_s"))
    result["model"] = tm.spec
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{tm.spec} ({tm.family}) on {len(flights)} segment(s), {result['duration_s']:.1f} s at {tm.dt_s:g} s")
    ds = result["delayed_setpoint"]
    print(f"delayed-setpoint baseline: {ds['delay_s']:.2f} s, fitted on {ds['fitted_on']}")
    print(f"{'mode':<10} {'predictor':<20} {'RMSE m':>9} {'mean m':>9} {'max m':>9}")
    for mode in MODES:
        entry = result[mode]
        for name, s in [("model", entry["model"]), *entry["baselines"].items()]:
            print(f"{mode:<10} {name:<20} {s['rmse_m']:>9.4f} {s['mean_m']:>9.4f} {s['max_m']:>9.4f}")
        if "interval_coverage" in entry:
            print(f"{mode:<10} {'90% interval hits':<20} {entry['interval_coverage']:>9.3f}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from models.reproduce import ReproduceConfig, quick_config, reproduce

    real = args.real_flights
    if real is None:
        real = Path(__file__).resolve().parents[3] / "shared" / "flights" / "nanobench"  # beside the checkout
    config = quick_config(real, args.seed) if args.quick else replace(ReproduceConfig(), real_flights_dir=real, seed=args.seed)
    results = reproduce(args.out, config, progress=_progress(args))
    print((args.out / "results.md").read_text(encoding="utf-8"))
    print(f"wrote results.json, results.md and figures to {args.out}")
    if "skipped" in results["hybrid_real"]:
        print(f"note: {results['hybrid_real']['skipped']}")
    return 0


def cmd_models_list(args: argparse.Namespace) -> int:
    reg = _registry(args)
    infos = reg.list()
    if args.json:
        print(json.dumps([_info_json(i) for i in infos], indent=2))
        return 0
    if not infos:
        print(f"no models in {reg.root}")
        return 0
    print(f"{'model':<28} {'source':<8} {'family':<11} {'step s':>7} {'parent':<24} {'created':<20} problem")
    for i in infos:
        m = i.metadata
        print(
            f"{i.spec:<28} {i.source:<8} {m.get('family', '-'):<11} {m.get('dt_s', float('nan')):>7.3g} {m.get('parent') or '-':<24} "
            f"{str(m.get('created_utc', '-'))[:19]:<20} {i.problem or ''}"
        )
    return 0


def cmd_models_show(args: argparse.Namespace) -> int:
    info = _registry(args).resolve(args.spec)
    print(json.dumps(_info_json(info), indent=2))
    return 0


def _info_json(info: Any) -> dict[str, Any]:
    return {"spec": info.spec, "source": info.source, "path": str(info.path), "problem": info.problem, "metadata": info.metadata}
