"""The MAVLink 2 side of the simulated fleet: what each vehicle sends and how it answers commands.

Every vehicle has its own UDP socket, its own system id (component 1), its own sequence numbers,
and speaks like PX4 SITL: telemetry streams at PX4's Onboard-link rates (changeable with
MAV_CMD_SET_MESSAGE_INTERVAL), COMMAND_ACK for every command addressed to it, replies to whoever
sent the command. As PX4 does, the messages a vehicle has due in one period leave in one UDP
datagram. The frame conversions (ENU -> NED, local -> WGS-84) happen here and in the two modules
this one hands messages to, through :mod:`sim.frames`: the mission protocol
(:mod:`sim.fleet.mission_link`) and the commands and setpoints that fly a vehicle somewhere
(:mod:`sim.fleet.nav_link`). :mod:`sim.fleet.stack` knows nothing of MAVLink.
"""

from __future__ import annotations

import errno
import logging
import math
import selectors
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet import mission_link, nav_link
from sim.fleet.mission_link import MissionProtocol
from sim.fleet.nav_link import Guidance
from sim.fleet.px4 import PARAM_RANGES, FlightMode, split_custom_mode
from sim.fleet.stack import CommandResult, Fleet
from sim.fleet.telemetry import CAPABILITIES, DEFAULT_RATES_HZ, ON_REQUEST, PX4_VERSION, STREAMS, Snapshot, Stream
from sim.frames import LocalFrame, ecef_to_geodetic, enu_rotation, geodetic_to_ecef_m

log = logging.getLogger(__name__)

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
MAX_DATAGRAM_BYTES = 1400  # below a 1500-byte MTU, as PX4 keeps its UDP packets
PEER_TIMEOUT_S = 10.0  # a client that sent nothing for this long gets no more streams
MAX_PEERS = 8
MAX_CATCH_UP_PERIODS = 10  # behind by more than this many periods, the schedule slips instead of bursting
HEARTBEAT_MAX_WALL_S = 1.0  # whatever the speed-up, a HEARTBEAT at least this often in wall-clock time
KEPT_UP_FRACTION = 0.95  # a run whose pace (real-time factor / speed-up) is below this did not keep up


FORCE_ARM_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces it

_STATE_COMMANDS = frozenset(
    {mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_SET_MODE, *nav_link.MODE_COMMANDS}
)
_HEARTBEAT_K = STREAMS.index(Stream.HEARTBEAT)
_MISSION_CURRENT_K = STREAMS.index(Stream.MISSION_CURRENT)
_PARAM_IDS = (mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_SET)


def parse_udp_target(text: str) -> tuple[str, int]:
    """``udp:HOST:PORT`` (or ``udpout:``) -> (host, port); ValueError with the reason otherwise."""
    scheme, _, rest = text.partition(":")
    host, _, port_text = rest.rpartition(":")
    if scheme not in ("udp", "udpout") or not host or not port_text.isdigit() or not (0 < int(port_text) < 65536):
        raise ValueError(f"target must look like udp:HOST:PORT, got {text!r}")
    return host, int(port_text)


@dataclass
class LinkStats:
    datagrams_sent: int = 0
    messages_sent: int = 0
    bytes_sent: int = 0
    send_errors: int = 0
    messages_received: int = 0
    commands: int = 0
    bad_input: int = 0
    by_stream: dict[int, int] = field(default_factory=dict)


class FleetLink:
    """The MAVLink endpoints of a :class:`~sim.fleet.Fleet`: one UDP socket per vehicle.

    ``targets[i]`` is where vehicle i streams to. Call :meth:`poll` to read and answer commands,
    :meth:`send_due` once per period after :meth:`Fleet.step`.
    """

    def __init__(
        self,
        fleet: Fleet,
        targets: list[tuple[str, int]],
        bind_host: str = "0.0.0.0",
        boot_offset_ms: NDArray[np.int64] | None = None,
        also: Sequence[tuple[str, int]] = (),
    ) -> None:
        if len(targets) != fleet.n:
            raise ValueError(f"{len(targets)} targets for {fleet.n} vehicles")
        self.fleet = fleet
        self.targets = list(targets)
        self.also = [a for a in dict.fromkeys(also)]  # more ground links every vehicle sends to (a MAVLink router's other outputs)
        self.stats = LinkStats()
        b = fleet.n
        self.mav = [mavlink.MAVLink(None, srcSystem=v.sysid, srcComponent=COMPONENT_ID) for v in fleet.vehicles]
        for m in self.mav:
            m.robust_parsing = True
        self.sysids = [v.sysid for v in fleet.vehicles]
        self.interval_s = np.array([[1.0 / DEFAULT_RATES_HZ[s] for s in STREAMS]] * b)
        # stagger the first sends so that 100 vehicles' heartbeats do not leave in one burst
        self.next_s = np.random.default_rng(0).uniform(0.0, 1.0, size=(b, 1)) * self.interval_s
        self.peers: list[dict[tuple[str, int], float]] = [{} for _ in range(b)]
        self.boot_offset_ms = np.zeros(b, dtype=np.int64) if boot_offset_ms is None else np.asarray(boot_offset_ms, dtype=np.int64)
        self.homes = [LocalFrame(v.home_lat_deg, v.home_lon_deg, v.home_alt_m) for v in fleet.vehicles]  # geodetic -> local ENU
        homes = np.array([(v.home_lat_deg, v.home_lon_deg, v.home_alt_m) for v in fleet.vehicles])
        self._home_ecef = geodetic_to_ecef_m(homes[:, 0], homes[:, 1], homes[:, 2])
        self._home_rot = np.array([enu_rotation(v.home_lat_deg, v.home_lon_deg) for v in fleet.vehicles])  # (B, 3, 3)
        self.selector = selectors.DefaultSelector()
        self.socks: list[socket.socket] = []
        for i in range(b):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            s.bind((bind_host, 0))
            s.setblocking(False)
            self.socks.append(s)
            self.selector.register(s, selectors.EVENT_READ, i)
        self._out = [bytearray() for _ in range(b)]
        self._queued: list[list[mavlink.MAVLink_message]] = [[] for _ in range(b)]  # sent with the next telemetry
        self.missions = MissionProtocol(self)
        self.guidance = Guidance(self)

    def close(self) -> None:
        self.selector.close()
        for s in self.socks:
            s.close()

    # --- time ---------------------------------------------------------------------------------------

    def time_boot_ms(self, i: int) -> int:
        return int(self.fleet.t_s * 1000.0) + int(self.boot_offset_ms[i])

    def time_usec(self, i: int) -> int:
        return int(self.fleet.t_s * 1e6) + int(self.boot_offset_ms[i]) * 1000

    # --- receiving --------------------------------------------------------------------------------------

    def poll(self, timeout_s: float) -> None:
        """Wait up to timeout_s for datagrams; read and handle everything that arrived."""
        for key, _ in self.selector.select(timeout=max(0.0, timeout_s)):
            i = key.data
            sock = self.socks[i]
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except BlockingIOError:
                    break
                except OSError as err:  # e.g. ICMP port unreachable reported on a later call
                    if err.errno not in (errno.ECONNREFUSED, errno.ECONNRESET):
                        log.warning("vehicle %d: receive failed: %s", self.sysids[i], err)
                    break
                self._on_datagram(i, data, addr)

    def _on_datagram(self, i: int, data: bytes, addr: tuple[str, int]) -> None:
        if addr != self.targets[i] and addr not in self.also:
            peers = self.peers[i]
            if addr in peers or len(peers) < MAX_PEERS:
                peers[addr] = time.monotonic()
        parser = self.mav[i]
        if parser.buf_len() > 0:  # a frame cut short in the last datagram: UDP frames never span datagrams
            self.stats.bad_input += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink.HEADER_LEN_V1 + 2  # as a fresh parser
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink.MAVError as err:
            self.stats.bad_input += 1
            log.debug("vehicle %d: unparsable datagram from %s: %s", self.sysids[i], addr, err)
            return
        for msg in msgs:
            self.stats.messages_received += 1
            if msg.get_type() == "BAD_DATA":
                self.stats.bad_input += 1
                continue
            try:
                self._on_message(i, msg, addr)
            except (ValueError, OverflowError) as err:  # a value out of range in a client's message
                self.stats.bad_input += 1
                log.info("vehicle %d: ignored %s from %s: %s", self.sysids[i], msg.get_type(), addr, err)

    def _for_me(self, i: int, msg: mavlink.MAVLink_message) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysids[i]) and tc in (0, COMPONENT_ID)

    def _on_message(self, i: int, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        mid = msg.get_msgId()
        if mid in (mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT):
            if self._for_me(i, msg):
                self.stats.commands += 1
                self._on_command(i, msg, addr)
        elif mid in mission_link.MESSAGE_IDS:
            if msg.target_system == self.sysids[i] and msg.target_component in (0, COMPONENT_ID, mission_link.MISSION_PLANNER_COMPONENT):
                self.missions.handle(i, msg, addr)
        elif mid == mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL:
            if msg.target == self.sysids[i]:
                self.guidance.message(i, msg)
        elif mid in nav_link.MESSAGES:
            if self._for_me(i, msg):
                self.guidance.message(i, msg)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # a request: answer with our clock
                self.reply(i, self.mav[i].timesync_encode(self.time_usec(i) * 1000, msg.ts1), addr)
        elif mid == mavlink.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0:  # a ping request: answer it to the sender, as PX4 does
                self.reply(i, self.mav[i].ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()), addr)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_MODE:
            if msg.target_system in (0, self.sysids[i]):
                self._set_px4_mode(i, msg.custom_mode)
        elif mid in _PARAM_IDS and self._for_me(i, msg):
            self._on_param(i, msg, addr)

    def _on_command(self, i: int, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        f = self.fleet
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        is_int = msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_INT
        p7 = float(msg.z) if is_int else float(msg.param7)
        p1 = p[0]
        follow_up: list[mavlink.MAVLink_message] = []
        result: CommandResult
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p1):
                result = CommandResult.DENIED
            else:
                result = f.arm(i, p1 >= 0.5, force=round(p[1]) == FORCE_ARM_MAGIC if math.isfinite(p[1]) else False)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = f.takeoff(i, p7)  # NaN (unused): MIS_TAKEOFF_ALT above home
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = f.land(i)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p1) and int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and math.isfinite(p[1])):
                result = CommandResult.DENIED
            else:
                sub = int(p[2]) if math.isfinite(p[2]) else 0
                result = self._set_px4_mode(i, (int(p[1]) << 16) | (sub << 24))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(i, p1, p[1])
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = CommandResult.ACCEPTED if math.isfinite(p1) else CommandResult.DENIED
            if result is CommandResult.ACCEPTED:
                follow_up.append(self.mav[i].message_interval_encode(int(p1), self._interval_us(i, int(p1))))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p1) if math.isfinite(p1) else -1
            result = CommandResult.ACCEPTED if mid in ON_REQUEST else CommandResult.DENIED
            if result is CommandResult.ACCEPTED:
                follow_up.append(self._message(i, mid))
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = CommandResult.ACCEPTED
            follow_up.append(self._message(i, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            result = CommandResult.ACCEPTED
            follow_up.append(self._message(i, mavlink.MAVLINK_MSG_ID_HOME_POSITION))
        elif cmd in nav_link.COMMANDS:
            result = self.guidance.command(i, msg)
        else:
            result = CommandResult.UNSUPPORTED
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        ack = self.mav[i].command_ack_encode(cmd, int(result), 0, 0, src_sys, src_comp)
        self.reply(i, ack, addr)
        for m in follow_up:
            self.reply(i, m, addr)
        if result is CommandResult.ACCEPTED and cmd in _STATE_COMMANDS:
            self.next_s[i, _HEARTBEAT_K] = f.t_s  # announce the new mode or arming state at once, as PX4 does
        log.debug("vehicle %d: command %d from %s -> %s", self.sysids[i], cmd, addr, result.name)

    def _set_px4_mode(self, i: int, custom: int) -> CommandResult:
        main, sub = split_custom_mode(custom)
        mode = FlightMode.from_px4(main, sub)
        return CommandResult.DENIED if mode is None else self.fleet.set_mode(i, mode)

    def _set_interval(self, i: int, msg_id: float, interval_us: float) -> CommandResult:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return CommandResult.DENIED
        try:
            k = STREAMS.index(Stream(int(msg_id)))
        except ValueError:
            return CommandResult.DENIED  # a message this vehicle does not stream
        if interval_us < 0:
            self.interval_s[i, k] = math.inf  # -1: stop the stream
        elif interval_us == 0:
            self.interval_s[i, k] = 1.0 / DEFAULT_RATES_HZ[STREAMS[k]]
        else:
            self.interval_s[i, k] = max(interval_us * 1e-6, self.fleet.dt_s)  # at most once per period
        self.next_s[i, k] = self.fleet.t_s + min(self.interval_s[i, k], 1e9)
        return CommandResult.ACCEPTED

    def _interval_us(self, i: int, msg_id: int) -> int:
        try:
            k = STREAMS.index(Stream(msg_id))
        except ValueError:
            return 0  # not streamed
        v = self.interval_s[i, k]
        return -1 if math.isinf(v) else round(v * 1e6)

    def _on_param(self, i: int, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        """A small PX4 parameter table (the ones the simulator uses), read and written as floats."""
        names = sorted(self.fleet.settings)
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            wanted = names
        else:
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace").rstrip("\x00")
            if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ and name not in self.fleet.settings and 0 <= msg.param_index < len(names):
                name = names[msg.param_index]
            if name not in self.fleet.settings:
                return  # PX4 stays silent about unknown parameters
            if mid == mavlink.MAVLINK_MSG_ID_PARAM_SET and math.isfinite(msg.param_value):
                lo, hi = PARAM_RANGES.get(name, (-math.inf, math.inf))
                self.fleet.settings[name] = min(max(float(msg.param_value), lo), hi)
            wanted = [name]
        for name in wanted:
            value = self.mav[i].param_value_encode(name.encode(), self.fleet.settings[name], mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))
            self.reply(i, value, addr)

    # --- sending ---------------------------------------------------------------------------------------

    def _pack(self, i: int, msg: mavlink.MAVLink_message) -> bytes:
        """Frame a message of vehicle i with its next sequence number (pack() alone does not advance it)."""
        mav = self.mav[i]
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return data

    def reply(self, i: int, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        """Send msg from vehicle i to addr, now, in a datagram of its own."""
        self._sendto(i, self._pack(i, msg), addr)
        self.stats.messages_sent += 1

    def _sendto(self, i: int, data: bytes | bytearray, addr: tuple[str, int]) -> None:
        try:
            self.socks[i].sendto(data, addr)
            self.stats.datagrams_sent += 1
            self.stats.bytes_sent += len(data)
        except OSError as err:  # nobody listening (ECONNREFUSED), buffer full: telemetry is best effort
            self.stats.send_errors += 1
            if err.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                log.warning("vehicle %d: send to %s failed: %s", self.sysids[i], addr, err)

    def queue(self, i: int, msg: mavlink.MAVLink_message) -> None:
        """Send msg from vehicle i with its next telemetry (to the target and every peer)."""
        self._queued[i].append(msg)

    def send_due(self) -> int:
        """Send every stream that is due at the fleet's current time, and the queued messages;
        returns messages sent. Mission transfers' retries and timeouts run here, once a period."""
        t = self.fleet.t_s
        self.missions.tick()
        self.missions.before_send(_MISSION_CURRENT_K)
        due = self.next_s <= t + 1e-9
        queued = [i for i, q in enumerate(self._queued) if q]
        if not due.any() and not queued:
            return 0
        self.next_s = np.where(due, np.maximum(self.next_s + self.interval_s, t), self.next_s)
        snap = Snapshot(self)
        now = time.monotonic()
        sent = 0
        rows = np.flatnonzero(due.any(axis=1)).tolist()
        for i in sorted(set(rows).union(queued)):
            out = self._out[i]
            msgs = [snap.message(i, STREAMS[k]) for k in np.flatnonzero(due[i]).tolist()] + self._queued[i]
            self._queued[i] = []
            for msg in msgs:
                data = self._pack(i, msg)
                if len(out) + len(data) > MAX_DATAGRAM_BYTES:
                    self._flush(i, out, now)
                out += data
                sent += 1
            self._flush(i, out, now)
        self.stats.messages_sent += sent
        return sent

    def _flush(self, i: int, out: bytearray, now: float) -> None:
        if not out:
            return
        self._sendto(i, out, self.targets[i])
        for addr in self.also:
            if addr != self.targets[i]:
                self._sendto(i, out, addr)
        peers = self.peers[i]
        for addr, seen in list(peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del peers[addr]
            else:
                self._sendto(i, out, addr)
        out.clear()

    def _message(self, i: int, msg_id: int) -> mavlink.MAVLink_message:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            sysid = self.sysids[i]
            return self.mav[i].autopilot_version_encode(
                CAPABILITIES, PX4_VERSION, PX4_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x7472616A63617374 ^ sysid, [sysid, *([0] * 17)]
            )
        return Snapshot(self).message(i, Stream(msg_id))

    def home_geodetic(self, pos_enu_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(B, 3) local ENU of each vehicle (home origin) -> WGS-84 (lat_deg, lon_deg, alt_m)."""
        ecef = np.einsum("bij,bi->bj", self._home_rot, pos_enu_m) + self._home_ecef
        return ecef_to_geodetic(ecef)


@dataclass
class RunStats:
    """How well a run kept real time."""

    periods: int = 0
    wall_s: float = 0.0  # wall-clock time of the whole run, slipped time included
    sim_s: float = 0.0
    paced_sim_s: float = 0.0  # the part of sim_s flown on the wall clock (sim_s less the untimed warm-up period)
    late_periods: int = 0  # periods that started more than one period behind schedule
    max_lag_s: float = 0.0
    busy_s: float = 0.0  # time spent working (not waiting)
    slipped_s: float = 0.0  # wall time given up when the fleet fell more than a few periods behind (part of wall_s)

    @property
    def realtime_factor(self) -> float:
        """Fleet time advanced per wall-clock second (``speedup`` when the fleet kept up): the slipped
        time counts, so a fleet that cannot keep up reports its real, lower pace."""
        return self.paced_sim_s / self.wall_s if self.wall_s > 0 else 0.0

    def pace(self, speedup: float = 1.0) -> float:
        """The real-time factor relative to the requested speed-up: 1.0 when the fleet kept up."""
        return self.realtime_factor / speedup

    @property
    def load(self) -> float:
        return self.busy_s / self.wall_s if self.wall_s > 0 else 0.0


def run(
    fleet: Fleet,
    link: FleetLink,
    *,
    speedup: float = 1.0,
    duration_s: float | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    clock: Callable[[], float] = time.monotonic,
) -> RunStats:
    """Fly the fleet in real time (times ``speedup``) until ``should_stop()`` or ``duration_s`` of
    fleet time. Each period: commands in, mode logic and physics, telemetry out; then wait for the
    next period's wall-clock start while listening for commands."""
    if not (speedup > 0 and math.isfinite(speedup)):
        raise ValueError(f"speedup must be a positive number, got {speedup}")
    period_wall_s = fleet.dt_s / speedup
    # One batched kernel call per 0.01 s period is too little work to share out: numba's worker
    # threads would only add wake-up latency and spin (measured: 57 % vs 128 % CPU for 100 vehicles).
    numba.set_num_threads(1)
    stats = RunStats()
    # In slow motion a HEARTBEAT per second of fleet time would be rarer than clients allow (MAVSDK
    # drops a link after 3 s of wall-clock time without one): keep at least one per wall second.
    hb = link.interval_s[:, _HEARTBEAT_K]
    link.interval_s[:, _HEARTBEAT_K] = np.minimum(hb, HEARTBEAT_MAX_WALL_S * speedup)
    sim0 = fleet.t_s
    fleet.step()  # the first period loads the compiled kernels (up to a second): not on the clock
    link.send_due()
    paced0 = fleet.t_s
    t_start = t0 = clock()  # t0: the schedule's origin, moved on when the schedule slips; t_start stays
    k = 0
    while not should_stop() and (duration_s is None or fleet.t_s - sim0 < duration_s - 1e-9):
        start = clock()
        link.poll(0.0)
        fleet.step()
        link.send_due()
        k += 1
        done = clock()
        stats.busy_s += done - start
        due = t0 + k * period_wall_s
        lag = done - due
        stats.max_lag_s = max(stats.max_lag_s, lag)
        if lag > period_wall_s:
            stats.late_periods += 1
        if lag > MAX_CATCH_UP_PERIODS * period_wall_s:  # fell far behind: slip the schedule rather than burst to catch up
            t0 += lag
            stats.slipped_s += lag
            due = done
        while True:  # listen for commands until the next period is due
            remaining = due - clock()
            if remaining <= 0:
                break
            link.poll(remaining)
    stats.periods = k
    stats.wall_s = clock() - t_start
    stats.sim_s = fleet.t_s - sim0
    stats.paced_sim_s = fleet.t_s - paced0
    return stats
