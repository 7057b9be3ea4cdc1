"""The vehicles a replica shows when it does not mirror every cell (``scale_mirror=cells``).

A replica feeds into its bridge only the streams of the cells it owns and of their neighbours (what
its work needs). Every other vehicle it knows from the cells' results: each owner publishes, beside
its vehicles' forecasts, the row it shows of each (:class:`~service.bridge.view.VehicleInfo`, ages
counted from its cycle), and :class:`Picture` keeps, per vehicle, the positions those rows gave cycle
after cycle: a track at the live period's resolution (the bridge's is at the vehicle's rate).

So a list (``/v1/vehicles``, the stream, Remote ID, GeoJSON) is the same on every replica: the
freshest row of each vehicle, its bridge's where it mirrors the vehicle, else its owner's. A GET of
one vehicle's forecast or track detail first reads the vehicle's cell stream into the bridge
(:meth:`service.scale.node.ScaleNode.peek`).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import LandedState, LinkState, TrackSeries, VehicleHistory, VehicleInfo, resample
from trajcast.errors import UnknownVehicleError, VehicleDataError

TRACK_KEEP_S = 120.0  # how much of each vehicle's published positions a replica keeps
_VECTORS = ("position_enu_m", "velocity_enu_m_s", "setpoint_enu_m", "setpoint_velocity_enu_m_s", "wind_enu_m_s")
_AGES = ("last_heartbeat_age_s", "data_age_s")


# A row on the wire: its numbers as one float64 row of a block (NaN where None; a bit of "mask" says
# which optional ones are None, a vector's NaN components being data), the rest as a JSON list.
_NUMBERS: tuple[tuple[str, int], ...] = (
    ("position_enu_m", 3),
    ("velocity_enu_m_s", 3),
    ("setpoint_enu_m", 3),
    ("setpoint_velocity_enu_m_s", 3),
    ("wind_enu_m_s", 3),
    ("position_t_s", 1),
    ("setpoint_yaw_rad", 1),
    ("last_heartbeat_age_s", 1),
    ("data_age_s", 1),
    ("gps_h_acc_m", 1),
    ("gps_v_acc_m", 1),
    ("gps_vel_acc_m_s", 1),
    ("home_alt_amsl_m", 1),
)
WIDTH = sum(n for _, n in _NUMBERS)  # floats a row
_TEXTS = ("uid", "address", "vehicle_type", "mode", "position_source")
_INTS = ("sysid", "compid", "messages", "reboots", "out_of_order")
_OPT_INTS = ("mav_type", "autopilot", "system_status")
_OPT_TEXTS = ("position_reason", "invalid_reason")
_PLAIN = (*_TEXTS, *_INTS, *_OPT_INTS, *_OPT_TEXTS)
_LINK = LinkState._value2member_map_
_LANDED = LandedState._value2member_map_


def rows_to_wire(rows: Iterable[VehicleInfo]) -> tuple[list[list[Any]], NDArray[np.float64]]:
    """Rows as (their JSON lists, their (N, WIDTH) numbers)."""
    fields: list[list[Any]] = []
    numbers: list[float] = []
    for v in rows:
        mask = 0
        for bit, (name, n) in enumerate(_NUMBERS):
            x = getattr(v, name)
            if x is None:
                mask |= 1 << bit
                numbers += [math.nan] * n
            elif n == 1:
                numbers.append(x)
            else:
                numbers += x
        fields.append([*(getattr(v, k) for k in _PLAIN), v.link_state.value, int(v.landed_state), bool(v.armed), v.rejected, mask])
    return fields, np.array(numbers, dtype="<f8").reshape(len(fields), WIDTH)


def rows_from_wire(fields: Sequence[Any], numbers: NDArray[np.float64]) -> list[VehicleInfo]:
    """Rows back from :func:`rows_to_wire`'s parts; ValueError when they are not rows."""
    if not isinstance(fields, list) or numbers.shape != (len(fields), WIDTH):
        raise ValueError("vehicle rows: their numbers do not match them")
    nt, ni, noi, not_ = len(_TEXTS), len(_INTS), len(_OPT_INTS), len(_OPT_TEXTS)
    out: list[VehicleInfo] = []
    for f, x in zip(fields, numbers.tolist(), strict=True):
        if not isinstance(f, list) or len(f) != nt + ni + noi + not_ + 5:
            raise ValueError("vehicle row: not a row")
        texts, ints, opt_ints, opt_texts = f[:nt], f[nt : nt + ni], f[nt + ni : nt + ni + noi], f[nt + ni + noi : nt + ni + noi + not_]
        link, landed, armed, rejected, mask = f[nt + ni + noi + not_ :]
        if not all(isinstance(t, str) for t in texts) or not all(t is None or isinstance(t, str) for t in opt_texts):
            raise ValueError("vehicle row: a text field is not text")
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in ints) or not all(i is None or isinstance(i, int) for i in opt_ints):
            raise ValueError("vehicle row: an integer field is not an integer")
        if link not in _LINK or landed not in _LANDED or not isinstance(armed, bool) or not isinstance(mask, int):
            raise ValueError("vehicle row: bad link state, landed state, armed or mask")
        if not (isinstance(rejected, dict) and all(isinstance(k, str) and isinstance(n, int) for k, n in rejected.items())):
            raise ValueError("vehicle row: rejected is not counts by reason")
        if mask & (1 << 8):
            raise ValueError("vehicle row: data_age_s is null")
        kw: dict[str, Any] = {}
        col = 0
        for bit, (name, n) in enumerate(_NUMBERS):
            kw[name] = None if mask & (1 << bit) else x[col] if n == 1 else tuple(x[col : col + n])
            col += n
        kw.update(zip(_PLAIN, f[: nt + ni + noi + not_], strict=True))
        kw.update(link_state=_LINK[link], landed_state=_LANDED[landed], armed=armed, rejected=rejected)
        # every field set, each checked above: the frozen dataclass's __init__ (a guarded setattr per
        # field, most of the decode's time at thousands of rows a cycle) is not needed to build it
        v = object.__new__(VehicleInfo)
        v.__dict__.update(kw)
        out.append(v)
    return out


def fresher(a: VehicleInfo, b: VehicleInfo) -> VehicleInfo:
    """The row with the newer position (the newer data when neither has one)."""
    ta, tb = a.position_t_s, b.position_t_s
    if ta is not None and tb is not None:
        return a if ta >= tb else b
    if (ta is None) != (tb is None):
        return a if ta is not None else b
    return a if a.data_age_s <= b.data_age_s else b


class Picture:
    """The merged picture's vehicle rows and their tracks, as of the last merge."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.rows: dict[str, VehicleInfo] = {}  # vehicle id -> its row, from the results (ages as of the merge)
        self.merged_at_s: float | None = None
        self._tracks: dict[str, collections.deque[tuple[float, float, float, float]]] = {}

    def record(self, rows: Mapping[str, VehicleInfo], now_s: float) -> None:
        """The rows of the last merge; their positions added to the tracks, the tracks of vehicles no
        result has held for TRACK_KEEP_S forgotten."""
        self.rows = dict(rows)
        self.merged_at_s = now_s
        keep = max(2, math.ceil(TRACK_KEEP_S / max(self.period_s, 1e-3)) + 1)
        for uid, v in rows.items():
            if v.position_enu_m is None or v.position_t_s is None or not all(math.isfinite(c) for c in v.position_enu_m):
                continue
            track = self._tracks.get(uid)
            if track is None:
                track = self._tracks[uid] = collections.deque(maxlen=keep)
            if track and v.position_t_s <= track[-1][0]:
                continue  # the same sample as last cycle (or older)
            track.append((v.position_t_s, *v.position_enu_m))
        for uid in [u for u, tr in self._tracks.items() if u not in rows and (not tr or now_s - tr[-1][0] > TRACK_KEEP_S)]:
            del self._tracks[uid]

    def vehicles(self, local: Iterable[VehicleInfo], now_s: float, max_age_s: float | None = None) -> list[VehicleInfo]:
        """Every vehicle, by id: the fresher of the bridge's row and the published one (the published
        ones left out once the last merge is more than ``max_age_s`` old: Redis has been away that long)."""
        older = 0.0 if self.merged_at_s is None else now_s - self.merged_at_s
        stale = max_age_s is not None and older > max_age_s
        out = {} if stale else {uid: aged(v, older) for uid, v in self.rows.items()}
        for v in local:
            seen = out.get(v.uid)
            out[v.uid] = v if seen is None else fresher(v, seen)
        return [out[uid] for uid in sorted(out)]

    def row(self, uid: str, local: VehicleInfo | None, now_s: float) -> VehicleInfo:
        """One vehicle's row, the fresher of ``local`` (its bridge's) and the published one; UnknownVehicleError."""
        published = self.rows.get(uid)
        if published is not None and self.merged_at_s is not None:
            published = aged(published, now_s - self.merged_at_s)
        if published is None or local is None:
            if local is not None:
                return local
            if published is None:
                raise UnknownVehicleError(f"unknown vehicle {uid!r}")
            return published
        return fresher(local, published)

    def history(self, uid: str, duration_s: float, step_s: float) -> VehicleHistory:
        """A vehicle's published positions over its last ``duration_s``, every ``step_s`` (no setpoints, no wind)."""
        track = self._tracks.get(uid)
        if track is None:
            raise UnknownVehicleError(f"unknown vehicle {uid!r}")
        if len(track) < 1:
            raise VehicleDataError(f"vehicle {uid!r} has no position yet")
        a = np.array(track, dtype=float)  # (N, 4): t, x, y, z
        e3, e1 = np.zeros((0, 3)), np.zeros(0)
        return resample(uid, TrackSeries(a[:, 0], a[:, 1:], e1, e3, e3, e1, e1, e3), duration_s, step_s)


def aged(v: VehicleInfo, by_s: float) -> VehicleInfo:
    """The row ``by_s`` later (its ages that much more; never less)."""
    if by_s <= 0.0:
        return v
    hb = None if v.last_heartbeat_age_s is None else v.last_heartbeat_age_s + by_s
    return dataclasses.replace(v, data_age_s=v.data_age_s + by_s, last_heartbeat_age_s=hb)
