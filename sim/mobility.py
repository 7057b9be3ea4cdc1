"""Desired trajectories: the 3-D smooth-turn random mobility model, and analytic paths.

Smooth turn (Wan et al., IEEE Trans. Vehicular Technology 62(7), 2013; 3-D extension by Xie et al.):
the vehicle flies at a constant horizontal speed V. At random instants, separated by exponentially
distributed durations, it picks a turn centre on the line perpendicular to its heading, at signed
distance r whose inverse 1/r (the curvature) is drawn from a zero-mean Gaussian, and circles that
centre until the next instant. Its altitude follows its own random segments of constant climb or
descent rate, with their own exponential durations. Position, velocity and acceleration come from
the closed form of each arc, not from differencing samples.

Staying inside the region: before an arc is flown it is checked against the region shrunk by a
margin; if it would leave, it is cut where it would, and the next segment is a recovery turn of
radius ``recovery_radius_m`` towards the region's centre, which the margin has room for. Vertical
segments that would cross the altitude band are cut at the boundary and the next one turns back.
Curvatures are clipped to 1 / ``recovery_radius_m``, the tightest turn the model flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trajcast.errors import ConfigError

MAX_SEGMENTS = 1_000_000


@dataclass
class DesiredTrajectory:
    """Setpoints of B vehicles on a common time grid t (N,)."""

    t_s: NDArray[np.float64]  # (N,)
    pos_m: NDArray[np.float64]  # (B, N, 3) ENU
    vel_m_s: NDArray[np.float64]  # (B, N, 3)
    acc_m_s2: NDArray[np.float64]  # (B, N, 3)
    yaw_rad: NDArray[np.float64]  # (B, N)
    yaw_rate_rad_s: NDArray[np.float64]  # (B, N)

    @property
    def n_vehicles(self) -> int:
        return int(self.pos_m.shape[0])

    def as_refs(self) -> NDArray[np.float64]:
        """(B, N, 11) in the layout of sim.dynamics."""
        return np.concatenate([self.pos_m, self.vel_m_s, self.acc_m_s2, self.yaw_rad[..., None], self.yaw_rate_rad_s[..., None]], axis=2)

    @staticmethod
    def stack(parts: list[DesiredTrajectory]) -> DesiredTrajectory:
        return DesiredTrajectory(
            parts[0].t_s,
            np.concatenate([p.pos_m for p in parts]),
            np.concatenate([p.vel_m_s for p in parts]),
            np.concatenate([p.acc_m_s2 for p in parts]),
            np.concatenate([p.yaw_rad for p in parts]),
            np.concatenate([p.yaw_rate_rad_s for p in parts]),
        )


@dataclass(frozen=True)
class SmoothTurnConfig:
    speed_m_s: float = 4.0  # constant horizontal speed
    mean_turn_duration_s: float = 2.0  # mean of the exponential time between turn decisions
    curvature_std_1_m: float = 0.05  # std of the Gaussian inverse turn radius
    recovery_radius_m: float = 5.0  # tightest turn, used to turn back towards the centre
    region_min_m: tuple[float, float, float] = (-100.0, -100.0, 10.0)
    region_max_m: tuple[float, float, float] = (100.0, 100.0, 60.0)
    mean_climb_duration_s: float = 3.0
    max_climb_rate_m_s: float = 1.0
    yaw_rad: float = 0.5  # the paper's constant psi_d

    def __post_init__(self) -> None:
        checks = {
            "speed_m_s": self.speed_m_s,
            "mean_turn_duration_s": self.mean_turn_duration_s,
            "recovery_radius_m": self.recovery_radius_m,
            "mean_climb_duration_s": self.mean_climb_duration_s,
        }
        for name, value in checks.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"smooth-turn: {name} must be finite and > 0, got {value}")
        if not (self.curvature_std_1_m >= 0.0 and self.max_climb_rate_m_s >= 0.0):
            raise ConfigError("smooth-turn: curvature_std_1_m and max_climb_rate_m_s must be >= 0")
        lo, hi = np.asarray(self.region_min_m), np.asarray(self.region_max_m)
        if np.any(hi <= lo):
            raise ConfigError(f"smooth-turn: region_max_m must exceed region_min_m, got {self.region_min_m} .. {self.region_max_m}")
        if np.any(hi[:2] - lo[:2] <= 2.0 * self.margin_m + 1.0):
            raise ConfigError(
                f"smooth-turn: horizontal region must be wider than {2 * self.margin_m + 1:.1f} m for recovery turns of {self.recovery_radius_m} m"
            )

    @property
    def sample_spacing_m(self) -> float:
        return min(1.0, self.recovery_radius_m / 4.0)

    @property
    def margin_m(self) -> float:
        return 2.0 * self.recovery_radius_m + self.sample_spacing_m


def _arc(
    p0: NDArray[np.float64], h0: NDArray[np.float64] | float, kappa: NDArray[np.float64] | float, speed: float, tau: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Closed form of constant-curvature arcs: start p0 (2,) or (M, 2), heading h0 and curvature
    kappa scalars or (M,), at times tau (M,) since the arc's start -> pos, vel, acc (M, 2)."""
    omega = speed * np.broadcast_to(kappa, tau.shape)  # heading rate, rad/s
    half = 0.5 * omega * tau
    chord = speed * tau * np.sinc(half / math.pi)  # |p(tau) - p0|; np.sinc(x) = sin(pi x) / (pi x)
    mid = h0 + half
    pos = p0 + chord[:, None] * np.stack([np.cos(mid), np.sin(mid)], axis=1)
    heading = h0 + omega * tau
    vel = speed * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    acc = (speed * omega)[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return pos, vel, acc


def _outside_m(p: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
    """How far (m) each point (M, 2) lies beyond each of the box's four sides (M, 4); 0 inside."""
    return np.concatenate([np.maximum(lo - p, 0.0), np.maximum(p - hi, 0.0)], axis=1)


def smooth_turn(cfg: SmoothTurnConfig, duration_s: float, dt_s: float, rngs: list[np.random.Generator]) -> DesiredTrajectory:
    """One smooth-turn path per generator, sampled at t = 0, dt, ..., < duration."""
    n = round(duration_s / dt_s)
    t = np.arange(n) * dt_s
    b = len(rngs)
    pos = np.empty((b, n, 3))
    vel = np.empty((b, n, 3))
    acc = np.zeros((b, n, 3))
    for i, rng in enumerate(rngs):  # per path: a handful of segments, each evaluated vectorised
        pos[i, :, :2], vel[i, :, :2], acc[i, :, :2] = _horizontal(cfg, t, duration_s, rng)
        pos[i, :, 2], vel[i, :, 2] = _vertical(cfg, t, duration_s, rng)
    yaw = np.full((b, n), cfg.yaw_rad)
    return DesiredTrajectory(t, pos, vel, acc, yaw, np.zeros((b, n)))


def _horizontal(cfg: SmoothTurnConfig, t: NDArray[np.float64], duration_s: float, rng: np.random.Generator) -> tuple[NDArray[np.float64], ...]:
    lo_full, hi_full = np.asarray(cfg.region_min_m[:2]), np.asarray(cfg.region_max_m[:2])
    lo, hi = lo_full + cfg.margin_m, hi_full - cfg.margin_m
    centre = 0.5 * (lo_full + hi_full)
    v = cfg.speed_m_s
    kappa_max = 1.0 / cfg.recovery_radius_m
    p = rng.uniform(lo, hi)
    h = rng.uniform(-math.pi, math.pi)
    seg_start, seg_p, seg_h, seg_k = [], [], [], []
    t_now, recover = 0.0, False
    while t_now < duration_s:
        if len(seg_start) > MAX_SEGMENTS:
            raise ConfigError(f"smooth-turn: more than {MAX_SEGMENTS} segments; is the region too small for the speed?")
        if recover:
            to_centre = math.atan2(centre[1] - p[1], centre[0] - p[0])
            dh = math.remainder(to_centre - h, 2.0 * math.pi)
            kappa = math.copysign(kappa_max, dh)
            tau = abs(dh) / (v * kappa_max)
            recover = False
        else:
            tau = rng.exponential(cfg.mean_turn_duration_s)
            kappa = float(np.clip(rng.normal(0.0, cfg.curvature_std_1_m), -kappa_max, kappa_max))
            n_check = max(2, math.ceil(v * tau / cfg.sample_spacing_m) + 1)
            taus = np.linspace(0.0, tau, n_check)
            pts = _arc(p, h, kappa, v, taus)[0]
            out = _outside_m(pts, lo, hi)
            bad = np.nonzero(np.any(out > out[0] + 1e-9, axis=1))[0]  # leaving, or further out than at the start
            if bad.size:  # cut where it would leave the shrunk region, then turn back
                tau = float(taus[bad[0] - 1])
                recover = True
        seg_start.append(t_now)
        seg_p.append(p.copy())
        seg_h.append(h)
        seg_k.append(kappa)
        p = _arc(p, h, kappa, v, np.array([tau]))[0][0]
        h = h + v * kappa * tau
        t_now += tau
    starts = np.asarray(seg_start)
    seg = np.searchsorted(starts, t, side="right") - 1
    return _arc(np.asarray(seg_p)[seg], np.asarray(seg_h)[seg], np.asarray(seg_k)[seg], v, t - starts[seg])


def _vertical(cfg: SmoothTurnConfig, t: NDArray[np.float64], duration_s: float, rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    z_lo, z_hi = cfg.region_min_m[2], cfg.region_max_m[2]
    z = rng.uniform(z_lo, z_hi)
    starts, z0s, rates = [], [], []
    t_now = 0.0
    while t_now < duration_s:
        tau = rng.exponential(cfg.mean_climb_duration_s)
        rate = rng.uniform(-cfg.max_climb_rate_m_s, cfg.max_climb_rate_m_s)
        if (z >= z_hi and rate > 0.0) or (z <= z_lo and rate < 0.0):
            rate = -rate  # at a boundary: turn back
        if rate > 0.0:
            tau = min(tau, (z_hi - z) / rate)
        elif rate < 0.0:
            tau = min(tau, (z_lo - z) / rate)
        tau = max(tau, 1e-6)
        starts.append(t_now)
        z0s.append(z)
        rates.append(rate)
        z = min(max(z + rate * tau, z_lo), z_hi)
        t_now += tau
    seg = np.searchsorted(np.asarray(starts), t, side="right") - 1
    rate_t = np.asarray(rates)[seg]
    return np.asarray(z0s)[seg] + rate_t * (t - np.asarray(starts)[seg]), rate_t


# --- analytic paths of the paper's field tests (section IV.B) -------------------------------------


def field_trajectory_1(t: NDArray[np.float64], lam: float = 0.041, alpha: float = 5.0, r_m: float = 0.8, z_m: float = 1.2) -> DesiredTrajectory:
    """x = rho cos(lam t), y = rho sin(lam t), rho = r cos(alpha lam t), z = 1.2, psi_d = 0."""
    a = alpha * lam
    rho, drho, ddrho = r_m * np.cos(a * t), -r_m * a * np.sin(a * t), -r_m * a * a * np.cos(a * t)
    c, s = np.cos(lam * t), np.sin(lam * t)
    pos = np.stack([rho * c, rho * s, np.full_like(t, z_m)], axis=1)
    vel = np.stack([drho * c - rho * lam * s, drho * s + rho * lam * c, np.zeros_like(t)], axis=1)
    acc = np.stack(
        [ddrho * c - 2 * drho * lam * s - rho * lam**2 * c, ddrho * s + 2 * drho * lam * c - rho * lam**2 * s, np.zeros_like(t)],
        axis=1,
    )
    return _single(t, pos, vel, acc)


def field_trajectory_2(t: NDArray[np.float64]) -> DesiredTrajectory:
    """x = sin(0.04 t + 0.5), y = cos(0.04 t + 0.6), z = 1, psi_d = 0."""
    w = 0.04
    pos = np.stack([np.sin(w * t + 0.5), np.cos(w * t + 0.6), np.ones_like(t)], axis=1)
    vel = np.stack([w * np.cos(w * t + 0.5), -w * np.sin(w * t + 0.6), np.zeros_like(t)], axis=1)
    acc = np.stack([-(w**2) * np.sin(w * t + 0.5), -(w**2) * np.cos(w * t + 0.6), np.zeros_like(t)], axis=1)
    return _single(t, pos, vel, acc)


def _single(t: NDArray[np.float64], pos: NDArray[np.float64], vel: NDArray[np.float64], acc: NDArray[np.float64]) -> DesiredTrajectory:
    zeros = np.zeros((1, t.size))
    return DesiredTrajectory(t, pos[None], vel[None], acc[None], zeros, zeros.copy())
