"""Ours: a translation-invariant MLP that predicts the displacement, trained on open-loop rollouts.

The paper's formulation feeds absolute positions scaled to the training range, so a model trained
over +-100 m at 10-60 m altitude meets a 1 m-high indoor flight far outside its inputs; and it is
trained one step ahead, so its small one-step errors compound when its predictions are fed back.
This family fixes both:

- **Translation invariant.** Every position input is relative to the current position p(t): the
  setpoints pos_d(tau) - p(t) and the past positions p(tau) - p(t) over a strided history
  tau = t, t - s, ..., t - (K-1)s; plus the wind at t and (sin, cos) of psi_d(t). Moving a whole
  flight in space changes nothing the model sees.
- **Displacement out.** The output is the step p(t+1) - p(t) as a correction to the recent mean
  velocity (p(t) - p(t-s)) / s, z-scored; the model only learns how the motion changes.
- **Linear core, nonlinear residual.** The correction is linear(features) + MLP(features). The
  linear part starts as the least-squares one-step predictor (an ARX model of the closed loop, solved
  in closed form by ``refit_linear``, its ridge chosen by open-loop validation error in
  models/train.py); the MLP's output layer starts at zero. A PD-controlled
  quadrotor is close to linear, and the ARX core alone is stable in open loop where an MLP trained
  one step ahead is not (measured: README).
- **Trained where it is used.** From the ARX start, the training loss is the position error of
  open-loop rollouts over H steps (models/train.py; no one-step epochs in the ``fast`` and ``quick``
  presets), which is what p_h = N asks for.

Shapes: K = history_points, s = stride, L = (K-1)s + 1 rows of raw X in a window::

    window (B, L, 10) -> features (B, 3K + 3(K-1) + 5) -> MLP -> (B, 3) z-scored step correction
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from models.base import POS, POS_D, PSI_D, WIND, pad_front
from models.scaling import Standardizer
from trajcast.errors import ModelError


@dataclass(frozen=True)
class DeltaConfig:
    history_points: int = 8  # K
    stride: int = 3  # s, in model steps
    hidden: int = 32
    layers: int = 1
    dt_s: float = 0.01

    def __post_init__(self) -> None:
        if self.history_points < 2 or self.stride < 1 or self.hidden < 1 or self.layers < 1:
            raise ModelError(f"delta model needs history_points >= 2 and stride, hidden, layers >= 1, got {self}")

    @property
    def window(self) -> int:
        return (self.history_points - 1) * self.stride + 1

    @property
    def n_features(self) -> int:
        return 3 * self.history_points + 3 * (self.history_points - 1) + 5


class DeltaMLP(nn.Module):
    family: ClassVar[str] = "delta-mlp"
    TRANSLATION_INVARIANT: ClassVar[bool] = True  # only displacements and relative setpoints go in: forecasts run it relative to the last position

    def __init__(self, config: DeltaConfig = DeltaConfig()) -> None:
        super().__init__()
        self.config = config
        self.history = config.window
        self.dt_s = config.dt_s
        # rows of the window the features use, newest first: L-1, L-1-s, ..., 0
        self.register_buffer("rows", torch.arange(config.window - 1, -1, -config.stride), persistent=False)
        self.in_norm = Standardizer(config.n_features)
        self.out_norm = Standardizer(3)
        dims = [config.n_features] + [config.hidden] * config.layers
        blocks: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        self.linear = nn.Linear(config.n_features, 3)  # the ARX part, solved by least squares (refit_linear)
        self.net = nn.Sequential(*blocks, nn.Linear(dims[-1], 3))  # the nonlinear residual, starts at zero
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # the range of the first hidden layer's pre-activations seen in training (fit_bounds); outside
        # it the residual extrapolates flat, so far from its data the model falls back to its linear core
        self.register_buffer("pre_lo", torch.full((config.hidden,), -torch.inf))
        self.register_buffer("pre_hi", torch.full((config.hidden,), torch.inf))

    def hparams(self) -> dict[str, Any]:
        return asdict(self.config)

    # --- features -------------------------------------------------------------------------------

    def features(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, L, 10) raw -> (B, n_features)
        pts = window[:, self.rows]  # (B, K, 10), newest first
        p_now = pts[:, :1, POS]  # (B, 1, 3)
        setpoints = (pts[:, :, POS_D] - p_now).flatten(1)  # (B, 3K)
        past = (pts[:, 1:, POS] - p_now).flatten(1)  # (B, 3(K-1))
        psi = pts[:, 0, PSI_D]
        return torch.cat([setpoints, past, pts[:, 0, WIND], torch.sin(psi)[:, None], torch.cos(psi)[:, None]], dim=1)

    def base_step(self, window: torch.Tensor) -> torch.Tensor:
        """The prior: the mean step over the last stride, (B, 3)."""
        s = self.config.stride
        return (window[:, -1, POS] - window[:, -1 - s, POS]) / s

    @torch.no_grad()
    def fit_normalisation(self, xs: list[torch.Tensor], max_windows: int = 200_000) -> None:
        """xs: each training flight's raw rows (N_i, 10). Fits the feature and output z-scores on
        (a sample of) the flights' windows."""
        from models.base import windows

        w = torch.cat([windows(x[None], self.history)[0, :-1] for x in xs])  # (M, L, 10)
        nxt = torch.cat([x[1:, POS] for x in xs])  # (M, 3)
        if w.shape[0] > max_windows:
            idx = torch.randperm(w.shape[0], generator=torch.Generator().manual_seed(0))[:max_windows]
            w, nxt = w[idx], nxt[idx]
        feats = self.features(w)
        self.in_norm.fit(feats)
        self.out_norm.fit(nxt - w[:, -1, POS] - self.base_step(w))
        # the linear part starts at zero: models.train fits it with refit_linear, its ridge chosen on validation
        self.linear.weight.zero_()
        self.linear.bias.zero_()

    @torch.no_grad()
    def refit_linear(self, xs: list[torch.Tensor], ridge: float) -> None:
        """Fine-tuning in closed form: the linear part's least squares on new flights ``xs``, pulled
        toward the current (pretrained) weights: argmin ||F W - Y||^2 / n + ridge ||W - W0||^2, with the
        feature scaling and the MLP residual kept as they are. ridge = 0 is the new data alone."""
        from models.base import windows

        w = torch.cat([windows(x[None], self.history)[0, :-1] for x in xs])  # (M, L, 10)
        nxt = torch.cat([x[1:, POS] for x in xs])
        f = self.in_norm(self.features(w))
        y = (self.targets(w, nxt) - self.residual(f)).double()  # what the linear part must explain
        f1 = torch.cat([f.double(), torch.ones(f.shape[0], 1, dtype=torch.float64)], dim=1)
        w0 = torch.cat([self.linear.weight.T, self.linear.bias[None]]).double()  # (n_features + 1, 3)
        n = f1.shape[0]
        a = f1.T @ f1 / n + ridge * torch.eye(f1.shape[1], dtype=torch.float64)
        sol = torch.linalg.lstsq(a, f1.T @ y / n + ridge * w0, driver="gelsd").solution
        self.linear.weight.copy_(sol[:-1].T.float())
        self.linear.bias.copy_(sol[-1].float())

    # --- prediction -----------------------------------------------------------------------------

    def residual(self, f: torch.Tensor) -> torch.Tensor:
        # f (B, n_features) z-scored -> (B, 3): the MLP, its first pre-activations clamped to the training range
        z = torch.clamp(self.net[0](f), self.pre_lo, self.pre_hi)  # (B, H)
        return self.net[1:](z)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, L, 10) raw -> (B, 3) z-scored correction to the base step
        f = self.in_norm(self.features(window))  # (B, n_features)
        return self.linear(f) + self.residual(f)

    @torch.no_grad()
    def fit_bounds(self, xs: list[torch.Tensor], margin: float = 0.1, union: bool = False, max_windows: int = 200_000) -> None:
        """Set the clamp of the first hidden layer to the range its pre-activations take on the
        flights ``xs`` (each (N_i, 10) raw), widened by ``margin`` of that range on each side; with
        ``union`` (fine-tuning) the range already set is kept too."""
        from models.base import windows

        w = torch.cat([windows(x[None], self.history)[0] for x in xs])  # (M, L, 10)
        if w.shape[0] > max_windows:
            w = w[torch.randperm(w.shape[0], generator=torch.Generator().manual_seed(0))[:max_windows]]
        z = self.net[0](self.in_norm(self.features(w)))  # (M, H)
        lo, hi = z.min(0).values, z.max(0).values
        pad = margin * (hi - lo)
        lo, hi = lo - pad, hi + pad
        if union:
            lo, hi = torch.minimum(lo, self.pre_lo), torch.maximum(hi, self.pre_hi)
        self.pre_lo.copy_(lo)
        self.pre_hi.copy_(hi)

    def targets(self, window: torch.Tensor, next_pos: torch.Tensor) -> torch.Tensor:
        return self.out_norm(next_pos - window[:, -1, POS] - self.base_step(window))

    def scale(self, window: torch.Tensor) -> torch.Tensor:
        return window  # features are built inside forward

    def next_position(self, window: torch.Tensor) -> torch.Tensor:
        # window (B, L, 10) raw -> (B, 3) metres
        return window[:, -1, POS] + self.base_step(window) + self.out_norm.inverse(self.forward(window))

    # --- the fast open-loop path ----------------------------------------------------------------

    @torch.inference_mode()
    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
        """Open-loop rollout, equal to the generic loop of models.base up to float rounding.

        Every input is affine in the raw rows, so the first layer (linear part and MLP together)
        splits into a part of the known future (setpoints, wind, yaw), computed for a block of steps
        at once, and a part of the K past positions, the only thing computed step by step:

            z(t) = E(t) + P(t) @ Wp,   P(t) = [p(t), p(t-s), ..., p(t-(K-1)s)]   (B, 3K)

        Positions are taken relative to each vehicle's p(0) first, so float32 keeps millimetres
        anywhere in the world. x (B, N, 10) -> (B, N, 3).
        """
        cfg = self.config
        K, s, L = cfg.history_points, cfg.stride, self.history
        b, n, _ = x.shape
        origin = x[:, :1, POS].clone()  # (B, 1, 3)
        # first layer of the linear part and of the MLP, stacked: W (3 + H, F), bias (3 + H,), on raw features
        first = self.net[0]
        w_all = torch.cat([self.linear.weight, first.weight]) / self.in_norm.std  # (3 + H, F), per-feature scaling folded in
        b_all = torch.cat([self.linear.bias, first.bias]) - w_all @ self.in_norm.mean
        w_sp = w_all[:, : 3 * K].reshape(-1, K, 3)  # on pos_d(tau_j) - p(t)
        w_past = w_all[:, 3 * K : 3 * K + 3 * (K - 1)].reshape(-1, K - 1, 3)  # on p(tau_j) - p(t), j >= 1
        w_exo = w_all[:, 3 * K + 3 * (K - 1) :]  # on wind(t), sin, cos psi_d(t)
        # position part: coefficient of p(t - j s) for j = 0..K-1
        w_pos = torch.cat([-(w_sp.sum(1) + w_past.sum(1))[:, None], w_past], dim=1)  # (3 + H, K, 3)
        wp = w_pos.reshape(w_pos.shape[0], 3 * K).T.contiguous()  # (3K, 3 + H)
        w_sp_flat = w_sp.reshape(w_sp.shape[0], 3 * K).T.contiguous()  # (3K, 3 + H)

        lags = torch.arange(0, K * s, s)  # 0, s, ..., (K-1)s back from the newest row
        if len(self.net) == 3:  # one hidden layer: the fused numba loop of models.delta_kernel, on the raw rows
            from models.delta_kernel import delta_rollout

            w_out = self.net[2].weight
            w_in = torch.cat([wp, w_sp_flat, w_exo.T, b_all[None]])  # (6K + 6, 3 + H): positions, setpoints, exogenous, bias
            if not bool(torch.any(w_out != 0)):  # the residual MLP adds nothing (e.g. the ridge refit kept the ARX core alone):
                keep = 3  # exactly the same rollout without its hidden layer, ~10x less arithmetic
                w_in, pre_lo, pre_hi, w_out = w_in[:, :keep], self.pre_lo[:0], self.pre_hi[:0], w_out[:, :0]
            else:
                pre_lo, pre_hi = self.pre_lo, self.pre_hi
            weights = (w_in.T, pre_lo, pre_hi, w_out, self.net[2].bias, self.out_norm.std, self.out_norm.mean)
            arrays = [t.detach().float().contiguous().numpy() for t in weights]
            xf = x.detach().float().contiguous()
            psi = xf[..., PSI_D]
            out = torch.empty(b, n, 3)
            sin_psi, cos_psi, p0 = torch.sin(psi).numpy(), torch.cos(psi).numpy(), origin[:, 0].float().contiguous().numpy()
            delta_rollout(xf.numpy(), sin_psi, cos_psi, p0, out.numpy(), n_known, *arrays, lags.numpy(), s)
            return out.to(x.dtype)
        # row t of the flight is row t + L - 1 of these, the first row repeated in front (models.base)
        sp_all = pad_front(x[..., POS_D] - origin, L - 1)  # (B, R, 3) setpoints relative to p(0)
        pos = pad_front(x[..., POS] - origin, L - 1)  # (B, R, 3) positions, overwritten from n_known on
        psi = pad_front(x[..., PSI_D : PSI_D + 1], L - 1)
        exo = torch.cat([pad_front(x[..., WIND], L - 1), torch.sin(psi), torch.cos(psi)], dim=-1)  # (B, R, 5)
        block = 256
        for t0 in range(n_known - 1, n - 1, block):
            t1 = min(t0 + block, n - 1)
            rows = torch.arange(t0, t1) + L - 1  # rows of the newest sample for t = t0..t1-1
            sp = sp_all[:, rows[:, None] - lags].reshape(b, t1 - t0, 3 * K)  # (B, T, 3K)
            e_blk = sp @ w_sp_flat + exo[:, rows] @ w_exo.T + b_all  # (B, T, 3 + H)
            for k, r in enumerate(rows.tolist()):  # any depth: the same in torch ops
                p_hist = pos[:, r - lags].reshape(b, 3 * K)  # (B, 3K), newest first
                z = torch.addmm(e_blk[:, k], p_hist, wp)  # (B, 3 + H)
                h = torch.clamp(z[:, 3:], self.pre_lo, self.pre_hi)
                for layer in self.net[1:]:
                    h = layer(h)
                p_now = pos[:, r]
                pos[:, r + 1] = p_now + (p_now - pos[:, r - s]) / s + (z[:, :3] + h) * self.out_norm.std + self.out_norm.mean
        return pos[:, L - 1 :] + origin
