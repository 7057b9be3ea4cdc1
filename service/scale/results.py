"""Each owner's cycle results, one Redis value per cell it owns, and their merge into one picture.

A cell's result is what its owner found in its last cycle for the vehicles whose work it holds: each
one's forecast (or why it has none), the conflicts it reports (a pair is reported by the owner of
the lower vehicle id's cell, so once), the pairs' tracked alert levels and the vehicles'
conformance. It expires a few live periods after it was written, so a dead owner's results leave
the picture soon after its lease, and a replica's merged picture (:func:`merge`) is every live
cell's result: the same on every replica.

The value: 4 bytes of header length (little-endian), the header (JSON: everything but the arrays,
each forecast's array shapes, the vehicle rows' texts and integers), then the forecasts' float64
arrays one after another, then the vehicle rows' numbers (:func:`service.scale.picture.rows_to_wire`).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.conflicts.engine import Conflict
from service.forecast import Forecast, ForecastStatus
from service.intent import IntentSource
from service.live.conflicts import LiveConflict, LiveConflictSet
from service.scale.picture import WIDTH, aged, rows_from_wire, rows_to_wire
from service.utm.conformance import ConformanceState, ConformanceStatus
from service.utm.declared import DeclaredSource

_LEN = struct.Struct("<I")
MAX_HEADER_BYTES = 64 << 20


@dataclass
class CellResult:
    """One cell's part of a cycle."""

    replica: str
    t_s: float  # the cycle's time (service clock: wall-clock seconds)
    cycle: int
    duration_s: float
    vehicles: list[str] = field(default_factory=list)  # whose work the cell holds
    forecasts: dict[str, Forecast] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    conflicts: list[LiveConflict] = field(default_factory=list)
    levels: dict[tuple[str, str], AlertLevel] = field(default_factory=dict)
    conformance: dict[str, ConformanceStatus] = field(default_factory=dict)
    cell: str = ""  # the cell's tag
    infos: dict[str, VehicleInfo] = field(default_factory=dict)  # each vehicle's row as its owner shows it (ages from t_s)


def _opt(x: float | None) -> float | str | None:
    if x is None:
        return None
    return x if math.isfinite(x) else repr(float(x))  # inf, -inf, nan as text (JSON has none of them)


def _num(x: Any) -> float:
    return float(x)  # float("inf") reads the text back


def _field(v: Any) -> Any:
    if isinstance(v, enum.Enum):
        return v.value
    return _opt(v) if isinstance(v, float) else v


def _forecast_header(f: Forecast) -> dict[str, Any]:
    return {
        "m": int(f.t_s.size),
        "w": f.half_width_m is not None,
        "model": f.model,
        "level": f.level,
        "status": f.status.value,
        "intent": f.intent.value,
    }


def pack(result: CellResult) -> bytes:
    arrays: list[bytes] = []
    forecasts = {}
    for uid, f in result.forecasts.items():
        forecasts[uid] = _forecast_header(f)
        parts = [f.t_s, f.pos_m, f.setpoint_m] + ([f.half_width_m] if f.half_width_m is not None else [])
        arrays += [np.ascontiguousarray(a, dtype="<f8").tobytes() for a in parts]
    conflicts = [
        {"a": c.a, "b": c.b, "ttl": _opt(c.time_to_loss_s), "alert": int(c.alert), "c": {k: _opt(v) for k, v in dataclasses.asdict(c.conflict).items()}}
        for c in result.conflicts
    ]
    conformance = {uid: {k: _field(v) for k, v in dataclasses.asdict(st).items()} for uid, st in result.conformance.items()}
    rows, numbers = rows_to_wire(result.infos.values())
    arrays.append(numbers.tobytes())
    header = {
        "replica": result.replica,
        "cell": result.cell,
        "t_s": result.t_s,
        "cycle": result.cycle,
        "duration_s": result.duration_s,
        "vehicles": result.vehicles,
        "forecasts": forecasts,
        "order": list(result.forecasts),
        "errors": result.errors,
        "conflicts": conflicts,
        "levels": [[a, b, int(lv)] for (a, b), lv in result.levels.items()],
        "conformance": conformance,
        "infos": rows,
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    return _LEN.pack(len(head)) + head + b"".join(arrays)


def unpack(blob: bytes) -> CellResult:
    """A cell result back; ValueError when the value is not one."""
    try:
        (n,) = _LEN.unpack_from(blob, 0)
        if n > MAX_HEADER_BYTES or 4 + n > len(blob):
            raise ValueError("header length")
        h = json.loads(blob[4 : 4 + n])
        tail = len(blob) - 4 - n
        if tail % 8:
            raise ValueError("arrays of a partial float64")
        flat = np.frombuffer(blob, dtype="<f8", offset=4 + n).astype(float)  # one copy, writable; the arrays are views of it
        off = 0  # in floats
        forecasts: dict[str, Forecast] = {}
        for uid in h["order"]:
            fh = h["forecasts"][uid]
            m = int(fh["m"])
            if m < 0:
                raise ValueError("a negative length")
            arrs = []
            for cols in (1, 3, 3, 3) if fh["w"] else (1, 3, 3):
                size = m * cols
                if off + size > flat.size:
                    raise ValueError("arrays shorter than their shapes")
                part = flat[off : off + size]
                arrs.append(part if cols == 1 else part.reshape(m, cols))
                off += size
            forecasts[uid] = Forecast(
                arrs[0], arrs[1], arrs[3] if fh["w"] else None, arrs[2], str(fh["model"]), fh["level"], ForecastStatus(fh["status"]), IntentSource(fh["intent"])
            )
        rows = h.get("infos", [])
        size = len(rows) * WIDTH if isinstance(rows, list) else 0
        if off + size > flat.size:
            raise ValueError("vehicle rows shorter than their count")
        infos = {v.uid: v for v in rows_from_wire(rows, flat[off : off + size].reshape(-1, WIDTH))}
        conflicts = [LiveConflict(str(c["a"]), str(c["b"]), _conflict(c["c"]), _num(c["ttl"]), AlertLevel(c["alert"])) for c in h["conflicts"]]
        conformance = {uid: _conformance(d) for uid, d in h["conformance"].items()}
        return CellResult(
            str(h["replica"]),
            float(h["t_s"]),
            int(h["cycle"]),
            float(h["duration_s"]),
            [str(v) for v in h["vehicles"]],
            forecasts,
            {str(k): str(v) for k, v in h["errors"].items()},
            conflicts,
            {(str(a), str(b)): AlertLevel(lv) for a, b, lv in h["levels"]},
            conformance,
            str(h.get("cell", "")),
            infos,
        )
    except (KeyError, TypeError, ValueError, struct.error, json.JSONDecodeError) as err:
        raise ValueError(f"not a cell result: {err}") from err


def _conflict(d: Mapping[str, Any]) -> Conflict:
    return Conflict(**{k: (int(v) if k in ("i", "j") else _num(v)) for k, v in d.items()})


def _conformance(d: Mapping[str, Any]) -> ConformanceStatus:
    def opt(x: Any) -> float | None:
        return None if x is None else _num(x)

    return ConformanceStatus(
        uid=str(d["uid"]),
        source=DeclaredSource(d["source"]),
        state=ConformanceState(d["state"]),
        since_s=_num(d["since_s"]),
        distance_m=_num(d["distance_m"]),
        distance_outside_m=_num(d["distance_outside_m"]),
        outside_since_s=opt(d["outside_since_s"]),
        predicted_exit_s=opt(d["predicted_exit_s"]),
        warned_s=opt(d["warned_s"]),
        volumes=int(d["volumes"]),
        reason=str(d["reason"]),
    )


@dataclass
class Merged:
    """Every live cell's result together."""

    forecasts: dict[str, Forecast] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    conflicts: LiveConflictSet = field(default_factory=lambda: LiveConflictSet([], 0, False))
    levels: dict[tuple[str, str], AlertLevel] = field(default_factory=dict)
    conformance: dict[str, ConformanceStatus] = field(default_factory=dict)
    duration_s: float = 0.0  # the slowest owner's cycle
    owner_of: dict[str, str] = field(default_factory=dict)  # vehicle id -> the replica that did its work
    worked_t_s: dict[str, float] = field(default_factory=dict)  # vehicle id -> the time of that cycle
    worked_cell: dict[str, str] = field(default_factory=dict)  # vehicle id -> the cell whose result held it
    infos: dict[str, VehicleInfo] = field(default_factory=dict)  # vehicle id -> its owner's row (ages from now_s)
    cells: int = 0


def shifted(f: Forecast, by_s: float) -> Forecast:
    """A forecast's times (from its cycle's now) from another now, ``by_s`` later."""
    return dataclasses.replace(f, t_s=f.t_s - by_s) if by_s else f


def merge(results: Iterable[CellResult], limit: int | None = None, now_s: float | None = None) -> Merged:
    """The cells' results as one picture. A vehicle or pair found in two cells (a hand-over between two
    owners' reads of the cell map) keeps the newer cell's; conflicts worst first, at most ``limit``.
    With ``now_s``, every forecast's times count from it (each owner's from its own cycle's start)."""
    out = Merged()
    pairs: dict[tuple[str, str], tuple[float, LiveConflict]] = {}
    for r in sorted(results, key=lambda r: r.t_s):
        out.cells += 1
        out.duration_s = max(out.duration_s, r.duration_s)
        for uid in r.vehicles:
            out.worked_t_s[uid] = r.t_s
            out.worked_cell[uid] = r.cell
            out.owner_of[uid] = r.replica
            out.errors.pop(uid, None)
            out.forecasts.pop(uid, None)
            out.infos.pop(uid, None)
        by_s = 0.0 if now_s is None else now_s - r.t_s
        out.infos.update({uid: aged(v, by_s) for uid, v in r.infos.items()})
        out.forecasts.update({uid: shifted(f, by_s) for uid, f in r.forecasts.items()})
        out.errors.update(r.errors)
        out.conformance.update(r.conformance)
        out.levels.update(r.levels)
        for c in r.conflicts:
            pairs[(c.a, c.b) if c.a < c.b else (c.b, c.a)] = (r.t_s, c)
    found = sorted((c for _, c in pairs.values()), key=lambda c: (c.conflict.t_first_loss_s, c.conflict.h_dist_cpa_m))
    total = len(found)
    if limit is not None and total > limit:
        found = found[:limit]
    out.conflicts = LiveConflictSet(found, total, limit is not None and total > limit)
    return out
