"""Named scenarios: what the vehicles are asked to fly, and in which wind.

- ``smooth-turn``: the paper's dataset (IV.A.1): smooth-turn desired paths, psi_d = 0.5, Dryden wind
  with xi = 2 m/s, n = 5 and a static component drawn from {0, 1, ..., 9} m/s per flight.
- ``paper-fig4``: the paper's test flight (Figure 4): one smooth-turn path, w_s = 0, 2, 4 m/s over
  [0, 3), [3, 6), [6, 10) s.
- ``paper-field1``, ``paper-field2``: the field-test desired trajectories of IV.B (100 s, psi_d = 0,
  no wind).

A scenario builds, for B flights each with its own random generator, the desired trajectory and the
wind; every flight's randomness comes from its own generator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim.mobility import DesiredTrajectory, SmoothTurnConfig, field_trajectory_1, field_trajectory_2, smooth_turn
from sim.wind import DrydenConfig, DrydenWind, StaticWindMode
from trajcast.errors import ScenarioError

Builder = Callable[[float, float, list[np.random.Generator]], tuple[DesiredTrajectory, DrydenWind]]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    default_duration_s: float
    build: Builder


def _smooth_turn(duration_s: float, dt_s: float, rngs: list[np.random.Generator]) -> tuple[DesiredTrajectory, DrydenWind]:
    traj = smooth_turn(SmoothTurnConfig(), duration_s, dt_s, rngs)
    return traj, DrydenWind.draw(DrydenConfig(), rngs)


FIG4_SCHEDULE_S = (0.0, 3.0, 6.0)
FIG4_STATIC_M_S = (0.0, 2.0, 4.0)


def _fig4(duration_s: float, dt_s: float, rngs: list[np.random.Generator]) -> tuple[DesiredTrajectory, DrydenWind]:
    traj = smooth_turn(SmoothTurnConfig(), duration_s, dt_s, rngs)
    turbulence = DrydenWind.draw(DrydenConfig(static_mode=StaticWindMode.NONE), rngs)
    steps = [(w, w, 0.0) for w in FIG4_STATIC_M_S]  # the paper's w_s on both horizontal axes
    return traj, turbulence.with_static_schedule(list(FIG4_SCHEDULE_S), steps)


def _field(path: Callable[[np.ndarray], DesiredTrajectory]) -> Builder:
    def build(duration_s: float, dt_s: float, rngs: list[np.random.Generator]) -> tuple[DesiredTrajectory, DrydenWind]:
        t = np.arange(round(duration_s / dt_s)) * dt_s
        one = path(t)
        return DesiredTrajectory.stack([one] * len(rngs)), DrydenWind.calm(len(rngs))

    return build


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("smooth-turn", "the paper's dataset: smooth-turn paths in Dryden wind, w_s in {0..9} m/s", 10.0, _smooth_turn),
        Scenario("paper-fig4", "the paper's test flight: w_s = 0, 2, 4 m/s over [0,3), [3,6), [6,10) s", 10.0, _fig4),
        Scenario("paper-field1", "field-test trajectory 1 (IV.B): rho = 0.8 cos(5 lam t), lam = 0.041, z = 1.2 m", 100.0, _field(field_trajectory_1)),
        Scenario("paper-field2", "field-test trajectory 2 (IV.B): x = sin(0.04 t + 0.5), y = cos(0.04 t + 0.6), z = 1 m", 100.0, _field(field_trajectory_2)),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError as err:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from err
