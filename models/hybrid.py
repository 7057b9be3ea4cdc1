"""Ours, the hybrid: calibrated physics plus a learned correction of what the physics misses.

The family ``physics-residual``. The calibrated profile (:mod:`models.physics`) flies the setpoints
open loop; a small MLP then corrects each predicted position from what the physics predicted and
what the vehicle was told, nothing fed back::

    p(t) = p_phys(t) + ramp(h) * clip(MLP(features(t)))        h: time since the last known position

    features(t) = [pos_d(t - j s) - p_phys(t)  for j = -2..K-1   (setpoints before and after t, relative)
                   v_phys(t), a_phys(t)]                          (B, 3 (K + 2) + 6)

- **What it learns**: the residual of calibrated-physics rollouts on real flights (started every
  :data:`START_EVERY_S` from the true state, up to :data:`HORIZON_S` ahead), e.g. the Crazyflie's
  integral action after take-off and its landings, which the paper's PD cannot show.
- **Synthetic anchors**: flights of the calibrated profile itself (smooth-turn paths whose speeds,
  climb rates and winds span and exceed the real flights', :func:`anchor_flights`) have the physics'
  own residual, about zero: trained on them too, the correction stays near zero where only the
  physics is known instead of extrapolating the real flights' corrections.
- **Bounded by construction**: no feedback, so no divergence; the first layer's pre-activations are
  clamped to their training range (as in models/delta.py) and the correction to 1.5 times the largest
  residual seen in training. Far outside its data the hybrid is the calibrated physics.
- ``ramp(h) = clip((h - dt) / RAMP_S, 0, 1)``: at h = 0 the position is known, one step later the
  physics from the true state is all there is to say, and a rollout's error grows from zero: so
  does the correction.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from models.base import POS, POS_D, FlightBatch, OpenLoopModel
from models.physics import PhysicsConfig, PhysicsModel, _default_profile, simulate_rows
from models.scaling import Standardizer
from sim.flight import Flight
from sim.params import VehicleParams
from trajcast.errors import ModelError

log = logging.getLogger(__name__)

START_EVERY_S = 0.5
HORIZON_S = 10.0
RAMP_S = 0.5
OUT_CLIP_MARGIN = 1.5
FUTURE_POINTS = 2  # setpoints ahead of t that the correction sees (a forecast knows the plan)


@dataclass(frozen=True)
class HybridConfig:
    profile: dict[str, Any] = field(default_factory=_default_profile)
    dt_s: float = 0.1
    history_points: int = 8  # K
    stride: int = 3  # s, rows
    hidden: int = 32

    def __post_init__(self) -> None:
        PhysicsConfig(self.profile, self.dt_s)  # the same checks of the profile and the step
        if self.history_points < 1 or self.stride < 1 or self.hidden < 1:
            raise ModelError(f"physics-residual needs history_points, stride, hidden >= 1, got {self}")

    @property
    def n_features(self) -> int:
        return 3 * (self.history_points + FUTURE_POINTS) + 6


class HybridModel(OpenLoopModel):
    family: ClassVar[str] = "physics-residual"

    def __init__(self, config: HybridConfig = HybridConfig()) -> None:
        super().__init__()
        self.config = config
        self.physics = PhysicsModel(PhysicsConfig(config.profile, config.dt_s))
        self.dt_s = config.dt_s
        self.history = max(self.physics.history, 3)
        self.in_norm = Standardizer(config.n_features)
        self.first = nn.Linear(config.n_features, config.hidden)
        self.out = nn.Linear(config.hidden, 3)
        nn.init.zeros_(self.out.weight)  # starts as the physics alone
        nn.init.zeros_(self.out.bias)
        self.register_buffer("pre_lo", torch.full((config.hidden,), -torch.inf))
        self.register_buffer("pre_hi", torch.full((config.hidden,), torch.inf))
        self.register_buffer("out_clip", torch.full((3,), torch.inf))  # metres, per axis

    def hparams(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)

    # --- the correction -------------------------------------------------------------------------

    def features(self, sp: torch.Tensor, phys: torch.Tensor) -> torch.Tensor:
        """sp, phys (B, N, 3) setpoints and physics positions at the rows -> (B, N, n_features)."""
        cfg = self.config
        n = sp.shape[1]
        idx = torch.arange(n)
        lags = [-(j + 1) * cfg.stride for j in range(FUTURE_POINTS)][::-1] + [j * cfg.stride for j in range(cfg.history_points)]
        parts = [sp[:, torch.clamp(idx - lag, 0, n - 1)] - phys for lag in lags]
        vel = torch.zeros_like(phys)
        acc = torch.zeros_like(phys)
        if n > 1:
            vel[:, 1:] = (phys[:, 1:] - phys[:, :-1]) / self.dt_s
            acc[:, 1:] = (vel[:, 1:] - vel[:, :-1]) / self.dt_s
        return torch.cat([*parts, vel, acc], dim=-1)

    def correction(self, f: torch.Tensor) -> torch.Tensor:
        # f (..., n_features) raw -> (..., 3) metres, before the ramp
        z = torch.clamp(self.first(self.in_norm(f)), self.pre_lo, self.pre_hi)
        c = self.out(nn.functional.silu(z))
        return torch.maximum(torch.minimum(c, self.out_clip), -self.out_clip)

    def ramp(self, n: int, n_known: int) -> torch.Tensor:
        h = (torch.arange(n, dtype=torch.float32) - (n_known - 1)) * self.dt_s
        return torch.clamp((h - self.dt_s) / RAMP_S, 0.0, 1.0)  # (N,)

    def apply_correction(self, x: torch.Tensor, phys: torch.Tensor, n_known: int) -> torch.Tensor:
        """x (B, N, 10) rows, phys (B, N, 3) the physics rollout -> (B, N, 3) corrected."""
        origin = x[:, :1, POS].double()
        sp = (x[..., POS_D].double() - origin).float()
        rel = (phys.double() - origin).float()
        c = self.correction(self.features(sp, rel)) * self.ramp(x.shape[1], n_known)[None, :, None]
        out = phys.clone()
        out[:, n_known:] = (phys[:, n_known:].double() + c[:, n_known:].double()).to(phys.dtype)
        return out

    # --- the TrajectoryModel protocol ------------------------------------------------------------

    @torch.inference_mode()
    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
        phys = self.physics.rollout_fast(x, n_known)
        return self.apply_correction(x, phys, n_known)


# --- training data: physics rollouts from many starts ----------------------------------------------


@dataclass
class ResidualSet:
    """Samples of the correction: features (M, F), residual targets (M, 3) and the ramp (M,)."""

    features: torch.Tensor
    targets: torch.Tensor
    ramp: torch.Tensor

    @staticmethod
    def cat(parts: Sequence[ResidualSet]) -> ResidualSet:
        return ResidualSet(torch.cat([p.features for p in parts]), torch.cat([p.targets for p in parts]), torch.cat([p.ramp for p in parts]))

    @property
    def n(self) -> int:
        return int(self.targets.shape[0])


def residual_set(model: HybridModel, flights: Sequence[Flight]) -> ResidualSet:
    """The physics' open-loop residuals on ``flights`` (at the model's step): from the flight's start
    (only p(0) known) and from every START_EVERY_S with the model's history known, HORIZON_S ahead."""
    params = model.physics.profile
    every = max(1, round(START_EVERY_S / model.dt_s))
    horizon = max(2, round(HORIZON_S / model.dt_s))
    hist = model.history
    parts: list[ResidualSet] = []
    for f in flights:
        x = FlightBatch.from_flights([f]).x.double()  # (1, N, 10)
        n = x.shape[1]
        if n < 3:
            continue
        segments = [(0, min(n, horizon + 1), 1)]  # (first row, end row, known rows)
        segments += [(s - hist, min(n, s + horizon), hist) for s in range(hist, n - 2, every)]
        by_len: dict[int, list[tuple[int, int, int]]] = {}
        for seg in segments:
            by_len.setdefault((seg[1] - seg[0]) * 1000 + seg[2], []).append(seg)
        for group in by_len.values():
            xs = torch.stack([x[0, a:b] for a, b, _ in group])  # (S, L, 10)
            known = group[0][2]
            phys = torch.from_numpy(simulate_rows(params, xs.numpy(), known, model.dt_s, model.physics.substeps))
            origin = xs[:, :1, POS]
            feats = model.features((xs[..., POS_D] - origin).float(), (phys - origin).float())
            target = (xs[..., POS] - phys).float()
            ramp = model.ramp(xs.shape[1], known)
            keep = slice(known, None)
            parts.append(
                ResidualSet(
                    feats[:, keep].reshape(-1, feats.shape[-1]),
                    target[:, keep].reshape(-1, 3),
                    ramp[keep].repeat(len(group)),
                )
            )
    if not parts:
        raise ModelError("flights too short for the hybrid's residual (need at least 3 rows)")
    return ResidualSet.cat(parts)


@dataclass
class ResidualReport:
    seconds: float
    iterations: int
    train_rmse_m: float  # the physics' residual left after the correction, real training samples
    physics_train_rmse_m: float
    val_rmse_m: float | None
    physics_val_rmse_m: float | None
    correction_rms_m: float  # how large the learned correction is on the real training samples: not zero
    stopped: str

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def fit_residual(
    model: HybridModel,
    real: ResidualSet,
    anchors: ResidualSet | None,
    val: ResidualSet | None,
    *,
    seed: int = 0,
    iterations: int = 400,
    batch: int = 2048,
    lr: float = 3e-3,
    weight_decay: float = 1e-3,
    anchor_weight: float = 0.5,
) -> ResidualReport:
    """Fit the correction in place: the MSE of ramp * correction against the residuals on batches
    of real samples, plus ``anchor_weight`` times the same on batches of anchor samples; the best
    state on ``val`` kept (zero correction, the physics alone, is the first candidate)."""
    import copy
    import time

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    data = real if anchors is None else ResidualSet.cat([real, anchors])
    with torch.no_grad():
        model.in_norm.fit(data.features)
        nn.init.kaiming_uniform_(model.first.weight, a=math.sqrt(5))
        nn.init.zeros_(model.out.weight)
        nn.init.zeros_(model.out.bias)
        model.pre_lo.fill_(-math.inf)
        model.pre_hi.fill_(math.inf)
        model.out_clip.copy_(OUT_CLIP_MARGIN * real.targets.abs().max(dim=0).values.clamp_min(1e-3))

    def loss_on(s: ResidualSet, idx: torch.Tensor | None = None) -> torch.Tensor:
        f, r, y = (s.features, s.ramp, s.targets) if idx is None else (s.features[idx], s.ramp[idx], s.targets[idx])
        return ((model.correction(f) * r[:, None] - y) ** 2).sum(-1).mean()

    def draw(s: ResidualSet) -> torch.Tensor | None:
        return None if s.n <= batch else torch.randint(s.n, (batch,), generator=gen)

    opt = torch.optim.Adam(list(model.first.parameters()) + list(model.out.parameters()), lr=lr, weight_decay=weight_decay)
    best_val, best_state, stopped = math.inf, copy.deepcopy(model.state_dict()), "finished"
    if val is not None and val.n:
        with torch.no_grad():
            best_val = float(loss_on(val))
    for it in range(iterations):
        opt.zero_grad(set_to_none=True)
        loss = loss_on(real, draw(real))
        if anchors is not None and anchors.n:
            loss = loss + anchor_weight * loss_on(anchors, draw(anchors))
        loss.backward()
        opt.step()
        if val is not None and val.n and (it + 1) % 20 == 0:
            with torch.no_grad():
                v = float(loss_on(val))
            if v < best_val:
                best_val, best_state = v, copy.deepcopy(model.state_dict())
    if val is not None and val.n:
        model.load_state_dict(best_state)
        if torch.count_nonzero(model.out.weight) == 0:
            stopped = "no correction helped on validation: the physics alone"
    with torch.no_grad():
        z = model.first(model.in_norm(data.features))
        lo, hi = z.min(0).values, z.max(0).values
        pad = 0.1 * (hi - lo)
        model.pre_lo.copy_(lo - pad)
        model.pre_hi.copy_(hi + pad)
        corr = model.correction(real.features) * real.ramp[:, None]
        report = ResidualReport(
            seconds=time.perf_counter() - t0,
            iterations=iterations,
            train_rmse_m=float(((corr - real.targets) ** 2).sum(-1).mean().sqrt()),
            physics_train_rmse_m=float((real.targets**2).sum(-1).mean().sqrt()),
            val_rmse_m=float(loss_on(val).sqrt()) if val is not None and val.n else None,
            physics_val_rmse_m=float((val.targets**2).sum(-1).mean().sqrt()) if val is not None and val.n else None,
            correction_rms_m=float((corr**2).sum(-1).mean().sqrt()),
            stopped=stopped,
        )
    return report


# --- synthetic anchors ----------------------------------------------------------------------------


def envelope(flights: Sequence[Flight]) -> dict[str, float]:
    """What the flights span: setpoint speed, climb rate and turn rate (p99), wind speed (max), extent."""
    speed, climb, turn, wind, extent = [], [], [], [], []
    for f in flights:
        if f.n_samples < 3:
            continue
        v = np.gradient(f.pos_d_m, f.t_s, axis=0)
        hs = np.linalg.norm(v[:, :2], axis=1)
        speed.append(np.percentile(hs, 99))
        climb.append(np.percentile(np.abs(v[:, 2]), 99))
        heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
        rate = np.abs(np.gradient(heading, f.t_s))[hs > 0.2 * max(hs.max(), 1e-9)]
        turn.append(np.percentile(rate, 90) if rate.size else 0.0)
        wind.append(float(np.linalg.norm(f.wind_m_s, axis=1).max()))
        extent.append(float(np.max(np.ptp(f.pos_d_m[:, :2], axis=0))))
    if not speed:
        raise ModelError("flights too short to measure their envelope")
    return {
        "speed_m_s": float(max(speed)),
        "climb_m_s": float(max(climb)),
        "turn_rate_rad_s": float(max(turn)),
        "wind_m_s": float(max(wind)),
        "extent_m": float(max(extent)),
    }


def anchor_flights(profile: VehicleParams, env: dict[str, float], n_flights: int = 24, duration_s: float = 20.0, seed: int = 0) -> list[Flight]:
    """Smooth-turn flights of ``profile`` (at the simulator's step) spanning and exceeding ``env``:
    speeds from a third to 1.5 times the fastest real one, climb rates to 1.5 times, turns as tight
    as the real ones and tighter, winds up to 1.5 times the strongest (at least 1 m/s)."""
    from sim.dataset import flight_rngs
    from sim.mobility import SmoothTurnConfig, smooth_turn
    from sim.simulator import DT_S, fly
    from sim.wind import DrydenConfig, DrydenWind, StaticWindMode

    rngs = flight_rngs(seed, n_flights)
    top = max(env["speed_m_s"], 0.2)
    speeds = np.linspace(top / 3.0, 1.5 * top, n_flights)
    out: list[Flight] = []
    half = max(env["extent_m"], 2.0)
    wind_top = max(1.5 * env["wind_m_s"], 1.0)
    for i, rng in enumerate(rngs):  # setup: one small path per flight, then one batched flight below
        rate = max(env["turn_rate_rad_s"], 0.3) * (0.5 + 1.5 * (i % 4) / 3.0)
        cfg = SmoothTurnConfig(
            speed_m_s=float(speeds[i]),
            mean_turn_duration_s=2.0,
            curvature_std_1_m=float(rate / speeds[i]),
            recovery_radius_m=float(max(0.2, min(half / 4.0, speeds[i] / max(rate, 1e-3)))),
            region_min_m=(-half, -half, 0.5),
            region_max_m=(half, half, 0.5 + max(2.0, 4.0 * env["climb_m_s"])),
            max_climb_rate_m_s=float(1.5 * max(env["climb_m_s"], 0.1)),
            yaw_rad=0.0,
        )
        traj = smooth_turn(cfg, duration_s, DT_S, [rng])
        wind_cfg = DrydenConfig(w20_m_s=wind_top / 3.0, static_choices_m_s=tuple(np.linspace(0.0, wind_top, 4)), static_mode=StaticWindMode.RANDOM_HEADING)
        wind = DrydenWind.draw(wind_cfg, [rng])
        res = fly(traj, wind, [dataclasses.replace(profile, position_noise_std_m=0.0)], [rng])
        out.append(Flight(traj.t_s, traj.pos_m[0], traj.yaw_rad[0], res.pos_true_m[0], res.wind_m_s[0], {"source": f"anchor-{i}", "synthetic": True}))
    return out
