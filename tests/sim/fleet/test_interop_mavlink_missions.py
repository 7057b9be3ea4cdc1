"""Bad mission uploads to `trajcast fleet`, sent with pymavlink over a real UDP socket.

One fleet of two vehicles (``--speedup 4``) for the module; the tests run in file order and send
vehicle 1 what a careless or hostile ground station might: 65,535 items, a NaN altitude, a latitude
out of range, a command it cannot fly, a geofence, an upload it never finishes. Each must get PX4's
MISSION_ACK error (or, for the abandoned upload, its retries and then a clean timeout), and the
vehicle must still take a good mission afterwards. The last test checks that vehicle 2 streamed
without a gap all along.
"""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.mission_link import MAX_MISSION_ITEMS, RETRY_S, TIMEOUT_S, MissionAck
from sim.frames import LocalFrame

SPEEDUP = 4.0
GCS = (245, 190)
FIRST_HEARTBEAT_TIMEOUT_S = 60.0  # the fleet's start-up (imports, compiled kernels) on a busy machine
REPLY_TIMEOUT_S = 3.0
MAX_GAP_S = 1.0  # vehicle 2's LOCAL_POSITION_NED (30 Hz of fleet time, 120 Hz of wall time) never stops this long
HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's home, where vehicle 1 stands without a scenario
REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@dataclass
class Gcs:
    """A ground station's socket on the fleet's target port: what each vehicle sends, and sending
    to one vehicle (at the address it streams from)."""

    sock: socket.socket
    fleet: Any
    mav: mavlink.MAVLink = field(default_factory=lambda: mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1]))
    addr: dict[int, tuple[str, int]] = field(default_factory=dict)
    arrivals: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))  # LOCAL_POSITION_NED wall times

    def pump(self, timeout_s: float) -> list[Any]:
        """Everything that arrives within timeout_s (at least one read)."""
        out: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock.settimeout(max(0.0, min(0.05, deadline - time.monotonic())) or 0.001)
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                data = b""
            if data:
                now = time.monotonic()
                for msg in mavlink.MAVLink(None).parse_buffer(data) or []:
                    sysid = msg.get_srcSystem()
                    self.addr[sysid] = addr
                    if msg.get_type() == "LOCAL_POSITION_NED":
                        self.arrivals[sysid].append(now)
                    out.append(msg)
            if time.monotonic() >= deadline:
                return out

    def send(self, sysid: int, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr[sysid])

    def expect(self, sysid: int, mtype: str, where: Callable[[Any], bool] = lambda m: True, or_type: str = "", timeout_s: float = REPLY_TIMEOUT_S) -> Any:
        """The next mtype from sysid that passes where (or the next or_type from it), failing after
        timeout_s; what came before it is dropped."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.pump(0.05):
                if msg.get_srcSystem() == sysid and ((msg.get_type() == mtype and where(msg)) or msg.get_type() == or_type):
                    return msg
            self.fleet.check_alive()
        pytest.fail(f"no {mtype} from vehicle {sysid} within {timeout_s} s\n{self.fleet.output()}")

    # --- the mission protocol, from the ground station's side ------------------------------------------

    def count(self, sysid: int, n: int, mission_type: int = 0) -> None:
        self.send(sysid, self.mav.mission_count_encode(sysid, 1, n, mission_type))

    def request(self, sysid: int, seq: int) -> Any:
        return self.expect(sysid, "MISSION_REQUEST_INT", where=lambda m: m.seq == seq)

    def ack(self, sysid: int) -> Any:
        return self.expect(sysid, "MISSION_ACK", where=lambda m: m.target_system == GCS[0])

    def upload(self, sysid: int, items: list[Any]) -> Any:
        """Send items (MISSION_ITEM_INT or MISSION_ITEM) as the vehicle asks for them; its MISSION_ACK
        (at the first refused item, or after the last). A request asked again for an item already
        sent is skipped."""
        self.count(sysid, len(items))
        for it in items:
            reply = self.expect(sysid, "MISSION_REQUEST_INT", where=lambda m, s=it.seq: m.seq == s, or_type="MISSION_ACK")
            if reply.get_type() == "MISSION_ACK":
                return reply
            self.send(sysid, it)
        return self.ack(sysid)

    def download(self, sysid: int, mission_type: int = 0) -> list[Any]:
        self.send(sysid, self.mav.mission_request_list_encode(sysid, 1, mission_type))
        n = self.expect(sysid, "MISSION_COUNT", where=lambda m: m.mission_type == mission_type).count
        items = []
        for seq in range(n):
            self.send(sysid, self.mav.mission_request_int_encode(sysid, 1, seq, mission_type))
            items.append(self.expect(sysid, "MISSION_ITEM_INT", where=lambda m, s=seq: m.seq == s))
        self.send(sysid, self.mav.mission_ack_encode(sysid, 1, 0, mission_type))
        return items


def item(gcs: Gcs, seq: int, east_m: float, north_m: float, up_m: float, command: int = mavlink.MAV_CMD_NAV_WAYPOINT, x: int | None = None) -> Any:
    lat, lon, _ = LocalFrame(*HOME).to_geodetic([east_m, north_m, 0.0])
    return gcs.mav.mission_item_int_encode(
        1, 1, seq, REL, command, int(seq == 0), 1, 0.0, 2.0, 0.0, math.nan, round(float(lat) * 1e7) if x is None else x, round(float(lon) * 1e7), up_m
    )


@pytest.fixture(scope="module")
def gcs(start_fleet_module: Callable[..., Any], free_port: Callable[[], int]) -> Iterator[Gcs]:
    port = free_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", port))
    fleet = start_fleet_module(port, vehicles=2, speedup=SPEEDUP)
    g = Gcs(sock, fleet)
    deadline = time.monotonic() + FIRST_HEARTBEAT_TIMEOUT_S
    while not {1, 2} <= set(g.addr):
        g.pump(0.2)
        fleet.check_alive()
        if time.monotonic() > deadline:
            pytest.fail(f"no HEARTBEAT from both vehicles within {FIRST_HEARTBEAT_TIMEOUT_S} s\n{fleet.output()}")
    g.arrivals.clear()  # the gap check starts here
    yield g
    sock.close()


def test_a_count_of_65535_is_refused_with_no_space(gcs: Gcs) -> None:
    gcs.count(1, 65535)
    ack = gcs.ack(1)
    assert ack.type == MissionAck.NO_SPACE and ack.mission_type == 0, f"MISSION_ACK type {ack.type} for 65535 items (at most {MAX_MISSION_ITEMS})"


def test_a_nan_altitude_is_refused_and_the_old_mission_stays(gcs: Gcs) -> None:
    good = [item(gcs, 0, 10.0, 0.0, 5.0), item(gcs, 1, 10.0, 10.0, 5.0)]
    assert gcs.upload(1, good).type == MissionAck.ACCEPTED
    ack = gcs.upload(1, [item(gcs, 0, 0.0, 10.0, 5.0), item(gcs, 1, 5.0, 5.0, math.nan)])
    assert ack.type == MissionAck.INVALID_PARAM7, f"MISSION_ACK type {ack.type} for a NaN altitude"
    kept = gcs.download(1)
    assert [(m.x, m.y, m.z) for m in kept] == [(g.x, g.y, g.z) for g in good], "a refused upload replaced the mission"


def test_a_latitude_out_of_range_is_refused(gcs: Gcs) -> None:
    assert gcs.upload(1, [item(gcs, 0, 0.0, 10.0, 5.0, x=950_000_000)]).type == MissionAck.INVALID_PARAM5_X
    frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    nan_lat = gcs.mav.mission_item_encode(1, 1, 0, frame, mavlink.MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 2, 0, math.nan, math.nan, HOME[1], 5.0)
    gcs.count(1, 1)
    gcs.request(1, 0)
    gcs.send(1, nan_lat)  # MISSION_ITEM carries degrees as floats: NaN can be sent
    assert gcs.ack(1).type == MissionAck.INVALID_PARAM5_X


def test_an_unsupported_command_is_refused(gcs: Gcs) -> None:
    jump = gcs.mav.mission_item_int_encode(1, 1, 0, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_JUMP, 1, 1, 0, 1, 0, 0, 0, 0, 0)
    gcs.count(1, 1)
    gcs.request(1, 0)
    gcs.send(1, jump)
    assert gcs.ack(1).type == MissionAck.UNSUPPORTED


def test_a_geofence_is_refused_and_none_downloads(gcs: Gcs) -> None:
    gcs.count(1, 4, mission_type=mavlink.MAV_MISSION_TYPE_FENCE)
    ack = gcs.ack(1)
    assert ack.type == MissionAck.UNSUPPORTED and ack.mission_type == mavlink.MAV_MISSION_TYPE_FENCE
    assert gcs.download(1, mavlink.MAV_MISSION_TYPE_FENCE) == []


def test_an_unanswered_upload_is_retried_then_times_out_cleanly(gcs: Gcs) -> None:
    gcs.count(1, 3)
    t0 = time.monotonic()
    requests, timeout = 0, None
    patience_s = TIMEOUT_S / SPEEDUP + 10.0  # a loaded machine may fly the fleet slower than asked
    while time.monotonic() - t0 < patience_s and timeout is None:
        for msg in gcs.pump(0.05):
            if msg.get_srcSystem() != 1:
                continue
            if msg.get_type() == "MISSION_REQUEST_INT":
                assert msg.seq == 0
                requests += 1
            elif msg.get_type() == "STATUSTEXT" and "timeout" in msg.text.lower():
                timeout = time.monotonic() - t0
        gcs.fleet.check_alive()
    assert timeout is not None, f"no 'Operation timeout' within {patience_s:.1f} s\n{gcs.fleet.output()}"
    assert timeout >= TIMEOUT_S / SPEEDUP - 0.1, f"gave up after {timeout:.2f} s, before PX4's {TIMEOUT_S} s of fleet time"
    assert requests >= 3, f"asked {requests} times for the item that never came (PX4 asks again every {RETRY_S} s)"
    late = [m for m in gcs.pump(3 * RETRY_S) if m.get_srcSystem() == 1 and m.get_type() == "MISSION_REQUEST_INT"]
    assert not late, "the vehicle still asks for items after giving the upload up"
    good = [item(gcs, 0, 0.0, 20.0, 8.0), item(gcs, 1, 20.0, 20.0, 8.0), item(gcs, 2, 20.0, 0.0, 8.0)]
    assert gcs.upload(1, good).type == MissionAck.ACCEPTED, "a good upload after the timeout"
    assert [(m.x, m.y, m.z) for m in gcs.download(1)] == [(g.x, g.y, g.z) for g in good]


def test_the_other_vehicle_streamed_all_along(gcs: Gcs) -> None:
    gcs.pump(0.2)
    for sysid in (1, 2):
        t = gcs.arrivals[sysid]
        assert len(t) > 100, f"vehicle {sysid}: only {len(t)} LOCAL_POSITION_NED"
        gap = max(b - a for a, b in itertools.pairwise(t))
        assert gap < MAX_GAP_S, f"vehicle {sysid}: LOCAL_POSITION_NED stopped for {gap:.2f} s"
    gcs.fleet.check_alive()
