"""One live cycle made ready for the stream: :class:`FrameBuilder` keeps, from one cycle to the next,
every vehicle's recent track, the JSON of its declared plan and its key (a small integer the messages
name it by), and turns a cycle into a :class:`StreamFrame`. A frame holds the cycle's pieces per
vehicle and serialises each piece once, when a view first needs it: a vehicle's identity, its
position at a given quantum, its detail at a quantum (or in full), each alert. What a client's view
takes from a frame, and the message from what it had before, are in :mod:`service.stream.views`.

A frame is a function of the cycle (a :class:`~service.live.forecasts.LiveSnapshot`, its alerts and
conformance), the declared plans and the geodetic frame, whatever produced them: a local bridge or
the merged picture of several replicas."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.forecast import Forecast
from service.live.checks import VehicleState
from service.live.conflicts import LiveConflict
from service.live.forecasts import LiveSnapshot
from service.live.plans import DeclaredPlan, PlanStore
from service.stream.encode import (
    POS_DECIMALS,
    TIME_DECIMALS,
    _num,
    alert_dict,
    alert_id,
    conformance_alert_dict,
    dumps,
    geo_positions,
    heading_deg,
    plan_dict,
    quantise,
    reference_dict,
    vehicle_detail_json,
)
from service.utm.conformance import ConformanceState, ConformanceStatus
from sim.frames import GeoReference

TRACK_S = 60.0  # how much of a vehicle's past track the stream shows
TRACK_STEP_S = 1.0  # one track point about every second
# a point is kept when at least this share of a step has passed since the last one (a 1 s cycle that
# runs a little early still adds its point)
_TRACK_STEP_SHARE = 0.9
TRACK_MAX_POINTS = math.ceil(TRACK_S / (TRACK_STEP_S * _TRACK_STEP_SHARE)) + 2  # the deque's hard bound

TrackPoint = tuple[float, float, float, float, str]  # t_s, x, y, z, "[x,y,z]"


@dataclass
class VehicleParts:
    """One vehicle of a frame: what its detail is made of."""

    key: int
    info: VehicleInfo
    forecast: Forecast | None
    track: tuple[TrackPoint, ...]
    plan: tuple[DeclaredPlan, str] | None  # the plan and its JSON in full
    invalid_reason: str | None
    geo: dict[str, Any] | None
    conformance: ConformanceStatus | None


@dataclass
class StreamFrame:
    """One cycle, its pieces serialised once each, on first use (:meth:`identity`, :meth:`positions`,
    :meth:`detail`), then shared by every view and client. Not thread-safe on its own: the hub fills
    its caches in one thread before publishing it, then only the event loop reads it."""

    seq: int
    t_s: float | None
    reference: dict[str, Any] | None
    ids: tuple[str, ...]
    sysids: tuple[str, ...]
    keys: tuple[int, ...]
    pos_enu_m: NDArray[np.float64]  # (N, 3), NaN without a position
    vel_enu_m_s: NDArray[np.float64]  # (N, 3), NaN without a velocity
    vehicles: list[VehicleParts]
    alerts: tuple[tuple[str, str], ...]  # (id, JSON)
    alert_pairs: tuple[tuple[int, int], ...]  # indices into ids (-1: not among the cycle's vehicles)
    points_xy: NDArray[np.float64]  # (M, 2) what the area filter looks at: positions and forecast points
    owner: NDArray[np.intp]  # (M,) index of the vehicle of each point
    identities: tuple[str, ...]  # per vehicle: its identity's JSON (see service.stream)
    _positions: dict[float | None, dict[int, str]] = field(default_factory=dict, repr=False)
    _headings: NDArray[np.float64] | None = field(default=None, repr=False)
    _details: dict[tuple[int, float | None], str] = field(default_factory=dict, repr=False)
    cache: dict[Any, Any] = field(default_factory=dict, repr=False)  # the views' pictures and messages (service.stream.views)

    def __len__(self) -> int:
        return len(self.ids)

    def positions(self, q: float | None, idx: Sequence[int]) -> list[str]:
        """Vehicles idx's ``[k, x, y, z, heading_deg]`` at the quantum q (None: mm), as JSON."""
        cache = self._positions.setdefault(q, {})
        missing = [i for i in idx if i not in cache]
        if missing:
            if self._headings is None:
                self._headings = heading_deg(self.vel_enu_m_s)
            pos = quantise(self.pos_enu_m[missing], q)
            for i, p, h in zip(missing, pos, self._headings[missing].tolist(), strict=True):
                xyz = p if all(c is not None for c in p) else (None, None, None)
                cache[i] = dumps([self.keys[i], *xyz, None if math.isnan(h) else int(h)])
        return [cache[i] for i in idx]

    def detail(self, i: int, q: float | None) -> str:
        """Vehicle i's detail at the quantum q (None: in full), as JSON."""
        text = self._details.get((i, q))
        if text is None:
            p = self.vehicles[i]
            text = self._details[(i, q)] = vehicle_detail_json(p.key, p.info, p.forecast, p.track, p.plan, p.invalid_reason, p.geo, p.conformance, q)
        return text

    def matching(self, wanted: frozenset[str]) -> NDArray[np.bool_]:
        """The vehicles named in ``wanted`` (a full id or a bare system id)."""
        return np.fromiter((uid in wanted or sysid in wanted for uid, sysid in zip(self.ids, self.sysids, strict=True)), bool, len(self.ids))

    def in_area(self, area: tuple[float, float, float, float]) -> NDArray[np.bool_]:
        """The vehicles with their position or a forecast point in the ENU box."""
        x0, y0, x1, y1 = area
        xy = self.points_xy
        inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        out = np.zeros(len(self.ids), dtype=bool)
        out[self.owner[inside]] = True
        return out


_NO_VEC = (math.nan, math.nan, math.nan)


def _vectors(values: Sequence[tuple[float, float, float] | None]) -> NDArray[np.float64]:
    """(N, 3) of 3-vectors, a row of NaN for each missing one or one with a non-finite component."""
    arr = np.array([_NO_VEC if v is None else v for v in values], dtype=float).reshape(-1, 3)
    arr[~np.isfinite(arr).all(axis=1)] = np.nan
    return arr


class FrameBuilder:
    """The stream's memory from one cycle to the next (every vehicle's track, its plan's JSON, its key,
    the frame count) and the building of a cycle's frame. :meth:`build` runs in a worker thread or the
    event loop, never concurrently with itself; the tracks are guarded by a lock all the same."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._seq = 0
        self._tracks: dict[str, deque[TrackPoint]] = {}
        self._plan_json: dict[str, tuple[DeclaredPlan, str]] = {}  # uid -> (plan, its JSON): plans change rarely
        self._keys: dict[str, int] = {}  # uid -> its key while it stays in the cycles; never reused
        self._next_key = 1
        self._identities: dict[str, tuple[tuple[Any, ...], str]] = {}  # uid -> (what its identity says, its JSON)
        self._lock = threading.Lock()

    @property
    def seq(self) -> int:
        """Frames built so far (the ``seq`` of the latest)."""
        return self._seq

    def track(self, uid: str) -> list[tuple[float, float, float, float]]:
        """A vehicle's kept track points, (t_s, x, y, z), oldest first."""
        with self._lock:
            return [p[:4] for p in self._tracks.get(uid, ())]

    def _update_tracks(self, snap: LiveSnapshot) -> None:
        """Add this cycle's positions to the tracks; forget the vehicles gone."""
        now = snap.t_s if math.isfinite(snap.t_s) else self.clock()
        present = set()
        for v in snap.vehicles:
            present.add(v.uid)
            track = self._tracks.get(v.uid)
            if track is None:
                track = self._tracks[v.uid] = deque(maxlen=TRACK_MAX_POINTS)
                self._keys[v.uid] = self._next_key
                self._next_key += 1
            p = v.position_enu_m
            t = v.position_t_s if v.position_t_s is not None and math.isfinite(v.position_t_s) else now
            if p is not None and all(math.isfinite(c) for c in p) and (not track or t - track[-1][0] >= TRACK_STEP_S * _TRACK_STEP_SHARE):
                x, y, z = round(float(p[0]), POS_DECIMALS), round(float(p[1]), POS_DECIMALS), round(float(p[2]), POS_DECIMALS)
                track.append((t, x, y, z, f"[{x!r},{y!r},{z!r}]"))  # finite floats: their repr is their JSON
            while track and now - track[0][0] > TRACK_S:
                track.popleft()
        for store in (self._tracks, self._plan_json, self._keys, self._identities):
            for uid in [u for u in store if u not in present]:
                del store[uid]

    def _plan(self, uid: str, plans: PlanStore | None) -> tuple[DeclaredPlan, str] | None:
        plan = plans.get(uid) if plans is not None else None
        if plan is None:
            self._plan_json.pop(uid, None)
            return None
        cached = self._plan_json.get(uid)
        if cached is None or cached[0] is not plan:
            cached = self._plan_json[uid] = (plan, dumps(plan_dict(plan)))
        return cached

    def _identity(self, key: int, v: VehicleInfo, invalid: bool) -> str:
        """``[k, id, sysid, link_state, state]`` as JSON, the same string while it says the same."""
        what = (key, v.sysid, v.link_state.value, invalid)
        cached = self._identities.get(v.uid)
        if cached is None or cached[0] != what:
            state = (VehicleState.INVALID if invalid else VehicleState.OK).value
            cached = self._identities[v.uid] = (what, dumps([key, v.uid, v.sysid, v.link_state.value, state]))
        return cached[1]

    def build(
        self,
        snap: LiveSnapshot,
        alerts: Sequence[tuple[LiveConflict, AlertLevel]] = (),
        plans: PlanStore | None = None,
        reference: GeoReference | tuple[float, float, float] | None = None,
        *,
        serialise: bool = True,
        conformance: Mapping[str, ConformanceStatus] | None = None,
    ) -> StreamFrame | None:
        """One cycle: the tracks updated and the frame counted, always; its frame when ``serialise``, else None
        (nobody listens: no message is built). ``conformance``: the cycle's, by vehicle id; each vehicle
        not conforming adds an alert."""
        with self._lock:
            self._update_tracks(snap)
            self._seq += 1
            if not serialise:
                return None
            geo = geo_positions(snap.vehicles, reference)
            conformance = conformance or {}
            parts: list[VehicleParts] = []
            identities: list[str] = []
            xy: list[NDArray[np.float64]] = []  # the forecasts' points
            xy_owner: list[int] = []
            for k, v in enumerate(snap.vehicles):
                reason = snap.errors.get(v.uid)
                fc = snap.forecasts.get(v.uid) if reason is None else None  # an invalid vehicle has no forecast
                key = self._keys[v.uid]
                invalid = (reason if reason is not None else v.invalid_reason) is not None
                parts.append(VehicleParts(key, v, fc, tuple(self._tracks[v.uid]), self._plan(v.uid, plans), reason, geo[k], conformance.get(v.uid)))
                identities.append(self._identity(key, v, invalid))
                if fc is not None:
                    xy.append(np.asarray(fc.pos_m, dtype=float)[:, :2])
                    xy_owner.append(k)
            pos = _vectors([v.position_enu_m for v in snap.vehicles])
            vel = _vectors([v.velocity_enu_m_s for v in snap.vehicles])
            points = np.concatenate([pos[:, :2], *xy])
            owner = np.concatenate([np.arange(len(pos)), np.repeat(np.asarray(xy_owner, dtype=np.intp), [len(a) for a in xy])])
            finite = np.isfinite(points).all(axis=1)
            ids = tuple(v.uid for v in snap.vehicles)
            index = {uid: k for k, uid in enumerate(ids)}
            off = [c for c in conformance.values() if c.state is not ConformanceState.CONFORMING]
            alert_json = tuple((alert_id(c.a, c.b), dumps({"id": alert_id(c.a, c.b), **alert_dict(c, level)})) for c, level in alerts)
            alert_json += tuple((alert_id(c.uid), dumps({"id": alert_id(c.uid), **conformance_alert_dict(c)})) for c in off)
            return StreamFrame(
                seq=self._seq,
                t_s=_num(snap.t_s, TIME_DECIMALS),
                reference=reference_dict(reference),
                ids=ids,
                sysids=tuple(str(v.sysid) for v in snap.vehicles),
                keys=tuple(p.key for p in parts),
                pos_enu_m=pos,
                vel_enu_m_s=vel,
                vehicles=parts,
                alerts=alert_json,
                alert_pairs=tuple((index.get(c.a, -1), index.get(c.b, -1)) for c, _ in alerts) + tuple((index.get(c.uid, -1), -1) for c in off),
                points_xy=points[finite],
                owner=owner[finite].astype(np.intp),
                identities=tuple(identities),
            )
