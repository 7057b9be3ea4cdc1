"""``trajcast bench sim``: simulator throughput and memory, batched kernel beside the reference.

Each row runs in this process, one after the other, on the same machine state. Vehicle-steps/s
counts control periods (0.01 s) of one vehicle, the Dryden wind included. Timed runs are not traced;
"peak MiB" is the largest allocation traced (numpy's buffers included) during one more untimed
call, plus for the kernel the state and setpoint arrays it works on. The process's peak RSS is
printed at the end.
"""

from __future__ import annotations

import resource
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from sim import dynamics, kernel
from sim.dataset import flight_rngs, generate
from sim.mobility import SmoothTurnConfig, smooth_turn
from sim.params import VehicleParams, load_profile
from sim.simulator import CHUNK_STEPS, DT_S, initial_states
from sim.wind import DrydenConfig, DrydenWind
from trajcast.bench.common import print_table
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

REPEATS = 3


@dataclass
class BenchRow:
    case: str
    implementation: str
    vehicles: int
    steps: int
    seconds: float
    vehicle_steps_per_s: float
    peak_traced_mib: float


def _traced_peak(fn: Callable[[], object]) -> int:
    """Peak bytes allocated while fn runs (numpy's buffers are traced too); timed runs are untraced."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@dataclass
class _Batch:
    """What a row of B vehicles flies: CHUNK_STEPS smooth-turn setpoints each, their Dryden winds and
    initial states, drawn from the same seeds for the batched and the reference row of that B."""

    params: VehicleParams
    refs: NDArray[np.float64]  # (B, CHUNK_STEPS, 11)
    wind: DrydenWind
    state: NDArray[np.float64]  # (B, 16); the rows fly copies

    @staticmethod
    def draw(b: int, profile: str) -> _Batch:
        p = load_profile(profile)
        rngs = flight_rngs(1, b)
        traj = smooth_turn(SmoothTurnConfig(), CHUNK_STEPS * DT_S, DT_S, rngs)
        wind = DrydenWind.draw(DrydenConfig(), rngs)
        return _Batch(p, traj.as_refs(), wind, initial_states(traj, [p] * b))


def _batched(batch: _Batch, steps: int) -> BenchRow:
    b, p, refs, wind = batch.refs.shape[0], batch.params, batch.refs, batch.wind
    state = batch.state.copy()
    packed = kernel.pack_params([p] * b, DT_S)
    kernel.run(state.copy(), refs[:, :2], packed, wind, 0.0, DT_S)  # compile / warm up
    # Throughput only: the same CHUNK_STEPS setpoints are replayed while time advances.
    out = (np.empty((b, refs.shape[1], 3)), np.empty((b, refs.shape[1], 3)))
    el = float("inf")
    for _ in range(REPEATS):  # best of: the machine is shared
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            kernel.run(state, refs, packed, wind, done * DT_S, DT_S, out=out)
            done += refs.shape[1]
        el = min(el, time.perf_counter() - t0)
    peak = _traced_peak(lambda: kernel.run(state, refs, packed, wind, done * DT_S, DT_S))
    return BenchRow(f"step B={b} (best of {REPEATS})", "batched kernel", b, done, el, b * done / el, (peak + refs.nbytes + state.nbytes) / 2**20)


def _reference(batch: _Batch, steps: int) -> BenchRow:
    b, p = batch.refs.shape[0], batch.params
    refs = batch.refs.tolist()
    states = batch.state.tolist()
    winds = [batch.wind.select(slice(i, i + 1)) for i in range(b)]

    def advance(k: int) -> None:
        t = k * DT_S
        for i in range(b):  # the per-vehicle reference: one vehicle at a time, by design
            w = winds[i].velocity_enu(t, np.asarray(states[i][:3]))[0]
            states[i] = dynamics.step(states[i], refs[i][k % CHUNK_STEPS], w, p, DT_S)

    t0 = time.perf_counter()
    for k in range(steps):
        advance(k)
    el = time.perf_counter() - t0
    peak = _traced_peak(lambda: advance(steps))
    return BenchRow(f"step B={b} (one run)", "per-vehicle reference", b, steps, el, b * steps / el, peak / 2**20)


def _paper_dataset(repeats: int) -> BenchRow:
    p = load_profile(DEFAULT_VEHICLE_TYPE)
    generate(p, 2, 0.5, seed=0)  # warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        generate(p, 100, 10.0, seed=0)
        best = min(best, time.perf_counter() - t0)
    peak = _traced_peak(lambda: generate(p, 100, 10.0, seed=0))
    return BenchRow(f"paper dataset 100 x 10 s (best of {repeats})", "batched kernel", 100, 1000, best, 100 * 1000 / best, peak / 2**20)


def run_bench(quick: bool = False, profile: str = DEFAULT_VEHICLE_TYPE) -> list[BenchRow]:
    scale = 0.1 if quick else 1.0
    cases = [(1, 20_000, 2_000), (100, 5_000, 50), (10_000, 2_048, 2)]
    rows: list[BenchRow] = []
    t0 = time.perf_counter()
    kernel.run(  # the first call compiles the kernel (or loads it from numba's cache)
        np.array([dynamics.hover_state([0.0, 0.0, 10.0], 0.0, load_profile(profile))]),
        np.zeros((1, 1, dynamics.N_REF)),
        kernel.pack_params([load_profile(profile)], DT_S),
        DrydenWind.calm(1),
        0.0,
        DT_S,
    )
    rows.append(BenchRow("compile or cache load", "batched kernel", 1, 1, time.perf_counter() - t0, 0.0, 0.0))
    # All batched rows run first, then the reference rows, so the kernel rows see the same process
    # state in every run; run-to-run spread on the shared cores is still about +-20 %.
    # The batches are drawn once (drawing 10,000 smooth-turn paths takes seconds) and flown by both.
    batches = [_Batch.draw(b, profile) for b, _, _ in cases]
    batched = [_batched(batch, max(CHUNK_STEPS, int(n * scale))) for batch, (_, n, _) in zip(batches, cases, strict=True)]
    batched.append(_paper_dataset(1 if quick else 5))
    reference = [_reference(batches.pop(0), max(1, int(n * scale))) for _, _, n in cases]  # each batch released after its last row
    for i in range(len(cases)):
        rows += [batched[i], reference[i]]
    rows.append(batched[-1])
    return rows


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rows_as_dicts(rows: list[BenchRow]) -> list[dict[str, object]]:
    return [asdict(r) for r in rows]


def print_rows(rows: list[BenchRow]) -> None:
    """The table of :func:`run_bench`, the batched / reference ratio per B and the process's peak RSS (CLI output)."""
    headers = ("case", "implementation", "vehicles", "steps", "seconds", "vehicle-steps/s", "peak MiB")
    specs = ("<", "<", ">", ">", ">.4f", ">,.0f", ">.1f")
    print_table(headers, [(r.case, r.implementation, r.vehicles, r.steps, r.seconds, r.vehicle_steps_per_s or None, r.peak_traced_mib) for r in rows], specs)
    by_b: dict[int, dict[str, float]] = {}
    for r in rows:
        if r.case.startswith("step"):
            by_b.setdefault(r.vehicles, {})[r.implementation] = r.vehicle_steps_per_s
    for b, v in sorted(by_b.items()):
        if len(v) == 2:
            print(f"B={b}: batched / reference = {v['batched kernel'] / v['per-vehicle reference']:,.0f}x")
    print(f"process peak RSS {peak_rss_mib():.0f} MiB")
