"""The read side of the bridge: its tracks in the shared frame, as the service reads them.

The track store (:mod:`service.bridge.tracks`) keeps what vehicles sent: NED, each in its own local
frame, degrees. :class:`TrackView` converts on reading (rare next to ingest): into the shared local
ENU frame around the bridge's reference point (metres, z up, float64 throughout), on the service
clock.

Only trusted points place a vehicle (:meth:`TrackView.origin_enu`). Its LOCAL_POSITION_NED and
setpoints are placed through its local origin: GPS_GLOBAL_ORIGIN (the local frame's own geodetic
origin, the EKF's; ArduPilot's HOME_POSITION carries x = y = z = 0, not home's local position), else
HOME_POSITION's geodetic point minus its local x, y, z, else the latest GLOBAL_POSITION_INT taken
with a 3-D GPS fix (GPS_RAW_INT fix_type >= 3) minus the LOCAL_POSITION_NED of the same moment.
Without LOCAL_POSITION_NED, GLOBAL_POSITION_INT is used, when taken with a 3-D fix or once the
vehicle has an origin. Until then the vehicle has no position, and :meth:`TrackView.position_problem`
says why. A reboot restarts the vehicle's local frame (:mod:`service.bridge.tracks`): its old local
samples, home and origin go, so nothing is placed through a stale origin. Altitudes are AMSL
throughout (the frame treats them as heights, which is exact enough locally). With no configured
reference the frame is chosen on first need (:meth:`TrackView.ensure_frame`).

What it gives: :class:`VehicleInfo` (one vehicle now), :class:`TrackSeries` (its positions,
setpoints and winds) and, resampled on a uniform grid, :class:`VehicleHistory` (what the forecasts
read), and the rows the flight recorder writes.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from service.bridge import tracks as T  # noqa: N812 - the track layout constants, read as T.LP_X
from service.bridge.config import BridgeSettings, mode_name
from service.bridge.missions import AMSL_FRAMES, POSITION_COMMANDS, RELATIVE_ALT_FRAMES, MissionItem
from service.bridge.tracks import Ring, TrackStore
from sim.fleet.px4 import LandedState
from sim.frames import GeoReference, ned_to_enu, yaw_ned_to_enu_rad

log = logging.getLogger(__name__)


class LinkState(enum.Enum):
    LIVE = "live"  # a HEARTBEAT within stale_after_s
    STALE = "stale"  # heard from, but no HEARTBEAT for stale_after_s (dropped after drop_after_s)
    NO_HEARTBEAT = "no_heartbeat"  # other messages but never a HEARTBEAT


@dataclass(frozen=True)
class VehicleInfo:
    """One tracked vehicle as the service shows it; positions in the shared ENU frame."""

    uid: str
    sysid: int
    compid: int
    address: str
    vehicle_type: str
    link_state: LinkState
    armed: bool
    mode: str  # see mode_name: PX4 or ArduPilot mode name, "custom:<n>", or "unknown"
    landed_state: LandedState
    mav_type: int | None
    autopilot: int | None
    position_enu_m: tuple[float, float, float] | None
    velocity_enu_m_s: tuple[float, float, float] | None
    position_t_s: float | None
    setpoint_enu_m: tuple[float, float, float] | None
    setpoint_velocity_enu_m_s: tuple[float, float, float] | None
    setpoint_yaw_rad: float | None
    wind_enu_m_s: tuple[float, float, float] | None
    last_heartbeat_age_s: float | None
    data_age_s: float
    messages: int
    reboots: int
    out_of_order: int
    position_source: str  # "local", "global" or "none"
    position_reason: str | None = None  # why there is no position (position_source "none"); None when there is one
    rejected: dict[str, int] = field(default_factory=dict)  # messages rejected by RejectReason value (those that occurred)
    invalid_reason: str | None = None  # set when the vehicle's state could not be read (then no position is given)
    gps_h_acc_m: float | None = None  # its GPS receiver's 1-sigma accuracies (GPS_RAW_INT h_acc, v_acc, vel_acc); None: not sent
    gps_v_acc_m: float | None = None
    gps_vel_acc_m_s: float | None = None
    home_alt_amsl_m: float | None = None  # HOME_POSITION's altitude (None: no home yet)
    system_status: int | None = None  # HEARTBEAT's MAV_STATE (None: no HEARTBEAT yet)


@dataclass(frozen=True)
class VehicleHistory:
    """A vehicle's recent past on a uniform grid (service clock), shared ENU frame."""

    uid: str
    t_s: NDArray[np.float64]  # (N,)
    pos_enu_m: NDArray[np.float64]  # (N, 3)
    setpoint_enu_m: NDArray[np.float64]  # (N, 3); NaN where no setpoint was known
    setpoint_vel_enu_m_s: NDArray[np.float64]  # (N, 3)
    yaw_sp_rad: NDArray[np.float64]  # (N,) ENU yaw
    wind_enu_m_s: NDArray[np.float64]  # (N, 3); zeros where unknown (see wind_known)
    wind_known: bool


@dataclass(frozen=True)
class TrackSeries:
    """A vehicle's samples as the store holds them (oldest first), converted to the shared ENU frame."""

    t_s: NDArray[np.float64]  # (N,) position samples
    pos_enu_m: NDArray[np.float64]  # (N, 3)
    sp_t_s: NDArray[np.float64]  # (M,) setpoints in the local NED frame
    sp_pos_enu_m: NDArray[np.float64]  # (M, 3); NaN on the axes a setpoint leaves free
    sp_vel_enu_m_s: NDArray[np.float64]  # (M, 3); 0 on those axes
    sp_yaw_rad: NDArray[np.float64]  # (M,) ENU yaw; NaN when free
    wind_t_s: NDArray[np.float64]  # (K,)
    wind_enu_m_s: NDArray[np.float64]  # (K, 3)


class TrackRef(Protocol):
    """What the read side needs of a tracked vehicle (the bridge's track)."""

    @property
    def slot(self) -> int: ...
    @property
    def sysid(self) -> int: ...
    @property
    def compid(self) -> int: ...
    @property
    def address(self) -> tuple[str, int]: ...
    @property
    def uid(self) -> str: ...


class TrackView:
    """The tracks in the shared frame: the frame itself, each vehicle's origin in it (cached by
    slot), and the conversions of its rings. Reads the bridge's store and its live map of tracks;
    not thread-safe: the bridge holds its lock around every call."""

    def __init__(self, store: TrackStore, settings: BridgeSettings, tracks: Mapping[int, TrackRef]) -> None:
        self.store = store
        self.settings = settings
        self._tracks = tracks
        n_m = settings.geoid_undulation_m
        self._frame: GeoReference | None = GeoReference(*settings.reference, n_m) if settings.reference else None  # n_m from the settings
        self._origins: dict[int, tuple[tuple[float, ...], NDArray[np.float64]]] = {}  # slot -> (home key, origin): origin_enu

    # --- the frame and the origins -----------------------------------------------------------------

    @property
    def frame(self) -> GeoReference | None:
        """The shared ENU frame (None until a reference point is known)."""
        return self._frame

    def learn_geoid(self) -> None:
        """The frame's geoid undulation from the vehicles' GPS_RAW_INT, when neither the settings nor
        the vehicle that anchored the frame gave one (the bridge's upkeep: a scan of the vehicles, not
        on the read path)."""
        if self._frame is not None and self._frame.geoid_undulation_m is None:
            self._learn_geoid(self._frame)

    def _learn_geoid(self, frame: GeoReference) -> None:
        """The geoid undulation of the lowest system id whose GPS receiver reports one."""
        latest = self.store.latest
        for sysid, compid, slot in sorted((t.sysid, t.compid, t.slot) for t in self._tracks.values()):
            n_m = latest[slot, T.L_GEOID_M]
            if np.isfinite(n_m) and frame.learn(float(n_m), f"GPS_RAW_INT of {sysid}:{compid}"):
                log.info("geoid undulation %.2f m, from %s", n_m, frame.geoid_source)
                return

    def _geoid_at(self, slot: int) -> tuple[float | None, str]:
        """The undulation a new frame anchored by vehicle ``slot`` is made with, and its source: the
        settings', else that vehicle's receiver's, else None (learned later)."""
        if self.settings.geoid_undulation_m is not None:
            return self.settings.geoid_undulation_m, "settings"
        n_m = self.store.latest[slot, T.L_GEOID_M]
        track = next((t for t in self._tracks.values() if t.slot == slot), None)
        source = f"GPS_RAW_INT of {track.sysid}:{track.compid}" if track is not None else "GPS_RAW_INT"
        return (float(n_m), source) if np.isfinite(n_m) else (None, source)

    def ensure_frame(self, s: int | None) -> GeoReference | None:
        """The shared frame, chosen on first need when no reference is configured: the home of the
        vehicle with the lowest system id that has sent HOME_POSITION; else the GPS_GLOBAL_ORIGIN of
        the lowest that has sent one; while none has, vehicle s's latest GLOBAL_POSITION_INT taken
        with a 3-D fix, at its home's altitude (alt - relative_alt). Never a position without a fix."""
        if self._frame is not None:
            return self._frame
        latest = self.store.latest
        # Only validated values reach the store (tracks._apply); a point LocalFrame still refuses is
        # passed over, never adopted, and the next candidate tried.
        for t_col, lat, lon, alt in ((T.L_HOME_T, T.L_HOME_LAT, T.L_HOME_LON, T.L_HOME_ALT), (T.L_GPO_T, T.L_GPO_LAT, T.L_GPO_LON, T.L_GPO_ALT)):
            for _sysid, _compid, slot in sorted((t.sysid, t.compid, t.slot) for t in self._tracks.values() if not np.isnan(latest[t.slot, t_col])):
                self._frame = _frame_or_none(latest[slot, lat], latest[slot, lon], latest[slot, alt], *self._geoid_at(slot))
                if self._frame is not None:
                    break
            if self._frame is not None:
                break
        if self._frame is None and s is not None:
            gp = self._fixed_global(s)
            if gp.shape[0]:
                self._frame = _frame_or_none(gp[-1, T.GP_LAT], gp[-1, T.GP_LON], gp[-1, T.GP_ALT] - gp[-1, T.GP_RELALT], *self._geoid_at(s))
        if self._frame is not None:
            log.info("shared ENU frame: %r", self._frame)
        return self._frame

    def forget(self, slot: int) -> None:
        """Slot's vehicle is gone: its cached origin goes."""
        self._origins.pop(slot, None)

    def move(self, src: int, dst: int) -> None:
        """Slot src's vehicle moved to slot dst (the store's move): so does its cached origin."""
        cached = self._origins.pop(src, None)
        if cached is not None:
            self._origins[dst] = cached

    def _fixed_global(self, s: int) -> NDArray[np.float64]:
        """Vehicle s's GLOBAL_POSITION_INT rows that can be trusted: taken while its GPS said a 3-D
        fix, or all once it has an origin (HOME_POSITION or GPS_GLOBAL_ORIGIN: its estimator is
        anchored, and its global positions with it)."""
        gp = self.store.ring(s, Ring.GLOBAL_POSITION)
        lt = self.store.latest[s]
        if not gp.shape[0] or not (np.isnan(lt[T.L_HOME_T]) and np.isnan(lt[T.L_GPO_T])):
            return gp
        return gp[gp[:, T.GP_FIX] > 0.0]

    def origin_enu(self, s: int) -> NDArray[np.float64] | None:
        """Vehicle s's local NED origin in the shared ENU frame (None: nothing trusted places it)."""
        frame = self.ensure_frame(s)
        if frame is None:
            return None
        lt = self.store.latest[s]
        if not np.isnan(lt[T.L_GPO_T]):
            return frame.to_enu_m(lt[T.L_GPO_LAT], lt[T.L_GPO_LON], lt[T.L_GPO_ALT])
        if not np.isnan(lt[T.L_HOME_T]):
            # the same home gives the same origin: cached by slot, keyed by the home and the frame
            key = (id(frame), lt[T.L_HOME_LAT], lt[T.L_HOME_LON], lt[T.L_HOME_ALT], lt[T.L_HOME_X], lt[T.L_HOME_Y], lt[T.L_HOME_Z])
            hit = self._origins.get(s)
            if hit is not None and hit[0] == key:
                return hit[1].copy()
            home = frame.to_enu_m(lt[T.L_HOME_LAT], lt[T.L_HOME_LON], lt[T.L_HOME_ALT])
            origin = home - ned_to_enu([lt[T.L_HOME_X], lt[T.L_HOME_Y], lt[T.L_HOME_Z]])
            self._origins[s] = (key, origin)
            return origin.copy()
        gp, lp = self._fixed_global(s), self.store.ring(s, Ring.LOCAL_POSITION)
        if not (gp.shape[0] and lp.shape[0]):
            return None
        k = int(np.argmin(np.abs(lp[:, T.LP_TB] - gp[-1, T.GP_TB])))  # the same moment on the vehicle's own clock
        return frame.to_enu_m(gp[-1, T.GP_LAT], gp[-1, T.GP_LON], gp[-1, T.GP_ALT]) - ned_to_enu(lp[k, T.LP_X : T.LP_Z + 1])

    # --- conversions of the rings ------------------------------------------------------------------

    def positions(self, track: TrackRef) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], str] | None:
        """Times, ENU positions and velocities, and the source ("local" or "global"); None: none placeable yet."""
        s = track.slot
        lp = self.store.ring(s, Ring.LOCAL_POSITION)
        origin = self.origin_enu(s)
        if lp.shape[0] and origin is not None:
            return lp[:, T.LP_T], origin + ned_to_enu(lp[:, T.LP_X : T.LP_Z + 1]), ned_to_enu(lp[:, T.LP_VX : T.LP_VZ + 1]), "local"
        gp = self._fixed_global(s)
        frame = self.ensure_frame(s)
        if gp.shape[0] and frame is not None:
            pos = frame.to_enu_m(gp[:, T.GP_LAT], gp[:, T.GP_LON], gp[:, T.GP_ALT])
            return gp[:, T.GP_T], np.atleast_2d(pos), ned_to_enu(gp[:, T.GP_VX : T.GP_VZ + 1]), "global"
        return None

    def position_problem(self, track: TrackRef) -> str:
        """Why :meth:`positions` has none for this vehicle (call it when it has none)."""
        s = track.slot
        lp, gp = self.store.ring(s, Ring.LOCAL_POSITION), self.store.ring(s, Ring.GLOBAL_POSITION)
        rejected = self.store.rejected_of(s)
        if not (lp.shape[0] or gp.shape[0]):
            zero = rejected.get(T.RejectReason.ZERO_POSITION.value, 0)
            if zero:
                return f"no position yet: {zero} GLOBAL_POSITION_INT at lat = lon = 0 (no GPS fix) and no LOCAL_POSITION_NED"
            return "no position yet: neither LOCAL_POSITION_NED nor GLOBAL_POSITION_INT received"
        fix = self.store.latest[s, T.L_FIX_TYPE]
        gps = "no GPS_RAW_INT received" if np.isnan(fix) else f"GPS_RAW_INT fix_type {int(fix)}, under the 3-D fix (3) needed"
        what = "LOCAL_POSITION_NED" if lp.shape[0] else "GLOBAL_POSITION_INT"
        return f"no geodetic anchor for its {what}: no HOME_POSITION or GPS_GLOBAL_ORIGIN, and no GLOBAL_POSITION_INT with a 3-D fix ({gps})"

    def mission_enu(self, track: TrackRef, items: Sequence[MissionItem]) -> NDArray[np.float64]:
        """(K, 3) the items' positions in the shared ENU frame (float64); NaN where an item has none
        or it cannot be placed: a DO item, 0/0 ("here") for takeoff or land, a terrain-relative
        altitude, a relative altitude without a home, no frame yet."""
        out = np.full((len(items), 3), np.nan)
        frame = self.ensure_frame(track.slot)
        if frame is None or not items:
            return out
        lt = self.store.latest[track.slot]
        home_alt = lt[T.L_HOME_ALT] if not np.isnan(lt[T.L_HOME_T]) else np.nan
        origin = self.origin_enu(track.slot)
        for k, it in enumerate(items):
            if it.command not in POSITION_COMMANDS:
                continue
            if it.is_global:
                if it.x == 0.0 and it.y == 0.0:
                    continue
                if it.frame in RELATIVE_ALT_FRAMES:
                    alt = home_alt + it.z
                elif it.frame in AMSL_FRAMES:
                    alt = it.z
                else:
                    continue  # above terrain: unknown here
                if np.isfinite(alt):
                    out[k] = frame.to_enu_m(it.x, it.y, alt)
            elif it.frame == mavlink.MAV_FRAME_LOCAL_NED and origin is not None:
                out[k] = origin + ned_to_enu([it.x, it.y, it.z])
        return out

    def setpoints(self, track: TrackRef) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Setpoint times, positions and velocities (shared ENU; NaN for ignored axes) and ENU yaw."""
        s = track.slot
        sp = self.store.ring(s, Ring.SETPOINT)
        origin = self.origin_enu(s)
        sp = sp[sp[:, T.SP_FRAME] == mavlink.MAV_FRAME_LOCAL_NED] if sp.shape[0] else sp
        if not sp.shape[0] or origin is None:
            empty = np.empty((0, 3))
            return np.empty(0), empty, empty, np.empty(0)
        mask = sp[:, T.SP_MASK].astype(np.int64)
        ned = sp[:, T.SP_X : T.SP_Z + 1].copy()
        vel = sp[:, T.SP_VX : T.SP_VZ + 1].copy()
        for axis in range(3):
            ned[(mask & (1 << axis)) != 0, axis] = np.nan
            vel[(mask & (8 << axis)) != 0, axis] = 0.0
        yaw = np.where((mask & 1024) != 0, np.nan, yaw_ned_to_enu_rad(sp[:, T.SP_YAW]))
        return sp[:, T.SP_T], origin + ned_to_enu(ned), ned_to_enu(vel), yaw

    def winds(self, track: TrackRef) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        wd = self.store.ring(track.slot, Ring.WIND)
        if not wd.shape[0]:
            return np.empty(0), np.empty((0, 3))
        return wd[:, T.W_T], ned_to_enu(wd[:, T.W_X : T.W_Z + 1])

    def series(self, track: TrackRef) -> TrackSeries | None:
        """Everything of a vehicle the forecasts read, in the shared frame; None: no position yet."""
        pos = self.positions(track)
        if pos is None:
            return None
        t, p, _v, _src = pos
        sp_t, sp_pos, sp_vel, sp_yaw = self.setpoints(track)
        w_t, wind = self.winds(track)
        return TrackSeries(t, p, sp_t, sp_pos, sp_vel, sp_yaw, w_t, wind)

    def recording_rows(self, track: TrackRef, after_t_s: float) -> NDArray[np.float64] | None:
        """(N, 11) flight-CSV rows (t, x_d, y_d, z_d, psi_d, x, y, z, w_x, w_y, w_z) of the position
        samples newer than ``after_t_s``; None: no position yet. A sample without a known position
        setpoint keeps NaN there, and the recorder drops it: a flight is only worth recording with
        its setpoints."""
        series = self.positions(track)
        if series is None:
            return None
        t, pos, _vel, _src = series
        new = t > after_t_s
        if not np.any(new):
            return np.empty((0, 11))
        t, pos = t[new], pos[new]
        sp_t, sp_pos, _sp_vel, sp_yaw = self.setpoints(track)
        rows = np.full((t.size, 11), np.nan)
        rows[:, 0] = t
        rows[:, 5:8] = pos
        if sp_t.size:
            k = np.searchsorted(sp_t, t, side="right") - 1  # the setpoint in force at each sample
            ok = k >= 0
            rows[ok, 1:4] = sp_pos[k[ok]]
            rows[ok, 4] = sp_yaw[k[ok]]
        w_t, wind = self.winds(track)
        rows[:, 8:11] = _interp_rows(t, w_t, wind) if w_t.size else 0.0
        # a yaw setpoint the vehicle leaves free: its own heading (ATTITUDE), else 0
        heading = self.store.latest[track.slot, T.L_YAW]
        rows[np.isnan(rows[:, 4]), 4] = 0.0 if np.isnan(heading) else float(yaw_ned_to_enu_rad(heading))
        return rows

    # --- state -------------------------------------------------------------------------------------

    def armed(self, s: int) -> bool:
        bm = self.store.latest[s, T.L_BASE_MODE]
        return bool(not np.isnan(bm) and int(bm) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def vehicle_type(self, track: TrackRef) -> str:
        lt = self.store.latest[track.slot]
        return self.settings.type_map.resolve(track.sysid, lt[T.L_TYPE], lt[T.L_AUTOPILOT], lt[T.L_VENDOR], lt[T.L_PRODUCT])

    def link_state(self, s: int, now: float) -> LinkState:
        hb = self.store.latest[s, T.L_LAST_HB]
        if np.isnan(hb):
            return LinkState.NO_HEARTBEAT
        return LinkState.LIVE if now - hb < self.settings.stale_after_s else LinkState.STALE

    def link_state_counts(self, now: float, slots_in: list[int] | None = None) -> dict[LinkState, int]:
        """Tracked vehicles (those in ``slots_in``, default all) by link state, from their last
        HEARTBEAT times in one pass (cheap)."""
        if slots_in is None:
            slots_in = [t.slot for t in self._tracks.values()]
        slots = np.array(slots_in, dtype=np.int64)
        hb = self.store.latest[slots, T.L_LAST_HB]
        heard = ~np.isnan(hb)
        live = heard & (now - np.where(heard, hb, 0.0) < self.settings.stale_after_s)
        return {LinkState.LIVE: int(live.sum()), LinkState.STALE: int((heard & ~live).sum()), LinkState.NO_HEARTBEAT: int((~heard).sum())}

    def info(self, track: TrackRef, now: float) -> VehicleInfo:
        s = track.slot
        lt = self.store.latest[s]
        pos = self.positions(track)
        sp_t, sp_pos, sp_vel, sp_yaw = self.setpoints(track)
        w_t, wind = self.winds(track)
        mode = mode_name(lt[T.L_AUTOPILOT], lt[T.L_TYPE], lt[T.L_CUSTOM_MODE])
        landed_code = -1 if np.isnan(lt[T.L_LANDED]) else int(lt[T.L_LANDED])
        landed = LandedState(landed_code) if landed_code in LandedState._value2member_map_ else LandedState.UNDEFINED

        def tup(v: NDArray[np.float64]) -> tuple[float, float, float]:
            return (float(v[0]), float(v[1]), float(v[2]))

        hb = lt[T.L_LAST_HB]

        def opt(col: int) -> float | None:
            return None if np.isnan(lt[col]) else float(lt[col])

        return VehicleInfo(
            uid=track.uid,
            sysid=track.sysid,
            compid=track.compid,
            address=f"{track.address[0]}:{track.address[1]}",
            vehicle_type=self.vehicle_type(track),
            link_state=self.link_state(s, now),
            armed=self.armed(s),
            mode=mode,
            landed_state=landed,
            mav_type=None if np.isnan(lt[T.L_TYPE]) else int(lt[T.L_TYPE]),
            autopilot=None if np.isnan(lt[T.L_AUTOPILOT]) else int(lt[T.L_AUTOPILOT]),
            position_enu_m=tup(pos[1][-1]) if pos else None,
            velocity_enu_m_s=tup(pos[2][-1]) if pos else None,
            position_t_s=float(pos[0][-1]) if pos else None,
            setpoint_enu_m=tup(sp_pos[-1]) if sp_t.size else None,
            setpoint_velocity_enu_m_s=tup(sp_vel[-1]) if sp_t.size else None,
            setpoint_yaw_rad=float(sp_yaw[-1]) if sp_t.size and np.isfinite(sp_yaw[-1]) else None,
            wind_enu_m_s=tup(wind[-1]) if w_t.size else None,
            last_heartbeat_age_s=None if np.isnan(hb) else now - hb,
            data_age_s=now - lt[T.L_LAST_MSG],
            messages=int(lt[T.L_MESSAGES]),
            reboots=int(lt[T.L_REBOOTS]),
            out_of_order=int(lt[T.L_OUT_OF_ORDER]),
            position_source=pos[3] if pos else "none",
            position_reason=None if pos else self.position_problem(track),
            rejected=self.store.rejected_of(s),
            gps_h_acc_m=opt(T.L_H_ACC_M),
            gps_v_acc_m=opt(T.L_V_ACC_M),
            gps_vel_acc_m_s=opt(T.L_VEL_ACC_M_S),
            home_alt_amsl_m=None if np.isnan(lt[T.L_HOME_T]) else opt(T.L_HOME_ALT),
            system_status=None if np.isnan(lt[T.L_SYSTEM_STATUS]) else int(lt[T.L_SYSTEM_STATUS]),
        )

    def invalid_info(self, track: TrackRef, now: float, reason: str) -> VehicleInfo:
        """What is known of a vehicle whose state cannot be read, and why (no position)."""
        lt = self.store.latest[track.slot]

        def safe(fn: Callable[[], Any], default: Any) -> Any:
            try:
                return fn()
            except Exception:
                return default

        return VehicleInfo(
            uid=track.uid,
            sysid=track.sysid,
            compid=track.compid,
            address=f"{track.address[0]}:{track.address[1]}",
            vehicle_type=safe(lambda: self.vehicle_type(track), self.settings.type_map.default),
            link_state=safe(lambda: self.link_state(track.slot, now), LinkState.NO_HEARTBEAT),
            armed=safe(lambda: self.armed(track.slot), False),
            mode="unknown",
            landed_state=LandedState.UNDEFINED,
            mav_type=None,
            autopilot=None,
            position_enu_m=None,
            velocity_enu_m_s=None,
            position_t_s=None,
            setpoint_enu_m=None,
            setpoint_velocity_enu_m_s=None,
            setpoint_yaw_rad=None,
            wind_enu_m_s=None,
            last_heartbeat_age_s=safe(lambda: None if np.isnan(lt[T.L_LAST_HB]) else float(now - lt[T.L_LAST_HB]), None),
            data_age_s=safe(lambda: float(now - lt[T.L_LAST_MSG]), math.nan),
            messages=safe(lambda: int(lt[T.L_MESSAGES]), 0),
            reboots=safe(lambda: int(lt[T.L_REBOOTS]), 0),
            out_of_order=safe(lambda: int(lt[T.L_OUT_OF_ORDER]), 0),
            position_source="none",
            rejected=safe(lambda: self.store.rejected_of(track.slot), {}),
            invalid_reason=reason,
        )


def resample(uid: str, series: TrackSeries, duration_s: float, step_s: float) -> VehicleHistory:
    """The last ``duration_s`` of a series every ``step_s`` (linear for position and wind, the
    setpoint in force for setpoints), ending at its newest position sample."""
    t = series.t_s
    n = max(1, math.floor(min(duration_s, t[-1] - t[0]) / step_s + 1e-9) + 1)
    grid = t[-1] - step_s * np.arange(n)[::-1]
    out_pos = _interp_rows(grid, t, series.pos_enu_m)
    sp = np.full((n, 3), np.nan)
    spv = np.zeros((n, 3))
    yaw = np.full(n, np.nan)
    if series.sp_t_s.size:
        k = np.searchsorted(series.sp_t_s, grid, side="right") - 1
        ok = k >= 0
        sp[ok], spv[ok], yaw[ok] = series.sp_pos_enu_m[k[ok]], series.sp_vel_enu_m_s[k[ok]], series.sp_yaw_rad[k[ok]]
    w_t = series.wind_t_s
    wnd = _interp_rows(grid, w_t, series.wind_enu_m_s) if w_t.size else np.zeros((n, 3))
    return VehicleHistory(uid, grid, out_pos, sp, spv, yaw, wnd, bool(w_t.size))


def _frame_or_none(lat_deg: float, lon_deg: float, alt_m: float, geoid_undulation_m: float | None, source: str) -> GeoReference | None:
    try:
        return GeoReference(float(lat_deg), float(lon_deg), float(alt_m), geoid_undulation_m, source)
    except ValueError as err:
        log.warning("not a frame reference: %s", err)
        return None


def _interp_rows(t: NDArray[np.float64], tp: NDArray[np.float64], fp: NDArray[np.float64]) -> NDArray[np.float64]:
    """np.interp per column: (N,) times, samples (M,), (M, K) -> (N, K); held at the ends."""
    return np.column_stack([np.interp(t, tp, fp[:, k]) for k in range(fp.shape[1])])
