"""Training and fine-tuning: presets, the one-step loop, the open-loop rollout loop, early stopping.

Presets (``--preset``):

- ``paper``: section IV.A.1 exactly: Adam(eta 1e-3, beta 0.9/0.999, eps 1e-8), e = 8 epochs, batch 5,
  one-step targets, no validation.
- ``fast``: batch 256, Adam 2e-3 with cosine decay, a validation split (10 % of the flights, or the
  last 10 % of each flight when there are fewer than 5), up to 60 epochs with early stopping on the
  validation error. Families with a linear core (``delta-mlp``) instead start from its ridge-chosen
  least-squares fit and are trained on open-loop rollouts only (25, 100, 300 steps).
- ``finetune``: ``fast`` with a lower rate and fewer steps, starting from a trained model and keeping
  its scaling (the hybrid framework of IV.B).
- ``quick``: a few seconds, for tests and ``reproduce --quick``.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from models.base import POS, flight_inputs, pad_front, predict_one_step, predict_open_loop
from sim.flight import Flight
from trajcast.errors import ModelError

log = logging.getLogger(__name__)

LOSS_SCALE_M = 0.01  # rollout loss in units of (1 cm)^2: keeps Adam's eps irrelevant


@dataclass(frozen=True)
class Preset:
    name: str
    batch_size: int
    lr: float
    epochs: int  # one-step epochs (max, with early stopping)
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    cosine: bool = False  # cosine learning-rate decay over the one-step epochs
    val_fraction: float = 0.0
    patience: int = 0  # epochs without improvement before stopping; 0 = never stop early
    samples_per_epoch: int | None = None  # None = every window once per epoch
    rollout_horizons: tuple[int, ...] = ()  # H per rollout stage, in model steps
    rollout_only: bool = False  # families trained in open loop skip the one-step epochs (their init is already the one-step fit)
    rollout_iters: int = 0  # iterations per rollout stage
    rollout_batch: int = 64
    rollout_lr: float = 1e-3
    rollout_min_gain: float = 0.05  # a rollout-trained state replaces the best one only if it lowers the validation error by this fraction
    val_every: int = 50  # rollout iterations between validations
    max_seconds: float = math.inf  # wall-clock cap on the whole training


PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", batch_size=5, lr=1e-3, epochs=8),
    "fast": Preset(
        "fast",
        batch_size=256,
        lr=2e-3,
        epochs=60,
        cosine=True,
        val_fraction=0.1,
        patience=8,
        rollout_horizons=(25, 100, 300),
        rollout_only=True,
        rollout_iters=120,
        rollout_batch=64,
        rollout_lr=5e-4,
        max_seconds=55.0,
    ),
    "finetune": Preset(
        "finetune",
        batch_size=128,
        lr=5e-4,
        epochs=12,
        cosine=True,
        val_fraction=0.2,
        patience=3,
        rollout_horizons=(50,),
        rollout_iters=100,
        rollout_batch=32,
        rollout_lr=2e-4,
        val_every=25,
        max_seconds=9.0,
    ),
    "quick": Preset(
        "quick",
        batch_size=128,
        lr=3e-3,
        epochs=4,
        cosine=True,
        val_fraction=0.2,
        patience=2,
        samples_per_epoch=20_000,
        rollout_horizons=(20,),
        rollout_only=True,
        rollout_iters=30,
        rollout_batch=32,
        rollout_lr=5e-4,
        val_every=15,
        max_seconds=20.0,
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError as err:
        raise ModelError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from err


def finetune_preset(base: Preset) -> Preset:
    """The fine-tuning variant of a preset: paper stays the paper's procedure, others use ``finetune``."""
    if base.name == "paper":
        return base
    if base.name == "quick":
        return replace(base, name="quick-finetune", lr=base.lr / 3, rollout_lr=base.rollout_lr / 2)
    return PRESETS["finetune"]


# --- data ---------------------------------------------------------------------------------------


class WindowSet:
    """Many flights' rows, each padded in front by ``history - 1`` copies of its first row and
    concatenated, so that a sample (flight, t) is a contiguous slice: no window is materialised."""

    def __init__(self, flights: Sequence[Flight], history: int) -> None:
        if not flights:
            raise ModelError("no training flights")
        self.history = history
        parts, starts, lengths = [], [], []
        offset = 0
        for f in flights:
            x = torch.from_numpy(flight_inputs(f)).float()[None]  # (1, N, 10)
            xp = pad_front(x, history - 1)[0]
            parts.append(xp)
            starts.append(offset)
            lengths.append(f.n_samples)
            offset += xp.shape[0]
        self.rows = torch.cat(parts)  # (R, 10)
        self.flight_start = torch.tensor(starts)
        self.flight_len = torch.tensor(lengths)
        self.n_samples = int(sum(n - 1 for n in lengths))
        # sample k -> first row of its window; t = 0..N_i-2 for each flight i
        self.window_start = torch.cat([s + torch.arange(n - 1) for s, n in zip(starts, lengths, strict=True)])

    def raw(self) -> torch.Tensor:
        """The unpadded rows of every flight, (sum N_i, 10), for fitting scalers."""
        keep = torch.ones(self.rows.shape[0], dtype=torch.bool)
        for s in self.flight_start.tolist():
            keep[s : s + self.history - 1] = False
        return self.rows[keep]

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples idx -> windows (B, L, 10) and the true next positions (B, 3)."""
        first = self.window_start[idx]
        rows = first[:, None] + torch.arange(self.history)
        return self.rows[rows], self.rows[first + self.history, POS]

    def segment_starts(self, horizon: int) -> torch.Tensor:
        """First rows of every segment with a full window and ``horizon`` true positions after it."""
        return torch.cat([s + torch.arange(max(0, int(n) - horizon)) for s, n in zip(self.flight_start.tolist(), self.flight_len.tolist(), strict=True)])

    def segments(self, first: torch.Tensor, horizon: int) -> torch.Tensor:
        """(B,) first rows -> (B, L + horizon, 10)."""
        return self.rows[first[:, None] + torch.arange(self.history + horizon)]


def split_flights(flights: Sequence[Flight], fraction: float, seed: int) -> tuple[list[Flight], list[Flight]]:
    """Validation split: whole flights when there are 5 or more, else the last part of each flight."""
    flights = list(flights)
    if fraction <= 0.0:
        return flights, []
    if len(flights) >= 5:
        order = np.random.default_rng(seed).permutation(len(flights))
        n_val = max(1, round(fraction * len(flights)))
        val = {int(i) for i in order[:n_val]}
        return [f for i, f in enumerate(flights) if i not in val], [f for i, f in enumerate(flights) if i in val]
    train, val = [], []
    for f in flights:
        cut = round((1.0 - fraction) * f.n_samples)
        if cut < 2 or f.n_samples - cut < 2:
            train.append(f)
            continue
        train.append(_slice(f, 0, cut))
        val.append(_slice(f, cut, f.n_samples))
    return train, val


def _slice(f: Flight, a: int, b: int) -> Flight:
    return Flight(f.t_s[a:b], f.pos_d_m[a:b], f.psi_d_rad[a:b], f.pos_m[a:b], f.wind_m_s[a:b], dict(f.meta, slice=[a, b]))


# --- metrics used for early stopping --------------------------------------------------------------


def _by_length(flights: Sequence[Flight]) -> list[torch.Tensor]:
    groups: dict[int, list[Flight]] = {}
    for f in flights:
        groups.setdefault(f.n_samples, []).append(f)
    return [torch.from_numpy(np.stack([flight_inputs(f) for f in g])).float() for g in groups.values()]


def validation_mse(model: nn.Module, flights: Sequence[Flight], open_loop: bool) -> float:
    """Mean squared position error (m^2) over the flights, one-step or open-loop from p(0)."""
    total, count = 0.0, 0
    model.eval()
    for x in _by_length(flights):
        pred = predict_open_loop(model, x) if open_loop else predict_one_step(model, x)
        err = ((pred[:, 1:] - x[:, 1:, POS]) ** 2).sum(-1)
        total += float(err.sum())
        count += err.numel()
    return total / max(count, 1)


# --- training ---------------------------------------------------------------------------------------


@dataclass
class TrainReport:
    preset: str
    seconds: float
    epochs: int
    rollout_iters: int
    train_loss: float | None  # last one-step epoch's mean loss (None: no one-step epochs)
    rollout_loss: float | None  # last rollout iteration's loss, in LOSS_SCALE_M^2 (None: no rollout stage)
    val_one_step_mse_m2: float | None
    val_open_loop_mse_m2: float | None
    stopped: str  # why training ended
    history: list[dict[str, float]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def rollout(model: nn.Module, seg: torch.Tensor, horizon: int) -> torch.Tensor:
    """Differentiable open-loop rollout: seg (B, L + H, 10) -> predicted positions (B, H, 3) at rows L..L+H-1."""
    L = model.history
    pos = list(seg[:, :L, POS].unbind(1))  # true positions in the first window
    preds = []
    for k in range(horizon):
        win = torch.cat([seg[:, k : k + L, :3], torch.stack(pos[k : k + L], 1), seg[:, k : k + L, 6:]], dim=2)
        p = model.next_position(win)
        pos.append(p)
        preds.append(p)
    return torch.stack(preds, 1)


def train(
    model: nn.Module,
    flights: Sequence[Flight],
    preset: Preset,
    *,
    seed: int = 0,
    fit_normalisation: bool = True,
    progress: bool = False,
) -> TrainReport:
    """Train ``model`` in place on ``flights`` (already at the model's step); returns what happened."""
    t_start = time.perf_counter()
    deadline = t_start + preset.max_seconds
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    train_flights, val_flights = split_flights(flights, preset.val_fraction, seed)
    data = WindowSet(train_flights, model.history)
    if data.n_samples < 1:
        raise ModelError("training flights are too short: need at least 2 samples")
    if fit_normalisation:
        model.fit_normalisation([torch.from_numpy(flight_inputs(f)).float() for f in train_flights])
    open_loop_family = bool(preset.rollout_horizons) and getattr(model, "family", "") == "delta-mlp"

    opt = torch.optim.Adam(model.parameters(), lr=preset.lr, betas=preset.betas, eps=preset.eps)
    per_epoch = data.n_samples if preset.samples_per_epoch is None else min(preset.samples_per_epoch, data.n_samples)
    steps_per_epoch = max(1, math.ceil(per_epoch / preset.batch_size))
    total_steps = steps_per_epoch * preset.epochs
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_steps, eta_min=preset.lr * 0.05) if preset.cosine else None

    report = TrainReport(preset.name, 0.0, 0, 0, None, None, None, None, "finished")
    if hasattr(model, "refit_linear"):
        ridge_log: dict[str, float] = {}
        _ridge_refit(model, train_flights, val_flights, ridge_log, scratch=fit_normalisation)
        report.history.append(ridge_log)
    best_val, best_state, bad_epochs = math.inf, None, 0
    n_epochs = 0 if open_loop_family and preset.rollout_only else preset.epochs
    bar = _bar(progress, n_epochs, f"train {model.family}") if n_epochs else None
    stopped = "finished"
    for epoch in range(n_epochs):
        model.train()
        order = torch.randperm(data.n_samples, generator=gen)[:per_epoch]
        running, n_batches = 0.0, 0
        for i in range(0, per_epoch, preset.batch_size):
            win, nxt = data.batch(order[i : i + preset.batch_size])
            loss = ((model(model.scale(win)) - model.targets(win, nxt)) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            running += loss.item()
            n_batches += 1
            if time.perf_counter() > deadline:
                stopped = "time limit"
                break
        report.epochs = epoch + 1
        report.train_loss = running / max(n_batches, 1)
        entry = {"epoch": epoch + 1, "train_loss": report.train_loss}
        if val_flights:
            val = validation_mse(model, val_flights, open_loop=False)
            entry["val_one_step_mse_m2"] = val
            if val < best_val:
                best_val, best_state, bad_epochs = val, copy.deepcopy(model.state_dict()), 0
            else:
                bad_epochs += 1
        report.history.append(entry)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{report.train_loss:.3g}")
        log.info("epoch %d: %s", epoch + 1, entry)
        if stopped == "time limit":
            break
        if preset.patience and bad_epochs >= preset.patience:
            stopped = "early stop"
            break
    if bar is not None:
        bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)

    if open_loop_family and time.perf_counter() < deadline:
        stopped = _train_rollout(model, data, val_flights, preset, gen, deadline, report, progress) or stopped
    model.eval()
    if hasattr(model, "fit_bounds"):  # the residual's training range (models/delta.py)
        model.fit_bounds([torch.from_numpy(flight_inputs(f)).float() for f in train_flights], union=not fit_normalisation)
    if val_flights:
        report.val_one_step_mse_m2 = validation_mse(model, val_flights, open_loop=False)
        report.val_open_loop_mse_m2 = validation_mse(model, val_flights, open_loop=True)
    report.stopped = stopped
    report.seconds = time.perf_counter() - t_start
    return report


RIDGE_GRID = (0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # fine-tuning: pull toward the pretrained linear core
SCRATCH_RIDGE_GRID = (0.0, 1e-7, 1e-6, 1e-5, 1e-4)  # training from scratch: pull toward zero


def _ridge_refit(model: nn.Module, train_flights: Sequence[Flight], val_flights: Sequence[Flight], out: dict[str, float], *, scratch: bool = False) -> None:
    """Choose the linear core of a family that has one (``refit_linear``) by its open-loop error on
    the validation flights, over a grid of ridges. Fine-tuning refits it on the new data pulled toward
    the pretrained weights (keeping them counts as a candidate); from scratch, it is the one-step
    least-squares ARX fit pulled toward zero, because the unregularised fit of a closed loop from
    noise-free, strongly collinear features can be unstable when its predictions are fed back
    (measured: README). Without validation flights the grid's middle is used."""
    xs = [torch.from_numpy(flight_inputs(f)).float() for f in train_flights]
    grid = SCRATCH_RIDGE_GRID if scratch else RIDGE_GRID
    if scratch:
        with torch.no_grad():
            model.linear.weight.zero_()
            model.linear.bias.zero_()
    start = copy.deepcopy(model.state_dict())
    if not val_flights:
        model.refit_linear(xs, grid[len(grid) // 2])
        out["ridge"] = grid[len(grid) // 2]
        return
    best = (math.inf, math.inf)
    best_state = start
    if not scratch:
        best = (validation_mse(model, val_flights, open_loop=True), math.inf)
        out["ridge_pretrained_val_open_loop_mse_m2"] = best[0]
    for ridge in grid:
        model.load_state_dict(start)
        model.refit_linear(xs, ridge)
        val = validation_mse(model, val_flights, open_loop=True)
        out[f"ridge_{ridge:g}_val_open_loop_mse_m2"] = val
        if math.isfinite(val) and val < best[0]:
            best, best_state = (val, ridge), copy.deepcopy(model.state_dict())  # keep what was validated
    if scratch and not math.isfinite(best[1]):  # every candidate diverged: the grid's middle, not no core at all
        model.load_state_dict(start)
        model.refit_linear(xs, grid[len(grid) // 2])
        best = (math.inf, grid[len(grid) // 2])
    else:
        model.load_state_dict(best_state)
    out["ridge"] = best[1]
    log.info("ridge refit: chose %s (val open-loop mse %.3g m^2)", best[1], best[0])


def _train_rollout(
    model: nn.Module,
    data: WindowSet,
    val_flights: Sequence[Flight],
    preset: Preset,
    gen: torch.Generator,
    deadline: float,
    report: TrainReport,
    progress: bool,
) -> str | None:
    """Rollout stages: minimise the open-loop position error over H steps; keep the best on validation.

    A state is kept only if it beats the best so far by ``rollout_min_gain``: measured on the paper
    dataset, rollout training moves the validation error by a percent or two while it can change the
    error on other scenarios by metres (the README), so a change within the noise is not taken."""
    opt = torch.optim.Adam(model.parameters(), lr=preset.rollout_lr, betas=preset.betas, eps=preset.eps)
    best_val = validation_mse(model, val_flights, open_loop=True) if val_flights else math.inf
    best_state = copy.deepcopy(model.state_dict())
    bar = _bar(progress, preset.rollout_iters * len(preset.rollout_horizons), f"rollout {model.family}")
    stopped = None
    for horizon in preset.rollout_horizons:
        starts = data.segment_starts(horizon)
        if starts.numel() == 0:
            log.info("no segment of %d steps; skipping that rollout stage", horizon)
            continue
        for it in range(preset.rollout_iters):
            model.train()
            first = starts[torch.randint(starts.numel(), (preset.rollout_batch,), generator=gen)]
            seg = data.segments(first, horizon)
            pred = rollout(model, seg, horizon)
            loss = (((pred - seg[:, model.history :, POS]) / LOSS_SCALE_M) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            report.rollout_iters += 1
            report.rollout_loss = loss.item()
            if bar is not None:
                bar.update(1)
            last = it == preset.rollout_iters - 1
            if val_flights and ((it + 1) % preset.val_every == 0 or last):
                val = validation_mse(model, val_flights, open_loop=True)
                report.history.append({"rollout_horizon": horizon, "iter": it + 1, "loss": loss.item(), "val_open_loop_mse_m2": val})
                if val < best_val * (1.0 - preset.rollout_min_gain):
                    best_val, best_state = val, copy.deepcopy(model.state_dict())
            if time.perf_counter() > deadline:
                stopped = "time limit"
                break
        if stopped:
            break
    if bar is not None:
        bar.close()
    if val_flights:
        model.load_state_dict(best_state)
    return stopped


def _bar(progress: bool, total: int, desc: str) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=False)
