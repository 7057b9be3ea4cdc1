"""The MAVLink bridge: UDP listeners in, live vehicle tracks out, flights recorded.

Each listener thread reads datagrams in batches (non-blocking ``recvfrom_into`` into one buffer
until the socket is empty), decodes the batch in one compiled call (:mod:`service.bridge.decode`)
and applies it to the tracks (:mod:`service.bridge.tracks`). A vehicle is one (source address,
sysid, compid); one sysid heard from two addresses is two vehicles, and counted as a conflict.

What the service reads (:meth:`Bridge.vehicles`, :meth:`Bridge.vehicle`, :meth:`Bridge.history`)
is in the shared local ENU frame around the bridge's reference point (metres, z up) on the service
clock (``time.monotonic`` seconds unless a clock is given). A vehicle's LOCAL_POSITION_NED and
setpoints are placed in that frame through its local origin: HOME_POSITION's geodetic point minus
its local x, y, z, or, before a HOME_POSITION arrives, the latest GLOBAL_POSITION_INT minus the
LOCAL_POSITION_NED of the same moment. Without LOCAL_POSITION_NED, GLOBAL_POSITION_INT is used.
Altitudes are AMSL throughout (the frame treats them as heights, which is exact enough locally).

Hostile or faulty input is bounded at this edge: every decoded value is validated in the compiled
pass (:mod:`service.bridge.tracks`, ``Limits``) and a rejected message changes nothing; messages
from system id 0 are rejected; each source address has a message-rate budget (a token bucket,
vectorised over the batch); vehicles are bounded in total and per source address, new ones refused
and counted when full; source addresses are bounded too. Memory of dropped vehicles is given back:
upkeep moves the live tracks into the lowest slots and shrinks the store. Upkeep runs each of its
steps, and each vehicle within a step, in isolation, so that one failure cannot stop the rest, and
a vehicle that cannot be read is listed with its error (``VehicleInfo.invalid_reason``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import enum
import logging
import math
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from service.bridge import tracks as T  # noqa: N812 - the track layout constants, read as T.LP_X
from service.bridge.decode import META_DATAGRAM, META_SOURCE, FrameDecoder
from service.bridge.recorder import FlightRecorder
from service.bridge.signing import SignatureScreen, SigningCounters, SigningSettings
from service.bridge.tracks import Ring
from sim.fleet.px4 import FlightMode, LandedState, split_custom_mode
from sim.frames import LocalFrame, ned_to_enu, yaw_ned_to_enu_rad
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

BATCH_BYTES = 4 << 20  # one receive batch at most: 4 MiB
BATCH_DATAGRAMS = 8192
MAX_DATAGRAM = 65535
DEFAULT_RCVBUF_BYTES = 8 << 20
MAINTENANCE_PERIOD_S = 0.5
GCS_SYSID, GCS_COMPID = 254, 190  # the bridge's own MAVLink identity when it asks for streams
# What the bridge asks each vehicle for (msg id -> Hz) when request_streams is on.
REQUESTED_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_WIND_COV: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}
REQUEST_ROUNDS = 3  # SET_MESSAGE_INTERVAL rounds per vehicle
VERSION_REQUESTS = 5  # REQUEST_MESSAGE(AUTOPILOT_VERSION) at most, until one arrives
REQUEST_RETRY_S = 1.0
SYSID_CONFLICT_LOG_FIRST = 10  # sysid conflicts logged one by one; then at most one line per period
SYSID_CONFLICT_LOG_PERIOD_S = 10.0
MIN_STORE_SLOTS = 64  # the track store never shrinks below this
REJECT_LOG_PERIOD_S = 10.0  # at most one line per vehicle (and per bridge-wide counter) per period
REJECT_LOG_LINES = 20  # vehicle lines per period at most; the rest are summed in one line
SOURCE_REUSE_AFTER_S = 10.0  # a forgotten source address's index is reused only this much later (wall clock)


class RefuseReason(enum.Enum):
    """Why a new vehicle was not tracked."""

    MAX_VEHICLES = "max_vehicles"  # the bridge tracks max_vehicles already
    MAX_PER_SOURCE = "max_per_source"  # its source address has max_vehicles_per_source already
    SOURCE_GONE = "source_gone"  # its source address was forgotten while its datagrams were in flight


class LinkState(enum.Enum):
    LIVE = "live"  # a HEARTBEAT within stale_after_s
    STALE = "stale"  # heard from, but no HEARTBEAT for stale_after_s (dropped after drop_after_s)
    NO_HEARTBEAT = "no_heartbeat"  # other messages but never a HEARTBEAT


def parse_listen(text: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` (or ``udp:``) -> (host, port)."""
    scheme, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udp") or not host or not port.isdigit() or not (0 <= int(port) < 65536):
        raise BridgeError(f"listen address must look like udpin:HOST:PORT, got {text!r}")
    return host, int(port)


RULE_FIELDS = ("sysid", "mav_type", "autopilot", "vendor_id", "product_id")
_RULE_RANGES = {"sysid": (1, 255), "mav_type": (0, 255), "autopilot": (0, 255), "vendor_id": (0, 65535), "product_id": (0, 65535)}
_RULE_ENUMS = {"mav_type": "MAV_TYPE", "autopilot": "MAV_AUTOPILOT"}  # names from pymavlink's enums


@dataclass(frozen=True)
class TypeRule:
    """Map vehicles to a registry vehicle type: every given field must match (None: any)."""

    vehicle_type: str
    sysid: int | None = None
    mav_type: int | None = None  # HEARTBEAT.type
    autopilot: int | None = None  # HEARTBEAT.autopilot
    vendor_id: int | None = None  # AUTOPILOT_VERSION.vendor_id
    product_id: int | None = None  # AUTOPILOT_VERSION.product_id

    @property
    def needs_autopilot_version(self) -> bool:
        return self.vendor_id is not None or self.product_id is not None


def _rule_value(name: str, text: str) -> int:
    """One field's value: an integer (``7``, ``0x26ac``) or, for mav_type and autopilot, a
    pymavlink enum name with or without its prefix (``quadrotor``, ``MAV_AUTOPILOT_PX4``)."""
    try:
        value = int(text, 0)
    except ValueError:
        enum_name = _RULE_ENUMS.get(name)
        if enum_name is None:
            raise BridgeError(f"{name} must be an integer, got {text!r}") from None
        entries = {e.name: v for v, e in mavlink.enums[enum_name].items() if not e.name.endswith("_ENUM_END")}
        key = text.upper()
        value_or_none = entries.get(key, entries.get(f"{enum_name}_{key}"))
        if value_or_none is None:
            raise BridgeError(f"unknown {name} {text!r} (an integer or a {enum_name}_* name, e.g. {next(iter(entries))})") from None
        value = value_or_none
    lo, hi = _RULE_RANGES[name]
    if not lo <= value <= hi:
        raise BridgeError(f"{name} must be in {lo}..{hi}, got {text!r}")
    return value


def parse_type_rule(text: str) -> TypeRule:
    """``SYSID=TYPE`` or ``FIELD:VALUE[,FIELD:VALUE ...]=TYPE`` -> TypeRule (BridgeError naming
    what is wrong). FIELD is one of :data:`RULE_FIELDS`, e.g. ``7=bebop-like``,
    ``autopilot:ardupilotmega,mav_type:quadrotor=arducopter-quad``, ``vendor_id:0x26ac=px4-x500``."""
    from models.registry import validate_vehicle_type
    from trajcast.errors import RegistryError

    match, sep, vehicle_type = text.rpartition("=")
    if not sep or not match.strip():
        raise BridgeError(f"vehicle type rule must be SYSID=TYPE or FIELD:VALUE[,FIELD:VALUE]=TYPE, got {text!r}")
    try:
        validate_vehicle_type(vehicle_type.strip())
    except RegistryError as err:
        raise BridgeError(f"vehicle type rule {text!r}: {err}") from err
    fields: dict[str, int] = {}
    try:
        if ":" not in match:
            fields["sysid"] = _rule_value("sysid", match.strip())
        for part in match.split(",") if ":" in match else ():
            name, colon, value = part.partition(":")
            name = name.strip()
            if not colon or name not in RULE_FIELDS:
                raise BridgeError(f"{part.strip()!r} must be FIELD:VALUE with FIELD one of {', '.join(RULE_FIELDS)}")
            if name in fields:
                raise BridgeError(f"{name} given twice")
            fields[name] = _rule_value(name, value.strip())
    except BridgeError as err:
        raise BridgeError(f"vehicle type rule {text!r}: {err}") from err
    return TypeRule(vehicle_type.strip(), **fields)


@dataclass(frozen=True)
class VehicleTypeMap:
    """The first rule that matches names a vehicle's type; with none, ``default``. A rule on
    AUTOPILOT_VERSION fields matches once the vehicle has sent one (the bridge asks for it)."""

    rules: tuple[TypeRule, ...] = ()
    default: str = DEFAULT_VEHICLE_TYPE

    @property
    def needs_autopilot_version(self) -> bool:
        return any(r.needs_autopilot_version for r in self.rules)

    def resolve(self, sysid: int, mav_type: float, autopilot: float, vendor: float, product: float) -> str:
        have = {"sysid": sysid, "mav_type": mav_type, "autopilot": autopilot, "vendor_id": vendor, "product_id": product}
        for rule in self.rules:
            if all(getattr(rule, k) is None or getattr(rule, k) == v for k, v in have.items()):
                return rule.vehicle_type
        return self.default


def mode_name(autopilot: float, mav_type: float, custom_mode: float) -> str:
    """A HEARTBEAT's flight mode by name (NaN fields: not heard yet). PX4: the simulated fleet's names
    (HOLD, MISSION, OFFBOARD, TAKEOFF, LAND), other PX4 modes by pymavlink's names (POSCTL, RTL, ...);
    ArduPilot: pymavlink's table for the vehicle type (GUIDED, LOITER, ...); else ``custom:<n>``."""
    if math.isnan(custom_mode):
        return "unknown"
    custom = int(custom_mode)
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = split_custom_mode(custom)
        fm = FlightMode.from_px4(main, sub)
        if fm is not None and fm.custom_mode == custom:
            return fm.px4_name
        name = mavutil.interpret_px4_mode(0, custom)
        return name if name != "UNKNOWN" else f"custom:{custom}"
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and not math.isnan(mav_type):
        name = (mavutil.mode_mapping_bynumber(int(mav_type)) or {}).get(custom)
        if name is not None:
            return name
    return f"custom:{custom}"


@dataclass
class BridgeSettings:
    listen: list[tuple[str, int]] = field(default_factory=lambda: [("0.0.0.0", 14550)])
    stale_after_s: float = 3.0
    drop_after_s: float = 60.0
    reference: tuple[float, float, float] | None = None  # lat_deg, lon_deg, alt_m; None: the first vehicle's home
    type_map: VehicleTypeMap = field(default_factory=VehicleTypeMap)
    request_streams: bool = False
    rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES
    # Sockets per listen address (SO_REUSEPORT): the kernel spreads senders over them by address, so
    # each adds a receive buffer to absorb bursts, and their threads decode in parallel.
    receivers: int = 4
    record_db: str | None = None  # SQLite file for flight recording; None: no recording
    record_gap_s: float = 10.0
    signing: SigningSettings = field(default_factory=SigningSettings)  # MAVLink 2 signing keys and mode (service.bridge.signing)
    limits: T.Limits = field(default_factory=T.Limits)  # what a decoded value must satisfy to reach a track
    max_vehicles: int = 2000  # tracked at once; more new ones are refused (counted) until some are dropped
    max_vehicles_per_source: int = 256  # per source address (ip, port); a router forwarding a fleet is one source
    max_sources: int = 8192  # source addresses known at once (one with no vehicle is forgotten after drop_after_s)
    rate_per_source_msg_s: float = 20_000.0  # decoded messages per second per source address (token bucket)
    burst_per_source_msgs: float = 20_000.0  # the bucket's size: what a source may send at once

    def __post_init__(self) -> None:
        if not (0 < self.stale_after_s < self.drop_after_s):
            raise BridgeError(f"need 0 < stale_after_s < drop_after_s, got {self.stale_after_s}, {self.drop_after_s}")
        if not self.listen:
            raise BridgeError("at least one listen address is needed")
        if not 1 <= self.receivers <= 16:
            raise BridgeError(f"receivers must be in 1..16, got {self.receivers}")
        self.signing.check_listen(self.listen)
        if not 1 <= self.max_vehicles <= 100_000:
            raise BridgeError(f"max_vehicles must be in 1..100000, got {self.max_vehicles}")
        if not 1 <= self.max_vehicles_per_source <= self.max_vehicles:
            raise BridgeError(f"max_vehicles_per_source must be in 1..max_vehicles ({self.max_vehicles}), got {self.max_vehicles_per_source}")
        if not 1 <= self.max_sources <= 1_000_000:
            raise BridgeError(f"max_sources must be in 1..1000000, got {self.max_sources}")
        if not (self.rate_per_source_msg_s > 0 and math.isfinite(self.rate_per_source_msg_s)):
            raise BridgeError(f"rate_per_source_msg_s must be a positive number, got {self.rate_per_source_msg_s}")
        if not (self.burst_per_source_msgs >= 1 and math.isfinite(self.burst_per_source_msgs)):
            raise BridgeError(f"burst_per_source_msgs must be at least 1, got {self.burst_per_source_msgs}")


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
    rejected: dict[str, int] = field(default_factory=dict)  # messages rejected by RejectReason value (those that occurred)
    invalid_reason: str | None = None  # set when the vehicle's state could not be read (then no position is given)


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


@dataclass
class _Track:
    slot: int
    source: int
    sysid: int
    compid: int
    address: tuple[str, int]
    sock_index: int  # the socket it was first heard on (requests go out from it); -1: from ingest()
    recorded_t_s: float = -math.inf
    stream_requests: int = 0  # SET_MESSAGE_INTERVAL rounds sent
    version_requests: int = 0  # REQUEST_MESSAGE(AUTOPILOT_VERSION) sent
    next_request_s: float = -math.inf
    rejected_log_s: float = -math.inf  # when its rejections were last logged

    @property
    def uid(self) -> str:
        return f"{self.sysid}:{self.compid}@{self.address[0]}:{self.address[1]}"


@dataclass
class BridgeCounters:
    datagrams: int = 0
    batches: int = 0
    vehicles_seen: int = 0
    vehicles_dropped: int = 0
    sysid_conflicts: int = 0  # a (sysid, compid) heard from a second address
    receive_errors: int = 0
    # new vehicles refused, by RefuseReason value; one still sending is refused again in each batch
    vehicles_refused: dict[str, int] = field(default_factory=lambda: {r.value: 0 for r in RefuseReason})
    rate_limited_datagrams: int = 0  # datagrams with messages dropped for their source's rate
    sources_refused: int = 0  # datagrams from a new source address while max_sources were known
    sources_forgotten: int = 0
    upkeep_errors: int = 0  # upkeep steps or vehicles that raised (a bug; logged at a bounded rate)
    read_errors: int = 0  # vehicles that could not be read (listed with invalid_reason)


class Bridge:
    """Listens on UDP, tracks vehicles, records flights. Start with :meth:`start`, stop with
    :meth:`stop` (or use as a context manager). :meth:`ingest` is the same path without sockets."""

    def __init__(self, settings: BridgeSettings | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings or BridgeSettings()
        self.clock = clock
        self.store = T.TrackStore(MIN_STORE_SLOTS, self.settings.limits)
        self.decoder = FrameDecoder()  # for ingest(); every receiver thread has its own
        self._rx_decoders: list[FrameDecoder] = []
        self.counters = BridgeCounters()
        self._lock = threading.RLock()
        self._record_lock = threading.Lock()
        self._tracks: dict[int, _Track] = {}  # vehicle key -> track
        self._by_uid: dict[str, _Track] = {}
        self._systems: dict[tuple[int, int], int] = {}  # (sysid, compid) -> tracks with it (conflicts)
        self._next_slot = 0  # slots 0.._next_slot-1 are in use (upkeep keeps them dense)
        self._sources: dict[tuple[str, int], int] = {}
        # source index -> (address, socket index; -1: ingest()), None once forgotten
        self._source_addr: list[tuple[tuple[str, int], int] | None] = []
        self._free_sources: deque[tuple[float, int]] = deque()  # (wall time forgotten, index) of forgotten sources
        n = 64
        self._source_vehicles = np.zeros(n, dtype=np.int64)  # per source index: its tracked vehicles
        self._source_last_s = np.full(n, -math.inf)  # per source index: its last datagram (service clock)
        self._tokens = np.zeros(n)  # per source index: the rate budget left, messages
        self._tokens_t = np.full(n, -math.inf)  # when it was last topped up (-inf: full)
        self._allowed = np.zeros(n, dtype=np.int64)  # per source index: what the last charge let through
        self._log_state: dict[str, tuple[float, Any]] = {}  # bounded-rate logging: key -> (last logged, snapshot)
        self._frame: LocalFrame | None = LocalFrame(*self.settings.reference) if self.settings.reference else None
        self._origins: dict[int, tuple[tuple[float, ...], NDArray[np.float64]]] = {}  # slot -> (home key, origin): _origin_enu
        self._conflict_logged_s = -math.inf  # when a sysid conflict was last logged
        self._socks: list[socket.socket] = []
        self._listener_of: list[int] = []  # socket index -> listen address index
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.recorder: FlightRecorder | None = None
        self._gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._signing = SignatureScreen(self.settings.signing, self.settings.listen) if self.settings.signing.active else None

    # --- life cycle ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Bind every listener (BridgeError if one cannot), start the receive and upkeep threads."""
        self._warm_up()
        for k, (host, port) in enumerate(self.settings.listen):
            bound = port
            for _ in range(self.settings.receivers):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    if self.settings.receivers > 1:
                        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                    _set_rcvbuf(sock, self.settings.rcvbuf_bytes)
                    sock.bind((host, bound))
                except OSError as err:
                    sock.close()
                    self.stop()
                    raise BridgeError(f"cannot listen on udpin:{host}:{port}: {err}") from err
                bound = sock.getsockname()[1]  # port 0: the others join the port the first one got
                sock.setblocking(False)
                self._socks.append(sock)
                self._listener_of.append(k)
        if self.settings.record_db:
            self.recorder = FlightRecorder(self.settings.record_db, gap_s=self.settings.record_gap_s)
        for k, sock in enumerate(self._socks):
            self._rx_decoders.append(FrameDecoder())
            t = threading.Thread(target=self._receive_loop, args=(k, sock, self._rx_decoders[-1]), name=f"mavlink-rx-{k}", daemon=True)
            t.start()
            self._threads.append(t)
        t = threading.Thread(target=self._upkeep_loop, name="mavlink-upkeep", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("MAVLink bridge listening on %s", ", ".join(f"udpin:{h}:{p}" for h, p in self.listen_addresses))

    def _warm_up(self) -> None:
        """Load (or compile) the decode and apply kernels before any socket is open, so that the
        first datagrams are not lost while numba compiles."""
        hb = mavlink.MAVLink(None, srcSystem=1, srcComponent=1).heartbeat_encode(2, 12, 0, 0, 0)
        data = hb.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
        buf = np.frombuffer(bytearray(data), dtype=np.uint8)
        batch = FrameDecoder().decode(buf, np.zeros(1, np.int64), np.array([len(data)], np.int64), np.zeros(1, np.int32))
        T.TrackStore(capacity=1).apply(batch.meta, batch.values, np.zeros(batch.n, np.int64), np.zeros(batch.n))

    @property
    def listen_addresses(self) -> list[tuple[str, int]]:
        """One (host, port) per listen address (its receivers share the port)."""
        seen: dict[int, tuple[str, int]] = {}
        for sock, k in zip(self._socks, self._listener_of, strict=True):
            seen.setdefault(k, sock.getsockname())
        return [seen[k] for k in sorted(seen)]

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=timeout_s)
            if t.is_alive():
                log.warning("bridge thread %s did not stop within %.1f s", t.name, timeout_s)
        self._threads.clear()
        for s in self._socks:
            s.close()
        self._socks.clear()
        self._listener_of.clear()
        if self.recorder is not None:
            self.record_now()
            self.recorder.close(timeout_s)
            self.recorder = None

    def __enter__(self) -> Bridge:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- ingest ----------------------------------------------------------------------------------------

    def _receive_loop(self, sock_index: int, sock: socket.socket, decoder: FrameDecoder) -> None:
        buf = bytearray(BATCH_BYTES)
        mv = memoryview(buf)
        arr = np.frombuffer(buf, dtype=np.uint8)
        offsets = np.zeros(BATCH_DATAGRAMS, dtype=np.int64)
        sizes = np.zeros(BATCH_DATAGRAMS, dtype=np.int64)
        sources = np.zeros(BATCH_DATAGRAMS, dtype=np.int32)
        limit = BATCH_BYTES - MAX_DATAGRAM
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.2)
            except (OSError, ValueError):  # closed under us during stop
                return
            if not ready:
                continue
            n = off = 0
            while n < BATCH_DATAGRAMS and off <= limit:
                try:
                    nbytes, addr = sock.recvfrom_into(mv[off:], MAX_DATAGRAM)
                except BlockingIOError:
                    break
                except OSError as err:
                    self.counters.receive_errors += 1
                    log.debug("receive error on socket %d: %s", sock_index, err)
                    break
                src = self._sources.get(addr)
                if src is None:
                    src = self._new_source(addr, sock_index)
                    if src < 0:  # max_sources known: dropped (counted)
                        continue
                offsets[n], sizes[n], sources[n] = off, nbytes, src
                off += nbytes
                n += 1
            if n:
                self._ingest_arrays(arr, offsets[:n], sizes[:n], sources[:n], self.clock(), decoder, self._listener_of[sock_index])

    def _new_source(self, addr: tuple[str, int], sock_index: int) -> int:
        """The index of a new source address, or -1 (counted) while max_sources are known. The index
        of a forgotten one is reused only SOURCE_REUSE_AFTER_S later, so that a batch a receiver read
        just before is not attributed to another address."""
        with self._lock:
            src = self._sources.get(addr)
            if src is not None:
                return src
            if len(self._sources) >= self.settings.max_sources:
                self.counters.sources_refused += 1
                return -1
            if self._free_sources and time.monotonic() - self._free_sources[0][0] >= SOURCE_REUSE_AFTER_S:
                src = self._free_sources.popleft()[1]
                self._source_addr[src] = (addr, sock_index)
            else:
                src = len(self._source_addr)
                self._source_addr.append((addr, sock_index))
                if src >= self._source_vehicles.size:
                    self._grow_sources(2 * self._source_vehicles.size)
            self._source_vehicles[src] = 0
            self._source_last_s[src] = -math.inf
            self._tokens[src], self._tokens_t[src] = 0.0, -math.inf  # a full bucket
            self._sources[addr] = src
            return src

    def _grow_sources(self, n: int) -> None:
        old = self._source_vehicles.size

        def bigger(a: NDArray, fill: float) -> NDArray:
            out = np.full(n, fill, dtype=a.dtype)
            out[:old] = a
            return out

        self._source_vehicles = bigger(self._source_vehicles, 0)
        self._source_last_s = bigger(self._source_last_s, -math.inf)
        self._tokens = bigger(self._tokens, 0.0)
        self._tokens_t = bigger(self._tokens_t, -math.inf)
        self._allowed = bigger(self._allowed, 0)

    def ingest(self, datagrams: Sequence[bytes], addresses: Sequence[tuple[str, int]], now_s: float | None = None) -> None:
        """Ingest datagrams as if received now from the given addresses (tests, replays)."""
        if len(datagrams) != len(addresses):
            raise ValueError("one address per datagram")
        if not datagrams:
            return
        known = [self._sources.get(a) for a in addresses]  # upkeep may forget one meanwhile: then it is new again
        sources = np.array([self._new_source(a, -1) if src is None else src for a, src in zip(addresses, known, strict=True)], dtype=np.int32)
        if np.any(sources < 0):  # from new addresses while max_sources were known: dropped, as the receivers do
            datagrams = [d for d, src in zip(datagrams, sources.tolist(), strict=True) if src >= 0]
            sources = sources[sources >= 0]
            if not datagrams:
                return
        sizes = np.array([len(d) for d in datagrams], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        buf = np.frombuffer(bytearray(b"".join(datagrams)), dtype=np.uint8)  # writable, as in the receive loop: one compiled variant
        with self._lock:
            self._ingest_arrays(buf, offsets, sizes, sources, self.clock() if now_s is None else now_s, self.decoder)

    def _ingest_arrays(
        self,
        buf: NDArray[np.uint8],
        offsets: NDArray[np.int64],
        sizes: NDArray[np.int64],
        sources: NDArray[np.int32],
        now_s: float,
        decoder: FrameDecoder,
        listener: int = -1,  # the listen address index the datagrams came in on; -1: ingest()
    ) -> None:
        batch = decoder.decode(buf, offsets, sizes, sources)  # outside the lock: receivers decode in parallel
        if self._signing is not None:
            batch = self._signing.screen(buf, batch, listener)  # drops what fails the signing policy before it is applied
        with self._lock:
            self.counters.datagrams += len(offsets)
            self.counters.batches += 1
            self._source_last_s[sources] = now_s
            if batch.n == 0:
                return
            meta, values = batch.meta, batch.values
            keys = T.vehicle_keys(meta)
            uniq, inverse, per_key = np.unique(keys, return_inverse=True, return_counts=True)
            keep = self._rate_limit(meta, uniq, per_key, now_s)
            if keep is not None:  # some source over its rate: its excess messages go (rare; the rest as usual)
                meta, values = meta[keep], values[keep]
                if meta.shape[0] == 0:
                    return
                uniq, inverse, per_key = np.unique(keys[keep], return_inverse=True, return_counts=True)
            slot_of = np.empty(uniq.size, dtype=np.int64)
            for k, key in enumerate(uniq.tolist()):
                track = self._tracks.get(key)
                if track is None:
                    if (key >> 8) & 0xFF == 0:  # system id 0 is MAVLink's broadcast id, never a sender's
                        self.store.rejected_total[T.R_BAD_SYSID] += int(per_key[k])
                        slot_of[k] = -1
                        continue
                    track = self._new_track(key, now_s)
                    if track is None:
                        self.store.rejected_total[T.R_VEHICLE_REFUSED] += int(per_key[k])
                        slot_of[k] = -1
                        continue
                slot_of[k] = track.slot
            slots = slot_of[inverse]
            if np.any(slot_of < 0):
                ok = slots >= 0
                meta, values, slots = meta[ok], values[ok], slots[ok]
            self.store.apply(meta, values, slots, np.full(slots.size, now_s))

    def _rate_limit(self, meta: NDArray[np.int64], uniq: NDArray[np.int64], per_key: NDArray[np.int64], now_s: float) -> NDArray[np.bool_] | None:
        """Charge each source's token bucket for its messages in this batch (one compiled pass over
        the vehicle keys). None when every source is within budget; else the mask of the messages
        kept: each source's first ones, as many as its budget allows."""
        st = self.settings
        allowed = self._allowed
        if not T.charge_tokens(uniq >> 16, per_key, self._tokens, self._tokens_t, now_s, st.rate_per_source_msg_s, st.burst_per_source_msgs, allowed):
            return None
        src = meta[:, META_SOURCE]
        order = np.argsort(src, kind="stable")  # each source's messages in arrival order
        _srcs, first, wanted = np.unique(src[order], return_index=True, return_counts=True)
        rank = np.empty(src.size, dtype=np.int64)
        rank[order] = np.arange(src.size) - np.repeat(first, wanted)
        keep = rank < allowed[src]
        dropped = int(src.size - np.count_nonzero(keep))
        self.store.rejected_total[T.R_RATE_LIMITED] += dropped
        self.counters.rate_limited_datagrams += int(np.unique(meta[~keep, META_DATAGRAM]).size)
        return keep

    def _new_track(self, key: int, now_s: float) -> _Track | None:
        """A track for a new vehicle, or None (counted) when the bridge or its source is full."""
        source, sysid, compid = key >> 16, (key >> 8) & 0xFF, key & 0xFF
        entry = self._source_addr[source]
        refused = None
        if entry is None:
            refused = RefuseReason.SOURCE_GONE
        elif len(self._tracks) >= self.settings.max_vehicles:
            refused = RefuseReason.MAX_VEHICLES
        elif self._source_vehicles[source] >= self.settings.max_vehicles_per_source:
            refused = RefuseReason.MAX_PER_SOURCE
        if refused is not None or entry is None:
            self.counters.vehicles_refused[refused.value if refused is not None else RefuseReason.SOURCE_GONE.value] += 1
            return None
        addr, sock_index = entry
        if self._systems.get((sysid, compid), 0):
            self.counters.sysid_conflicts += 1
            # a spoofer can make thousands of these: the first few are logged, then one line per 10 s
            if self.counters.sysid_conflicts <= SYSID_CONFLICT_LOG_FIRST or now_s - self._conflict_logged_s >= SYSID_CONFLICT_LOG_PERIOD_S:
                self._conflict_logged_s = now_s
                log.warning(
                    "system %d:%d heard from a second address %s:%d; tracked as another vehicle (%d such so far)",
                    sysid,
                    compid,
                    *addr,
                    self.counters.sysid_conflicts,
                )
        slot = self._next_slot
        self._next_slot += 1
        self.store.reset_slot(slot, now_s)
        track = _Track(slot, source, sysid, compid, addr, sock_index)
        self._tracks[key] = track
        self._by_uid[track.uid] = track
        self._systems[(sysid, compid)] = self._systems.get((sysid, compid), 0) + 1
        self._source_vehicles[source] += 1
        self.counters.vehicles_seen += 1
        log.info("new vehicle %s", track.uid)
        return track

    # --- upkeep: liveness, stream requests, recording -------------------------------------------------

    def _upkeep_loop(self) -> None:
        while not self._stop.wait(MAINTENANCE_PERIOD_S):
            try:
                self.upkeep()
            except Exception:  # the upkeep must go on; the error is a bug to read in the log
                log.exception("bridge upkeep failed")

    def upkeep(self) -> None:
        """Choose the frame, drop vehicles silent for drop_after_s (and give their memory back),
        forget idle source addresses, ask new vehicles for streams, record flights, log rejections.
        Each step runs even when another fails, and within a step each vehicle on its own: a
        failure is counted and logged at a bounded rate, never the end of upkeep."""
        now = self.clock()
        steps: tuple[tuple[str, Callable[[float], None]], ...] = (
            ("frame", self._upkeep_frame),
            ("drop", self._upkeep_drop),
            ("sources", self._upkeep_sources),
            ("requests", self._upkeep_requests),
            ("recording", self._upkeep_recording),
            ("rejections", self._upkeep_log_rejections),
        )
        for name, step in steps:
            try:
                step(now)
            except Exception:  # a bug: counted, logged (bounded), and the other steps still run
                self._upkeep_failed(f"step {name}", now)

    def _upkeep_failed(self, what: str, now: float) -> None:
        self.counters.upkeep_errors += 1
        if self._log_due(f"upkeep {what}", now, None):
            log.exception("bridge upkeep: %s failed (logged at most every %.0f s)", what, REJECT_LOG_PERIOD_S)

    def _log_due(self, key: str, now: float, snapshot: Any) -> bool:
        """Bounded-rate logging: True at most once per REJECT_LOG_PERIOD_S per key (and only when
        ``snapshot`` differs from the one logged last, unless it is None)."""
        last = self._log_state.get(key)
        if last is not None and (now - last[0] < REJECT_LOG_PERIOD_S or (snapshot is not None and snapshot == last[1])):
            return False
        self._log_state[key] = (now, snapshot)
        return True

    def _upkeep_frame(self, now: float) -> None:
        with self._lock:
            if self._frame is None:
                self._ensure_frame(None)  # from a home, if one has arrived

    def _upkeep_drop(self, now: float) -> None:
        with self._lock:
            latest = self.store.latest
            dropped = 0
            for key, track in list(self._tracks.items()):
                silent = now - latest[track.slot, T.L_LAST_MSG]
                if silent <= self.settings.drop_after_s:
                    continue
                if self.recorder is not None:  # its last samples, then the flight ends with the link
                    try:
                        self._record_track(track)
                        self.recorder.end_flight(track.uid)
                    except Exception:  # the vehicle goes all the same
                        self._upkeep_failed(f"recording of dropped {track.uid}", now)
                self._forget_track(key, track)
                dropped += 1
                log.info("vehicle %s dropped: silent for %.0f s", track.uid, silent)
            if dropped:
                self._compact()

    def _forget_track(self, key: int, track: _Track) -> None:
        del self._tracks[key]
        self._by_uid.pop(track.uid, None)
        system = (track.sysid, track.compid)
        left = self._systems.get(system, 1) - 1
        if left > 0:
            self._systems[system] = left
        else:
            self._systems.pop(system, None)
        self._source_vehicles[track.source] -= 1
        self._origins.pop(track.slot, None)
        self.counters.vehicles_dropped += 1

    def _compact(self) -> None:
        """Move the tracks in the highest slots into the holes the dropped ones left, so that slots
        0..n-1 are in use, then shrink the store when under a quarter of it is used (to the next
        power of two, at least MIN_STORE_SLOTS)."""
        n = len(self._tracks)
        used = {t.slot for t in self._tracks.values()}
        holes = [s for s in range(n) if s not in used]
        movers = sorted((t for t in self._tracks.values() if t.slot >= n), key=lambda t: t.slot)
        for track, dst in zip(movers, holes, strict=True):
            self.store.move(track.slot, dst)
            cached = self._origins.pop(track.slot, None)
            if cached is not None:
                self._origins[dst] = cached
            track.slot = dst
        self._next_slot = n
        capacity = self.store.capacity
        if capacity > MIN_STORE_SLOTS and n < capacity // 4:
            self.store.resize(max(MIN_STORE_SLOTS, 1 << max(n - 1, 0).bit_length()))
            _release_free_memory()
            log.debug("track store shrunk from %d to %d slots (%d vehicles)", capacity, self.store.capacity, n)

    def _upkeep_sources(self, now: float) -> None:
        """Forget source addresses with no vehicle left and no datagram for drop_after_s."""
        with self._lock:
            for addr, src in list(self._sources.items()):
                if self._source_vehicles[src] == 0 and now - self._source_last_s[src] > self.settings.drop_after_s:
                    del self._sources[addr]
                    self._source_addr[src] = None
                    self._free_sources.append((time.monotonic(), src))
                    self.counters.sources_forgotten += 1

    def _upkeep_requests(self, now: float) -> None:
        pending = []
        with self._lock:
            for t in self._tracks.values():
                try:
                    if t.sock_index >= 0 and now >= t.next_request_s:
                        streams = self.settings.request_streams and t.stream_requests < REQUEST_ROUNDS
                        version = self._wants_version(t)
                        if streams or version:
                            pending.append((t, streams, version))
                except Exception:
                    self._upkeep_failed(f"requests of {t.uid}", now)
        for track, streams, version in pending:
            try:
                self._send_requests(track, now, streams, version)
            except Exception:
                self._upkeep_failed(f"requests of {track.uid}", now)

    def _upkeep_recording(self, now: float) -> None:
        if self.recorder is None:
            return
        with self._lock:
            tracks = list(self._tracks.values())
        for track in tracks:
            try:
                self._record_track(track)
            except Exception:
                self._upkeep_failed(f"recording of {track.uid}", now)

    def _upkeep_log_rejections(self, now: float) -> None:
        """Rejections and refusals, summed since they were last logged: at most one line per vehicle
        per REJECT_LOG_PERIOD_S (REJECT_LOG_LINES vehicles at most, the rest in one line) and one
        line for the bridge-wide counts."""
        lines: list[tuple[str, dict[str, int]]] = []
        more = 0
        with self._lock:
            n = self._next_slot
            store = self.store
            fresh = store.rejected[:n] - store.rejected_logged[:n]
            rows = np.flatnonzero(fresh.any(axis=1))
            if rows.size:
                by_slot = {t.slot: t for t in self._tracks.values()}
                for s in rows.tolist():
                    track = by_slot.get(s)
                    if track is None or now - track.rejected_log_s < REJECT_LOG_PERIOD_S:
                        continue
                    if len(lines) >= REJECT_LOG_LINES:
                        more += 1
                        continue
                    lines.append((track.uid, {T.REJECT_REASONS[r].value: int(c) for r, c in enumerate(fresh[s].tolist()) if c}))
                    track.rejected_log_s = now
                    store.rejected_logged[s] = store.rejected[s]
            totals = {r.value: int(c) for r, c in zip(T.REJECT_REASONS[T.N_VEHICLE_REJECT :], store.rejected_total[T.N_VEHICLE_REJECT :].tolist(), strict=True)}
            totals |= {f"refused_{k}": v for k, v in self.counters.vehicles_refused.items()}
            totals["sources_refused"] = self.counters.sources_refused
        for uid, counts in lines:
            log.warning("vehicle %s: messages rejected since last reported: %s", uid, ", ".join(f"{k} {v}" for k, v in counts.items()))
        if more:
            log.warning("%d more vehicles had messages rejected (see /metrics and the vehicles' 'rejected')", more)
        if any(totals.values()) and self._log_due("bridge rejections", now, totals):
            log.warning("bridge totals so far: %s", ", ".join(f"{k} {v}" for k, v in totals.items() if v))

    def _wants_version(self, track: _Track) -> bool:
        """AUTOPILOT_VERSION is asked for when a type rule needs it (or with request_streams), until it arrives."""
        if not (self.settings.type_map.needs_autopilot_version or self.settings.request_streams):
            return False
        return track.version_requests < VERSION_REQUESTS and math.isnan(self.store.latest[track.slot, T.L_VENDOR])

    def _send_requests(self, track: _Track, now: float, streams: bool, version: bool) -> None:
        """One round of requests to a vehicle, from the socket it is heard on. SET_MESSAGE_INTERVAL
        is idempotent, so a round is repeated (REQUEST_ROUNDS) rather than acknowledged: one lost
        datagram must not leave a vehicle at its default rates."""
        if track.sock_index >= len(self._socks):
            return
        out = bytearray()
        if streams:
            for msg_id, hz in REQUESTED_RATES_HZ.items():
                cmd = self._gcs.command_long_encode(track.sysid, track.compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
                out += cmd.pack(self._gcs)
        if version:
            cmd = self._gcs.command_long_encode(
                track.sysid, track.compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
            )
            out += cmd.pack(self._gcs)
        track.next_request_s = now + REQUEST_RETRY_S
        track.stream_requests += streams
        track.version_requests += version
        try:
            self._socks[track.sock_index].sendto(out, track.address)
        except OSError as err:
            log.info("cannot send requests to %s: %s", track.uid, err)

    def record_now(self) -> int:
        """Hand every vehicle's position samples since the last call to the recorder; rows written."""
        if self.recorder is None:
            return 0
        with self._lock:
            tracks = list(self._tracks.values())
        return sum(self._record_track(t) for t in tracks)

    def _record_track(self, track: _Track) -> int:
        recorder = self.recorder
        if recorder is None:
            return 0
        with self._record_lock:  # one caller at a time: rows are handed over exactly once
            with self._lock:
                rows = self._recording_rows(track)
                armed = self._armed(track.slot)
                vtype = self._vehicle_type(track)
            if rows is None or rows.shape[0] == 0:
                return 0
            track.recorded_t_s = float(rows[-1, 0])
            recorder.append(track.uid, vtype, armed, rows)
            return int(rows.shape[0])

    def _recording_rows(self, track: _Track) -> NDArray[np.float64] | None:
        """(N, 11) flight-CSV rows (t, x_d, y_d, z_d, psi_d, x, y, z, w_x, w_y, w_z) of the position
        samples newer than the last recorded one. A sample without a known position setpoint keeps
        NaN there, and the recorder drops it: a flight is only worth recording with its setpoints."""
        series = self._positions(track)
        if series is None:
            return None
        t, pos, _vel, _src = series
        new = t > track.recorded_t_s
        if not np.any(new):
            return np.empty((0, 11))
        t, pos = t[new], pos[new]
        sp_t, sp_pos, _sp_vel, sp_yaw = self._setpoints(track)
        rows = np.full((t.size, 11), np.nan)
        rows[:, 0] = t
        rows[:, 5:8] = pos
        if sp_t.size:
            k = np.searchsorted(sp_t, t, side="right") - 1  # the setpoint in force at each sample
            ok = k >= 0
            rows[ok, 1:4] = sp_pos[k[ok]]
            rows[ok, 4] = sp_yaw[k[ok]]
        w_t, wind = self._winds(track)
        rows[:, 8:11] = _interp_rows(t, w_t, wind) if w_t.size else 0.0
        # a yaw setpoint the vehicle leaves free: its own heading (ATTITUDE), else 0
        heading = self.store.latest[track.slot, T.L_YAW]
        rows[np.isnan(rows[:, 4]), 4] = 0.0 if np.isnan(heading) else float(yaw_ned_to_enu_rad(heading))
        return rows

    # --- reading -------------------------------------------------------------------------------------

    @property
    def frame(self) -> LocalFrame | None:
        """The shared ENU frame (None until a reference point is known)."""
        return self._frame

    def _ensure_frame(self, s: int | None) -> LocalFrame | None:
        """The shared frame, chosen on first need when no reference is configured: the home of the
        vehicle with the lowest system id that has sent HOME_POSITION; while none has, vehicle s's
        current fix at its home's altitude (GLOBAL_POSITION_INT alt - relative_alt)."""
        if self._frame is not None:
            return self._frame
        latest = self.store.latest
        homes = sorted((t.sysid, t.compid, t.slot) for t in self._tracks.values() if not np.isnan(latest[t.slot, T.L_HOME_T]))
        # Only validated values reach the store (tracks._apply); a point LocalFrame still refuses is
        # passed over, never adopted, and the next candidate tried.
        for _sysid, _compid, slot in homes:
            lt = latest[slot]
            self._frame = _frame_or_none(lt[T.L_HOME_LAT], lt[T.L_HOME_LON], lt[T.L_HOME_ALT])
            if self._frame is not None:
                break
        if self._frame is None and s is not None:
            gp = self.store.ring(s, Ring.GLOBAL_POSITION)
            if gp.shape[0]:
                self._frame = _frame_or_none(gp[-1, T.GP_LAT], gp[-1, T.GP_LON], gp[-1, T.GP_ALT] - gp[-1, T.GP_RELALT])
        if self._frame is not None:
            log.info("shared ENU frame: %r", self._frame)
        return self._frame

    def _origin_enu(self, s: int) -> NDArray[np.float64] | None:
        """Vehicle s's local NED origin in the shared ENU frame."""
        frame = self._ensure_frame(s)
        if frame is None:
            return None
        lt = self.store.latest[s]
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
        gp, lp = self.store.ring(s, Ring.GLOBAL_POSITION), self.store.ring(s, Ring.LOCAL_POSITION)
        if not (gp.shape[0] and lp.shape[0]):
            return None
        k = int(np.argmin(np.abs(lp[:, T.LP_TB] - gp[-1, T.GP_TB])))  # the same moment on the vehicle's own clock
        return frame.to_enu_m(gp[-1, T.GP_LAT], gp[-1, T.GP_LON], gp[-1, T.GP_ALT]) - ned_to_enu(lp[k, T.LP_X : T.LP_Z + 1])

    def _positions(self, track: _Track) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], str] | None:
        s = track.slot
        lp = self.store.ring(s, Ring.LOCAL_POSITION)
        origin = self._origin_enu(s)
        if lp.shape[0] and origin is not None:
            return lp[:, T.LP_T], origin + ned_to_enu(lp[:, T.LP_X : T.LP_Z + 1]), ned_to_enu(lp[:, T.LP_VX : T.LP_VZ + 1]), "local"
        gp = self.store.ring(s, Ring.GLOBAL_POSITION)
        frame = self._ensure_frame(s)
        if gp.shape[0] and frame is not None:
            pos = frame.to_enu_m(gp[:, T.GP_LAT], gp[:, T.GP_LON], gp[:, T.GP_ALT])
            return gp[:, T.GP_T], np.atleast_2d(pos), ned_to_enu(gp[:, T.GP_VX : T.GP_VZ + 1]), "global"
        return None

    def _setpoints(self, track: _Track) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Setpoint times, positions and velocities (shared ENU; NaN for ignored axes) and ENU yaw."""
        s = track.slot
        sp = self.store.ring(s, Ring.SETPOINT)
        origin = self._origin_enu(s)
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

    def _winds(self, track: _Track) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        wd = self.store.ring(track.slot, Ring.WIND)
        if not wd.shape[0]:
            return np.empty(0), np.empty((0, 3))
        return wd[:, T.W_T], ned_to_enu(wd[:, T.W_X : T.W_Z + 1])

    def _armed(self, s: int) -> bool:
        bm = self.store.latest[s, T.L_BASE_MODE]
        return bool(not np.isnan(bm) and int(bm) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _vehicle_type(self, track: _Track) -> str:
        lt = self.store.latest[track.slot]
        return self.settings.type_map.resolve(track.sysid, lt[T.L_TYPE], lt[T.L_AUTOPILOT], lt[T.L_VENDOR], lt[T.L_PRODUCT])

    def _link_state(self, s: int, now: float) -> LinkState:
        hb = self.store.latest[s, T.L_LAST_HB]
        if np.isnan(hb):
            return LinkState.NO_HEARTBEAT
        return LinkState.LIVE if now - hb < self.settings.stale_after_s else LinkState.STALE

    def _info(self, track: _Track, now: float) -> VehicleInfo:
        s = track.slot
        lt = self.store.latest[s]
        pos = self._positions(track)
        sp_t, sp_pos, sp_vel, sp_yaw = self._setpoints(track)
        w_t, wind = self._winds(track)
        mode = mode_name(lt[T.L_AUTOPILOT], lt[T.L_TYPE], lt[T.L_CUSTOM_MODE])
        landed_code = -1 if np.isnan(lt[T.L_LANDED]) else int(lt[T.L_LANDED])
        landed = LandedState(landed_code) if landed_code in LandedState._value2member_map_ else LandedState.UNDEFINED

        def tup(v: NDArray[np.float64]) -> tuple[float, float, float]:
            return (float(v[0]), float(v[1]), float(v[2]))

        hb = lt[T.L_LAST_HB]
        return VehicleInfo(
            uid=track.uid,
            sysid=track.sysid,
            compid=track.compid,
            address=f"{track.address[0]}:{track.address[1]}",
            vehicle_type=self._vehicle_type(track),
            link_state=self._link_state(s, now),
            armed=self._armed(s),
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
            rejected=self.store.rejected_of(s),
        )

    def _info_or_invalid(self, track: _Track, now: float) -> VehicleInfo:
        """_info, or when the vehicle's state cannot be read, what is known without it and the error
        (no position: the live cycle and the routes leave it out)."""
        try:
            return self._info(track, now)
        except Exception as err:  # one vehicle's bad state must not fail every reader
            self.counters.read_errors += 1
            if self._log_due(f"read {track.uid}", now, None):
                log.exception("vehicle %s cannot be read", track.uid)
            return self._invalid_info(track, now, f"{type(err).__name__}: {err}")

    def _invalid_info(self, track: _Track, now: float, reason: str) -> VehicleInfo:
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
            vehicle_type=safe(lambda: self._vehicle_type(track), self.settings.type_map.default),
            link_state=safe(lambda: self._link_state(track.slot, now), LinkState.NO_HEARTBEAT),
            armed=safe(lambda: self._armed(track.slot), False),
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

    def vehicles(self) -> list[VehicleInfo]:
        """Every tracked vehicle (not yet dropped), by sysid then address. A vehicle whose state
        cannot be read is listed with ``invalid_reason`` and no position; the others as usual."""
        now = self.clock()
        with self._lock:
            infos = [self._info_or_invalid(t, now) for t in self._tracks.values()]
        return sorted(infos, key=lambda v: (v.sysid, v.compid, v.address))

    def vehicle_count(self) -> int:
        """How many vehicles are tracked (cheap: no vehicle is read)."""
        with self._lock:
            return len(self._tracks)

    def link_state_counts(self) -> dict[LinkState, int]:
        """Tracked vehicles by link state, from their last HEARTBEAT times in one pass (cheap)."""
        now = self.clock()
        with self._lock:
            slots = np.fromiter((t.slot for t in self._tracks.values()), np.int64, len(self._tracks))
            hb = self.store.latest[slots, T.L_LAST_HB]
        heard = ~np.isnan(hb)
        live = heard & (now - np.where(heard, hb, 0.0) < self.settings.stale_after_s)
        return {LinkState.LIVE: int(live.sum()), LinkState.STALE: int((heard & ~live).sum()), LinkState.NO_HEARTBEAT: int((~heard).sum())}

    def _track(self, uid: str) -> _Track:
        track = self._by_uid.get(uid)
        if track is None:
            raise BridgeError(f"unknown vehicle {uid!r}")
        return track

    def vehicle(self, uid: str) -> VehicleInfo:
        with self._lock:
            return self._info_or_invalid(self._track(uid), self.clock())

    def history(self, uid: str, duration_s: float, step_s: float) -> VehicleHistory:
        """The last ``duration_s`` of a vehicle resampled every ``step_s`` (linear for position and
        wind, the setpoint in force for setpoints), ending at its newest position sample."""
        if not (duration_s > 0 and step_s > 0 and duration_s / step_s <= 100_000):
            raise BridgeError(f"history needs duration_s > 0 and step_s > 0, got {duration_s}, {step_s}")
        with self._lock:
            track = self._track(uid)
            try:
                pos = self._positions(track)
                if pos is not None:
                    t, p, _v, _src = pos
                    sp_t, sp_pos, sp_vel, sp_yaw = self._setpoints(track)
                    w_t, wind = self._winds(track)
            except Exception as err:  # its state cannot be read: a domain error for this vehicle only
                self.counters.read_errors += 1
                raise BridgeError(f"vehicle {uid!r} cannot be read: {type(err).__name__}: {err}") from err
            if pos is None:
                raise BridgeError(f"vehicle {uid!r} has sent no position yet")
        n = max(1, math.floor(min(duration_s, t[-1] - t[0]) / step_s + 1e-9) + 1)
        grid = t[-1] - step_s * np.arange(n)[::-1]
        out_pos = _interp_rows(grid, t, p)
        sp = np.full((n, 3), np.nan)
        spv = np.zeros((n, 3))
        yaw = np.full(n, np.nan)
        if sp_t.size:
            k = np.searchsorted(sp_t, grid, side="right") - 1
            ok = k >= 0
            sp[ok], spv[ok], yaw[ok] = sp_pos[k[ok]], sp_vel[k[ok]], sp_yaw[k[ok]]
        wnd = _interp_rows(grid, w_t, wind) if w_t.size else np.zeros((n, 3))
        return VehicleHistory(uid, grid, out_pos, sp, spv, yaw, wnd, bool(w_t.size))

    def decoder_counters(self) -> dict[str, int]:
        """The decoders' counters summed over the receivers and ingest()."""
        total: dict[str, int] = dict(self.decoder.counters.__dict__)
        for d in self._rx_decoders:
            for k, v in d.counters.__dict__.items():
                total[k] += v
        return total

    def rejected_by_vehicle(self) -> dict[str, dict[str, int]]:
        """The tracked vehicles that had messages rejected: vehicle id -> {RejectReason value: count} (cheap: one array read)."""
        with self._lock:
            tracks = list(self._tracks.values())
            if not tracks:
                return {}
            slots = np.fromiter((t.slot for t in tracks), np.int64, len(tracks))
            counts = self.store.rejected[slots]
        out: dict[str, dict[str, int]] = {}
        for k in np.flatnonzero(counts.any(axis=1)).tolist():
            out[tracks[k].uid] = {T.REJECT_REASONS[r].value: int(n) for r, n in enumerate(counts[k].tolist()) if n}
        return out

    def rejected_totals(self) -> dict[str, int]:
        """Messages rejected over the bridge's life, by RejectReason value (every reason)."""
        with self._lock:
            return {r.value: int(n) for r, n in zip(T.REJECT_REASONS, self.store.rejected_total.tolist(), strict=True)}

    def stats(self) -> dict[str, Any]:
        with self._lock:
            bridge = self.counters.__dict__.copy()
            bridge["vehicles_refused"] = dict(self.counters.vehicles_refused)
            return {
                "decoder": self.decoder_counters(),
                "apply": dict(zip(("applied", "out_of_order", "reboots", "ignored"), self.store.counters.tolist(), strict=True)),
                "bridge": bridge,
                "rejected": self.rejected_totals(),
                "vehicles": len(self._tracks),
                "sources": len(self._sources),
                "store_slots": self.store.capacity,
                "recorder": self.recorder.stats if self.recorder is not None else None,
                "signing": self.signing_counters(),
            }

    def signing_counters(self) -> dict[str, int]:
        """MAVLink 2 signing outcomes (service.bridge.signing.SigningCounters); all 0 with signing off."""
        return self._signing.counts() if self._signing is not None else SigningCounters().as_dict()


def _release_free_memory() -> None:
    """Give freed heap memory back to the system (glibc's malloc_trim). Large arrays are mapped and
    unmapped on their own, but glibc raises its mapping threshold after each such free (up to 32 MiB),
    so a store that grew in steps holds some of its arrays in the heap, which only trimming returns."""
    global _malloc_trim  # noqa: PLW0603 - looked up once
    if _malloc_trim is None:
        try:
            _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim: Any = None


def _frame_or_none(lat_deg: float, lon_deg: float, alt_m: float) -> LocalFrame | None:
    try:
        return LocalFrame(float(lat_deg), float(lon_deg), float(alt_m))
    except ValueError as err:
        log.warning("not a frame reference: %s", err)
        return None


def _interp_rows(t: NDArray[np.float64], tp: NDArray[np.float64], fp: NDArray[np.float64]) -> NDArray[np.float64]:
    """np.interp per column: (N,) times, samples (M,), (M, K) -> (N, K); held at the ends."""
    return np.column_stack([np.interp(t, tp, fp[:, k]) for k in range(fp.shape[1])])


def _set_rcvbuf(sock: socket.socket, size: int) -> None:
    """Ask for a big receive buffer; as root SO_RCVBUFFORCE passes net.core.rmem_max."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, size)
            return
        except PermissionError:
            pass
        except OSError as err:
            log.debug("SO_RCVBUFFORCE failed: %s", err)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
