"""Per-vehicle state of the bridge: ring buffers filled by one compiled pass over decoded messages.

Ingest must keep up with 200,000 messages/s, so nothing here runs Python per message: the decoder
(:mod:`service.bridge.decode`) turns datagrams into a table, :func:`_apply` (numba) walks the table
once and writes every vehicle's rings and latest values. Everything is stored as the vehicle sent it
(NED, its local frame, degrees), plus the service-clock time of each sample; frame conversions to the
shared ENU frame happen when someone reads (:mod:`service.bridge.view`), which is rare next to
ingest.

Clock alignment: a sample's service time is its ``time_boot_ms`` (or ``time_usec``) plus the
vehicle's boot offset, the smallest ``t_received - t_boot`` seen (the least-delayed message), which
follows slow drift upwards. When ``t_boot`` goes back by more than :data:`REBOOT_BACKSTEP_S` the
vehicle rebooted: the offset is re-estimated and the reboot counted. A sample not newer than the
last one in its ring is out of order: dropped and counted.

Validation: every value a message carries into a track is checked in the same compiled pass before
anything of the vehicle changes (:func:`_reject_reason`, bounds in :class:`~service.bridge.config.Limits`):
finite, in range (WGS-84 degrees, not 0/0 as a position, altitudes AMSL in a band, local
coordinates within a box, speeds, accelerations and winds physically plausible; setpoints only on
the axes their type_mask uses), and a time stamp that does not claim the sample was sent more than
``Limits.time_ahead_max_s`` after it was received (a clock that jumped forward for good is accepted
as a reboot after :data:`AHEAD_RESYNC_S`). A rejected message changes nothing a reader sees (not even
the vehicle's last-message time or message count); it is counted per vehicle and per
:class:`RejectReason` in :attr:`TrackStore.rejected` and in the totals :attr:`TrackStore.rejected_total`.
"""

from __future__ import annotations

import enum
import math

import numba
import numpy as np
from numpy.typing import NDArray

from service.bridge.config import Limits
from service.bridge.decode import FIELDS, MAX_FIELDS, META_COMPID, META_MSGID, META_SOURCE, META_SYSID
from sim.frames import GEOID_UNDULATION_MAX_M

REBOOT_BACKSTEP_S = 2.0
OFFSET_RELAX = 0.01  # how fast the boot offset follows a clock that runs slow (per message)

# message ids
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN = 0, 1, 24, 30, 32, 33, 49
COMMAND_ACK, POSITION_TARGET_LOCAL_NED, AUTOPILOT_VERSION, WIND_COV, HOME_POSITION, EXTENDED_SYS_STATE = 77, 85, 148, 231, 242, 245
WIND = 168  # ArduPilot's (ardupilotmega dialect): direction the wind comes from, speed, vertical speed; no time stamp

# --- ring layouts (columns); t_s is the service clock --------------------------------------------
# The last column of every ring is the vehicle's own boot time of the sample (s): order is judged on it.
LP_T, LP_X, LP_Y, LP_Z, LP_VX, LP_VY, LP_VZ, LP_TB = range(8)  # LOCAL_POSITION_NED: m, m/s, NED local
N_LP = 8
# deg, m AMSL, m, m/s NED, deg; GP_FIX: 1 when taken while the vehicle's GPS said a 3-D fix, else 0
GP_T, GP_LAT, GP_LON, GP_ALT, GP_RELALT, GP_VX, GP_VY, GP_VZ, GP_HDG, GP_FIX, GP_TB = range(11)
N_GP = 11
SP_T, SP_X, SP_Y, SP_Z, SP_VX, SP_VY, SP_VZ, SP_AX, SP_AY, SP_AZ, SP_YAW, SP_YAWRATE, SP_MASK, SP_FRAME, SP_TB = range(15)
N_SP = 15
W_T, W_X, W_Y, W_Z, W_ALT, W_TB = range(6)  # WIND_COV or WIND: m/s NED, m AMSL (NaN from WIND); boot time (NaN from WIND)
N_W = 6
RING_POS = 512  # about 17 s of LOCAL_POSITION_NED at 30 Hz, 10 s of GLOBAL_POSITION_INT at 50 Hz
RING_SP = 256
RING_WIND = 256


class Ring(enum.IntEnum):
    """A vehicle's rings (:meth:`TrackStore.ring`), by what they hold; the value is its column of
    :attr:`TrackStore.heads` and :attr:`TrackStore.counts`."""

    LOCAL_POSITION = 0  # LOCAL_POSITION_NED, columns LP_*
    GLOBAL_POSITION = 1  # GLOBAL_POSITION_INT, columns GP_*
    SETPOINT = 2  # POSITION_TARGET_LOCAL_NED, columns SP_*
    WIND = 3  # WIND_COV or WIND, columns W_*


# --- latest values per vehicle (columns of `latest`) ------------------------------------------------
(
    L_FIRST_SEEN,
    L_LAST_MSG,
    L_LAST_HB,
    L_TYPE,
    L_AUTOPILOT,
    L_BASE_MODE,
    L_CUSTOM_MODE,
    L_SYSTEM_STATUS,
    L_OFFSET,  # service time - boot time, s (NaN: none yet)
    L_LAST_BOOT,  # the newest boot time seen, s
    L_REBOOTS,
    L_OUT_OF_ORDER,
    L_MESSAGES,
    L_HOME_T,  # NaN: no HOME_POSITION yet
    L_HOME_LAT,
    L_HOME_LON,
    L_HOME_ALT,
    L_HOME_X,
    L_HOME_Y,
    L_HOME_Z,
    L_LANDED,
    L_ATT_T,
    L_ROLL,
    L_PITCH,
    L_YAW,
    L_VENDOR,
    L_PRODUCT,
    L_BATTERY_V,
    L_BATTERY_PCT,
    L_SENSORS_HEALTH,
    L_ATT_TB,  # ATTITUDE's boot time, s: attitudes are kept in order as the rings are
    L_AHEAD_SINCE,  # receive time of the first of the current run of samples rejected for a time ahead (NaN: none)
    L_FIX_TYPE,  # GPS_RAW_INT's latest fix_type (GPS_FIX_TYPE; NaN: none heard)
    L_FIX_SINCE,  # receive time since which every GPS_RAW_INT said a 3-D fix or better (NaN: no fix now)
    L_GPO_T,  # receive time of GPS_GLOBAL_ORIGIN (NaN: none since boot); the local NED frame's own origin
    L_GPO_LAT,
    L_GPO_LON,
    L_GPO_ALT,  # m AMSL
    L_GEOID_M,  # GPS_RAW_INT's alt_ellipsoid - alt under a 3-D fix: the receiver's geoid undulation, m (NaN: not sent)
    L_H_ACC_M,  # GPS_RAW_INT's h_acc, v_acc (m), vel_acc (m/s): the receiver's 1-sigma accuracies (NaN: not sent)
    L_V_ACC_M,
    L_VEL_ACC_M_S,
) = range(42)
N_LATEST = 42
GEOID_MAX_M = GEOID_UNDULATION_MAX_M  # a larger alt_ellipsoid - alt is not a geoid undulation
GPS_FIX_3D = 3  # GPS_FIX_TYPE_3D_FIX: from here on (DGPS, RTK, ...) a position can anchor a frame


class RejectReason(enum.Enum):
    """Why a decoded message was not applied. The first four are judged per message in
    :func:`_apply` and counted per vehicle; the others are judged by the bridge before a message has a
    vehicle (totals only)."""

    NON_FINITE = "non_finite"  # a NaN or infinity in a value used
    OUT_OF_RANGE = "out_of_range"  # outside Limits or the field's defined range
    ZERO_POSITION = "zero_position"  # lat = lon = 0 (GLOBAL_POSITION_INT, HOME_POSITION): no fix
    TIME = "time"  # a time stamp ahead of the receive time by more than Limits.time_ahead_max_s
    BAD_SYSID = "bad_sysid"  # sender system id 0 (the broadcast id)
    RATE_LIMITED = "rate_limited"  # its source address was over its message rate
    VEHICLE_REFUSED = "vehicle_refused"  # from a new vehicle refused because the bridge or its source was full


REJECT_REASONS: tuple[RejectReason, ...] = tuple(RejectReason)
R_NON_FINITE, R_OUT_OF_RANGE, R_ZERO_POSITION, R_TIME, R_BAD_SYSID, R_RATE_LIMITED, R_VEHICLE_REFUSED = range(len(REJECT_REASONS))
N_REJECT = len(REJECT_REASONS)
N_VEHICLE_REJECT = 4  # the reasons judged per vehicle (the first N_VEHICLE_REJECT)
R_OK = -1

# Documented constants of the checks that are not settings (see Limits for those that are).
ACCEL_MAX_M_S2 = 100.0  # setpoint acceleration / force feed-forward, about 10 g
ANGLE_MAX_RAD = 2.0 * math.pi + 0.01  # attitude and yaw setpoints: [-pi, pi] or [0, 2 pi], either convention
YAW_RATE_MAX_RAD_S = 20.0
WIND_DIRECTION_MAX_DEG = 360.0  # WIND.direction, either sign
AHEAD_RESYNC_S = 3.0  # samples ahead of their receive time for this long: the clock jumped; re-aligned as after a reboot
HDG_UNKNOWN = 65535.0  # GLOBAL_POSITION_INT.hdg
HDG_MAX_CDEG = 36000.0


LIM_ALT_MIN, LIM_ALT_MAX, LIM_LOCAL_XY, LIM_LOCAL_Z, LIM_SPEED, LIM_WIND, LIM_AHEAD = range(7)  # columns of limits_array


def limits_array(limits: Limits) -> NDArray[np.float64]:
    """The kernel's view of the limits: columns LIM_*."""
    lim = limits
    return np.array([lim.alt_min_m, lim.alt_max_m, lim.local_max_m, lim.alt_max_m - lim.alt_min_m, lim.speed_max_m_s, lim.wind_max_m_s, lim.time_ahead_max_s])


def _cols(msgid: int, names: tuple[str, ...]) -> NDArray[np.int64]:
    index = {name: k for k, name in enumerate(FIELDS[msgid])}
    return np.array([index[n] for n in names], dtype=np.int64)


# Where each field we use sits in DecodedBatch.values, from the decoder's own FIELDS.
C_HB = _cols(HEARTBEAT, ("type", "autopilot", "base_mode", "custom_mode", "system_status"))
C_SYS = _cols(SYS_STATUS, ("voltage_battery", "battery_remaining", "onboard_control_sensors_health"))
C_ATT = _cols(ATTITUDE, ("time_boot_ms", "roll", "pitch", "yaw"))
C_LP = _cols(LOCAL_POSITION_NED, ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"))
C_GP = _cols(GLOBAL_POSITION_INT, ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"))
C_SP = _cols(
    POSITION_TARGET_LOCAL_NED, ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate", "type_mask", "coordinate_frame")
)
C_W = _cols(WIND_COV, ("time_usec", "wind_x", "wind_y", "wind_z", "wind_alt"))
C_HOME = _cols(HOME_POSITION, ("latitude", "longitude", "altitude", "x", "y", "z"))
C_GPS = _cols(GPS_RAW_INT, ("fix_type", "alt", "alt_ellipsoid", "h_acc", "v_acc", "vel_acc"))
C_GPO = _cols(GPS_GLOBAL_ORIGIN, ("latitude", "longitude", "altitude"))
C_AV = _cols(AUTOPILOT_VERSION, ("vendor_id", "product_id"))
C_ESS = _cols(EXTENDED_SYS_STATE, ("landed_state",))
C_WIND = _cols(WIND, ("direction", "speed", "speed_z"))

# counters of _apply
A_APPLIED, A_OUT_OF_ORDER, A_REBOOTS, A_IGNORED = range(4)
N_APPLY_COUNTERS = 4
assert MAX_FIELDS >= 14


@numba.njit(cache=True, inline="always")
def _service_time(latest: NDArray[np.float64], s: int, t_boot: float, t_recv: float, counters: NDArray[np.int64]) -> float:
    """Map a boot time to the service clock, updating the vehicle's offset (see the module doc)."""
    cand = t_recv - t_boot
    off = latest[s, L_OFFSET]
    if np.isnan(off) or t_boot < latest[s, L_LAST_BOOT] - REBOOT_BACKSTEP_S:
        if not np.isnan(off):
            latest[s, L_REBOOTS] += 1.0
            counters[A_REBOOTS] += 1
        off = cand
        latest[s, L_LAST_BOOT] = t_boot
    elif cand < off:
        off = cand
    else:
        off += OFFSET_RELAX * (cand - off)
    latest[s, L_OFFSET] = off
    latest[s, L_LAST_BOOT] = max(latest[s, L_LAST_BOOT], t_boot)
    return t_boot + off


@numba.njit(cache=True, inline="always")
def _ring_put(
    ring: NDArray[np.float64],
    head: NDArray[np.int64],
    count: NDArray[np.int64],
    latest: NDArray[np.float64],
    s: int,
    t_boot: float,
    t_recv: float,
    counters: NDArray[np.int64],
) -> int:
    """Append a sample of boot time t_boot to vehicle s's ring: writes its service time (column 0)
    and boot time (last column) and returns the row, or -1 (counted) if it is not newer than the
    ring's last sample. Service times are kept strictly increasing (an offset that improved must
    not reorder samples)."""
    t = _service_time(latest, s, t_boot, t_recv, counters)
    n = ring.shape[1]
    c = ring.shape[2]
    if count[s] > 0:
        last = (head[s] - 1) % n
        if t_boot <= ring[s, last, c - 1] and t_boot >= ring[s, last, c - 1] - REBOOT_BACKSTEP_S:
            latest[s, L_OUT_OF_ORDER] += 1.0
            counters[A_OUT_OF_ORDER] += 1
            return -1
        if t <= ring[s, last, 0]:
            t = ring[s, last, 0] + 1e-6
    return _ring_append(ring, head, count, s, t, t_boot)


@numba.njit(cache=True, inline="always")
def _ring_put_received(
    ring: NDArray[np.float64],
    head: NDArray[np.int64],
    count: NDArray[np.int64],
    latest: NDArray[np.float64],
    s: int,
    t_recv: float,
    counters: NDArray[np.int64],
) -> int:
    """Append a sample without a time stamp of its own (WIND) at its receive time; its boot time is
    NaN. Returns the row, or -1 (counted) if it is not newer than the ring's last sample."""
    if count[s] > 0 and t_recv <= ring[s, (head[s] - 1) % ring.shape[1], 0]:
        latest[s, L_OUT_OF_ORDER] += 1.0
        counters[A_OUT_OF_ORDER] += 1
        return -1
    return _ring_append(ring, head, count, s, t_recv, np.nan)


@numba.njit(cache=True, inline="always")
def _ring_append(ring: NDArray[np.float64], head: NDArray[np.int64], count: NDArray[np.int64], s: int, t: float, t_boot: float) -> int:
    """Write a new row to vehicle s's ring (the oldest goes once it is full): service time t in
    column 0, boot time in the last column. Returns the row."""
    n = ring.shape[1]
    k = head[s]
    head[s] = (k + 1) % n
    if count[s] < n:
        count[s] += 1
    ring[s, k, 0] = t
    ring[s, k, ring.shape[2] - 1] = t_boot
    return k


@numba.njit(cache=True, inline="always")
def _finite3(a: float, b: float, c: float) -> bool:
    return np.isfinite(a) and np.isfinite(b) and np.isfinite(c)


@numba.njit(cache=True, inline="always")
def _in_band(x: float, lo: float, hi: float) -> bool:
    return lo <= x <= hi  # False for NaN


@numba.njit(cache=True, inline="always")
def _check_geodetic(lat_e7: float, lon_e7: float, alt_m: float, lim: NDArray[np.float64]) -> int:
    """GLOBAL_POSITION_INT's and HOME_POSITION's point (integers on the wire: always finite)."""
    if lat_e7 == 0.0 and lon_e7 == 0.0:
        return R_ZERO_POSITION
    if not (abs(lat_e7) <= 90e7 and abs(lon_e7) <= 180e7 and _in_band(alt_m, lim[LIM_ALT_MIN], lim[LIM_ALT_MAX])):
        return R_OUT_OF_RANGE
    return R_OK


@numba.njit(cache=True, inline="always")
def _check_local(x: float, y: float, z: float, lim: NDArray[np.float64]) -> int:
    if not _finite3(x, y, z):
        return R_NON_FINITE
    if not (abs(x) <= lim[LIM_LOCAL_XY] and abs(y) <= lim[LIM_LOCAL_XY] and abs(z) <= lim[LIM_LOCAL_Z]):
        return R_OUT_OF_RANGE
    return R_OK


@numba.njit(cache=True, inline="always")
def _check_vector(x: float, y: float, z: float, limit: float) -> int:
    if not _finite3(x, y, z):
        return R_NON_FINITE
    if not x * x + y * y + z * z <= limit * limit:
        return R_OUT_OF_RANGE
    return R_OK


@numba.njit(cache=True)
def _check_setpoint(v: NDArray[np.float64], lim: NDArray[np.float64]) -> int:  # noqa: PLR0911 - a reason code per check
    """POSITION_TARGET_LOCAL_NED: only what its type_mask uses (ignored axes may be NaN, MAVLink's
    convention); the used velocity and acceleration components together within their bounds."""
    mask = np.int64(v[C_SP[12]])
    sq = 0.0
    for axis in range(3):
        if mask & (1 << axis) == 0:
            x = v[C_SP[1 + axis]]
            if not np.isfinite(x):
                return R_NON_FINITE
            if not abs(x) <= (lim[LIM_LOCAL_Z] if axis == 2 else lim[LIM_LOCAL_XY]):
                return R_OUT_OF_RANGE
    for axis in range(3):
        if mask & (8 << axis) == 0:
            x = v[C_SP[4 + axis]]
            if not np.isfinite(x):
                return R_NON_FINITE
            sq += x * x
    if not sq <= lim[LIM_SPEED] * lim[LIM_SPEED]:
        return R_OUT_OF_RANGE
    sq = 0.0
    for axis in range(3):
        if mask & (64 << axis) == 0:
            x = v[C_SP[7 + axis]]
            if not np.isfinite(x):
                return R_NON_FINITE
            sq += x * x
    if not sq <= ACCEL_MAX_M_S2 * ACCEL_MAX_M_S2:
        return R_OUT_OF_RANGE
    if mask & 1024 == 0:
        if not np.isfinite(v[C_SP[10]]):
            return R_NON_FINITE
        if not abs(v[C_SP[10]]) <= ANGLE_MAX_RAD:
            return R_OUT_OF_RANGE
    if mask & 2048 == 0:
        if not np.isfinite(v[C_SP[11]]):
            return R_NON_FINITE
        if not abs(v[C_SP[11]]) <= YAW_RATE_MAX_RAD_S:
            return R_OUT_OF_RANGE
    return R_OK


@numba.njit(cache=True, inline="always")
def _reject_reason(msgid: int, v: NDArray[np.float64], lim: NDArray[np.float64]) -> int:  # noqa: PLR0911 - a reason code per check
    """R_OK, or why the values of a message must not reach its vehicle's track (see the module doc).
    Integers on the wire are finite; only their ranges are checked."""
    if msgid == LOCAL_POSITION_NED:
        r = _check_local(v[C_LP[1]], v[C_LP[2]], v[C_LP[3]], lim)
        return r if r != R_OK else _check_vector(v[C_LP[4]], v[C_LP[5]], v[C_LP[6]], lim[LIM_SPEED])
    if msgid == GLOBAL_POSITION_INT:
        r = _check_geodetic(v[C_GP[1]], v[C_GP[2]], v[C_GP[3]] * 1e-3, lim)
        if r != R_OK:
            return r
        if not abs(v[C_GP[4]] * 1e-3) <= lim[LIM_LOCAL_Z]:
            return R_OUT_OF_RANGE
        if not (v[C_GP[8]] <= HDG_MAX_CDEG or v[C_GP[8]] == HDG_UNKNOWN):
            return R_OUT_OF_RANGE
        return _check_vector(v[C_GP[5]] * 1e-2, v[C_GP[6]] * 1e-2, v[C_GP[7]] * 1e-2, lim[LIM_SPEED])
    if msgid == POSITION_TARGET_LOCAL_NED:
        return _check_setpoint(v, lim)
    if msgid == WIND_COV:
        wx, wy, wz, alt = v[C_W[1]], v[C_W[2]], v[C_W[3]], v[C_W[4]]
        if not _finite3(wx, wy, wz) or np.isinf(alt):
            return R_NON_FINITE
        if not (wx * wx + wy * wy <= lim[LIM_WIND] * lim[LIM_WIND] and abs(wz) <= lim[LIM_WIND]):
            return R_OUT_OF_RANGE
        if not (np.isnan(alt) or _in_band(alt, lim[LIM_ALT_MIN], lim[LIM_ALT_MAX])):  # NaN: unknown (PX4 sends it so)
            return R_OUT_OF_RANGE
        return R_OK
    if msgid == WIND:
        d, speed, down = v[C_WIND[0]], v[C_WIND[1]], v[C_WIND[2]]
        if not _finite3(d, speed, down):
            return R_NON_FINITE
        if not (abs(d) <= WIND_DIRECTION_MAX_DEG and 0.0 <= speed <= lim[LIM_WIND] and abs(down) <= lim[LIM_WIND]):
            return R_OUT_OF_RANGE
        return R_OK
    if msgid == ATTITUDE:
        roll, pitch, yaw = v[C_ATT[1]], v[C_ATT[2]], v[C_ATT[3]]
        if not _finite3(roll, pitch, yaw):
            return R_NON_FINITE
        if not (abs(roll) <= ANGLE_MAX_RAD and abs(pitch) <= ANGLE_MAX_RAD and abs(yaw) <= ANGLE_MAX_RAD):
            return R_OUT_OF_RANGE
        return R_OK
    if msgid == HOME_POSITION:
        r = _check_geodetic(v[C_HOME[0]], v[C_HOME[1]], v[C_HOME[2]] * 1e-3, lim)
        return r if r != R_OK else _check_local(v[C_HOME[3]], v[C_HOME[4]], v[C_HOME[5]], lim)
    if msgid == GPS_GLOBAL_ORIGIN:
        return _check_geodetic(v[C_GPO[0]], v[C_GPO[1]], v[C_GPO[2]] * 1e-3, lim)
    if msgid == SYS_STATUS:
        if not -1.0 <= v[C_SYS[1]] <= 100.0:  # battery_remaining: -1 unknown, else percent
            return R_OUT_OF_RANGE
        return R_OK
    return R_OK  # HEARTBEAT, EXTENDED_SYS_STATE, AUTOPILOT_VERSION, COMMAND_ACK: integers used as they are


@numba.njit(cache=True)
def _reject_reasons(meta: NDArray[np.int64], values: NDArray[np.float64], lim: NDArray[np.float64]) -> NDArray[np.int64]:  # pragma: no cover - compiled
    out = np.empty(meta.shape[0], dtype=np.int64)
    for j in range(meta.shape[0]):
        out[j] = _reject_reason(meta[j, META_MSGID], values[j], lim)
    return out


@numba.njit(cache=True, inline="always")
def _boot_time_s(msgid: int, v: NDArray[np.float64]) -> float:
    """A message's own time stamp (the vehicle's boot clock), s; NaN for messages without one."""
    if msgid == LOCAL_POSITION_NED:
        return v[C_LP[0]] * 1e-3
    if msgid == GLOBAL_POSITION_INT:
        return v[C_GP[0]] * 1e-3
    if msgid == POSITION_TARGET_LOCAL_NED:
        return v[C_SP[0]] * 1e-3
    if msgid == ATTITUDE:
        return v[C_ATT[0]] * 1e-3
    if msgid == WIND_COV:
        return v[C_W[0]] * 1e-6
    return np.nan


@numba.njit(cache=True, inline="always")
def _time_ok(latest: NDArray[np.float64], s: int, t_boot: float, t_recv: float, lim: NDArray[np.float64], counters: NDArray[np.int64]) -> bool:
    """False when the sample would be placed more than LIM_AHEAD after it was received: a time stamp
    from the future, which would pull the vehicle's clock offset with it. Samples that stay ahead for
    AHEAD_RESYNC_S mean the vehicle's clock jumped: the offset is re-estimated (counted as a reboot)."""
    off = latest[s, L_OFFSET]
    if np.isnan(off) or t_boot + off - t_recv <= lim[LIM_AHEAD]:
        latest[s, L_AHEAD_SINCE] = np.nan
        return True
    since = latest[s, L_AHEAD_SINCE]
    if np.isnan(since) or t_recv < since:
        latest[s, L_AHEAD_SINCE] = t_recv
        return False
    if t_recv - since < AHEAD_RESYNC_S:
        return False
    latest[s, L_AHEAD_SINCE] = np.nan
    latest[s, L_OFFSET] = np.nan  # _service_time starts afresh
    latest[s, L_REBOOTS] += 1.0
    counters[A_REBOOTS] += 1
    return True


@numba.njit(cache=True, inline="always")
def _keep_last_row(ring: NDArray[np.float64], head: NDArray[np.int64], count: NDArray[np.int64], s: int, keep: bool) -> None:
    """Empty vehicle s's ring, or with ``keep`` leave only its newest row (as row 0)."""
    if keep and count[s] > 0:
        ring[s, 0] = ring[s, (head[s] - 1) % ring.shape[1]]
        head[s], count[s] = 1, 1
    else:
        head[s], count[s] = 0, 0


@numba.njit(cache=True)
def _restart_local_frame(latest, lp, lp_head, lp_count, sp, sp_head, sp_count, s, msgid):  # pragma: no cover - compiled
    """Vehicle s rebooted (its boot clock went back, or jumped ahead for good): its local NED frame
    starts anew where it is now, so the samples in the old one and the points that placed it (home,
    origin) no longer hold. What the vehicle sent after the reboot (the message that showed it) is
    kept; global positions (WGS-84) stay valid across a reboot and are kept."""
    _keep_last_row(lp, lp_head, lp_count, s, msgid == LOCAL_POSITION_NED)
    _keep_last_row(sp, sp_head, sp_count, s, msgid == POSITION_TARGET_LOCAL_NED)
    latest[s, L_HOME_T] = np.nan
    latest[s, L_GPO_T] = np.nan
    latest[s, L_FIX_SINCE] = np.nan  # until its GPS says again
    if msgid == GPS_RAW_INT and latest[s, L_FIX_TYPE] >= GPS_FIX_3D:
        latest[s, L_FIX_SINCE] = latest[s, L_LAST_MSG]


@numba.njit(cache=True, nogil=True)  # other receivers read their sockets meanwhile
def _apply(
    meta,
    values,
    slots,
    t_recv,
    latest,
    lp,
    lp_head,
    lp_count,
    gp,
    gp_head,
    gp_count,
    sp,
    sp_head,
    sp_count,
    wd,
    wd_head,
    wd_count,
    counters,
    lim,
    rejected,
    rejected_total,
):  # pragma: no cover - compiled
    n = meta.shape[0]
    for j in range(n):
        s = slots[j]
        if s < 0:
            counters[A_IGNORED] += 1
            continue
        msgid = meta[j, META_MSGID]
        v = values[j]
        tr = t_recv[j]
        # validation first: a rejected message changes nothing of the vehicle but its rejection counts
        r = _reject_reason(msgid, v, lim)
        tb = _boot_time_s(msgid, v)
        if r == R_OK and not np.isnan(tb) and not _time_ok(latest, s, tb, tr, lim, counters):
            r = R_TIME
        if r != R_OK:
            rejected[s, r] += 1
            rejected_total[r] += 1
            continue
        latest[s, L_LAST_MSG] = tr
        latest[s, L_MESSAGES] += 1.0
        counters[A_APPLIED] += 1
        # a reboot this message shows (its boot time went back) restarts the local frame, below; a clock
        # that jumped ahead for good (_time_ok) is realigned but keeps it: the estimator did not restart
        reboots = latest[s, L_REBOOTS]
        if msgid == HEARTBEAT:
            latest[s, L_LAST_HB] = tr
            for k in range(5):
                latest[s, L_TYPE + k] = v[C_HB[k]]
        elif msgid == LOCAL_POSITION_NED:
            k = _ring_put(lp, lp_head, lp_count, latest, s, tb, tr, counters)
            if k < 0:
                continue
            for c in range(1, 7):
                lp[s, k, c] = v[C_LP[c]]
        elif msgid == GLOBAL_POSITION_INT:
            k = _ring_put(gp, gp_head, gp_count, latest, s, tb, tr, counters)
            if k < 0:
                continue
            gp[s, k, GP_LAT] = v[C_GP[1]] * 1e-7
            gp[s, k, GP_LON] = v[C_GP[2]] * 1e-7
            gp[s, k, GP_ALT] = v[C_GP[3]] * 1e-3
            gp[s, k, GP_RELALT] = v[C_GP[4]] * 1e-3
            gp[s, k, GP_VX] = v[C_GP[5]] * 1e-2
            gp[s, k, GP_VY] = v[C_GP[6]] * 1e-2
            gp[s, k, GP_VZ] = v[C_GP[7]] * 1e-2
            gp[s, k, GP_HDG] = v[C_GP[8]] * 1e-2 if v[C_GP[8]] != HDG_UNKNOWN else np.nan
            gp[s, k, GP_FIX] = 0.0 if np.isnan(latest[s, L_FIX_SINCE]) else 1.0
        elif msgid == POSITION_TARGET_LOCAL_NED:
            k = _ring_put(sp, sp_head, sp_count, latest, s, tb, tr, counters)
            if k < 0:
                continue
            for c in range(1, 14):
                sp[s, k, c] = v[C_SP[c]]
        elif msgid == WIND_COV:
            k = _ring_put(wd, wd_head, wd_count, latest, s, tb, tr, counters)
            if k < 0:
                continue
            for c in range(1, 5):
                wd[s, k, c] = v[C_W[c]]
        elif msgid == WIND:
            k = _ring_put_received(wd, wd_head, wd_count, latest, s, tr, counters)
            if k < 0:
                continue
            # ArduPilot sends atan2(-wind_e, -wind_n) in degrees (where the wind comes from), the 3-D
            # speed and the down component: back to the NED velocity of the air
            down = v[C_WIND[2]]
            horiz = np.sqrt(max(v[C_WIND[1]] * v[C_WIND[1]] - down * down, 0.0))
            d = np.deg2rad(v[C_WIND[0]])
            wd[s, k, W_X] = -horiz * np.cos(d)
            wd[s, k, W_Y] = -horiz * np.sin(d)
            wd[s, k, W_Z] = down
            wd[s, k, W_ALT] = np.nan
        elif msgid == ATTITUDE:
            last = latest[s, L_ATT_TB]
            if tb <= last and tb >= last - REBOOT_BACKSTEP_S:  # as the rings judge order
                latest[s, L_OUT_OF_ORDER] += 1.0
                counters[A_OUT_OF_ORDER] += 1
                continue
            latest[s, L_ATT_TB] = tb
            latest[s, L_ATT_T] = _service_time(latest, s, tb, tr, counters)
            latest[s, L_ROLL] = v[C_ATT[1]]
            latest[s, L_PITCH] = v[C_ATT[2]]
            latest[s, L_YAW] = v[C_ATT[3]]
        elif msgid == HOME_POSITION:
            latest[s, L_HOME_T] = tr
            latest[s, L_HOME_LAT] = v[C_HOME[0]] * 1e-7
            latest[s, L_HOME_LON] = v[C_HOME[1]] * 1e-7
            latest[s, L_HOME_ALT] = v[C_HOME[2]] * 1e-3
            latest[s, L_HOME_X] = v[C_HOME[3]]
            latest[s, L_HOME_Y] = v[C_HOME[4]]
            latest[s, L_HOME_Z] = v[C_HOME[5]]
        elif msgid == EXTENDED_SYS_STATE:
            latest[s, L_LANDED] = v[C_ESS[0]]
        elif msgid == SYS_STATUS:
            latest[s, L_BATTERY_V] = v[C_SYS[0]] * 1e-3 if v[C_SYS[0]] != 65535.0 else np.nan
            latest[s, L_BATTERY_PCT] = v[C_SYS[1]] if v[C_SYS[1]] >= 0 else np.nan
            latest[s, L_SENSORS_HEALTH] = v[C_SYS[2]]
        elif msgid == AUTOPILOT_VERSION:
            latest[s, L_VENDOR] = v[C_AV[0]]
            latest[s, L_PRODUCT] = v[C_AV[1]]
        elif msgid == GPS_RAW_INT:
            fix = v[C_GPS[0]]
            latest[s, L_FIX_TYPE] = fix
            if fix < GPS_FIX_3D:
                latest[s, L_FIX_SINCE] = np.nan
            elif np.isnan(latest[s, L_FIX_SINCE]):
                latest[s, L_FIX_SINCE] = tr
            # The MAVLink 2 extensions: 0 is what a sender without them (or a truncated payload) gives.
            alt_ell = v[C_GPS[2]]
            geoid_m = (alt_ell - v[C_GPS[1]]) * 1e-3
            latest[s, L_GEOID_M] = geoid_m if fix >= GPS_FIX_3D and alt_ell != 0.0 and abs(geoid_m) <= GEOID_MAX_M else np.nan
            latest[s, L_H_ACC_M] = v[C_GPS[3]] * 1e-3 if v[C_GPS[3]] > 0.0 else np.nan
            latest[s, L_V_ACC_M] = v[C_GPS[4]] * 1e-3 if v[C_GPS[4]] > 0.0 else np.nan
            latest[s, L_VEL_ACC_M_S] = v[C_GPS[5]] * 1e-3 if v[C_GPS[5]] > 0.0 else np.nan
        elif msgid == GPS_GLOBAL_ORIGIN:
            latest[s, L_GPO_T] = tr
            latest[s, L_GPO_LAT] = v[C_GPO[0]] * 1e-7
            latest[s, L_GPO_LON] = v[C_GPO[1]] * 1e-7
            latest[s, L_GPO_ALT] = v[C_GPO[2]] * 1e-3
        if latest[s, L_REBOOTS] > reboots:
            _restart_local_frame(latest, lp, lp_head, lp_count, sp, sp_head, sp_count, s, msgid)


@numba.njit(cache=True)
def charge_tokens(
    key_source: NDArray[np.int64],
    per_key: NDArray[np.int64],
    tokens: NDArray[np.float64],
    tokens_t: NDArray[np.float64],
    now_s: float,
    rate: float,
    burst: float,
    allowed: NDArray[np.int64],
) -> bool:  # pragma: no cover - compiled
    """Token buckets per source: top up each source present (``key_source``, sorted, one entry per
    vehicle key with ``per_key`` messages) at ``rate`` up to ``burst`` since its last top-up, and
    charge its messages. Returns True if some source is over its budget; then ``allowed[source]``
    holds how many of its messages may pass (its bucket is emptied to the fraction left)."""
    n = key_source.size
    over = False
    i = 0
    while i < n:
        src = key_source[i]
        wanted = 0
        j = i
        while j < n and key_source[j] == src:
            wanted += per_key[j]
            j += 1
        elapsed = max(now_s - tokens_t[src], 0.0)  # a new source (-inf): a full bucket
        budget = min(tokens[src] + rate * elapsed, burst)
        tokens_t[src] = max(tokens_t[src], now_s)
        if wanted <= budget:
            tokens[src] = budget - wanted
            allowed[src] = wanted
        else:
            allowed[src] = np.int64(np.floor(budget))
            tokens[src] = budget - allowed[src]
            over = True
        i = j
    return over


def vehicle_keys(meta: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) one int per (source, sysid, compid): source << 16 | sysid << 8 | compid."""
    return (meta[:, META_SOURCE] << 16) | (meta[:, META_SYSID] << 8) | meta[:, META_COMPID]


class TrackStore:
    """The arrays of every tracked vehicle, indexed by slot. Grows by doubling; the bridge keeps the
    slots in use dense (:meth:`move`) and gives memory back with :meth:`resize` once vehicles are
    dropped. Not thread-safe: the bridge holds its lock around every call."""

    def __init__(self, capacity: int = 64, limits: Limits | None = None) -> None:
        self.capacity = 0
        self.limits = limits or Limits()
        self._lim = limits_array(self.limits)
        self.latest = np.empty((0, N_LATEST))
        self.lp = np.empty((0, RING_POS, N_LP))
        self.gp = np.empty((0, RING_POS, N_GP))
        self.sp = np.empty((0, RING_SP, N_SP))
        self.wd = np.empty((0, RING_WIND, N_W))
        self.heads = np.empty((0, len(Ring)), dtype=np.int64)  # per Ring
        self.counts = np.empty((0, len(Ring)), dtype=np.int64)
        self.rejected = np.empty((0, N_REJECT), dtype=np.int64)  # per vehicle and RejectReason
        self.rejected_logged = np.empty((0, N_REJECT), dtype=np.int64)  # what the bridge's log has reported of them
        self.counters = np.zeros(N_APPLY_COUNTERS, dtype=np.int64)
        self.rejected_total = np.zeros(N_REJECT, dtype=np.int64)  # over the store's life, every RejectReason
        self.resize(capacity)

    def _per_slot(self) -> tuple[str, ...]:
        return ("latest", "lp", "gp", "sp", "wd", "heads", "counts", "rejected", "rejected_logged")

    def resize(self, capacity: int) -> None:
        """Reallocate every per-slot array for ``capacity`` slots, keeping the first ones (the old
        arrays are freed: numpy's large blocks go back to the system)."""
        keep = min(self.capacity, capacity)
        for name in self._per_slot():
            a = getattr(self, name)
            fill = np.nan if a.dtype == np.float64 else 0
            out = np.full((capacity, *a.shape[1:]), fill, dtype=a.dtype)
            out[:keep] = a[:keep]
            setattr(self, name, out)
        self.capacity = capacity

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in self._per_slot())

    def reset_slot(self, s: int, now_s: float) -> None:
        """Prepare slot s for a new vehicle."""
        if s >= self.capacity:
            self.resize(max(2 * self.capacity, s + 1))
        self.latest[s] = np.nan
        for c in (L_REBOOTS, L_OUT_OF_ORDER, L_MESSAGES):
            self.latest[s, c] = 0.0
        self.latest[s, L_FIRST_SEEN] = now_s
        self.latest[s, L_LAST_MSG] = now_s
        self.heads[s] = 0
        self.counts[s] = 0
        self.rejected[s] = 0
        self.rejected_logged[s] = 0

    def move(self, src: int, dst: int) -> None:
        """Copy vehicle ``src``'s state into slot ``dst`` (whose vehicle is gone); ``src`` is then free."""
        for name in self._per_slot():
            a = getattr(self, name)
            a[dst] = a[src]

    def apply(self, meta: NDArray[np.int64], values: NDArray[np.float64], slots: NDArray[np.int64], t_recv: NDArray[np.float64]) -> None:
        """Validate and write decoded messages (rows of meta/values) into the slots given per row (-1: skip)."""
        if meta.shape[0] == 0:
            return
        h, c = self.heads, self.counts
        lp_h, gp_h, sp_h, wd_h = (np.ascontiguousarray(h[:, r]) for r in Ring)
        lp_c, gp_c, sp_c, wd_c = (np.ascontiguousarray(c[:, r]) for r in Ring)
        _apply(
            meta,
            values,
            slots,
            t_recv,
            self.latest,
            self.lp,
            lp_h,
            lp_c,
            self.gp,
            gp_h,
            gp_c,
            self.sp,
            sp_h,
            sp_c,
            self.wd,
            wd_h,
            wd_c,
            self.counters,
            self._lim,
            self.rejected,
            self.rejected_total,
        )
        h[:, 0], h[:, 1], h[:, 2], h[:, 3] = lp_h, gp_h, sp_h, wd_h
        c[:, 0], c[:, 1], c[:, 2], c[:, 3] = lp_c, gp_c, sp_c, wd_c

    def value_checks(self, meta: NDArray[np.int64], values: NDArray[np.float64]) -> NDArray[np.int64]:
        """Each message's reason to be refused on its values alone (R_OK: none), as :meth:`apply` judges them."""
        if meta.shape[0] == 0:
            return np.empty(0, dtype=np.int64)
        return _reject_reasons(meta, values, self._lim)

    def rejected_of(self, s: int) -> dict[str, int]:
        """Vehicle s's rejected messages by reason (only the reasons that occurred)."""
        return {REJECT_REASONS[r].value: int(n) for r, n in enumerate(self.rejected[s].tolist()) if n}

    def ring(self, s: int, which: Ring) -> NDArray[np.float64]:
        """A copy of vehicle s's ring ``which``, oldest first."""
        arr = (self.lp, self.gp, self.sp, self.wd)[which][s]
        n, head = int(self.counts[s, which]), int(self.heads[s, which])
        size = arr.shape[0]
        if n < size:
            return arr[:n].copy()
        return np.concatenate([arr[head:], arr[:head]])
