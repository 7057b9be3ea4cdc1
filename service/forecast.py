"""The forecast engine: "where will this vehicle be?" from its recent past and its plan.

A forecast is one open-loop rollout of a registry model (:mod:`models`) on a uniform grid at the
model's own step: the known past (positions, setpoints, wind) up to ``t_now``, then the setpoints
ahead (planned, or the last one held / moved on with its velocity feed-forward) and the wind held at
its last value. Outputs are resampled to the requested step. Models are loaded once per
(vehicle type, version) and cached; "the active version" of a type is its entry in ``active.json``
(:class:`ActiveVersions`), and the registry's latest for a type without an entry. A fine-tune job
writes the entry for the version served so far before it saves a new version (:mod:`service.jobs`),
so a new version serves only once it is activated.

Batching: requests of one model with equal grid shapes are stacked and rolled out in one call
(:meth:`ForecastEngine.forecast_many`); :class:`MicroBatcher` gathers concurrent requests of the
event loop for a bounded time so that one model call serves many of them.
"""

from __future__ import annotations

import asyncio
import enum
import json
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from models.base import Mode, predict_open_loop
from models.envelope import guard
from models.pipeline import TrainedModel, load
from models.registry import ArtifactInfo, Registry, parse_spec, validate_vehicle_type, write_atomic
from service.intent import IntentSource, SpreadTable, guess_setpoints, history_velocity_m_s, intent_half_width_m, spread_table, turn_rate_rad_s
from trajcast.errors import NotFoundError, RegistryError, RegistryStorageError, TrajcastError, UnavailableError

log = logging.getLogger(__name__)


class ForecastError(TrajcastError):
    """A forecast request is inconsistent (times, lengths, horizon)."""


class UnknownModelError(NotFoundError):
    """The vehicle type or version has no model, or its model cannot be loaded (HTTP 404)."""


class OverloadedError(UnavailableError):
    """Too many forecasts in flight (HTTP 503, Retry-After)."""


@dataclass
class ForecastInput:
    """One vehicle's forecast request, in the shared ENU frame on one clock (seconds)."""

    t_s: NDArray[np.float64]  # (H,) history times, increasing; the last one is "now"
    pos_m: NDArray[np.float64]  # (H, 3)
    setpoint_m: NDArray[np.float64]  # (H, 3) setpoint in force at each history time
    wind_m_s: NDArray[np.float64] | None = None  # (H, 3); None: calm
    yaw_sp_rad: NDArray[np.float64] | None = None  # (H,); None: 0
    plan_t_s: NDArray[np.float64] | None = None  # (P,) planned setpoints ahead, times > now
    plan_m: NDArray[np.float64] | None = None  # (P, 3)
    plan_yaw_rad: NDArray[np.float64] | None = None  # (P,)
    setpoint_vel_m_s: NDArray[np.float64] | None = None  # (3,) without a plan: the last setpoint moves on with it
    horizon_s: float = 60.0
    step_s: float = 1.0
    # where the future setpoints come from (service.intent); NONE: setpoint_m is ignored, guessed from the motion
    intent: IntentSource = IntentSource.SETPOINTS


class ForecastStatus(enum.StrEnum):
    """What a forecast is (models/envelope.py): the model's own, the model's with its interval widened
    because the inputs lie outside its training envelope, or the delayed setpoint where the model diverged."""

    MODEL = "model"
    OUTSIDE_ENVELOPE = "outside_envelope"
    FALLBACK = "fallback"


# model input rows (n, 10) float32, known rows, grid times (n,), the anchor subtracted from positions (3,)
GridRows = tuple[NDArray[np.float32], int, NDArray[np.float64], NDArray[np.float64]]


@dataclass
class Forecast:
    t_s: NDArray[np.float64]  # (M,) from now (exclusive) to now + horizon, every step_s
    pos_m: NDArray[np.float64]  # (M, 3)
    half_width_m: NDArray[np.float64] | None  # (M, 3) of the 90 % interval, or None
    setpoint_m: NDArray[np.float64]  # (M, 3) the setpoints assumed: the plain-tracking baseline
    model: str  # vehicle_type@version
    level: float | None  # interval level (0.9) or None
    status: ForecastStatus = field(default_factory=lambda: ForecastStatus.MODEL)
    intent: IntentSource = IntentSource.SETPOINTS  # where its setpoints came from; its interval includes that spread


@dataclass
class _Loaded:
    tm: TrainedModel
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.envelope = self.tm.envelope  # parsed once, not per forecast


class ActiveVersions:
    """Which version of each vehicle type serves forecasts: ``active.json`` beside the registry, a
    JSON object of vehicle type -> version; a type without an entry serves its latest version.

    Every write replaces the file atomically and durably (:func:`models.registry.write_atomic`) and
    then writes the same content to ``active.json.bak``, the last good copy. A file that cannot be
    used (empty, truncated, not JSON, not an object of type -> positive version) never stops the
    service: the problem is logged and kept in :attr:`warnings` (``GET /v1/models`` shows them), and
    the last good copy serves instead (none: no entries). The next successful write replaces both
    files and clears the warnings. Thread-safe."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._active: dict[str, int] = {}
        self._lock = threading.Lock()
        self.warnings: list[str] = []
        if path is not None:
            self._load(path)

    @property
    def backup_path(self) -> Path | None:
        return None if self.path is None else self.path.with_name(self.path.name + ".bak")

    def _load(self, path: Path) -> None:
        backup = self.backup_path
        assert backup is not None
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            return  # never written: no entries
        except OSError as err:
            problem = f"cannot read it: {err.strerror or err}"
        else:
            try:
                self._active = _parse_active(text)
            except ValueError as err:
                problem = str(err)
            else:
                self._refresh_backup(backup, text)
                return
        try:
            self._active = _parse_active(backup.read_bytes())
            fallback = f"serving the last good copy {backup.name} ({_describe(self._active)})"
        except (OSError, ValueError) as err:
            why = "there is none" if isinstance(err, FileNotFoundError) else f"it is unusable too: {err}"
            fallback = f"no last good copy ({backup.name}: {why}), so every type serves its latest version"
        message = f"active versions {path} are unusable ({problem}); {fallback}; activate a version to rewrite the file"
        log.error("%s", message)
        self.warnings.append(message)

    @staticmethod
    def _refresh_backup(backup: Path, text: bytes) -> None:
        """Keep the last good copy equal to a file just read successfully (best effort: the registry may be read-only)."""
        try:
            if backup.read_bytes() == text:
                return
        except OSError:
            pass
        try:
            write_atomic(backup, text)
        except OSError as err:
            log.warning("cannot write the last good copy %s of the active versions: %s", backup, err.strerror or err)

    def get(self, vehicle_type: str) -> int | None:
        with self._lock:
            return self._active.get(vehicle_type)

    def set(self, vehicle_type: str, version: int) -> None:
        """Serve ``version`` of the type from now on; RegistryError if the file cannot be written (nothing changes then)."""
        with self._lock:
            self._write({**self._active, vehicle_type: int(version)})

    def pin(self, vehicle_type: str, version: int) -> bool:
        """Record ``version`` as the type's active one unless the type already has an entry; True if written."""
        with self._lock:
            if vehicle_type in self._active:
                return False
            self._write({**self._active, vehicle_type: int(version)})
            return True

    def _write(self, active: dict[str, int]) -> None:
        if self.path is not None:
            text = (json.dumps(active, sort_keys=True, indent=2) + "\n").encode("utf-8")
            try:
                write_atomic(self.path, text)
            except OSError as err:
                raise RegistryStorageError(f"cannot write active versions {self.path}: {err.strerror or err}") from err
            backup = self.backup_path
            assert backup is not None
            try:
                write_atomic(backup, text)
            except OSError as err:  # the primary is written: the change stands, with an older last good copy
                log.warning("cannot write the last good copy %s of the active versions: %s", backup, err.strerror or err)
            if self.warnings:
                log.info("active versions %s rewritten; the earlier problem is gone", self.path)
        self._active = active
        self.warnings = []

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._active)


def _parse_active(data: bytes) -> dict[str, int]:
    """The content of an active versions file; ValueError saying what is wrong."""
    if not data.strip():
        raise ValueError("the file is empty")
    try:
        obj = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(f"not UTF-8 text: {err}") from err
    except json.JSONDecodeError as err:
        raise ValueError(f"not valid JSON (truncated?): {err}") from err
    if not isinstance(obj, dict):
        raise ValueError(f"a JSON {type(obj).__name__}, not an object of vehicle type -> version")
    out: dict[str, int] = {}
    for name, version in obj.items():
        try:
            validate_vehicle_type(name)
        except RegistryError as err:
            raise ValueError(f"entry {name!r}: {err}") from err
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise ValueError(f"entry {name!r}: version must be a positive integer, got {version!r}")
        out[name] = version
    return out


def _describe(active: dict[str, int]) -> str:
    return ", ".join(f"{k}@{v}" for k, v in sorted(active.items())) or "no entries"


class ForecastEngine:
    """Loads models from a registry and rolls them out; thread-safe."""

    def __init__(self, registry: Registry, active: ActiveVersions | None = None, intent_spread: SpreadTable | bool | None = True) -> None:
        """``intent_spread``: the table of service.intent added to every interval (True: the measured
        one, False: none, the model's own only)."""
        self.registry = registry
        self.active = active or ActiveVersions(None)
        self.intent_spread = spread_table() if intent_spread is True else intent_spread or None
        self._models: dict[str, _Loaded] = {}
        self._lock = threading.Lock()

    def resolve_spec(self, vehicle_type: str, version: int | None = None) -> str:
        """vehicle_type[@version] -> the exact spec that serves it (UnknownModelError if none)."""
        try:
            name, _ = parse_spec(vehicle_type)
        except RegistryError as err:
            raise UnknownModelError(str(err)) from err
        versions = self.registry.versions(name)
        if not versions:
            raise UnknownModelError(f"no model for vehicle type {name!r}")
        v = version if version is not None else self.active.get(name) or max(versions)
        if v not in versions:
            raise UnknownModelError(f"vehicle type {name!r} has no version {v} (versions: {', '.join(map(str, versions))})")
        return f"{name}@{v}"

    def artifacts(self, vehicle_type: str) -> list[ArtifactInfo]:
        """Every version of one vehicle type in the registry (UnknownModelError for an invalid name or a type with none)."""
        try:
            validate_vehicle_type(vehicle_type)
        except RegistryError as err:
            raise UnknownModelError(str(err)) from err
        infos = self.registry.list(vehicle_type)
        if not infos:
            raise UnknownModelError(f"no model for vehicle type {vehicle_type!r}")
        return infos

    def model(self, spec: str) -> _Loaded:
        with self._lock:
            loaded = self._models.get(spec)
        if loaded is None:
            try:
                tm = load(self.registry, spec)
            except RegistryError as err:
                raise UnknownModelError(str(err)) from err
            loaded = _Loaded(tm)
            with self._lock:
                loaded = self._models.setdefault(spec, loaded)
            log.info("loaded model %s (%s, step %.3g s)", spec, tm.family, tm.dt_s)
        return loaded

    def forget(self, spec: str) -> bool:
        """Drop a cached model (a version no longer served); forecasts running with it finish. True if it was cached."""
        with self._lock:
            return self._models.pop(spec, None) is not None

    # --- one model, many vehicles -------------------------------------------------------------------

    def forecast_many(self, spec: str, inputs: Sequence[ForecastInput]) -> list[Forecast]:
        """Forecasts of several vehicles with one model; stacked into one rollout per grid shape."""
        loaded = self.model(spec)
        tm = loaded.tm
        dt = tm.dt_s
        history_rows = int(getattr(tm.model, "history", 1))
        # float64 to the model's edge: a translation-invariant model sees positions relative to the
        # vehicle's last one (float32 is a millimetre at 10 km; relative, a micrometre), others as they are
        relative = bool(getattr(tm.model, "TRANSLATION_INVARIANT", False))
        rows = [_grid_rows(inp, dt, history_rows, relative) for inp in inputs]
        out: list[Forecast | None] = [None] * len(inputs)
        groups: dict[tuple[int, int], list[int]] = {}
        for k, (x, n_known, _grid, _anchor) in enumerate(rows):
            groups.setdefault((x.shape[0], n_known), []).append(k)
        for (_n, n_known), members in groups.items():
            x = torch.from_numpy(np.stack([rows[k][0] for k in members])).float()
            with loaded.lock, torch.inference_mode():  # torch modules are not re-entrant
                pred = predict_open_loop(tm.model, x, n_known).double().numpy()  # (B, n, 3)
            hw = tm.calibration.half_width_m(Mode.OPEN_LOOP, x.shape[1], n_known) if tm.calibration is not None else None
            g = guard(loaded.envelope, x.double().numpy(), pred, hw, n_known, dt)
            for b, k in enumerate(members):
                status = ForecastStatus.FALLBACK if g.fallback[b] else ForecastStatus.OUTSIDE_ENVELOPE if g.outside[b] else ForecastStatus.MODEL
                half = None if g.half_width_m is None else g.half_width_m[b]
                out[k] = _output(inputs[k], rows[k], g.pos_m[b], half, spec, tm, status, self.intent_spread)
        return [f for f in out if f is not None]

    def forecast(self, vehicle_type: str, inp: ForecastInput, version: int | None = None) -> Forecast:
        return self.forecast_many(self.resolve_spec(vehicle_type, version), [inp])[0]


def _grid_rows(inp: ForecastInput, dt: float, history_rows: int, relative: bool = False) -> GridRows:
    """The model's input rows (n, 10) on a grid of step dt, the number of known rows, the grid, and
    the anchor subtracted from every position and setpoint (the last position with ``relative``,
    else zero; computed in float64 before the rows become float32)."""
    t = inp.t_s
    now = float(t[-1])
    span = min(float(t[-1] - t[0]), (history_rows + 1) * dt)  # the model sees no further back than its window
    n_past = max(1, math.floor(span / dt + 1e-9)) + 1
    n_future = math.ceil(inp.horizon_s / dt - 1e-9)
    grid = now + dt * np.arange(-(n_past - 1), n_future + 1)
    past = grid[:n_past]
    anchor = inp.pos_m[-1].astype(np.float64) if relative else np.zeros(3)
    x = np.zeros((grid.size, 10), dtype=np.float32)
    x[:n_past, 3:6] = _interp(past, t, inp.pos_m) - anchor
    x[n_past:, 3:6] = x[n_past - 1, 3:6]  # placeholders, overwritten by the rollout
    sp = np.empty((grid.size, 3))
    k = np.clip(np.searchsorted(t, past, side="right") - 1, 0, t.size - 1)
    setpoints, guessed = inp.setpoint_m, None
    if inp.intent is IntentSource.NONE:  # nothing known of its setpoints: guessed from its motion
        setpoints, guessed = guess_setpoints(t, inp.pos_m, grid[n_past:])
    sp[:n_past] = setpoints[k]
    yaw = np.zeros(grid.size)
    if inp.yaw_sp_rad is not None:
        yaw[:n_past] = inp.yaw_sp_rad[k]
    future = grid[n_past:]
    if guessed is not None:
        sp[n_past:] = guessed
        yaw[n_past:] = yaw[n_past - 1]
    elif inp.plan_t_s is not None and inp.plan_m is not None and inp.plan_t_s.size:
        pt = np.concatenate([[now], inp.plan_t_s])
        pp = np.vstack([inp.setpoint_m[-1], inp.plan_m])
        sp[n_past:] = _interp(future, pt, pp)  # straight between planned points, the last one held
        if inp.plan_yaw_rad is not None:
            py = np.concatenate([[yaw[n_past - 1]], inp.plan_yaw_rad])
            yaw[n_past:] = np.interp(future, pt, py)
        else:
            yaw[n_past:] = yaw[n_past - 1]
    else:
        vel = np.zeros(3) if inp.setpoint_vel_m_s is None else inp.setpoint_vel_m_s
        sp[n_past:] = inp.setpoint_m[-1] + (future - now)[:, None] * vel
        yaw[n_past:] = yaw[n_past - 1]
    x[:, 0:3] = sp - anchor
    x[:, 9] = yaw
    if inp.wind_m_s is not None:
        x[:n_past, 6:9] = _interp(past, t, inp.wind_m_s)
        x[n_past:, 6:9] = x[n_past - 1, 6:9]
    return x, n_past, grid, anchor


def _output(
    inp: ForecastInput,
    rows: GridRows,
    pred: NDArray[np.float64],
    hw: NDArray[np.float64] | None,
    spec: str,
    tm: TrainedModel,
    status: ForecastStatus,
    spread: SpreadTable | None,
) -> Forecast:
    x, _, grid, anchor = rows
    now = float(inp.t_s[-1])
    m = math.floor(inp.horizon_s / inp.step_s + 1e-9)
    t_out = now + inp.step_s * np.arange(1, m + 1)
    pos = _interp(t_out, grid, pred) + anchor
    sp = _interp(t_out, grid, x[:, 0:3].astype(np.float64)) + anchor
    half = _interp(t_out, grid, hw) if hw is not None else None
    speed = float(np.linalg.norm(history_velocity_m_s(inp.t_s, inp.pos_m)[:2]))
    turn = turn_rate_rad_s(inp.intent, inp.t_s, inp.pos_m, t_out, sp) if spread is not None and half is not None else 0.0
    half = intent_half_width_m(half, inp.intent, t_out - now, speed, turn, spread)
    level = tm.calibration.level if tm.calibration is not None else None
    return Forecast(t_out, pos, half, sp, spec, level, status, inp.intent)


def _interp(t: NDArray[np.float64], tp: NDArray[np.float64], fp: NDArray[np.float64]) -> NDArray[np.float64]:
    """Column-wise linear interpolation, held at the ends: (N,), (M,), (M, K) -> (N, K)."""
    return np.column_stack([np.interp(t, tp, fp[:, k]) for k in range(fp.shape[1])])


class MicroBatcher:
    """Gathers concurrent forecasts of one model for up to ``wait_s`` (or ``max_batch``) and runs
    them as one rollout in a worker thread, off the event loop. At most ``max_pending`` forecasts
    wait or run at once; beyond that :class:`OverloadedError`."""

    def __init__(self, engine: ForecastEngine, wait_s: float = 0.002, max_batch: int = 256, max_pending: int = 64) -> None:
        self.engine = engine
        self.wait_s = wait_s
        self.max_batch = max_batch
        self.max_pending = max_pending
        self._queues: dict[str, list[tuple[ForecastInput, asyncio.Future[Forecast]]]] = {}
        self._timers: dict[str, asyncio.TimerHandle] = {}
        self._pending = 0
        self.batches = 0
        self.forecasts = 0

    @property
    def pending(self) -> int:
        return self._pending

    async def submit(self, spec: str, inputs: Sequence[ForecastInput]) -> list[Forecast]:
        if self._pending + len(inputs) > self.max_pending and self._pending > 0:
            raise OverloadedError(f"{self._pending} forecasts in flight; try again shortly")
        loop = asyncio.get_running_loop()
        futures: list[asyncio.Future[Forecast]] = []
        queue = self._queues.setdefault(spec, [])
        for inp in inputs:
            fut: asyncio.Future[Forecast] = loop.create_future()
            queue.append((inp, fut))
            futures.append(fut)
        self._pending += len(inputs)
        if len(queue) >= self.max_batch:
            self._flush(spec)
        elif spec not in self._timers:
            self._timers[spec] = loop.call_later(self.wait_s, self._flush, spec)
        try:
            return list(await asyncio.gather(*futures))
        finally:
            self._pending -= len(inputs)

    def _flush(self, spec: str) -> None:
        timer = self._timers.pop(spec, None)
        if timer is not None:
            timer.cancel()
        batch = self._queues.pop(spec, [])
        if not batch:
            return
        loop = asyncio.get_running_loop()
        self.batches += 1
        self.forecasts += len(batch)

        def run() -> list[Forecast]:
            return self.engine.forecast_many(spec, [inp for inp, _ in batch])

        task = loop.run_in_executor(None, run)

        def done(f: asyncio.Future[list[Forecast]]) -> None:
            err = f.exception()
            for k, (_, fut) in enumerate(batch):
                if fut.done():
                    continue
                if err is not None:
                    fut.set_exception(err)
                else:
                    fut.set_result(f.result()[k])

        task.add_done_callback(done)


def validate_input(inp: ForecastInput, max_horizon_s: float) -> None:
    """Consistency checks that pydantic cannot express; ForecastError naming the field."""
    n = inp.t_s.shape[0]
    if n < 1:
        raise ForecastError("history.t_s: at least one sample is needed")
    if np.any(np.diff(inp.t_s) <= 0):
        raise ForecastError("history.t_s must increase strictly")
    for name, arr, shape in (("history.positions", inp.pos_m, (n, 3)), ("history.setpoints", inp.setpoint_m, (n, 3))):
        if arr.shape != shape:
            raise ForecastError(f"{name}: expected {shape[0]} rows of 3, got shape {arr.shape}")
    if inp.wind_m_s is not None and inp.wind_m_s.shape != (n, 3):
        raise ForecastError(f"history.wind: expected {n} rows of 3, got shape {inp.wind_m_s.shape}")
    if inp.yaw_sp_rad is not None and inp.yaw_sp_rad.shape != (n,):
        raise ForecastError(f"history.yaw_setpoints: expected {n} values, got {inp.yaw_sp_rad.shape[0]}")
    if not (0 < inp.horizon_s <= max_horizon_s):
        raise ForecastError(f"horizon_s must be in (0, {max_horizon_s:g}], got {inp.horizon_s}")
    if not (0 < inp.step_s <= inp.horizon_s):
        raise ForecastError(f"step_s must be in (0, horizon_s], got {inp.step_s}")
    if inp.horizon_s / inp.step_s > 10_000:
        raise ForecastError("horizon_s / step_s: at most 10,000 output points")
    if inp.plan_t_s is not None:
        if inp.plan_m is None or inp.plan_m.shape != (inp.plan_t_s.size, 3):
            raise ForecastError("plan: one position of 3 per time")
        if inp.plan_t_s.size and (inp.plan_t_s[0] <= inp.t_s[-1] or np.any(np.diff(inp.plan_t_s) <= 0)):
            raise ForecastError("plan.t_s must increase strictly and start after the last history time")
