"""Model benchmarks: ``trajcast bench train`` and ``trajcast bench rollout``.

Each prints a table of measured figures with the paper's models and ours side by side in the same
run. Targets: pretraining on the paper dataset <= 60 s, fine-tuning on a 100 s flight
<= 10 s, open-loop rollout of 1,000 vehicles x 60 s <= 1 s. Wall-clock figures on a shared 2-core
machine vary by tens of percent between runs; the rollout rows are best of ``repeats``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

from models import pipeline
from models.base import FlightBatch, GenericLoop, Mode, predict, predict_open_loop
from models.train import get_preset
from sim.dataset import generate
from sim.params import load_profile
from trajcast.bench.common import best_of, print_table
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

FAMILIES = ("paper-mlp", "paper-lstm", "delta-mlp")


@dataclass
class Row:
    case: str
    model: str
    seconds: float
    detail: str = ""
    rate: float | None = None  # vehicle-steps (or predictions) per second

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def bench_train(quick: bool = False) -> list[Row]:
    """Training time per family and preset on the paper dataset; fine-tuning on a 100 s flight."""
    quad, bebop = load_profile(DEFAULT_VEHICLE_TYPE), load_profile("bebop-like")
    n_flights, field_s = (10, 20.0) if quick else (100, 100.0)
    flights = generate(quad, n_flights, 10.0, seed=0).flights()
    field = generate(bebop, 1, field_s, seed=2, scenario="paper-field1").flight(0)
    presets = ("quick",) if quick else ("fast", "paper")
    rows: list[Row] = []
    base: dict[str, pipeline.TrainedModel] = {}
    for preset_name in presets:
        # the paper's preset (batch 5, 8 epochs, no time cap) on the standard NN only: on the LSTM it
        # is about 145,000 optimiser steps of 22 cells, tens of minutes on these machines
        for fam in FAMILIES if preset_name != "paper" else ("paper-mlp",):
            t0 = time.perf_counter()
            tm = pipeline.fit(fam, flights, get_preset(preset_name))
            dt = time.perf_counter() - t0
            tr = tm.metadata["training"]
            rows.append(Row(f"pretrain, {n_flights} x 10 s", fam, dt, f"preset {preset_name}: {_done(tr)}"))
            base.setdefault(fam, tm)
    ft_preset = get_preset(presets[0])
    for fam in FAMILIES:
        t0 = time.perf_counter()
        tm = pipeline.finetune(base[fam], [field], ft_preset)
        dt = time.perf_counter() - t0
        tr = tm.metadata["training"]
        rows.append(Row(f"fine-tune, one {field_s:g} s flight", fam, dt, f"preset {tm.metadata['preset']}: {_done(tr)}"))
    return rows


def _done(tr: dict[str, Any]) -> str:
    return f"{tr['epochs']} epochs, {tr['rollout_iters']} rollout iters, {tr['stopped']}"


def bench_rollout(quick: bool = False, repeats: int = 3) -> list[Row]:
    """Open-loop rollouts (1,000 vehicles x 60 s; one vehicle x 60 s) and one-step throughput."""
    torch.manual_seed(0)
    quad = load_profile(DEFAULT_VEHICLE_TYPE)
    n_veh, dur_s = (100, 10.0) if quick else (1000, 60.0)
    train_flights = generate(quad, 10, 5.0, seed=0).flights()
    models = {fam: pipeline.fit(fam, train_flights, get_preset("quick")).model for fam in FAMILIES}
    x = FlightBatch.from_flights(generate(quad, n_veh, dur_s, seed=5).flights()).x  # (B, N, 10)
    steps = x.shape[1] - 1
    rows: list[Row] = []
    for fam, model in models.items():
        xb = x
        note = ""
        if fam == "paper-lstm" and not quick:  # T = 22 cells a step: measured on a tenth of the flight, rate comparable
            xb = x[:, : steps // 10 + 1]
            note = f"measured on {xb.shape[1] - 1} steps"
        n_steps = xb.shape[1] - 1
        sec = best_of(lambda m=model, xb=xb: predict_open_loop(m, xb), repeats)
        rows.append(Row(f"open loop, {n_veh} vehicles x {dur_s:g} s", fam, sec, note, n_veh * n_steps / sec))
        if fam == "delta-mlp":
            generic = GenericLoop(model)
            xg = x[:, : steps // 10 + 1]
            sec_g = best_of(lambda g=generic, xg=xg: predict_open_loop(g, xg), 1)
            n_g = xg.shape[1] - 1
            rows.append(Row(f"open loop, {n_veh} vehicles x {dur_s:g} s", "delta-mlp, torch loop", sec_g, f"measured on {n_g} steps", n_veh * n_g / sec_g))
    for fam, model in models.items():
        sec = best_of(lambda m=model: predict_open_loop(m, x[:1]), repeats)
        rows.append(Row(f"open loop, 1 vehicle x {dur_s:g} s (latency)", fam, sec, f"{sec * 1e3:.1f} ms", steps / sec))
    for fam, model in models.items():
        xb = x[: max(1, n_veh // 10)]
        sec = best_of(lambda m=model, xb=xb: predict(m, xb, Mode.ONE_STEP), repeats)
        rows.append(Row(f"one step, batched ({xb.shape[0]} vehicles x {dur_s:g} s)", fam, sec, "predictions/s", xb.shape[0] * steps / sec))
    return rows


def print_rows(rows: list[Row]) -> None:
    """The table of :func:`bench_train` or :func:`bench_rollout` (CLI output)."""
    print_table(
        ("case", "model", "seconds", "rate /s", "detail"),
        [(r.case, r.model, r.seconds, r.rate or None, r.detail) for r in rows],
        ("<", "<", ">.3f", ">,.0f", "<"),
    )
