"""``trajcast reproduce``: the paper's experiments end to end, beside ours and the baselines.

1. Simulation study (IV.A): 100 smooth-turn flights of ``paper-quadrotor`` (10 s, Dryden wind, w_s
   drawn from 0..9 m/s) train the models; the test flight is scenario ``paper-fig4`` (w_s = 0, 2,
   4 m/s), generated with its own seed. Figure 5 (MSE vs T), Figure 6 (trajectories and errors).
2. Hybrid framework (IV.B) on the stand-in real vehicle ``bebop-like``: the simulation models
   (pretrained) are fine-tuned on one flight of field trajectory 1 (``paper-field1``, 100 s) and
   tested on trajectory 2 (``paper-field2``); hybrid vs sim-only vs real-only (Figures 9-11).
3. The same on real data: fine-tune on one Crazyflie flight of ``../shared/flights``, test on the
   others (skipped with a message when that folder is absent).

Every table has the baselines beside the models. Output: ``results.json``, ``results.md`` and the
PNG figures in ``--out``. ``--quick`` shrinks every stage (fewer, shorter flights; the ``quick``
preset; T in {1, 5, 22}) so that it runs in the tests.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from models import figures, pipeline
from models.base import FlightBatch, Mode, predict
from models.evaluate import BASELINES, evaluate
from models.leave_out import KEYS as LEAVE_OUT_KEYS
from models.leave_out import leave_shapes_out
from models.logs import read_flights
from models.train import get_preset
from sim.dataset import generate
from sim.flight import Flight
from sim.params import load_profile
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import ModelError

log = logging.getLogger(__name__)

LEAVE_OUT_TRAIN = (("B2_circle_medium_rep1",), ("B2_circle_medium_rep1", "B3_figure8_slow_rep1", "B6_linear_ramp_rep3"))
REAL_FLIGHTS = ("B2_circle_medium_rep1.csv", "B3_figure8_slow_rep1.csv", "B6_linear_ramp_rep2.csv")
FAMILY_LABEL = {"paper-mlp": "paper NN (10-10-3)", "paper-lstm": "paper LSTM (T=22)", "delta-mlp": "ours (delta ARX+MLP)"}


@dataclass(frozen=True)
class ReproduceConfig:
    quick: bool = False
    seed: int = 0
    n_train_flights: int = 100
    flight_s: float = 10.0
    field_s: float = 100.0
    windows_t: tuple[int, ...] = (1, 2, 5, 10, 15, 22, 30, 40)
    preset: str = "fast"
    sweep_max_seconds: float = 30.0  # per LSTM of the Figure 5 sweep (T = 22 is the full model)
    with_paper_preset: bool = True  # also train the standard NN with the paper's own preset
    real_flights_dir: Path | None = None


def quick_config(real_flights_dir: Path | None = None, seed: int = 0) -> ReproduceConfig:
    return ReproduceConfig(
        quick=True,
        seed=seed,
        n_train_flights=20,
        field_s=30.0,
        windows_t=(1, 5, 22),
        preset="quick",
        sweep_max_seconds=5.0,
        with_paper_preset=False,
        real_flights_dir=real_flights_dir,
    )


class _Stages:
    """Progress over the stages on stderr (tqdm), and the time each took."""

    def __init__(self, names: Sequence[str], progress: bool) -> None:
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=len(names), desc="reproduce", unit="stage")
        self.seconds: dict[str, float] = {}

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        if self.bar is not None:
            self.bar.set_postfix_str(name)
        t0 = time.perf_counter()
        result = fn()
        self.seconds[name] = round(time.perf_counter() - t0, 2)
        log.info("%s: %.1f s", name, self.seconds[name])
        if self.bar is not None:
            self.bar.update(1)
        return result

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _row(label: str, result: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"model": label, "one-step": result["one-step"]["model"], "open-loop": result["open-loop"]["model"], **extra}


def _baseline_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"model": f"baseline: {b}", "one-step": result["one-step"]["baselines"][b], "open-loop": result["open-loop"]["baselines"][b]} for b in BASELINES]


def _preds(tm: pipeline.TrainedModel, flight: Flight, mode: Mode) -> np.ndarray:
    return predict(tm.model, FlightBatch.from_flights([flight]).x, mode)[0].double().numpy()


def reproduce(out_dir: Path, config: ReproduceConfig, progress: bool = False) -> dict[str, Any]:
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ModelError(f"cannot create output directory {out_dir}: {err}") from err
    preset = get_preset(config.preset)
    families = ("paper-mlp", "paper-lstm", "delta-mlp")
    stages = _Stages(
        ["data", *[f"train {f}" for f in families], "figure 5", "figure 6", "hybrid bebop-like", "hybrid real flights", "leave shapes out", "write"], progress
    )
    results: dict[str, Any] = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}}
    quad, bebop = load_profile(DEFAULT_VEHICLE_TYPE), load_profile("bebop-like")

    # 1. the paper's dataset and test flight ------------------------------------------------------------
    def data() -> tuple[list[Flight], Flight, Flight, Flight]:
        train_flights = generate(quad, config.n_train_flights, config.flight_s, seed=config.seed).flights()
        test = generate(quad, 1, config.flight_s, seed=config.seed + 1, scenario="paper-fig4").flight(0)
        field1 = generate(bebop, 1, config.field_s, seed=config.seed + 2, scenario="paper-field1").flight(0)
        field2 = generate(bebop, 1, config.field_s, seed=config.seed + 3, scenario="paper-field2").flight(0)
        return train_flights, test, field1, field2

    train_flights, test, field1, field2 = stages.run("data", data)

    sim_models: dict[str, pipeline.TrainedModel] = {}
    for fam in families:
        sim_models[fam] = stages.run(f"train {fam}", lambda fam=fam: pipeline.fit(fam, train_flights, preset, seed=config.seed, progress=progress))
    extra_models: dict[str, pipeline.TrainedModel] = {}
    if config.with_paper_preset:
        extra_models["paper-mlp (paper preset)"] = pipeline.fit("paper-mlp", train_flights, get_preset("paper"), seed=config.seed)

    sim_eval = {fam: evaluate(tm.model, [test], tm.calibration, tm.metadata.get("delay_baseline_s")) for fam, tm in sim_models.items()}
    rows = [_row(f"{FAMILY_LABEL[f]}, {preset.name} preset", sim_eval[f], train_s=sim_models[f].metadata["training"]["seconds"]) for f in families]
    for label, tm in extra_models.items():
        rows.append(_row(label, evaluate(tm.model, [test], None, tm.metadata.get("delay_baseline_s")), train_s=tm.metadata["training"]["seconds"]))
    rows += _baseline_rows(sim_eval["delta-mlp"])
    coverage = {FAMILY_LABEL[f]: {m.value: sim_eval[f][m.value].get("interval_coverage") for m in Mode} for f in families}
    results["simulation"] = {
        "train": f"{config.n_train_flights} x {config.flight_s:g} s smooth-turn, paper-quadrotor",
        "test": "paper-fig4",
        "rows": rows,
        "interval_coverage_90": coverage,
    }

    # Figure 5: MSE vs T ----------------------------------------------------------------------------------
    def sweep() -> dict[str, Any]:
        lstm_mse: dict[str, list[float]] = {"one-step": [], "open-loop": []}
        for T in config.windows_t:
            if sim_models["paper-lstm"].model.history == T:
                tm = sim_models["paper-lstm"]
            else:
                tm = pipeline.fit("paper-lstm", train_flights, replace(preset, max_seconds=config.sweep_max_seconds), hparams={"window": T}, seed=config.seed)
            r = evaluate(tm.model, [test], None, tm.metadata.get("delay_baseline_s"))
            for mode, values in lstm_mse.items():
                values.append(r[mode]["model"]["mse_m2"])
        mlp = {m: sim_eval["paper-mlp"][m]["model"]["mse_m2"] for m in ("one-step", "open-loop")}
        figures.figure5(list(config.windows_t), lstm_mse, mlp, out_dir / "figure5_mse_vs_T.png")
        best = {m: int(config.windows_t[int(np.argmin(v))]) for m, v in lstm_mse.items()}
        return {"T": list(config.windows_t), "lstm_mse_m2": lstm_mse, "mlp_mse_m2": mlp, "best_T": best}

    results["figure5"] = stages.run("figure 5", sweep)

    def fig6() -> None:
        for mode in Mode:
            preds = {f"{FAMILY_LABEL[f]}": _preds(tm, test, mode) for f, tm in sim_models.items()}
            figures.trajectories(test, preds, f"Figure 6 ({mode.value}): predictions on the test flight paper-fig4", out_dir / f"figure6_{mode.value}.png")

    stages.run("figure 6", fig6)

    # 2. hybrid framework on bebop-like --------------------------------------------------------------------
    def hybrid(fine: Sequence[Flight], tests: Sequence[Flight], tag: str, fig_prefix: str | None) -> dict[str, Any]:
        variants: dict[str, dict[str, pipeline.TrainedModel]] = {"hybrid": {}, "sim-only": {}, "real-only": {}}
        for fam in families:
            variants["sim-only"][fam] = sim_models[fam]
            variants["hybrid"][fam] = pipeline.finetune(sim_models[fam], fine, preset, seed=config.seed)
            variants["real-only"][fam] = pipeline.fit(fam, fine, preset, seed=config.seed)
        rows, base_eval = [], None
        for variant, by_fam in variants.items():
            for fam, tm in by_fam.items():
                r = evaluate(tm.model, tests, tm.calibration, tm.metadata.get("delay_baseline_s"))
                base_eval = r
                train_s = tm.metadata["training"]["seconds"] if variant != "sim-only" else None
                rows.append(_row(f"{FAMILY_LABEL[fam]}, {variant}", r, variant=variant, family=fam, train_s=train_s))
        rows += _baseline_rows(base_eval)
        if fig_prefix:
            for n_fig, variant in zip((9, 10, 11), ("hybrid", "sim-only", "real-only"), strict=True):
                preds = {FAMILY_LABEL[f]: _preds(tm, tests[0], Mode.OPEN_LOOP) for f, tm in variants[variant].items()}
                figures.trajectories(tests[0], preds, f"Figure {n_fig}: {variant} models, open loop, on {tag}", out_dir / f"{fig_prefix}{n_fig}_{variant}.png")
        return {
            "fine_tune_on": [f.meta.get("source", f.meta.get("scenario")) for f in fine],
            "test_on": [f.meta.get("source", f.meta.get("scenario")) for f in tests],
            "rows": rows,
        }

    results["hybrid_bebop"] = stages.run("hybrid bebop-like", lambda: hybrid([field1], [field2], "bebop-like, field trajectory 2", "figure"))

    real_dir = config.real_flights_dir
    if real_dir is None or not all((real_dir / name).is_file() for name in REAL_FLIGHTS):
        msg = f"real flights not available: {real_dir} lacks {', '.join(REAL_FLIGHTS)}" if real_dir else "real flights not available: no folder given"
        log.warning("%s; skipping the real-data experiment", msg)
        results["hybrid_real"] = {"skipped": msg}
        stages.run("hybrid real flights", lambda: None)
    else:
        dt = sim_models["delta-mlp"].dt_s
        real = [read_flights(real_dir / name, dt) for name in REAL_FLIGHTS]
        fine, tests = real[0], [f for segs in real[1:] for f in segs]
        for segs in real:
            for f in segs:
                f.meta["source"] = Path(f.meta.get("source", "")).name
        results["hybrid_real"] = stages.run("hybrid real flights", lambda: hybrid(fine, tests, "real Crazyflie flights", "real_figure"))

    # 3. leave shapes out on every real flight: what `trajcast finetune` serves, fitted on one flight and on three
    if real_dir is None or not all((real_dir / name).is_file() for name in LEAVE_OUT_TRAIN[1]):
        results["leave_shapes_out"] = {"skipped": f"real flights not available in {real_dir}"}
        stages.run("leave shapes out", lambda: None)
    else:
        folder = real_dir
        results["leave_shapes_out"] = stages.run(
            "leave shapes out", lambda: [leave_shapes_out(folder, list(names), seed=config.seed) for names in LEAVE_OUT_TRAIN]
        )

    results["stage_seconds"] = stages.seconds

    def write() -> None:
        (out_dir / "results.json").write_text(json.dumps(results, indent=2, default=_json_default) + "\n", encoding="utf-8")
        (out_dir / "results.md").write_text(markdown(results), encoding="utf-8")

    stages.run("write", write)
    stages.close()
    return results


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| model | one-step RMSE m | one-step max m | open-loop RMSE m | open-loop max m | train s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        s1, sn = r["one-step"], r["open-loop"]
        train_s = f"{r['train_s']:.1f}" if r.get("train_s") is not None else ""
        lines.append(f"| {r['model']} | {s1['rmse_m']:.4f} | {s1['max_m']:.4f} | {sn['rmse_m']:.4f} | {sn['max_m']:.4f} | {train_s} |")
    return lines


def _leave_out_markdown(runs: Any) -> list[str]:
    if not runs:
        return []
    if isinstance(runs, dict) and "skipped" in runs:
        return ["## Leave shapes out on the real Crazyflie flights", "", f"Skipped: {runs['skipped']}", ""]
    out: list[str] = []
    cols = ("tracking", "delayed", "served", "physics", "paper hybrid", "sim-only", "real-only", "90 % coverage, axes", "positions")
    for run in runs:
        out += [f"## Leave shapes out: fitted on {', '.join(run['train'])}", ""]
        out += [f"Served: {run['served']['spec_family']}. {run['served']['gate']['reason']}.", ""]
        out += ["| held-out flight | " + " | ".join(cols) + " |", "|---" + "|---:" * len(cols) + "|"]
        rows = [*run["rows"], {"flight": "median (same vehicle type)", **run["medians_same_type"]}]
        for r in rows:
            out.append(f"| {r['flight']} | " + " | ".join(f"{r[k]:.2f}" if k.startswith("served_coverage") else f"{r[k]:.3f}" for k in LEAVE_OUT_KEYS) + " |")
        out += [
            "",
            f"Served / delayed {run['served_vs_delayed']:.2f}, served / tracking {run['served_vs_tracking']:.2f}; served beats the delayed setpoint on "
            f"{run['served_beats_delayed_on']} of {run['n_same_type']}, sim-only and real-only on {run['served_beats_sim_and_real_only_on']}, "
            f"worse than tracking by more than 10 % on {run['served_worse_than_tracking_by_10pct_on']}.",
            "",
            f"One step ahead at the served model's {run['served_step_s']:g} s (median): served {run['medians_same_type']['served_one_step_m']:.4f} m, "
            f"persistence {run['medians_same_type']['persistence_one_step_m']:.4f} m, "
            f"constant velocity {run['medians_same_type']['constant_velocity_one_step_m']:.4f} m.",
            "",
        ]
    return out


def markdown(results: dict[str, Any]) -> str:
    cfg = results["config"]
    out = [f"# trajcast reproduce{' (--quick)' if cfg['quick'] else ''}", ""]
    sim = results["simulation"]
    out += [f"## Simulation study: train {sim['train']}; test {sim['test']}", "", *_table(sim["rows"]), ""]
    cov = sim["interval_coverage_90"]
    out += ["90 % prediction-interval coverage on the test flight (calibrated on the validation split):", ""]
    out += [f"- {name}: one-step {c['one-step']:.3f}, open-loop {c['open-loop']:.3f}" for name, c in cov.items() if c["one-step"] is not None]
    f5 = results["figure5"]
    out += ["", "## Figure 5: LSTM MSE (m^2) vs T", "", "| T | " + " | ".join(str(t) for t in f5["T"]) + " | standard NN |", "|---" * (len(f5["T"]) + 2) + "|"]
    for mode in ("one-step", "open-loop"):
        out.append(f"| {mode} | " + " | ".join(f"{v:.3g}" for v in f5["lstm_mse_m2"][mode]) + f" | {f5['mlp_mse_m2'][mode]:.3g} |")
    out += ["", f"Best T: one-step {f5['best_T']['one-step']}, open-loop {f5['best_T']['open-loop']} (the paper found 22).", ""]
    for key, title in (("hybrid_bebop", "Hybrid framework on bebop-like"), ("hybrid_real", "Hybrid framework on real Crazyflie flights")):
        h = results[key]
        if "skipped" in h:
            out += [f"## {title}", "", f"Skipped: {h['skipped']}", ""]
            continue
        out += [f"## {title}: fine-tune on {', '.join(map(str, h['fine_tune_on']))}; test on {', '.join(map(str, h['test_on']))}", "", *_table(h["rows"]), ""]
    out += _leave_out_markdown(results.get("leave_shapes_out"))
    out += ["Stage times (s): " + ", ".join(f"{k} {v}" for k, v in results["stage_seconds"].items()), ""]
    return "\n".join(out)
