"""Datasets of simulated flights: generation, and the on-disk format.

A dataset directory holds ``metadata.json`` (profile, scenario, seed, wind configuration, trajcast
version) and either ``flights.npz`` (columnar arrays over all flights, with each flight's wind
parameters) or one standard flight CSV per flight (``flight_0000.csv``, ...).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import trajcast
from sim.flight import Flight
from sim.params import VehicleParams
from sim.scenarios import get_scenario
from sim.simulator import SimConfig, fly
from sim.wind import DrydenConfig, DrydenWind
from trajcast.errors import ConfigError, DatasetError

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
BATCH_FLIGHTS = 2000  # flights simulated per batch: bounds memory, drives the progress bar
MAX_SAMPLES = 200_000_000  # flights x samples; about 10 GB of arrays


class DatasetFormat(enum.Enum):
    NPZ = "npz"
    CSV = "csv"


@dataclass
class Dataset:
    t_s: NDArray[np.float64]  # (N,)
    pos_d_m: NDArray[np.float64]  # (F, N, 3)
    psi_d_rad: NDArray[np.float64]  # (F, N)
    pos_m: NDArray[np.float64]  # (F, N, 3) measured position
    wind_m_s: NDArray[np.float64]  # (F, N, 3)
    metadata: dict[str, Any]
    wind_params: dict[str, NDArray[np.float64]] = dataclasses.field(default_factory=dict)

    @property
    def n_flights(self) -> int:
        return int(self.pos_m.shape[0])

    def flight(self, i: int) -> Flight:
        if not 0 <= i < self.n_flights:
            raise DatasetError(f"flight index {i} out of range: the dataset has {self.n_flights} flights")
        meta = {"vehicle_type": self.metadata.get("profile", {}).get("name"), "flight": i, "scenario": self.metadata.get("scenario")}
        return Flight(self.t_s.copy(), self.pos_d_m[i].copy(), self.psi_d_rad[i].copy(), self.pos_m[i].copy(), self.wind_m_s[i].copy(), meta)

    def flights(self) -> list[Flight]:
        return [self.flight(i) for i in range(self.n_flights)]

    def save(self, out_dir: str | Path, fmt: DatasetFormat = DatasetFormat.NPZ) -> Path:
        out = Path(out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DatasetError(f"cannot create output directory {out}: {err}") from err
        meta = dict(self.metadata, format=fmt.value)
        if fmt is DatasetFormat.NPZ:
            np.savez_compressed(
                out / "flights.npz",
                t_s=self.t_s,
                pos_d_m=self.pos_d_m,
                psi_d_rad=self.psi_d_rad,
                pos_m=self.pos_m,
                wind_m_s=self.wind_m_s,
                **{f"wind_{k}": v for k, v in self.wind_params.items()},
            )
        else:
            width = max(4, len(str(self.n_flights - 1)))
            for i in range(self.n_flights):
                self.flight(i).to_csv(out / f"flight_{i:0{width}d}.csv")
        (out / "metadata.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        return out

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Load a dataset directory written by :meth:`save` (npz format)."""
        root = Path(path)
        npz = root / "flights.npz" if root.is_dir() else root
        meta_path = npz.with_name("metadata.json")
        if not npz.is_file():
            raise DatasetError(f"no flights.npz in {root}")
        try:
            metadata = json.loads(meta_path.read_text(encoding="utf-8")) if meta_path.is_file() else {}
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, json.JSONDecodeError) as err:
            raise DatasetError(f"cannot read dataset {root}: {err}") from err
        try:
            wind = {k.removeprefix("wind_"): v for k, v in arrays.items() if k.startswith("wind_") and k != "wind_m_s"}
            return cls(arrays["t_s"], arrays["pos_d_m"], arrays["psi_d_rad"], arrays["pos_m"], arrays["wind_m_s"], metadata, wind)
        except KeyError as err:
            raise DatasetError(f"dataset {root} lacks array {err.args[0]!r}") from err


def flight_rngs(seed: int, n_flights: int) -> list[np.random.Generator]:
    """Flight i's generator depends on (seed, i) only, so flight i is the same in any batch."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_flights)]


def generate(
    profile: VehicleParams,
    n_flights: int,
    duration_s: float | None = None,
    seed: int = 0,
    scenario: str = "smooth-turn",
    config: SimConfig = SimConfig(),
    progress: bool = False,
) -> Dataset:
    """Simulate ``n_flights`` flights of one vehicle type in a named scenario."""
    scen = get_scenario(scenario)
    duration = scen.default_duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0.0):
        raise ConfigError(f"duration must be a positive number of seconds, got {duration_s}")
    if n_flights < 1:
        raise ConfigError(f"flights must be >= 1, got {n_flights}")
    n_samples = round(duration / config.dt_s)
    if n_samples < 2:
        raise ConfigError(f"duration {duration} s is shorter than two simulator steps of {config.dt_s} s")
    if n_flights * n_samples > MAX_SAMPLES:
        raise ConfigError(f"{n_flights} flights x {n_samples} samples exceeds the limit of {MAX_SAMPLES} samples")

    rngs = flight_rngs(seed, n_flights)
    parts: list[tuple[Any, ...]] = []
    winds: list[DrydenWind] = []
    batches = range(0, n_flights, BATCH_FLIGHTS)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_flights, unit="flight", desc=f"simulate {profile.name}")
    for f0 in batches:
        batch = rngs[f0 : f0 + BATCH_FLIGHTS]
        traj, wind = scen.build(duration, config.dt_s, batch)
        result = fly(traj, wind, [profile] * len(batch), batch, config)
        parts.append((traj.pos_m, traj.yaw_rad, result.pos_measured_m, result.wind_m_s))
        winds.append(wind)
        if bar is not None:
            bar.update(len(batch))
    if bar is not None:
        bar.close()
    t_s = np.arange(n_samples) * config.dt_s
    metadata = {
        "format_version": FORMAT_VERSION,
        "trajcast_version": trajcast.__version__,
        "profile": profile.to_dict(),
        "scenario": scen.name,
        "seed": seed,
        "n_flights": n_flights,
        "duration_s": duration,
        "dt_s": config.dt_s,
        "substeps": config.substeps,
        "wind": _jsonable(dataclasses.asdict(DrydenConfig())) if scen.name == "smooth-turn" else {"scenario": scen.description},
        "frame": "ENU, metres, z up; seconds",
    }
    wind_params = {
        "omega_rad_s": np.concatenate([w.omega_rad_s for w in winds]),
        "gamma_rad": np.concatenate([w.gamma_rad for w in winds]),
        "static_start_s": np.concatenate([w.static_start_s for w in winds]),
        "static_m_s": np.concatenate([w.static_m_s for w in winds]),
    }
    log.info("generated %d flights of %s (%s, %.1f s)", n_flights, profile.name, scen.name, duration)
    return Dataset(
        t_s,
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
        np.concatenate([p[3] for p in parts]),
        metadata,
        wind_params,
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
