"""Dryden wind of the paper's section II.C: a static component plus a sum of sinusoids.

    w(t) = w_s + sum_i a_i sin(Omega_i t + gamma_i),   a_i = sqrt(k * dOmega_i * Phi(Omega_i))

The spectra are MIL-F-8785C's low-altitude Dryden forms, in which the altitude h is in feet and the
scales L come out in feet:

    L_v = h,  L_h = h / (0.177 + 0.000823 h)^1.2,
    sigma_v = 0.1 W20,  sigma_h = sigma_v / (0.177 + 0.000823 h)^0.4,

with W20 the wind speed at 20 ft. What this module does with units, explicitly:

- The vehicle's ENU altitude z (m) is converted to h = z / 0.3048 ft and clamped to the model's
  range of validity, 10 ft <= h <= 1000 ft (this is the guard for z -> 0, where L_v = |z| -> 0
  would make the spectra vanish). L is converted back to metres.
- sigma_v = 0.1 W20 is a ratio, so it holds in any unit; W20 is given in m/s (``w20_m_s``). The
  paper's section IV.A states xi = 2 m/s, which is our default.
- MIL-F-8785C's Phi is a spatial PSD (per rad/m). The paper evaluates it at the temporal frequency
  Omega (rad/s), which is the same as converting with a reference airspeed of 1 m/s
  (Phi_t(Omega) = Phi_s(Omega / V) / V). ``airspeed_ref_m_s`` keeps that conversion explicit.
- dOmega_i: the Omega_i of one axis are sorted, dOmega_i = Omega_{i+1} - Omega_i, and the last one
  reaches the band's upper edge (1.5 rad/s by default).
- k: a sinusoid of amplitude a has variance a^2 / 2, so the paper's a_i = sqrt(dOmega Phi) gives
  half the variance of the spectrum it samples. ``AmplitudeConvention.VARIANCE`` (default) uses
  k = 2, so that the variance of w_n equals the integral of Phi over the band;
  ``AmplitudeConvention.PAPER`` uses the paper's k = 1.

The turbulence amplitudes follow the vehicle's altitude: they are evaluated at the position passed
in, each step.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from sim.frames import M_PER_FT
from trajcast.errors import ConfigError

H_MIN_FT = 10.0
H_MAX_FT = 1000.0


class AmplitudeConvention(enum.Enum):
    VARIANCE = 2.0  # variance of the sinusoid sum = integral of the PSD over the band
    PAPER = 1.0  # the paper's a_i = sqrt(dOmega Phi): half that variance


class StaticWindMode(enum.Enum):
    """How a drawn static speed w_s becomes a vector."""

    PAPER_XY = "paper-xy"  # w_s on both horizontal axes (east and north), none vertical
    RANDOM_HEADING = "random-heading"  # |w_s| horizontal, uniform random direction
    NONE = "none"


@runtime_checkable
class WindModel(Protocol):
    """Anything that gives the wind velocity (ENU, m/s) of B vehicles at time t."""

    n_vehicles: int

    def velocity_enu(self, t_s: float, pos_enu: NDArray[np.float64]) -> NDArray[np.float64]:
        """pos_enu (B, 3) m -> wind (B, 3) m/s."""
        ...


# --- the Dryden low-altitude forms (numpy, broadcast over any shape) -------------------------------


def altitude_ft(z_m: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """ENU altitude in metres -> feet, clamped to the low-altitude model's [10, 1000] ft."""
    return np.clip(np.abs(np.asarray(z_m, dtype=float)) / M_PER_FT, H_MIN_FT, H_MAX_FT)


def length_scales_m(z_m: NDArray[np.float64] | float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(L_h, L_v) in metres at altitude z."""
    h_ft = altitude_ft(z_m)
    lv_ft = h_ft
    lh_ft = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2
    return lh_ft * M_PER_FT, lv_ft * M_PER_FT


def intensities_m_s(z_m: NDArray[np.float64] | float, w20_m_s: NDArray[np.float64] | float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(sigma_h, sigma_v) in m/s at altitude z for a wind of w20 at 20 ft."""
    h_ft = altitude_ft(z_m)
    sigma_v = 0.1 * np.asarray(w20_m_s, dtype=float)
    sigma_h = sigma_v / (0.177 + 0.000823 * h_ft) ** 0.4
    return sigma_h, sigma_v


def psd_horizontal(
    omega_rad_s: NDArray[np.float64], length_m: NDArray[np.float64], sigma_m_s: NDArray[np.float64], airspeed_m_s: float = 1.0
) -> NDArray[np.float64]:
    """Phi_h as a temporal PSD, (m/s)^2 per rad/s."""
    lw = length_m * omega_rad_s / airspeed_m_s
    return sigma_m_s**2 * (2.0 * length_m / math.pi) / (1.0 + lw**2) / airspeed_m_s


def psd_vertical(
    omega_rad_s: NDArray[np.float64], length_m: NDArray[np.float64], sigma_m_s: NDArray[np.float64], airspeed_m_s: float = 1.0
) -> NDArray[np.float64]:
    """Phi_v as a temporal PSD, (m/s)^2 per rad/s."""
    lw2 = (length_m * omega_rad_s / airspeed_m_s) ** 2
    return sigma_m_s**2 * (length_m / math.pi) * (1.0 + 3.0 * lw2) / (1.0 + lw2) ** 2 / airspeed_m_s


# --- per-vehicle wind parameters ------------------------------------------------------------------


@dataclass(frozen=True)
class DrydenConfig:
    """How wind parameters are drawn (defaults: the paper's section IV.A)."""

    w20_m_s: float = 2.0
    n_sinusoids: int = 5
    omega_band_rad_s: tuple[float, float] = (0.1, 1.5)
    gamma_band_rad: tuple[float, float] = (-0.5, 0.5)
    static_choices_m_s: tuple[float, ...] = tuple(float(v) for v in range(10))
    static_mode: StaticWindMode = StaticWindMode.PAPER_XY
    amplitude: AmplitudeConvention = AmplitudeConvention.VARIANCE
    airspeed_ref_m_s: float = 1.0

    def __post_init__(self) -> None:
        lo, hi = self.omega_band_rad_s
        if not (0.0 < lo < hi and math.isfinite(hi)):
            raise ConfigError(f"omega_band_rad_s must satisfy 0 < low < high, got {self.omega_band_rad_s}")
        if self.n_sinusoids < 0:
            raise ConfigError(f"n_sinusoids must be >= 0, got {self.n_sinusoids}")
        if not (self.w20_m_s >= 0.0 and math.isfinite(self.w20_m_s)):
            raise ConfigError(f"w20_m_s must be finite and >= 0, got {self.w20_m_s}")
        if not self.airspeed_ref_m_s > 0.0:
            raise ConfigError(f"airspeed_ref_m_s must be > 0, got {self.airspeed_ref_m_s}")


@dataclass
class DrydenWind:
    """Wind of B vehicles. Arrays are per vehicle, axis (east, north, up) and sinusoid.

    The static component is a piecewise-constant schedule: ``static_m_s[b, j]`` holds from
    ``static_start_s[b, j]`` until the next start (the first start is -inf).
    """

    omega_rad_s: NDArray[np.float64]  # (B, 3, n), sorted along n
    d_omega_rad_s: NDArray[np.float64]  # (B, 3, n)
    gamma_rad: NDArray[np.float64]  # (B, 3, n)
    static_start_s: NDArray[np.float64]  # (B, S)
    static_m_s: NDArray[np.float64]  # (B, S, 3)
    w20_m_s: NDArray[np.float64]  # (B,)
    airspeed_ref_m_s: float = 1.0
    amplitude: AmplitudeConvention = AmplitudeConvention.VARIANCE

    @property
    def n_vehicles(self) -> int:
        return int(self.omega_rad_s.shape[0])

    def select(self, index: NDArray[np.intp] | slice) -> DrydenWind:
        """The wind of a subset of vehicles."""
        return DrydenWind(
            self.omega_rad_s[index],
            self.d_omega_rad_s[index],
            self.gamma_rad[index],
            self.static_start_s[index],
            self.static_m_s[index],
            self.w20_m_s[index],
            self.airspeed_ref_m_s,
            self.amplitude,
        )

    def static_at(self, t_s: float) -> NDArray[np.float64]:
        """(B, 3) static component at time t."""
        j = np.sum(self.static_start_s <= t_s, axis=1) - 1  # (B,)
        j = np.maximum(j, 0)
        return self.static_m_s[np.arange(self.n_vehicles), j]

    def amplitudes_m_s(self, z_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """(B, 3, n) sinusoid amplitudes at the vehicles' altitudes z (B,)."""
        lh, lv = length_scales_m(z_m)
        sh, sv = intensities_m_s(z_m, self.w20_m_s)
        v = self.airspeed_ref_m_s
        phi_h = psd_horizontal(self.omega_rad_s[:, :2, :], lh[:, None, None], sh[:, None, None], v)
        phi_v = psd_vertical(self.omega_rad_s[:, 2:, :], lv[:, None, None], sv[:, None, None], v)
        phi = np.concatenate([phi_h, phi_v], axis=1)
        return np.sqrt(self.amplitude.value * self.d_omega_rad_s * phi)

    def velocity_enu(self, t_s: float, pos_enu: NDArray[np.float64]) -> NDArray[np.float64]:
        pos_enu = np.asarray(pos_enu, dtype=float).reshape(self.n_vehicles, 3)
        a = self.amplitudes_m_s(pos_enu[:, 2])
        gust = np.sum(a * np.sin(self.omega_rad_s * t_s + self.gamma_rad), axis=2)
        return self.static_at(t_s) + gust

    # --- construction -----------------------------------------------------------------------------

    @classmethod
    def calm(cls, n_vehicles: int) -> DrydenWind:
        return cls.constant(np.zeros((n_vehicles, 3)))

    @classmethod
    def constant(cls, wind_m_s: NDArray[np.float64]) -> DrydenWind:
        w = np.asarray(wind_m_s, dtype=float).reshape(-1, 3)
        b = w.shape[0]
        z = np.zeros((b, 3, 0))
        return cls(z, z.copy(), z.copy(), np.full((b, 1), -np.inf), w[:, None, :].copy(), np.zeros(b))

    @classmethod
    def draw(cls, config: DrydenConfig, rngs: list[np.random.Generator]) -> DrydenWind:
        """One vehicle per generator: its Omega, gamma and static speed come from its own stream."""
        b, n = len(rngs), config.n_sinusoids
        lo, hi = config.omega_band_rad_s
        omega = np.empty((b, 3, n))
        gamma = np.empty((b, 3, n))
        static = np.zeros((b, 3))
        for i, rng in enumerate(rngs):  # setup only: one small draw per vehicle, not a hot path
            omega[i] = np.sort(rng.uniform(lo, hi, size=(3, n)), axis=1)
            gamma[i] = rng.uniform(*config.gamma_band_rad, size=(3, n))
            speed = float(rng.choice(np.asarray(config.static_choices_m_s))) if config.static_choices_m_s else 0.0
            if config.static_mode is StaticWindMode.PAPER_XY:
                static[i, :2] = speed
            elif config.static_mode is StaticWindMode.RANDOM_HEADING:
                heading = rng.uniform(-math.pi, math.pi)
                static[i, :2] = speed * math.cos(heading), speed * math.sin(heading)
        return cls(
            omega_rad_s=omega,
            d_omega_rad_s=band_widths(omega, hi),
            gamma_rad=gamma,
            static_start_s=np.full((b, 1), -np.inf),
            static_m_s=static[:, None, :],
            w20_m_s=np.full(b, config.w20_m_s),
            airspeed_ref_m_s=config.airspeed_ref_m_s,
            amplitude=config.amplitude,
        )

    def with_static_schedule(self, start_s: list[float], static_m_s: list[tuple[float, float, float]]) -> DrydenWind:
        """The same turbulence with a static component that changes at the given times (all vehicles)."""
        b = self.n_vehicles
        starts = np.array(start_s, dtype=float)
        starts[0] = -np.inf
        return DrydenWind(
            self.omega_rad_s,
            self.d_omega_rad_s,
            self.gamma_rad,
            np.broadcast_to(starts, (b, len(starts))).copy(),
            np.broadcast_to(np.asarray(static_m_s, dtype=float), (b, len(starts), 3)).copy(),
            self.w20_m_s,
            self.airspeed_ref_m_s,
            self.amplitude,
        )


def band_widths(omega_sorted: NDArray[np.float64], upper_rad_s: float) -> NDArray[np.float64]:
    """dOmega_i = Omega_{i+1} - Omega_i along the last axis, the last one up to the band's edge."""
    upper = np.full((*omega_sorted.shape[:-1], 1), upper_rad_s)
    return np.diff(np.concatenate([omega_sorted, upper], axis=-1), axis=-1)
