"""Each vehicle's mission, downloaded by the bridge with the MAVLink mission protocol.

The bridge (as GCS_SYSID:GCS_COMPID) asks a vehicle for its mission when it is first heard as a
vehicle, and again when the vehicle says it changed (MISSION_CURRENT's ``total`` differs from what was
downloaded, or an unsolicited MISSION_COUNT): MISSION_REQUEST_LIST, the vehicle answers MISSION_COUNT,
then each item MISSION_REQUEST_INT -> MISSION_ITEM_INT, then MISSION_ACK. Every step has a timeout
(:data:`STEP_TIMEOUT_S`) and a bounded number of retries (:data:`STEP_RETRIES`); a download that
fails is tried again after :data:`RETRY_AFTER_S`, at most :data:`MAX_ATTEMPTS` times until the
vehicle announces a change. Nothing here waits: :class:`MissionDownloads` is fed the decoded mission
messages after each ingest batch and answers with the datagrams to send (the next request goes out
at once, from the ingest path; timeouts are checked in upkeep).

Bad missions are refused, with a warning logged and the reason kept, never applied in part: a count
above :data:`MAX_MISSION_ITEMS`, an item whose coordinates are not finite or out of the WGS-84 range
(for a global frame), an item for another sequence number than asked. Other vehicles are never
affected: each vehicle has its own state machine, and only mission messages addressed to the bridge
are taken.

Coordinates are kept as the vehicle sent them (degrees and metres in the item's MAV_FRAME); placing
them in the shared frame is the reader's job (:mod:`service.live.missions`).
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from service.bridge.commands import GCS_COMPID, GCS_SYSID
from sim.frames import geodetic_problem

log = logging.getLogger(__name__)

MISSION_CURRENT, MISSION_COUNT, MISSION_ITEM_INT, MISSION_ACK = 42, 44, 73, 47
MISSION_MESSAGE_IDS = (MISSION_CURRENT, MISSION_COUNT, MISSION_ITEM_INT, MISSION_ACK)
MAX_MISSION_ITEMS = 2000  # more is refused (PX4 stores at most a few thousand; a 65,535-item announcement is hostile)
STEP_TIMEOUT_S = 1.0  # an unanswered request is sent again after this
STEP_RETRIES = 4  # resends of one request before the download fails
RETRY_AFTER_S = 20.0  # a failed download is tried again after this
MAX_ATTEMPTS = 3  # failed downloads before the bridge waits for the vehicle to announce a change

GLOBAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
RELATIVE_ALT_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})  # z above home
AMSL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})  # z above mean sea level
# Commands whose x, y are a position to fly to (NAV_*), as PX4 and ArduPilot fly them.
POSITION_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_NAV_WAYPOINT,
        mavlink.MAV_CMD_NAV_LOITER_UNLIM,
        mavlink.MAV_CMD_NAV_LOITER_TURNS,
        mavlink.MAV_CMD_NAV_LOITER_TIME,
        mavlink.MAV_CMD_NAV_LAND,
        mavlink.MAV_CMD_NAV_TAKEOFF,
        mavlink.MAV_CMD_NAV_LOITER_TO_ALT,
    }
)


class MissionState(enum.Enum):
    """Where a vehicle's mission download stands."""

    UNKNOWN = "unknown"  # not asked yet
    DOWNLOADING = "downloading"
    KNOWN = "known"  # downloaded (possibly empty)
    FAILED = "failed"  # refused, or unanswered: see the reason


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT as sent: x, y in degrees for global frames (metres for local ones), z in
    metres in the item's frame (AMSL for MAV_FRAME_GLOBAL_INT, above home for *_RELATIVE_ALT*)."""

    seq: int
    frame: int  # MAV_FRAME
    command: int  # MAV_CMD
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    autocontinue: bool

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES


@dataclass
class VehicleMission:
    """One vehicle's download state machine and what it knows."""

    state: MissionState = MissionState.UNKNOWN
    items: tuple[MissionItem, ...] = ()
    current_seq: int | None = None  # MISSION_CURRENT's seq
    announced_total: int | None = None  # MISSION_CURRENT's total (MAVLink 2 extension; None: not sent)
    reason: str | None = None  # why FAILED
    downloaded_at_s: float | None = None
    attempts: int = 0  # failed downloads since the last success or announced change
    # the download in progress
    expected: int = 0
    received: list[MissionItem] = field(default_factory=list)
    waiting_for: str = ""  # "count" or "item"
    sent_at_s: float = -math.inf
    resends: int = 0
    next_attempt_s: float = 0.0


def _item_problem(item: MissionItem) -> str | None:
    """Why an item cannot be flown or forecast, or None."""
    values = (item.param1, item.param2, item.param3, item.param4, item.z)
    if not all(math.isfinite(v) or math.isnan(v) for v in values):  # NaN params are MAVLink's "unused"
        return f"item {item.seq}: infinite parameter"
    if item.command in POSITION_COMMANDS and item.is_global:
        zero_ok = item.command in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND)  # 0/0: "here"
        if zero_ok and item.x == 0.0 and item.y == 0.0:
            return None
        alt = item.z if math.isfinite(item.z) or not zero_ok else 0.0  # takeoff and land may leave it NaN
        problem = geodetic_problem(item.x, item.y, alt)
        if problem is not None:
            return f"item {item.seq} ({_command_name(item.command)}): {problem}"
    return None


def _command_name(cmd: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    return entry.name if entry is not None else str(cmd)


class MissionDownloads:
    """The mission download of every vehicle, by the bridge's vehicle key. Not thread-safe: the
    bridge holds its lock around every call. Requests are returned as (key, datagram) to send."""

    def __init__(self) -> None:
        self._gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.by_key: dict[int, VehicleMission] = {}
        self.targets: dict[int, tuple[int, int]] = {}  # key -> (sysid, compid)

    def mission(self, key: int) -> VehicleMission | None:
        return self.by_key.get(key)

    def forget(self, key: int) -> None:
        self.by_key.pop(key, None)
        self.targets.pop(key, None)

    # --- what the vehicles sent ----------------------------------------------------------------------

    def on_message(self, key: int, sysid: int, compid: int, msgid: int, f: dict[str, float], now_s: float) -> bytes | None:
        """One decoded mission message of vehicle ``key``; returns the datagram to send next, if any."""
        m = self.by_key.setdefault(key, VehicleMission())
        self.targets[key] = (sysid, compid)
        if msgid == MISSION_CURRENT:
            return self._on_current(key, m, f, now_s)
        if int(f.get("target_system", -1)) != GCS_SYSID or int(f.get("mission_type", 0)) != mavlink.MAV_MISSION_TYPE_MISSION:
            return None  # addressed to someone else, or a fence / rally list
        if msgid == MISSION_COUNT:
            return self._on_count(key, m, int(f["count"]), now_s)
        if msgid == MISSION_ITEM_INT and m.state is MissionState.DOWNLOADING and m.waiting_for == "item":
            return self._on_item(key, m, f, now_s)
        return None

    def _on_current(self, key: int, m: VehicleMission, f: dict[str, float], now_s: float) -> bytes | None:
        m.current_seq = int(f["seq"])
        total = int(f["total"])
        # total is a MAVLink 2 extension (0 when not sent, as truncation makes it): a change is news
        if not total or total == m.announced_total:
            return None
        m.announced_total = total
        if m.state is MissionState.DOWNLOADING or (m.state is MissionState.KNOWN and total == len(m.items)):
            return None
        m.attempts = 0
        return self._start(key, m, now_s)

    def _on_count(self, key: int, m: VehicleMission, count: int, now_s: float) -> bytes | None:
        if m.state is not MissionState.DOWNLOADING or m.waiting_for != "count":
            m.attempts = 0  # unsolicited: the vehicle announces a new mission
        if count > MAX_MISSION_ITEMS:
            why = f"MISSION_COUNT announces {count} items, more than the {MAX_MISSION_ITEMS} accepted"
            return self._fail(key, m, now_s, why, ack=mavlink.MAV_MISSION_NO_SPACE)
        m.state, m.expected, m.received = MissionState.DOWNLOADING, count, []
        return self._done(key, m, now_s) if count == 0 else self._request_item(key, m, now_s)

    def _on_item(self, key: int, m: VehicleMission, f: dict[str, float], now_s: float) -> bytes | None:
        seq = int(f["seq"])
        if seq != len(m.received):
            return None  # a duplicate or a stray: the request for the one wanted is resent on timeout
        frame = int(f["frame"])
        scale = 1e-7 if frame in GLOBAL_FRAMES else 1.0
        item = MissionItem(
            seq, frame, int(f["command"]), f["param1"], f["param2"], f["param3"], f["param4"], f["x"] * scale, f["y"] * scale, f["z"], bool(f["autocontinue"])
        )
        problem = _item_problem(item)
        if problem is not None:
            return self._fail(key, m, now_s, f"refused: {problem}", ack=mavlink.MAV_MISSION_INVALID)
        m.received.append(item)
        return self._done(key, m, now_s) if len(m.received) == m.expected else self._request_item(key, m, now_s)

    # --- what the bridge asks ------------------------------------------------------------------------

    def start_if_new(self, key: int, sysid: int, compid: int, now_s: float) -> bytes | None:
        """A vehicle heard for the first time (or never asked): its mission is asked for."""
        self.targets[key] = (sysid, compid)
        m = self.by_key.setdefault(key, VehicleMission())
        if m.state is MissionState.UNKNOWN:
            return self._start(key, m, now_s)
        return None

    def due(self, now_s: float) -> list[tuple[int, bytes]]:
        """Resends of unanswered requests, failures of those that ran out, and retries of failed
        downloads (upkeep calls this)."""
        out = []
        for key, m in self.by_key.items():
            if m.state is MissionState.DOWNLOADING and now_s - m.sent_at_s >= STEP_TIMEOUT_S:
                if m.resends >= STEP_RETRIES:
                    what = "MISSION_COUNT" if m.waiting_for == "count" else f"item {len(m.received)} of {m.expected}"
                    self._fail(key, m, now_s, f"no answer: {what} not received after {STEP_RETRIES + 1} requests {STEP_TIMEOUT_S:g} s apart")
                    continue
                m.resends += 1
                out.append((key, self._resend(key, m, now_s)))
            elif m.state is MissionState.FAILED and m.attempts < MAX_ATTEMPTS and now_s >= m.next_attempt_s:
                out.append((key, self._start(key, m, now_s)))
        return out

    def _start(self, key: int, m: VehicleMission, now_s: float) -> bytes:
        m.state, m.waiting_for, m.resends, m.received, m.expected = MissionState.DOWNLOADING, "count", 0, [], 0
        return self._resend(key, m, now_s)

    def _resend(self, key: int, m: VehicleMission, now_s: float) -> bytes:
        sysid, compid = self.targets[key]
        m.sent_at_s = now_s
        gcs = self._gcs
        if m.waiting_for == "count":
            msg = gcs.mission_request_list_encode(sysid, compid, mavlink.MAV_MISSION_TYPE_MISSION)
        else:
            msg = gcs.mission_request_int_encode(sysid, compid, len(m.received), mavlink.MAV_MISSION_TYPE_MISSION)
        return bytes(msg.pack(gcs))

    def _request_item(self, key: int, m: VehicleMission, now_s: float) -> bytes:
        m.waiting_for, m.resends = "item", 0
        return self._resend(key, m, now_s)

    def _ack(self, key: int, result: int) -> bytes:
        sysid, compid = self.targets[key]
        return bytes(self._gcs.mission_ack_encode(sysid, compid, result, mavlink.MAV_MISSION_TYPE_MISSION).pack(self._gcs))

    def _done(self, key: int, m: VehicleMission, now_s: float) -> bytes:
        m.state, m.items, m.reason, m.downloaded_at_s, m.attempts = MissionState.KNOWN, tuple(m.received), None, now_s, 0
        m.received, m.waiting_for = [], ""
        log.info("vehicle key %#x: mission of %d items downloaded", key, len(m.items))
        return self._ack(key, mavlink.MAV_MISSION_ACCEPTED)

    def _fail(self, key: int, m: VehicleMission, now_s: float, reason: str, ack: int | None = None) -> bytes | None:
        m.state, m.reason, m.items, m.received, m.waiting_for = MissionState.FAILED, reason, (), [], ""
        m.attempts += 1
        m.next_attempt_s = now_s + RETRY_AFTER_S
        sysid, compid = self.targets[key]
        log.warning("vehicle %d:%d: mission download failed: %s", sysid, compid, reason)
        return self._ack(key, ack) if ack is not None else None
