"""The MAVLink bridge: UDP listeners in, live vehicle tracks out, flights recorded.

:class:`Bridge` ties the parts together and runs them. Listener threads (:mod:`service.bridge.udp`)
read datagrams in batches; each batch is decoded in one compiled call (:mod:`service.bridge.decode`),
screened for MAVLink 2 signing (:mod:`service.bridge.signing`), charged to its source addresses'
rate budgets (:mod:`service.bridge.sources`), given vehicles (:mod:`service.bridge.vehicles`) and
applied to the track store (:mod:`service.bridge.tracks`). A vehicle is one (source address, sysid,
compid); one sysid heard from two addresses is two vehicles, and counted as a conflict. Upkeep, every
:data:`MAINTENANCE_PERIOD_S`, chooses the shared frame, drops silent vehicles, forgets idle sources,
asks vehicles for streams (:mod:`service.bridge.commands`), records flights
(:mod:`service.bridge.recorder`) and logs rejections.

What the service reads (:meth:`Bridge.vehicles`, :meth:`Bridge.vehicle`, :meth:`Bridge.history`)
is in the shared local ENU frame on the service clock (``time.monotonic`` seconds unless a clock is
given), converted on reading (:mod:`service.bridge.view`). The settings are
:class:`~service.bridge.config.BridgeSettings`.

Hostile or faulty input is bounded at this edge: every decoded value is validated in the compiled
pass (``Limits``) and a rejected message changes nothing; messages from system id 0 are rejected;
each source address has a message-rate budget; vehicles are bounded in total and per source
address, new ones refused and counted when full; source addresses are bounded too. Memory of
dropped vehicles is given back: upkeep moves the live tracks into the lowest slots and shrinks the
store. Upkeep runs each of its steps, and each vehicle within a step, in isolation, so that one
failure cannot stop the rest, and a vehicle that cannot be read is listed with its error
(``VehicleInfo.invalid_reason``).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from service.bridge import tracks as T  # noqa: N812 - the track layout constants, read as T.L_LAST_MSG
from service.bridge.commands import REQUEST_RETRY_S, REQUEST_ROUNDS, VERSION_REQUESTS, RequestEncoder
from service.bridge.components import ComponentInfo, ComponentKind, enum_name, kind_of, vehicle_mask
from service.bridge.config import BridgeSettings
from service.bridge.decode import FIELDS, META_DATAGRAM, META_FRAME_LEN, META_FRAME_OFFSET, META_MSGID, FrameDecoder
from service.bridge.missions import MISSION_MESSAGE_IDS, MissionDownloads, VehicleMission
from service.bridge.params import PARAM_VALUE, ParamReads
from service.bridge.recorder import FlightRecorder
from service.bridge.relay import FrameScreen, FrameSink, accepted_frames
from service.bridge.signing import SignatureScreen, SigningCounters
from service.bridge.sources import SourceTable
from service.bridge.udp import UdpListeners
from service.bridge.vehicles import MIN_STORE_SLOTS, Track, TrackTable
from service.bridge.view import LinkState, TrackView, VehicleHistory, VehicleInfo, resample
from sim.frames import GeoReference
from trajcast.errors import BridgeError, UnknownVehicleError, VehicleDataError

log = logging.getLogger(__name__)

MAINTENANCE_PERIOD_S = 0.5
SYSID_CONFLICT_LOG_FIRST = 10  # sysid conflicts logged one by one; then at most one line per period
SYSID_CONFLICT_LOG_PERIOD_S = 10.0
REJECT_LOG_PERIOD_S = 10.0  # at most one line per vehicle (and per bridge-wide counter) per period
REJECT_LOG_LINES = 20  # vehicle lines per period at most; the rest are summed in one line


class RefuseReason(enum.Enum):
    """Why a new vehicle was not tracked."""

    MAX_VEHICLES = "max_vehicles"  # the bridge tracks max_vehicles already
    MAX_PER_SOURCE = "max_per_source"  # its source address has max_vehicles_per_source already
    SOURCE_GONE = "source_gone"  # its source address was forgotten while its datagrams were in flight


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
        self.settings = st = settings or BridgeSettings()
        self.clock = clock
        self.counters = BridgeCounters()
        self.store = T.TrackStore(MIN_STORE_SLOTS, st.limits)
        self.tracks = TrackTable(self.store)  # the vehicles, by key and uid, in their store slots
        self.sources = SourceTable(st.max_sources, st.rate_per_source_msg_s, st.burst_per_source_msgs)
        self.view = TrackView(self.store, st, self.tracks.by_key)  # the read side: the shared frame, conversions
        self.decoder = FrameDecoder()  # for ingest(); every receiver thread has its own
        self._rx_decoders: list[FrameDecoder] = []
        self._signing = SignatureScreen(st.signing, st.listen) if st.signing.active else None
        self._lock = threading.RLock()
        self._record_lock = threading.Lock()
        self._log_state: dict[str, tuple[float, Any]] = {}  # bounded-rate logging: key -> (last logged, snapshot)
        self._conflict_logged_s = -math.inf  # when a sysid conflict was last logged
        self._udp = UdpListeners(st.listen, st.receivers, st.rcvbuf_bytes)
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._requests = RequestEncoder()
        self.missions = MissionDownloads()  # each vehicle's mission, downloaded as it is heard
        self._mission_ids = np.array(MISSION_MESSAGE_IDS, dtype=np.int64)
        self.params = ParamReads()  # the autopilot parameters a mission forecast needs
        self.recorder: FlightRecorder | None = None
        # one of several replicas (service.scale.ingest): duplicates screened out, accepted frames handed on
        self.screen: FrameScreen | None = None
        self.relay: FrameSink | None = None

    # --- life cycle ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Bind every listener (BridgeError if one cannot), start the receive and upkeep threads."""
        if not self.settings.listen:
            raise BridgeError("at least one listen address is needed")
        self._warm_up()
        try:
            self._udp.open()
        except BridgeError:
            self.stop()
            raise
        if self.settings.record_db:
            self.recorder = FlightRecorder(self.settings.record_db, gap_s=self.settings.record_gap_s)
        self._rx_decoders = [FrameDecoder() for _ in range(self._udp.sockets)]
        self._threads += self._udp.start(self.sources.index, self._new_source, self._receive, self._receive_failed, self._stop)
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
        return self._udp.addresses

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=timeout_s)
            if t.is_alive():
                log.warning("bridge thread %s did not stop within %.1f s", t.name, timeout_s)
        self._threads.clear()
        self._udp.close()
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

    def _receive(self, sock_index: int, buf: NDArray[np.uint8], offsets: NDArray[np.int64], sizes: NDArray[np.int64], sources: NDArray[np.int32]) -> None:
        """A batch from a listener thread (service.bridge.udp)."""
        self._ingest_arrays(buf, offsets, sizes, sources, self.clock(), self._rx_decoders[sock_index], self._udp.listener_of(sock_index))

    def _receive_failed(self, sock_index: int, err: OSError) -> None:
        self.counters.receive_errors += 1
        log.debug("receive error on socket %d: %s", sock_index, err)

    def _new_source(self, addr: tuple[str, int], sock_index: int) -> int:
        """The index of a new source address, or -1 (counted) while max_sources are known."""
        with self._lock:
            src = self.sources.add(addr, sock_index)
            if src < 0:
                self.counters.sources_refused += 1
            return src

    def ingest(self, datagrams: Sequence[bytes], addresses: Sequence[tuple[str, int]], now_s: float | None = None, *, relay: bool = True) -> None:
        """Ingest datagrams as if received now from the given addresses (tests, replays, and the frames
        other replicas accepted: those with ``relay=False``, so that they are not handed on again)."""
        if len(datagrams) != len(addresses):
            raise ValueError("one address per datagram")
        if not datagrams:
            return
        known = [self.sources.index.get(a) for a in addresses]  # upkeep may forget one meanwhile: then it is new again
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
            self._ingest_arrays(buf, offsets, sizes, sources, self.clock() if now_s is None else now_s, self.decoder, relay=relay)

    def _ingest_arrays(
        self,
        buf: NDArray[np.uint8],
        offsets: NDArray[np.int64],
        sizes: NDArray[np.int64],
        sources: NDArray[np.int32],
        now_s: float,
        decoder: FrameDecoder,
        listener: int = -1,  # the listen address index the datagrams came in on; -1: ingest()
        *,
        relay: bool = True,  # hand accepted frames to self.relay (not those that came from it)
    ) -> None:
        batch = decoder.decode(buf, offsets, sizes, sources)  # outside the lock: receivers decode in parallel
        if self._signing is not None:
            batch = self._signing.screen(buf, batch, listener)  # drops what fails the signing policy before it is applied
        if self.screen is not None and batch.n:
            keep_rows = self.screen(buf, batch.meta, now_s)
            if not keep_rows.all():
                batch = dataclasses.replace(batch, n=int(keep_rows.sum()), meta=batch.meta[keep_rows], values=batch.values[keep_rows])
        with self._lock:
            self.counters.datagrams += len(offsets)
            self.counters.batches += 1
            self.sources.last_s[sources] = now_s
            if batch.n == 0:
                return
            meta, values = batch.meta, batch.values
            keys = T.vehicle_keys(meta)
            uniq, inverse, per_key = np.unique(keys, return_inverse=True, return_counts=True)
            keep = self.sources.charge(meta, uniq, per_key, now_s)
            if keep is not None:  # some source over its rate: its excess messages go (rare; the rest as usual)
                self.store.rejected_total[T.R_RATE_LIMITED] += int(keep.size - np.count_nonzero(keep))
                self.counters.rate_limited_datagrams += int(np.unique(meta[~keep, META_DATAGRAM]).size)
                meta, values = meta[keep], values[keep]
                if meta.shape[0] == 0:
                    return
                uniq, inverse, per_key = np.unique(keys[keep], return_inverse=True, return_counts=True)
            slot_of = np.empty(uniq.size, dtype=np.int64)
            by_key = self.tracks.by_key
            for k, key in enumerate(uniq.tolist()):
                track = by_key.get(key)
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
            if self.relay is not None and relay and slots.size:
                ok = self.store.value_checks(meta, values) == T.R_OK
                if ok.any():
                    self.relay(accepted_frames(buf, meta[ok], self.tracks.by_key, now_s))
            mission_rows = np.flatnonzero(np.isin(meta[:, META_MSGID], self._mission_ids))  # rare: Python per message is fine
            outgoing = self._on_mission_messages(meta, values, slots, mission_rows, now_s) if mission_rows.size else []
            param_rows = np.flatnonzero(meta[:, META_MSGID] == PARAM_VALUE)
            if param_rows.size:
                self._on_param_values(buf, meta, slots, param_rows)
        for track, datagram in outgoing:  # the next request of a download goes out at once, outside the lock
            self._send_to(track, datagram)

    def _on_mission_messages(
        self, meta: NDArray[np.int64], values: NDArray[np.float64], slots: NDArray[np.int64], rows: NDArray[np.int64], now_s: float
    ) -> list[tuple[Track, bytes]]:
        """Feed the mission messages of a batch (only those the apply pass accepted) to the downloads."""
        by_slot = {t.slot: t for t in self.tracks.by_key.values()}
        out = []
        for j in rows.tolist():
            track = by_slot.get(int(slots[j]))
            if track is None:
                continue
            msgid = int(meta[j, META_MSGID])
            fields = {name: float(values[j, k]) for k, name in enumerate(FIELDS[msgid])}
            try:
                reply = self.missions.on_message(self._key_of(track), track.sysid, track.compid, msgid, fields, now_s)
            except Exception:  # one vehicle's mission must not stop ingest
                self._upkeep_failed(f"mission message of {track.uid}", now_s)
                continue
            if reply is not None:
                out.append((track, reply))
        return out

    def _on_param_values(self, buf: NDArray[np.uint8], meta: NDArray[np.int64], slots: NDArray[np.int64], rows: NDArray[np.int64]) -> None:
        by_slot = {t.slot: t for t in self.tracks.by_key.values()}
        for j in rows.tolist():
            track = by_slot.get(int(slots[j]))
            if track is not None:
                off, n = int(meta[j, META_FRAME_OFFSET]), int(meta[j, META_FRAME_LEN])
                self.params.on_frame(self._key_of(track), bytes(buf[off : off + n]))

    @staticmethod
    def _key_of(track: Track) -> int:
        return track.source << 16 | track.sysid << 8 | track.compid

    def _send_to(self, track: Track, datagram: bytes) -> None:
        """A datagram to a vehicle from the socket it is heard on (none for ingest()'s vehicles)."""
        if not 0 <= track.sock_index < self._udp.sockets:
            return
        try:
            self._udp.send(track.sock_index, datagram, track.address)
        except OSError as err:
            log.info("cannot send to %s: %s", track.uid, err)

    def _new_track(self, key: int, now_s: float) -> Track | None:
        """A track for a new vehicle, or None (counted) when the bridge or its source is full."""
        source, sysid, compid = key >> 16, (key >> 8) & 0xFF, key & 0xFF
        entry = self.sources.entry(source)
        refused = None
        if entry is None:
            refused = RefuseReason.SOURCE_GONE
        elif len(self.tracks) >= self.settings.max_vehicles:
            refused = RefuseReason.MAX_VEHICLES
        elif self.sources.vehicles[source] >= self.settings.max_vehicles_per_source:
            refused = RefuseReason.MAX_PER_SOURCE
        if refused is not None or entry is None:
            self.counters.vehicles_refused[refused.value if refused is not None else RefuseReason.SOURCE_GONE.value] += 1
            return None
        addr, sock_index = entry
        if self.tracks.heard_elsewhere(sysid, compid):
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
        track = self.tracks.add(key, addr, sock_index, now_s)
        self.sources.vehicles[source] += 1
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
            ("missions", self._upkeep_missions),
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
            if self.view.frame is None:
                self.view.ensure_frame(None)  # from a home, if one has arrived
            self.view.learn_geoid()  # the geoid undulation, from a GPS_RAW_INT, if the frame has none yet

    def _upkeep_drop(self, now: float) -> None:
        with self._lock:
            latest = self.store.latest
            dropped = 0
            for key, track in list(self.tracks.by_key.items()):
                silent = now - latest[track.slot, T.L_LAST_MSG]
                if silent <= self.settings.drop_after_s:
                    continue
                if self.recorder is not None:  # its last samples, then the flight ends with the link
                    try:
                        self._record_track(track)
                        self.recorder.end_flight(track.uid)
                    except Exception:  # the vehicle goes all the same
                        self._upkeep_failed(f"recording of dropped {track.uid}", now)
                self.tracks.remove(key)
                self.sources.vehicles[track.source] -= 1
                self.view.forget(track.slot)
                self.missions.forget(key)
                self.params.forget(key)
                self.counters.vehicles_dropped += 1
                dropped += 1
                log.info("vehicle %s dropped: silent for %.0f s", track.uid, silent)
            if dropped:
                for src, dst in self.tracks.compact():
                    self.view.move(src, dst)

    def _upkeep_sources(self, now: float) -> None:
        """Forget source addresses with no vehicle left and no datagram for drop_after_s."""
        with self._lock:
            self.counters.sources_forgotten += self.sources.forget_idle(now, self.settings.drop_after_s)

    def _upkeep_requests(self, now: float) -> None:
        pending = []
        with self._lock:
            for t in self._split_tracks()[0]:  # components are not asked for a vehicle's streams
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

    def _upkeep_missions(self, now: float) -> None:
        """Ask new vehicles for their missions and parameters; resend unanswered requests; retry failed downloads."""
        pending: list[tuple[Track, bytes]] = []
        with self._lock:
            for t in self._split_tracks()[0]:
                if t.sock_index < 0:
                    continue
                key = self._key_of(t)
                first = self.missions.start_if_new(key, t.sysid, t.compid, now)
                if first is not None:
                    pending.append((t, first))
                reads = self.params.due(key, t.sysid, t.compid, self.store.latest[t.slot, T.L_AUTOPILOT], now)
                if reads is not None:
                    pending.append((t, reads))
            for key, datagram in self.missions.due(now):
                track = self.tracks.by_key.get(key)
                if track is not None:
                    pending.append((track, datagram))
        for track, datagram in pending:
            self._send_to(track, datagram)

    def mission(self, uid: str) -> VehicleMission:
        """What the bridge knows of a vehicle's mission (a copy; state UNKNOWN before it was asked)."""
        with self._lock:
            track = self._track(uid)
            m = self.missions.mission(self._key_of(track))
            return dataclasses.replace(m, received=list(m.received)) if m is not None else VehicleMission()

    def vehicle_params(self, uid: str) -> dict[str, float]:
        """The autopilot parameters the vehicle answered (PX4 names and SI units; service.bridge.params)."""
        with self._lock:
            return self.params.values(self._key_of(self._track(uid)))

    def mission_enu(self, uid: str) -> tuple[VehicleMission, NDArray[np.float64]]:
        """The vehicle's mission and its items' positions in the shared ENU frame (NaN where none)."""
        with self._lock:
            track = self._track(uid)
            m = self.missions.mission(self._key_of(track))
            m = dataclasses.replace(m, received=list(m.received)) if m is not None else VehicleMission()
            return m, self.view.mission_enu(track, m.items)

    def _upkeep_recording(self, now: float) -> None:
        if self.recorder is None:
            return
        with self._lock:
            tracks = self._split_tracks()[0]
        for track in tracks:
            try:
                self._record_track(track)
            except Exception:
                self._upkeep_failed(f"recording of {track.uid}", now)

    def _upkeep_log_rejections(self, now: float) -> None:
        """Rejections and refusals, summed since they were last logged: at most one line per vehicle
        per REJECT_LOG_PERIOD_S (REJECT_LOG_LINES vehicles at most, the rest in one line) and one
        line for the bridge-wide counts."""
        with self._lock:
            store = self.store
            lines, more = self.tracks.unreported_rejections(now, REJECT_LOG_PERIOD_S, REJECT_LOG_LINES)
            totals = {r.value: int(c) for r, c in zip(T.REJECT_REASONS[T.N_VEHICLE_REJECT :], store.rejected_total[T.N_VEHICLE_REJECT :].tolist(), strict=True)}
            totals |= {f"refused_{k}": v for k, v in self.counters.vehicles_refused.items()}
            totals["sources_refused"] = self.counters.sources_refused
        for uid, counts in lines:
            log.warning("vehicle %s: messages rejected since last reported: %s", uid, ", ".join(f"{k} {v}" for k, v in counts.items()))
        if more:
            log.warning("%d more vehicles had messages rejected (see /metrics and the vehicles' 'rejected')", more)
        if any(totals.values()) and self._log_due("bridge rejections", now, totals):
            log.warning("bridge totals so far: %s", ", ".join(f"{k} {v}" for k, v in totals.items() if v))

    def _wants_version(self, track: Track) -> bool:
        """AUTOPILOT_VERSION is asked for when a type rule needs it (or with request_streams), until it arrives."""
        if not (self.settings.type_map.needs_autopilot_version or self.settings.request_streams):
            return False
        return track.version_requests < VERSION_REQUESTS and math.isnan(self.store.latest[track.slot, T.L_VENDOR])

    def _send_requests(self, track: Track, now: float, streams: bool, version: bool) -> None:
        """One round of requests to a vehicle (service.bridge.commands), from the socket it is heard on."""
        if track.sock_index >= self._udp.sockets:
            return
        out = self._requests.encode(track.sysid, track.compid, streams, version)
        track.next_request_s = now + REQUEST_RETRY_S
        track.stream_requests += streams
        track.version_requests += version
        self._send_to(track, out)

    def record_now(self) -> int:
        """Hand every vehicle's position samples since the last call to the recorder; rows written."""
        if self.recorder is None:
            return 0
        with self._lock:
            tracks = list(self.tracks.by_key.values())
        return sum(self._record_track(t) for t in tracks)

    def _record_track(self, track: Track) -> int:
        recorder = self.recorder
        if recorder is None:
            return 0
        with self._record_lock:  # one caller at a time: rows are handed over exactly once
            with self._lock:
                rows = self.view.recording_rows(track, track.recorded_t_s)
                armed = self.view.armed(track.slot)
                vtype = self.view.vehicle_type(track)
            if rows is None or rows.shape[0] == 0:
                return 0
            track.recorded_t_s = float(rows[-1, 0])
            recorder.append(track.uid, vtype, armed, rows)
            return int(rows.shape[0])

    # --- reading -------------------------------------------------------------------------------------

    @property
    def frame(self) -> GeoReference | None:
        """The shared ENU frame (None until a reference point is known)."""
        return self.view.frame

    def _info_or_invalid(self, track: Track, now: float) -> VehicleInfo:
        """The vehicle's info, or when its state cannot be read, what is known without it and the
        error (no position: the live cycle and the routes leave it out)."""
        try:
            return self.view.info(track, now)
        except Exception as err:  # one vehicle's bad state must not fail every reader
            self.counters.read_errors += 1
            if self._log_due(f"read {track.uid}", now, None):
                log.exception("vehicle %s cannot be read", track.uid)
            return self.view.invalid_info(track, now, f"{type(err).__name__}: {err}")

    def _split_tracks(self) -> tuple[list[Track], list[Track]]:
        """The tracks that are vehicles and those that are other components (service.bridge.components),
        from their HEARTBEATs in one array read. Hold the lock."""
        tracks = list(self.tracks.by_key.values())
        if not tracks:
            return [], []
        slots = np.fromiter((t.slot for t in tracks), np.int64, len(tracks))
        latest = self.store.latest
        is_vehicle = vehicle_mask(latest[slots, T.L_TYPE], latest[slots, T.L_AUTOPILOT]).tolist()
        return [t for t, v in zip(tracks, is_vehicle, strict=True) if v], [t for t, v in zip(tracks, is_vehicle, strict=True) if not v]

    def vehicles(self) -> list[VehicleInfo]:
        """Every tracked vehicle (not yet dropped; not ground stations, companions or other
        components: :meth:`components`), by sysid then address. A vehicle whose state cannot be read
        is listed with ``invalid_reason`` and no position; the others as usual."""
        now = self.clock()
        with self._lock:
            infos = [self._info_or_invalid(t, now) for t in self._split_tracks()[0]]
        return sorted(infos, key=lambda v: (v.sysid, v.compid, v.address))

    def components(self) -> list[ComponentInfo]:
        """The MAVLink components heard that are not vehicles (by their HEARTBEAT), by sysid then compid."""
        now = self.clock()
        with self._lock:
            latest = self.store.latest
            out = []
            for t in self._split_tracks()[1]:
                lt = latest[t.slot]
                hb = lt[T.L_LAST_HB]
                out.append(
                    ComponentInfo(
                        uid=t.uid,
                        sysid=t.sysid,
                        compid=t.compid,
                        address=f"{t.address[0]}:{t.address[1]}",
                        kind=kind_of(lt[T.L_TYPE], lt[T.L_AUTOPILOT]),
                        mav_type=enum_name("MAV_TYPE", lt[T.L_TYPE]),
                        autopilot=enum_name("MAV_AUTOPILOT", lt[T.L_AUTOPILOT]),
                        last_heartbeat_age_s=None if math.isnan(hb) else float(now - hb),
                        messages=int(lt[T.L_MESSAGES]),
                    )
                )
        return sorted(out, key=lambda c: (c.sysid, c.compid, c.address))

    def vehicle_count(self) -> int:
        """How many vehicles are tracked, components not counted (cheap: no vehicle is read)."""
        with self._lock:
            return len(self._split_tracks()[0])

    def component_count(self) -> int:
        """How many components that are not vehicles are tracked (cheap)."""
        with self._lock:
            return len(self._split_tracks()[1])

    def link_state_counts(self) -> dict[LinkState, int]:
        """Tracked vehicles by link state, from their last HEARTBEAT times in one pass (cheap)."""
        now = self.clock()
        with self._lock:
            return self.view.link_state_counts(now, [t.slot for t in self._split_tracks()[0]])

    def _track(self, uid: str) -> Track:
        """A vehicle's track (UnknownVehicleError for an unknown id, or a component's)."""
        track = self.tracks.find(uid)
        if track is None:
            raise UnknownVehicleError(f"unknown vehicle {uid!r}")
        lt = self.store.latest[track.slot]
        kind = kind_of(lt[T.L_TYPE], lt[T.L_AUTOPILOT])
        if kind not in (ComponentKind.VEHICLE, ComponentKind.UNKNOWN):
            raise UnknownVehicleError(f"{uid!r} is not a vehicle: its HEARTBEAT says {kind.value} (see /v1/components)")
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
                series = self.view.series(track)
            except Exception as err:  # its state cannot be read: a domain error for this vehicle only
                self.counters.read_errors += 1
                raise VehicleDataError(f"vehicle {uid!r} cannot be read: {type(err).__name__}: {err}") from err
            if series is None:
                raise VehicleDataError(f"vehicle {uid!r} has no position: {self.view.position_problem(track)}")
        return resample(uid, series, duration_s, step_s)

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
            return self.tracks.rejected_by_uid()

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
                "vehicles": len(self._split_tracks()[0]),
                "components": len(self._split_tracks()[1]),
                "sources": len(self.sources),
                "store_slots": self.store.capacity,
                "recorder": self.recorder.stats if self.recorder is not None else None,
                "signing": self.signing_counters(),
            }

    def signing_counters(self) -> dict[str, int]:
        """MAVLink 2 signing outcomes (service.bridge.signing.SigningCounters); all 0 with signing off."""
        return self._signing.counts() if self._signing is not None else SigningCounters().as_dict()
