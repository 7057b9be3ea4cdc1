"""Per-vehicle state of the bridge: ring buffers filled by one compiled pass over decoded messages.

Ingest must keep up with 200,000 messages/s, so nothing here runs Python per message: the decoder
(:mod:`service.bridge.decode`) turns datagrams into a table, :func:`_apply` (numba) walks the table
once and writes every vehicle's rings and latest values. Everything is stored as the vehicle sent it
(NED, its local frame, degrees), plus the service-clock time of each sample; frame conversions to the
shared ENU frame happen when someone reads (:mod:`service.bridge.bridge`), which is rare next to
ingest.

Clock alignment: a sample's service time is its ``time_boot_ms`` (or ``time_usec``) plus the
vehicle's boot offset, the smallest ``t_received - t_boot`` seen (the least-delayed message), which
follows slow drift upwards. When ``t_boot`` goes back by more than :data:`REBOOT_BACKSTEP_S` the
vehicle rebooted: the offset is re-estimated and the reboot counted. A sample not newer than the
last one in its ring is out of order: dropped and counted.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from service.bridge.decode import FIELDS, MAX_FIELDS, META_COMPID, META_MSGID, META_SOURCE, META_SYSID

REBOOT_BACKSTEP_S = 2.0
OFFSET_RELAX = 0.01  # how fast the boot offset follows a clock that runs slow (per message)

# message ids
HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 0, 1, 30, 32, 33
COMMAND_ACK, POSITION_TARGET_LOCAL_NED, AUTOPILOT_VERSION, WIND_COV, HOME_POSITION, EXTENDED_SYS_STATE = 77, 85, 148, 231, 242, 245
WIND = 168  # ArduPilot's (ardupilotmega dialect): direction the wind comes from, speed, vertical speed; no time stamp

# --- ring layouts (columns); t_s is the service clock --------------------------------------------
# The last column of every ring is the vehicle's own boot time of the sample (s): order is judged on it.
LP_T, LP_X, LP_Y, LP_Z, LP_VX, LP_VY, LP_VZ, LP_TB = range(8)  # LOCAL_POSITION_NED: m, m/s, NED local
N_LP = 8
GP_T, GP_LAT, GP_LON, GP_ALT, GP_RELALT, GP_VX, GP_VY, GP_VZ, GP_HDG, GP_TB = range(10)  # deg, m AMSL, m, m/s NED, deg
N_GP = 10
SP_T, SP_X, SP_Y, SP_Z, SP_VX, SP_VY, SP_VZ, SP_AX, SP_AY, SP_AZ, SP_YAW, SP_YAWRATE, SP_MASK, SP_FRAME, SP_TB = range(15)
N_SP = 15
W_T, W_X, W_Y, W_Z, W_ALT, W_TB = range(6)  # WIND_COV or WIND: m/s NED, m AMSL (NaN from WIND); boot time (NaN from WIND)
N_W = 6
RING_POS = 512  # about 17 s of LOCAL_POSITION_NED at 30 Hz, 10 s of GLOBAL_POSITION_INT at 50 Hz
RING_SP = 256
RING_WIND = 256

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
) = range(30)
N_LATEST = 30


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


@numba.njit(cache=True, nogil=True)  # other receivers read their sockets meanwhile
def _apply(
    meta, values, slots, t_recv, latest, lp, lp_head, lp_count, gp, gp_head, gp_count, sp, sp_head, sp_count, wd, wd_head, wd_count, counters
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
        latest[s, L_LAST_MSG] = tr
        latest[s, L_MESSAGES] += 1.0
        counters[A_APPLIED] += 1
        if msgid == HEARTBEAT:
            latest[s, L_LAST_HB] = tr
            for k in range(5):
                latest[s, L_TYPE + k] = v[C_HB[k]]
        elif msgid == LOCAL_POSITION_NED:
            k = _ring_put(lp, lp_head, lp_count, latest, s, v[C_LP[0]] * 1e-3, tr, counters)
            if k < 0:
                continue
            for c in range(1, 7):
                lp[s, k, c] = v[C_LP[c]]
        elif msgid == GLOBAL_POSITION_INT:
            k = _ring_put(gp, gp_head, gp_count, latest, s, v[C_GP[0]] * 1e-3, tr, counters)
            if k < 0:
                continue
            gp[s, k, GP_LAT] = v[C_GP[1]] * 1e-7
            gp[s, k, GP_LON] = v[C_GP[2]] * 1e-7
            gp[s, k, GP_ALT] = v[C_GP[3]] * 1e-3
            gp[s, k, GP_RELALT] = v[C_GP[4]] * 1e-3
            gp[s, k, GP_VX] = v[C_GP[5]] * 1e-2
            gp[s, k, GP_VY] = v[C_GP[6]] * 1e-2
            gp[s, k, GP_VZ] = v[C_GP[7]] * 1e-2
            gp[s, k, GP_HDG] = v[C_GP[8]] * 1e-2 if v[C_GP[8]] != 65535.0 else np.nan
        elif msgid == POSITION_TARGET_LOCAL_NED:
            k = _ring_put(sp, sp_head, sp_count, latest, s, v[C_SP[0]] * 1e-3, tr, counters)
            if k < 0:
                continue
            for c in range(1, 14):
                sp[s, k, c] = v[C_SP[c]]
        elif msgid == WIND_COV:
            k = _ring_put(wd, wd_head, wd_count, latest, s, v[C_W[0]] * 1e-6, tr, counters)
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
            latest[s, L_ATT_T] = _service_time(latest, s, v[C_ATT[0]] * 1e-3, tr, counters)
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


def vehicle_keys(meta: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) one int per (source, sysid, compid): source << 16 | sysid << 8 | compid."""
    return (meta[:, META_SOURCE] << 16) | (meta[:, META_SYSID] << 8) | meta[:, META_COMPID]


class TrackStore:
    """The arrays of every tracked vehicle, indexed by slot. Grows by doubling; slots are reused
    after a vehicle is dropped. Not thread-safe: the bridge holds its lock around every call."""

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = 0
        self.latest = np.empty((0, N_LATEST))
        self.lp = np.empty((0, RING_POS, N_LP))
        self.gp = np.empty((0, RING_POS, N_GP))
        self.sp = np.empty((0, RING_SP, N_SP))
        self.wd = np.empty((0, RING_WIND, N_W))
        self.heads = np.empty((0, 4), dtype=np.int64)  # lp, gp, sp, wind
        self.counts = np.empty((0, 4), dtype=np.int64)
        self.counters = np.zeros(N_APPLY_COUNTERS, dtype=np.int64)
        self._grow(capacity)

    def _grow(self, capacity: int) -> None:
        old = self.capacity

        def bigger(a: NDArray, fill: float) -> NDArray:
            out = np.full((capacity, *a.shape[1:]), fill, dtype=a.dtype)
            out[:old] = a
            return out

        self.latest = bigger(self.latest, np.nan)
        self.lp, self.gp = bigger(self.lp, np.nan), bigger(self.gp, np.nan)
        self.sp, self.wd = bigger(self.sp, np.nan), bigger(self.wd, np.nan)
        self.heads, self.counts = bigger(self.heads, 0), bigger(self.counts, 0)
        self.capacity = capacity

    def reset_slot(self, s: int, now_s: float) -> None:
        """Prepare slot s for a new vehicle."""
        if s >= self.capacity:
            self._grow(max(2 * self.capacity, s + 1))
        self.latest[s] = np.nan
        for c in (L_REBOOTS, L_OUT_OF_ORDER, L_MESSAGES):
            self.latest[s, c] = 0.0
        self.latest[s, L_FIRST_SEEN] = now_s
        self.latest[s, L_LAST_MSG] = now_s
        self.heads[s] = 0
        self.counts[s] = 0

    def apply(self, meta: NDArray[np.int64], values: NDArray[np.float64], slots: NDArray[np.int64], t_recv: NDArray[np.float64]) -> None:
        """Write decoded messages (rows of meta/values) into the slots given per row (-1: skip)."""
        if meta.shape[0] == 0:
            return
        h, c = self.heads, self.counts
        lp_h, gp_h, sp_h, wd_h = (np.ascontiguousarray(h[:, k]) for k in range(4))
        lp_c, gp_c, sp_c, wd_c = (np.ascontiguousarray(c[:, k]) for k in range(4))
        _apply(meta, values, slots, t_recv, self.latest, self.lp, lp_h, lp_c, self.gp, gp_h, gp_c, self.sp, sp_h, sp_c, self.wd, wd_h, wd_c, self.counters)
        h[:, 0], h[:, 1], h[:, 2], h[:, 3] = lp_h, gp_h, sp_h, wd_h
        c[:, 0], c[:, 1], c[:, 2], c[:, 3] = lp_c, gp_c, sp_c, wd_c

    def ring(self, s: int, which: int) -> NDArray[np.float64]:
        """A copy of vehicle s's ring ``which`` (0 lp, 1 gp, 2 sp, 3 wind), oldest first."""
        arr = (self.lp, self.gp, self.sp, self.wd)[which][s]
        n, head = int(self.counts[s, which]), int(self.heads[s, which])
        size = arr.shape[0]
        if n < size:
            return arr[:n].copy()
        return np.concatenate([arr[head:], arr[:head]])
