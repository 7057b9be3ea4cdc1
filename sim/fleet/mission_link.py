"""The MAVLink mission protocol of the simulated vehicles, as PX4 speaks it (``mavlink_mission.cpp``).

One :class:`MissionProtocol` serves every vehicle of a :class:`~sim.fleet.link.FleetLink`; each
vehicle has its own transfer state and stored mission, so nothing one vehicle is sent reaches
another.

- **Upload** (the vehicle receives): MISSION_COUNT -> MISSION_REQUEST_INT for each item ->
  MISSION_ITEM_INT (or MISSION_ITEM, degrees) -> MISSION_ACK. The vehicle asks again for an item
  that does not come within 0.25 s (PX4's retry timeout; of fleet time and of wall-clock time both,
  as a client's own timeouts run on the wall clock and count the requests it gets again) and gives
  the transfer up 5 s of fleet time after it last heard from the partner (PX4's protocol timeout),
  with a STATUSTEXT "Operation timeout"; the mission it had stays. A count above :data:`MAX_MISSION_ITEMS` is refused with
  MAV_MISSION_NO_SPACE, a count of 0 clears the mission. Each item is checked as it arrives (see
  :func:`to_nav_item`); the first bad one ends the transfer with its MISSION_ACK error and a logged
  warning, and the mission the vehicle had stays.
- **Download** (the vehicle sends): MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT (or
  MISSION_REQUEST) -> MISSION_ITEM_INT (MISSION_ITEM) -> MISSION_ACK; the items come back as they were
  uploaded, ``current`` set on the vehicle's current item.
- An upload asks with MISSION_REQUEST_INT; a partner that answers it with MISSION_ACK
  MAV_MISSION_UNSUPPORTED is asked with MISSION_REQUEST instead (and the other way round), as PX4 does.
  An upload answered with MISSION_ITEM (degrees) goes on in that form.
- MISSION_CLEAR_ALL, MISSION_SET_CURRENT (answered with MISSION_CURRENT at once, as MAVSDK waits for),
  MISSION_ACK (ends a download; MAV_MISSION_OPERATION_CANCELLED cancels an upload).
- **Geofence and rally points** (mission_type 1, 2): not supported. An upload is refused with
  MAV_MISSION_UNSUPPORTED, a download gets a count of 0 (there is none), clearing them is accepted;
  AUTOPILOT_VERSION does not advertise MAV_PROTOCOL_CAPABILITY_MISSION_FENCE / _RALLY. Other
  mission types are refused with MAV_MISSION_INVALID, as PX4 does.
- **Progress**: MISSION_CURRENT streams at 1 Hz (PX4) and goes out at once when the current item or
  the mission state changes; MISSION_ITEM_REACHED goes out when an item is done and again with the
  next 10 MISSION_CURRENT (PX4 repeats it so that a lost datagram does not lose it).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.mission import NavItem, NavKind, SpeedKind
from sim.fleet.px4 import FlightMode
from sim.fleet.stack import CommandResult
from sim.frames import LocalFrame, yaw_ned_to_enu_rad

if TYPE_CHECKING:
    from sim.fleet.link import FleetLink

log = logging.getLogger(__name__)

MAX_MISSION_ITEMS = 500  # PX4's limit is board-configurable (CONFIG_NUM_MISSION_ITMES_SUPPORTED); the fleet keeps 500
RETRY_S = 0.25  # PX4 MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT: ask again for an item that did not come
TIMEOUT_S = 5.0  # PX4 MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT: give a transfer up after this silence
REACHED_REPEATS = 10  # MISSION_ITEM_REACHED sent again with this many MISSION_CURRENT
MAX_DISTANCE_M = 100_000.0  # a mission position farther than this from home is refused
ALT_RANGE_M = (-1_000.0, 10_000.0)  # relative altitudes outside are refused
UINT16_MAX = 65535
MISSION_PLANNER_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER: PX4 answers mission messages addressed to it too

GLOBAL_FRAMES_AMSL = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
GLOBAL_FRAMES_RELATIVE = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
GLOBAL_FRAMES = GLOBAL_FRAMES_AMSL | GLOBAL_FRAMES_RELATIVE

MESSAGE_IDS = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_MISSION_COUNT,
        mavlink.MAVLINK_MSG_ID_MISSION_ITEM,
        mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT,
        mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
        mavlink.MAVLINK_MSG_ID_MISSION_REQUEST,
        mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
        mavlink.MAVLINK_MSG_ID_MISSION_ACK,
        mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
        mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
    }
)


class MissionAck(enum.IntEnum):
    """MISSION_ACK.type (MAV_MISSION_RESULT)."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


class MissionType(enum.IntEnum):
    MISSION = 0
    FENCE = 1
    RALLY = 2
    ALL = 255


class TransferState(enum.Enum):
    IDLE = "idle"
    RECEIVING = "receiving"  # an upload: the vehicle asks for items
    SENDING = "sending"  # a download: the vehicle sends items


@dataclass(frozen=True)
class StoredItem:
    """A mission item as it was uploaded (MISSION_ITEM_INT fields; x, y in degE7), for download."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class Transfer:
    """One vehicle's mission transfer."""

    state: TransferState = TransferState.IDLE
    partner: tuple[int, int] = (0, 0)  # system, component
    addr: tuple[str, int] = ("", 0)
    mission_type: int = MissionType.MISSION
    count: int = 0
    next_seq: int = 0
    items: list[StoredItem] = field(default_factory=list)
    nav: list[NavItem] = field(default_factory=list)
    current: int = 0
    int_mode: bool = True
    last_sent_s: float = 0.0
    last_sent_wall_s: float = 0.0
    last_heard_s: float = 0.0
    done_count: int = -1  # the count of the last upload accepted (a repeated last item is acknowledged again)


class ItemError(ValueError):
    """A mission item the vehicle refuses: the MISSION_ACK type and why."""

    def __init__(self, ack: MissionAck, reason: str) -> None:
        super().__init__(reason)
        self.ack = ack


def _finite_or(value: float, default: float) -> float:
    return float(value) if math.isfinite(value) else default


def to_nav_item(item: StoredItem, home: LocalFrame) -> NavItem:
    """Check a mission item and give its local form; :class:`ItemError` with PX4's MISSION_ACK
    type if the vehicle cannot fly it. Positions (frames GLOBAL*, altitude AMSL or above home;
    x, y in degE7) become local ENU through the vehicle's home frame; lat = lon = 0 on a land or
    takeoff item means "where the vehicle is"."""
    try:
        kind = NavKind(item.command)
    except ValueError:
        raise ItemError(MissionAck.UNSUPPORTED, f"command {item.command} is not supported") from None
    p1, p2, _p3, p4 = item.params
    positional = kind in (NavKind.WAYPOINT, NavKind.LOITER_UNLIM, NavKind.LOITER_TIME, NavKind.LAND, NavKind.TAKEOFF)
    if positional and item.frame not in GLOBAL_FRAMES:
        raise ItemError(MissionAck.UNSUPPORTED_FRAME, f"frame {item.frame} (a position item needs a global frame)")
    if not positional and item.frame not in GLOBAL_FRAMES | {mavlink.MAV_FRAME_MISSION}:
        raise ItemError(MissionAck.UNSUPPORTED_FRAME, f"frame {item.frame}")
    if kind is NavKind.CHANGE_SPEED:
        if not (math.isfinite(p1) and p1 in tuple(SpeedKind)):
            raise ItemError(MissionAck.INVALID_PARAM1, f"speed type {p1}")
        if not (math.isfinite(p2) and (p2 > 0.0 or p2 in (-1.0, -2.0))):
            raise ItemError(MissionAck.INVALID_PARAM2, f"speed {p2}")
        return NavItem(kind, speed_kind=SpeedKind(int(p1)), speed_m_s=float(p2), autocontinue=bool(item.autocontinue))
    if kind is NavKind.RETURN_TO_LAUNCH:
        return NavItem(kind, autocontinue=bool(item.autocontinue))
    if kind is NavKind.DELAY:
        if not (math.isfinite(p1) and p1 >= 0.0):
            raise ItemError(MissionAck.INVALID_PARAM1, f"delay {p1} s (a time of day is not supported)")
        return NavItem(kind, hold_s=float(p1), autocontinue=bool(item.autocontinue))
    pos = _position(item, kind, home)
    hold = 0.0
    if kind is NavKind.WAYPOINT:
        hold = max(_finite_or(p1, 0.0), 0.0)
    elif kind is NavKind.LOITER_TIME:
        if not (math.isfinite(p1) and p1 >= 0.0):
            raise ItemError(MissionAck.INVALID_PARAM1, f"loiter time {p1} s")
        hold = float(p1)
    radius = _finite_or(p2, math.nan) if kind is NavKind.WAYPOINT else math.nan
    yaw = float(yaw_ned_to_enu_rad(math.radians(p4))) if math.isfinite(p4) and kind in (NavKind.WAYPOINT, NavKind.LOITER_TIME) else math.nan
    return NavItem(kind, pos, hold, radius if radius > 0 else math.nan, yaw, autocontinue=bool(item.autocontinue))


def _position(item: StoredItem, kind: NavKind, home: LocalFrame) -> tuple[float, float, float]:
    lat, lon, z = item.x * 1e-7, item.y * 1e-7, float(item.z)
    here = item.x == 0 and item.y == 0 and kind in (NavKind.LAND, NavKind.TAKEOFF)
    if not here:
        if not -90.0 <= lat <= 90.0:
            raise ItemError(MissionAck.INVALID_PARAM5_X, f"latitude {lat:.7f}")
        if not -180.0 <= lon <= 180.0:
            raise ItemError(MissionAck.INVALID_PARAM6_Y, f"longitude {lon:.7f}")
    if kind in (NavKind.LAND, NavKind.TAKEOFF) and not math.isfinite(z):
        z = math.nan  # takeoff: MIS_TAKEOFF_ALT; land: the altitude is the ground's
    elif not math.isfinite(z):
        raise ItemError(MissionAck.INVALID_PARAM7, f"altitude {z}")
    rel = z - home.alt_m if item.frame in GLOBAL_FRAMES_AMSL else z
    if math.isfinite(rel) and not ALT_RANGE_M[0] <= rel <= ALT_RANGE_M[1]:
        raise ItemError(MissionAck.INVALID_PARAM7, f"altitude {rel:.1f} m above home")
    if here:
        return (math.nan, math.nan, rel)
    enu = home.to_enu_m(lat, lon, home.alt_m + (rel if math.isfinite(rel) else 0.0))
    if math.hypot(enu[0], enu[1]) > MAX_DISTANCE_M:
        raise ItemError(MissionAck.INVALID_PARAM5_X, f"{math.hypot(enu[0], enu[1]) / 1000:.0f} km from home (at most {MAX_DISTANCE_M / 1000:.0f} km)")
    return (float(enu[0]), float(enu[1]), float(enu[2]) if math.isfinite(rel) else math.nan)


def _stored(msg: mavlink.MAVLink_message) -> StoredItem:
    """A MISSION_ITEM_INT as stored; a MISSION_ITEM (degrees) in the same form. ValueError if a float
    latitude or longitude cannot be one (NaN, out of the int32 range)."""
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT:
        x, y = int(msg.x), int(msg.y)
    else:
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
            bad = MissionAck.INVALID_PARAM5_X if not math.isfinite(msg.x) else MissionAck.INVALID_PARAM6_Y
            raise ItemError(bad, f"latitude / longitude {msg.x}, {msg.y}")
        x, y = round(msg.x * 1e7), round(msg.y * 1e7)
        if abs(x) >= 2**31 or abs(y) >= 2**31:
            raise ItemError(MissionAck.INVALID_PARAM5_X if abs(x) >= 2**31 else MissionAck.INVALID_PARAM6_Y, f"latitude / longitude {msg.x}, {msg.y}")
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    return StoredItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue), params, x, y, float(msg.z))


class MissionProtocol:
    """The mission protocol of every vehicle of a link: transfers, stored missions, progress."""

    def __init__(self, link: FleetLink) -> None:
        self.link = link
        n = link.fleet.n
        self.homes = [LocalFrame(v.home_lat_deg, v.home_lon_deg, v.home_alt_m) for v in link.fleet.vehicles]
        self.stored: list[list[StoredItem]] = [[] for _ in range(n)]
        self.transfers = [Transfer() for _ in range(n)]
        self._busy: set[int] = set()  # vehicles with a transfer under way
        self.reached_repeats = np.full(n, REACHED_REPEATS, dtype=np.int64)
        self.sent_current = np.full(n, -1, dtype=np.int64)  # what the last MISSION_CURRENT said
        self.sent_state = np.full(n, -1, dtype=np.int64)
        self.sent_total = np.full(n, -1, dtype=np.int64)

    # --- receiving ----------------------------------------------------------------------------------

    def handle(self, i: int, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        """A mission message for vehicle i (already checked to be addressed to it)."""
        mid = msg.get_msgId()
        tr = self.transfers[i]
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = int(getattr(msg, "mission_type", 0))
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_COUNT:
            self._on_count(i, int(msg.count), mission_type, partner, addr)
        elif mid in (mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM):
            self._on_item(i, msg, mission_type, partner, addr)
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            self._on_request_list(i, mission_type, partner, addr)
        elif mid in (mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST):
            self._on_request(i, int(msg.seq), mission_type, mid == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT, partner, addr)
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_ACK:
            if tr.state is not TransferState.IDLE and partner == tr.partner and mission_type == tr.mission_type:
                if tr.state is TransferState.RECEIVING and msg.type == MissionAck.UNSUPPORTED:
                    tr.int_mode = not tr.int_mode  # the partner does not speak this form: PX4 asks in the other
                    self._request(i)
                elif tr.state is TransferState.SENDING or msg.type == MissionAck.OPERATION_CANCELLED:
                    self._idle(i)  # a download acknowledged, or an upload cancelled
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            self._on_clear(i, mission_type, partner, addr)
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT:
            self._on_set_current(i, int(msg.seq), addr)

    def _on_count(self, i: int, count: int, mission_type: int, partner: tuple[int, int], addr: tuple[str, int]) -> None:
        tr, now = self.transfers[i], self.link.fleet.t_s
        if tr.state is TransferState.RECEIVING and partner == tr.partner and tr.next_seq == 0 and count == tr.count:
            tr.last_heard_s = now  # our first request was lost: ask again
            self._request(i)
            return
        if tr.state is not TransferState.IDLE:
            self._ack(i, partner, addr, MissionAck.ERROR, mission_type, "busy with another transfer")
            return
        if mission_type in (MissionType.FENCE, MissionType.RALLY):
            self._ack(i, partner, addr, MissionAck.UNSUPPORTED, mission_type, f"{MissionType(mission_type).name.lower()} upload: not supported")
            return
        if mission_type != MissionType.MISSION:
            self._ack(i, partner, addr, MissionAck.INVALID, mission_type, f"mission type {mission_type}")
            return
        if count > MAX_MISSION_ITEMS:
            self._ack(i, partner, addr, MissionAck.NO_SPACE, mission_type, f"{count} items, at most {MAX_MISSION_ITEMS}")
            return
        if count == 0:
            self._commit(i, [], [], 0)
            self._ack(i, partner, addr, MissionAck.ACCEPTED, mission_type)
            return
        tr.state, tr.partner, tr.addr, tr.mission_type = TransferState.RECEIVING, partner, addr, mission_type
        tr.count, tr.next_seq, tr.items, tr.nav, tr.current, tr.int_mode = count, 0, [], [], 0, True
        tr.last_heard_s = now
        self._busy.add(i)
        self._request(i)

    def _on_item(self, i: int, msg: mavlink.MAVLink_message, mission_type: int, partner: tuple[int, int], addr: tuple[str, int]) -> None:
        tr = self.transfers[i]
        if tr.state is not TransferState.RECEIVING or partner != tr.partner:
            if tr.state is TransferState.IDLE and partner == tr.partner and int(msg.seq) == tr.done_count - 1:
                self._ack(i, partner, addr, MissionAck.ACCEPTED, mission_type)  # our ACK was lost; the last item came again
            else:
                self._ack(i, partner, addr, MissionAck.ERROR, mission_type, f"item {msg.seq} without an upload")
            return
        tr.last_heard_s = self.link.fleet.t_s
        if mission_type != tr.mission_type:
            self._refuse_upload(i, MissionAck.ERROR, f"item {msg.seq} of mission type {mission_type}")
            return
        if int(msg.seq) != tr.next_seq:
            return  # not the one asked for: PX4 ignores it, the retry asks again
        tr.int_mode = msg.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT
        try:
            item = _stored(msg)
            nav = to_nav_item(item, self.homes[i])
        except ItemError as err:
            self._refuse_upload(i, err.ack, f"item {msg.seq}: {err}")
            return
        tr.items.append(item)
        tr.nav.append(nav)
        if item.current and not any(it.current for it in tr.items[:-1]):
            tr.current = item.seq
        tr.next_seq += 1
        if tr.next_seq < tr.count:
            self._request(i)
            return
        self._commit(i, tr.items, tr.nav, tr.current)
        log.info("vehicle %d: mission of %d items uploaded by %d/%d", self.link.sysids[i], tr.count, *tr.partner)
        tr.done_count = tr.count
        self._ack(i, tr.partner, tr.addr, MissionAck.ACCEPTED, tr.mission_type)
        self._idle(i)

    def _on_request_list(self, i: int, mission_type: int, partner: tuple[int, int], addr: tuple[str, int]) -> None:
        tr = self.transfers[i]
        if tr.state is TransferState.RECEIVING or (tr.state is TransferState.SENDING and partner != tr.partner):
            log.info("vehicle %d: mission download request from %d/%d ignored: busy", self.link.sysids[i], *partner)
            return
        count = len(self.stored[i]) if mission_type == MissionType.MISSION else 0  # no fence, no rally points
        if count:
            tr.state, tr.partner, tr.addr, tr.mission_type, tr.count = TransferState.SENDING, partner, addr, mission_type, count
            tr.last_heard_s = self.link.fleet.t_s
            self._busy.add(i)
        else:
            self._idle(i)
        self._send(i, addr, self.link.mav[i].mission_count_encode(partner[0], partner[1], count, mission_type))

    def _on_request(self, i: int, seq: int, mission_type: int, int_mode: bool, partner: tuple[int, int], addr: tuple[str, int]) -> None:
        tr = self.transfers[i]
        if tr.state is not TransferState.SENDING or partner != tr.partner or mission_type != tr.mission_type:
            return  # PX4 ignores requests outside a download (some OSDs send them)
        tr.last_heard_s = self.link.fleet.t_s
        if not 0 <= seq < len(self.stored[i]):
            self._idle(i)
            self._ack(i, partner, addr, MissionAck.ERROR, mission_type, f"request for item {seq} of {len(self.stored[i])}")
            return
        item = self.stored[i][seq]
        current = int(seq == self.link.fleet.missions.seq[i])
        mav = self.link.mav[i]
        head = (partner[0], partner[1], seq, item.frame, item.command, current, item.autocontinue, *item.params)
        if int_mode:
            out = mav.mission_item_int_encode(*head, item.x, item.y, item.z, mission_type)
        else:
            out = mav.mission_item_encode(*head, item.x * 1e-7, item.y * 1e-7, item.z, mission_type)
        self._send(i, addr, out)

    def _on_clear(self, i: int, mission_type: int, partner: tuple[int, int], addr: tuple[str, int]) -> None:
        if self.transfers[i].state is not TransferState.IDLE:
            log.info("vehicle %d: MISSION_CLEAR_ALL from %d/%d ignored: busy", self.link.sysids[i], *partner)
            return
        if mission_type not in tuple(MissionType):
            self._ack(i, partner, addr, MissionAck.INVALID, mission_type, f"mission type {mission_type}")
            return
        if mission_type in (MissionType.MISSION, MissionType.ALL):
            self._commit(i, [], [], 0)
        self._ack(i, partner, addr, MissionAck.ACCEPTED, mission_type)

    def _on_set_current(self, i: int, seq: int, addr: tuple[str, int]) -> None:
        if self.transfers[i].state is not TransferState.IDLE:
            return
        if self.link.fleet.set_mission_current(i, seq) is not CommandResult.ACCEPTED:
            log.warning("vehicle %d: MISSION_SET_CURRENT %d: not in the mission (%d items)", self.link.sysids[i], seq, len(self.stored[i]))
            self._statustext(i, addr, "WPM: WP CURR CMD: Not in list")
            return
        self._send(i, addr, self.current_message(i))

    # --- the vehicle's side ------------------------------------------------------------------------------

    def _commit(self, i: int, items: list[StoredItem], nav: list[NavItem], current: int) -> None:
        self.stored[i] = list(items)
        self.link.fleet.load_mission(i, nav, current)

    def _request(self, i: int) -> None:
        tr = self.transfers[i]
        mav = self.link.mav[i]
        encode = mav.mission_request_int_encode if tr.int_mode else mav.mission_request_encode
        tr.last_sent_s = self.link.fleet.t_s
        tr.last_sent_wall_s = time.monotonic()
        self._send(i, tr.addr, encode(tr.partner[0], tr.partner[1], tr.next_seq, tr.mission_type))

    def _refuse_upload(self, i: int, ack: MissionAck, reason: str) -> None:
        tr = self.transfers[i]
        self._ack(i, tr.partner, tr.addr, ack, tr.mission_type, reason)
        self._statustext(i, tr.addr, f"IGN MISSION_ITEM: {ack.name}")
        self._idle(i)

    def _idle(self, i: int) -> None:
        tr = self.transfers[i]
        tr.state = TransferState.IDLE
        tr.items, tr.nav = [], []
        self._busy.discard(i)

    def _ack(self, i: int, partner: tuple[int, int], addr: tuple[str, int], ack: MissionAck, mission_type: int, reason: str = "") -> None:
        if ack is not MissionAck.ACCEPTED:
            log.warning("vehicle %d: mission from %d/%d refused, %s: %s", self.link.sysids[i], partner[0], partner[1], ack.name, reason)
        self._send(i, addr, self.link.mav[i].mission_ack_encode(partner[0], partner[1], int(ack), mission_type))

    def _statustext(self, i: int, addr: tuple[str, int], text: str) -> None:
        self._send(i, addr, self.link.mav[i].statustext_encode(mavlink.MAV_SEVERITY_CRITICAL, text.encode()[:50]))

    def _send(self, i: int, addr: tuple[str, int], msg: mavlink.MAVLink_message) -> None:
        self.link.reply(i, msg, addr)

    def tick(self) -> None:
        """Once a period: ask again for items that did not come, give up silent transfers."""
        if not self._busy:
            return
        now = self.link.fleet.t_s
        for i in sorted(self._busy):  # transfers under way: a handful at most
            tr = self.transfers[i]
            if now - tr.last_heard_s > TIMEOUT_S:
                log.warning("vehicle %d: mission %s with %d/%d timed out after %.1f s of silence", self.link.sysids[i], tr.state.value, *tr.partner, TIMEOUT_S)
                self._statustext(i, tr.addr, "Operation timeout")
                self._idle(i)
            elif tr.state is TransferState.RECEIVING and now - tr.last_sent_s > RETRY_S and time.monotonic() - tr.last_sent_wall_s > RETRY_S:
                self._request(i)

    # --- progress ------------------------------------------------------------------------------------------

    def current_message(self, i: int) -> mavlink.MAVLink_message:
        """MISSION_CURRENT of vehicle i now (and what it said is remembered)."""
        f = self.link.fleet
        m = f.missions
        in_mission = f.mode == FlightMode.MISSION
        state = int(m.state(in_mission)[i])
        count = int(m.count[i])
        self.sent_current[i], self.sent_state[i], self.sent_total[i] = m.seq[i], state, count
        mode = 1 if in_mission[i] else 2  # MISSION_CURRENT.mission_mode: 1 in mission mode, 2 suspended
        return self.link.mav[i].mission_current_encode(int(m.seq[i]), count if count > 0 else UINT16_MAX, state, mode)

    def before_send(self, stream_k: int) -> None:
        """Before a period's telemetry: MISSION_CURRENT due at once where the current item or the state
        changed; MISSION_ITEM_REACHED for the items done, and repeated with the next MISSION_CURRENT."""
        f, link = self.link.fleet, self.link
        m = f.missions
        if not m.count.any() and not (self.sent_total > 0).any():
            return  # no mission anywhere, and every vehicle has said so: nothing can change (scripted fleets)
        state = m.state(f.mode == FlightMode.MISSION)
        changed = (m.seq != self.sent_current) | (state != self.sent_state) | (m.count != self.sent_total)
        if changed.any():
            link.next_s[changed, stream_k] = f.t_s
        repeat = (link.next_s[:, stream_k] <= f.t_s + 1e-9) & (self.reached_repeats < REACHED_REPEATS) & (m.reached_seq >= 0)
        for i in np.flatnonzero(repeat).tolist():
            link.queue(i, link.mav[i].mission_item_reached_encode(int(m.reached_seq[i])))
            self.reached_repeats[i] += 1
        for i, seq in m.reached_events:  # items done this period: reported now, repeated from the next MISSION_CURRENT on
            link.queue(i, link.mav[i].mission_item_reached_encode(seq))
            self.reached_repeats[i] = 0
        m.reached_events.clear()
