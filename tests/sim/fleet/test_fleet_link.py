"""The fleet's MAVLink side (sim.fleet.link.FleetLink) in process: one real UDP socket on
127.0.0.1 is the vehicles' target and the client that commands them; frames are parsed with
pymavlink and compared with the fleet's state at the period they were sent in.

The fleet is stepped by hand, without real-time pacing: each period is ``fleet.step()``, then
``link.send_due()``, then exactly the datagrams the link counted as sent are read (each with a
timeout), so every message is paired with the state it was made from.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import pytest
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet import link as fleet_link
from sim.fleet.link import FleetLink
from sim.fleet.px4 import FlightMode, LandedState
from sim.fleet.stack import Fleet, FleetVehicle
from sim.fleet.telemetry import DEFAULT_RATES_HZ, Stream
from sim.frames import LocalFrame
from sim.params import VehicleParams
from sim.wind import DrydenWind

GCS = (245, 190)  # the client's system and component (MAVSDK's defaults)
SYSIDS = (1, 7)
HOMES = ((47.397742, 8.545594, 488.0), (47.4, 8.55, 500.0))
HEADINGS_DEG = (0.0, 300.0)  # vehicle 0 faces north, vehicle 1 north-west
WIND_ENU = ((3.0, -1.0, 0.2), (0.0, 2.0, -0.5))
RECV_TIMEOUT_S = 2.0
COMMAND_TIMEOUT_S = 2.0
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED = mavlink.MAV_RESULT_DENIED
MAV_RESULT_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
CMD_GET_MESSAGE_INTERVAL = mavlink.MAV_CMD_GET_MESSAGE_INTERVAL  # 510


@contextlib.contextmanager
def one_numba_thread() -> Iterator[None]:
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread() -> Iterator[None]:
    with one_numba_thread():
        yield


# --- the client socket, the pump, the pairing of messages with states --------------------------------------


class Client:
    """The one socket: the vehicles stream to it and it sends them commands (as QGroundControl does
    from 14550), so the link never adds it as a second peer."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(RECV_TIMEOUT_S)
        self.mav = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self.sizes: list[int] = []

    @property
    def addr(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def send_raw(self, link: FleetLink, i: int, data: bytes) -> None:
        self.sock.sendto(data, link.socks[i].getsockname())

    def send(self, link: FleetLink, i: int, msg: Any) -> None:
        self.send_raw(link, i, msg.pack(self.mav))

    def recv(self, n: int) -> list[Any]:
        """Exactly n datagrams (each within RECV_TIMEOUT_S), parsed; every datagram holds whole frames."""
        out = []
        for _ in range(n):
            data, _addr = self.sock.recvfrom(65535)
            self.sizes.append(len(data))
            msgs = mavlink.MAVLink(None).parse_buffer(data) or []
            assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs), f"unparsable datagram {data[:16].hex()}"
            assert sum(len(m.get_msgbuf()) for m in msgs) == len(data)
            out.extend(msgs)
        return out

    def close(self) -> None:
        self.sock.close()


@dataclass(frozen=True)
class State:
    """The fleet at the instant a period's messages were made."""

    t_s: float
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    wind: NDArray[np.float64]
    ref: NDArray[np.float64]
    att: NDArray[np.float64]
    mode: NDArray[np.int8]
    armed: NDArray[np.bool_]
    landed: NDArray[np.int8]


def snapshot(fleet: Fleet) -> State:
    return State(
        fleet.t_s,
        fleet.pos_m.copy(),
        fleet.vel_m_s.copy(),
        fleet.wind_m_s.copy(),
        fleet.ref.copy(),
        fleet.attitude_rad.copy(),
        fleet.mode.copy(),
        fleet.armed.copy(),
        fleet.landed_state.copy(),
    )


@dataclass
class Rig:
    fleet: Fleet
    link: FleetLink
    client: Client

    def pump(self, periods: int) -> list[tuple[Any, State]]:
        """Step ``periods`` times; every message sent, with the state it was made from."""
        out = []
        for _ in range(periods):
            self.fleet.step()
            before = self.link.stats.datagrams_sent
            self.link.send_due()
            state = snapshot(self.fleet)
            out.extend((m, state) for m in self.client.recv(self.link.stats.datagrams_sent - before))
        return out

    def serve(self, wait_s: float) -> list[Any]:
        """Let the link read and answer for up to wait_s; what it sent back."""
        before = self.link.stats.datagrams_sent
        self.link.poll(wait_s)
        return self.client.recv(self.link.stats.datagrams_sent - before)

    def command(self, i: int, command: int, *params: float, target: tuple[int, int] | None = None) -> tuple[Any, list[Any]]:
        """COMMAND_LONG to vehicle i; (its COMMAND_ACK, the other replies). Fails after COMMAND_TIMEOUT_S."""
        ts, tc = target if target is not None else (SYSIDS[i], 1)
        p = [*map(float, params), *([0.0] * (7 - len(params)))]
        self.client.send(self.link, i, self.client.mav.command_long_encode(ts, tc, command, 0, *p))
        return self._ack(command)

    def _ack(self, command: int) -> tuple[Any, list[Any]]:
        replies: list[Any] = []
        for _ in range(round(COMMAND_TIMEOUT_S / 0.05)):
            replies += self.serve(0.05)
            acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
            if acks:
                assert len(acks) == 1 and acks[0].command == command
                return acks[0], [m for m in replies if m.get_type() != "COMMAND_ACK"]
        pytest.fail(f"no COMMAND_ACK for command {command} within {COMMAND_TIMEOUT_S} s")

    def silent_after(self, i: int, msg: Any) -> None:
        """Send msg to vehicle i: it must be received and parsed, and get no answer at all."""
        received = self.link.stats.messages_received
        self.client.send(self.link, i, msg)
        for _ in range(10):
            assert self.serve(0.03) == []
            if self.link.stats.messages_received > received:
                break
        assert self.link.stats.messages_received == received + 1, "the vehicle never read the message"
        assert self.serve(0.1) == []


def make_rig(params: VehicleParams) -> Rig:
    vehicles = [FleetVehicle(s, params, *home, yaw0_rad=math.radians(90.0 - hdg)) for s, home, hdg in zip(SYSIDS, HOMES, HEADINGS_DEG, strict=True)]
    fleet = Fleet(vehicles, DrydenWind.constant(np.array(WIND_ENU)))
    client = Client()
    link = FleetLink(fleet, [client.addr] * len(vehicles), bind_host="127.0.0.1")
    return Rig(fleet, link, client)


@contextlib.contextmanager
def taking_off(params: VehicleParams) -> Iterator[Rig]:
    """Vehicle 0 (sysid 1) armed and taking off, vehicle 1 (sysid 7) disarmed on the ground."""
    r = make_rig(params)
    r.fleet.arm(0, True)
    r.fleet.takeoff(0)
    try:
        yield r
    finally:
        r.link.close()
        r.client.close()


@pytest.fixture
def rig(quad: VehicleParams) -> Iterator[Rig]:
    with taking_off(quad) as r:
        yield r


def ned(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """ENU -> NED, written out here rather than taken from sim.frames."""
    return np.array([v[1], v[0], -v[2]])


def heading_rad(yaw_enu: float) -> float:
    """ENU yaw -> NED heading in (-pi, pi]."""
    h = math.remainder(math.pi / 2 - yaw_enu, 2 * math.pi)
    return math.pi if h == -math.pi else h


def f32(a: float, b: float, atol: float = 1e-5) -> bool:
    """Equal as a float32 field carries it."""
    return abs(a - b) <= atol + 1e-6 * abs(b)


def by(samples: list[tuple[Any, State]], mtype: str, sysid: int) -> list[tuple[Any, State]]:
    return [(m, s) for m, s in samples if m.get_type() == mtype and m.get_srcSystem() == sysid]


# --- telemetry content ------------------------------------------------------------------------------------------


@pytest.fixture
def flight(rig: Rig) -> list[tuple[Any, State]]:
    """Three seconds of fleet time from the takeoff command: TAKEOFF, then HOLD at 2.5 m."""
    return rig.pump(300)


def test_every_message_comes_from_its_vehicle(flight: list[tuple[Any, State]]) -> None:
    assert {m.get_srcSystem() for m, _ in flight} == set(SYSIDS)
    assert {m.get_srcComponent() for m, _ in flight} == {1}


def test_each_vehicle_numbers_its_frames_in_sequence(flight: list[tuple[Any, State]]) -> None:
    for sysid in SYSIDS:
        seq = np.array([m.get_seq() for m, _ in flight if m.get_srcSystem() == sysid])
        assert np.all(np.diff(seq) % 256 == 1)


def test_local_position_ned_is_the_fleets_position_in_ned(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "LOCAL_POSITION_NED", sysid)
        assert samples
        for m, s in samples:
            assert m.time_boot_ms == int(s.t_s * 1000)
            for got, want in zip((m.x, m.y, m.z, m.vx, m.vy, m.vz), [*ned(s.pos[i]), *ned(s.vel[i])], strict=True):
                assert f32(got, float(want)), (got, want)
    climbing = [m.vz for m, s in by(flight, "LOCAL_POSITION_NED", 1) if s.mode[0] == FlightMode.TAKEOFF and s.pos[0, 2] > 0.5]
    assert climbing and np.mean(climbing) == pytest.approx(-1.5, abs=0.2)  # NED: climbing is negative


def test_global_position_int_is_the_geodetic_position(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        frame = LocalFrame(*HOMES[i])
        samples = by(flight, "GLOBAL_POSITION_INT", sysid)
        assert samples
        for m, s in samples:
            lat, lon, alt = (float(x) for x in frame.to_geodetic(s.pos[i]))
            assert abs(m.lat * 1e-7 - lat) <= 1e-7 and abs(m.lon * 1e-7 - lon) <= 1e-7
            assert abs(m.alt * 1e-3 - alt) <= 1e-3
            assert abs(m.relative_alt - s.pos[i, 2] * 1000) <= 1
            v = ned(s.vel[i]) * 100
            assert abs(m.vx - v[0]) <= 1 and abs(m.vy - v[1]) <= 1 and abs(m.vz - v[2]) <= 1
            assert m.hdg == round(HEADINGS_DEG[i] * 100) % 36000
    assert max(m.relative_alt for m, _ in by(flight, "GLOBAL_POSITION_INT", 1)) > 2000
    assert {m.relative_alt for m, _ in by(flight, "GLOBAL_POSITION_INT", 7)} == {0}


def test_attitude_yaw_is_the_ned_heading(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "ATTITUDE", sysid)
        assert samples
        for m, s in samples:
            assert f32(m.yaw, heading_rad(float(s.att[i, 2])))
            assert f32(m.roll, float(s.att[i, 0])) and f32(m.pitch, -float(s.att[i, 1]))
        assert samples[-1][0].yaw == pytest.approx(math.remainder(math.radians(HEADINGS_DEG[i]), 2 * math.pi), abs=1e-3)


def test_position_target_is_the_reference_in_ned(flight: list[tuple[Any, State]]) -> None:
    samples = by(flight, "POSITION_TARGET_LOCAL_NED", 1)
    assert samples
    for m, s in samples:
        r = s.ref[0]
        assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and m.type_mask == 0
        want = [*ned(r[0:3]), *ned(r[3:6]), *ned(r[6:9]), heading_rad(float(r[9])), -float(r[10])]
        got = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate]
        assert all(f32(g, float(w)) for g, w in zip(got, want, strict=True)), (got, want)
    climb = [m.vz for m, s in samples if s.mode[0] == FlightMode.TAKEOFF]
    assert climb and min(climb) == pytest.approx(-1.5)  # the takeoff's climb rate, NED
    assert samples[-1][0].z == pytest.approx(-2.5)


def test_wind_cov_is_the_wind_in_ned(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "WIND_COV", sysid)
        assert samples
        for m, s in samples:
            assert f32(m.wind_x, WIND_ENU[i][1]) and f32(m.wind_y, WIND_ENU[i][0]) and f32(m.wind_z, -WIND_ENU[i][2])
            assert f32(m.wind_alt, HOMES[i][2] + float(s.pos[i, 2]), atol=1e-3)


def test_heartbeat_says_quadrotor_px4_mode_and_arming(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "HEARTBEAT", sysid)
        assert len(samples) >= 2
        for m, s in samples:
            assert m.type == mavlink.MAV_TYPE_QUADROTOR == 2
            assert m.autopilot == mavlink.MAV_AUTOPILOT_PX4 == 12
            assert m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == bool(s.armed[i])
            assert m.custom_mode == FlightMode(int(s.mode[i])).custom_mode
            assert m.system_status == (mavlink.MAV_STATE_ACTIVE if s.armed[i] else mavlink.MAV_STATE_STANDBY)
            assert m.mavlink_version == 3
    assert all(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m, _ in by(flight, "HEARTBEAT", 1))
    assert not any(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m, _ in by(flight, "HEARTBEAT", 7))
    assert {m.custom_mode for m, _ in by(flight, "HEARTBEAT", 7)} == {50593792}  # Hold


def test_extended_sys_state_carries_the_landed_state(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "EXTENDED_SYS_STATE", sysid)
        assert samples
        for m, s in samples:
            assert m.landed_state == s.landed[i]
    assert {m.landed_state for m, _ in by(flight, "EXTENDED_SYS_STATE", 1)} == {LandedState.TAKEOFF, LandedState.IN_AIR}
    assert {m.landed_state for m, _ in by(flight, "EXTENDED_SYS_STATE", 7)} == {LandedState.ON_GROUND}


def test_home_position_is_the_vehicles_home(flight: list[tuple[Any, State]]) -> None:
    for i, sysid in enumerate(SYSIDS):
        samples = by(flight, "HOME_POSITION", sysid)
        assert samples
        lat, lon, alt = HOMES[i]
        for m, _ in samples:
            assert (m.latitude, m.longitude, m.altitude) == (round(lat * 1e7), round(lon * 1e7), round(alt * 1000))


def test_default_stream_rates(flight: list[tuple[Any, State]]) -> None:
    counts = Counter((m.get_srcSystem(), m.get_type()) for m, _ in flight)
    for sysid in SYSIDS:
        for stream, hz in DEFAULT_RATES_HZ.items():
            assert abs(counts[(sysid, stream.name)] - 3.0 * hz) <= 1, (sysid, stream.name, counts[(sysid, stream.name)])
    assert set(counts) == {(s, st.name) for s in SYSIDS for st in DEFAULT_RATES_HZ}


# --- commands ------------------------------------------------------------------------------------------------------


def test_set_message_interval_changes_stops_and_restores_a_stream(rig: Rig) -> None:
    attitude = int(Stream.ATTITUDE)

    def count(sysid: int) -> int:
        return sum(1 for m, _ in rig.pump(300) if m.get_type() == "ATTITUDE" and m.get_srcSystem() == sysid)

    def interval_us() -> int:
        ack, replies = rig.command(0, CMD_GET_MESSAGE_INTERVAL, attitude)
        assert ack.result == MAV_RESULT_ACCEPTED
        (reply,) = [m for m in replies if m.get_type() == "MESSAGE_INTERVAL"]
        assert reply.message_id == attitude
        return int(reply.interval_us)

    assert interval_us() == 10_000
    ack, _ = rig.command(0, CMD_SET_MESSAGE_INTERVAL, attitude, 100_000)
    assert ack.result == MAV_RESULT_ACCEPTED and ack.target_system == GCS[0] and ack.target_component == GCS[1]
    assert interval_us() == 100_000
    samples = rig.pump(300)
    assert abs(sum(1 for m, _ in by(samples, "ATTITUDE", 1)) - 30) <= 1
    assert abs(sum(1 for m, _ in by(samples, "ATTITUDE", 7)) - 300) <= 1  # the other vehicle is unchanged
    assert abs(sum(1 for m, _ in by(samples, "GLOBAL_POSITION_INT", 1)) - 150) <= 1  # so are the other streams

    assert rig.command(0, CMD_SET_MESSAGE_INTERVAL, attitude, -1)[0].result == MAV_RESULT_ACCEPTED
    assert interval_us() == -1
    assert count(1) == 0

    assert rig.command(0, CMD_SET_MESSAGE_INTERVAL, attitude, 0)[0].result == MAV_RESULT_ACCEPTED
    assert interval_us() == 10_000
    assert abs(count(1) - 300) <= 1


def test_set_message_interval_of_a_message_not_streamed_is_denied(rig: Rig) -> None:
    ack, _ = rig.command(0, CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 100_000)
    assert ack.result == MAV_RESULT_DENIED


@pytest.mark.parametrize("target", [(7, 1), (99, 1), (1, 2)], ids=["other-vehicle", "nobody", "other-component"])
def test_a_command_for_another_system_is_ignored(rig: Rig, target: tuple[int, int]) -> None:
    on_ground = 1  # vehicle 1 (sysid 7) is disarmed; an arm command must not reach it through vehicle 0's socket
    arm = rig.client.mav.command_long_encode(*target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    commands = rig.link.stats.commands
    rig.silent_after(0, arm)
    assert rig.link.stats.commands == commands
    assert not rig.fleet.armed[on_ground]
    ack, _ = rig.command(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # the same command, addressed to it: answered
    assert ack.result == MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("long", [True, False], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_an_unknown_command_is_unsupported(rig: Rig, long: bool) -> None:
    servo = mavlink.MAV_CMD_DO_SET_SERVO
    if long:
        ack, replies = rig.command(0, servo, 1, 1500)
    else:
        rig.client.send(rig.link, 0, rig.client.mav.command_int_encode(1, 1, 0, servo, 0, 0, 1, 1500, 0, 0, 0, 0, 0))
        ack, replies = rig._ack(servo)
    assert ack.result == MAV_RESULT_UNSUPPORTED
    assert ack.get_srcSystem() == 1 and ack.target_system == GCS[0]
    assert replies == []


def test_an_accepted_arm_command_is_announced_by_a_heartbeat_at_once(rig: Rig) -> None:
    rig.pump(5)
    ack, _ = rig.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == MAV_RESULT_ACCEPTED and rig.fleet.armed[1]
    (hb,) = [m for m, _ in by(rig.pump(1), "HEARTBEAT", 7)]
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


# --- bad input ------------------------------------------------------------------------------------------------------


def _corrupt_crc(frame: bytes) -> bytes:
    return frame[:-2] + bytes([frame[-2] ^ 0xFF, frame[-1] ^ 0xFF])


def test_garbage_datagrams_do_not_raise_and_the_vehicle_keeps_answering(rig: Rig) -> None:
    mav = rig.client.mav
    frame = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0).pack(mav)
    no_magic = bytes(b for b in os.urandom(4000) if b not in (0xFD, 0xFE))[:500]
    garbage = [b"", b"\x00", bytes(1000), no_magic, _corrupt_crc(frame), b"\xff" * 60000]
    bad = rig.link.stats.bad_input
    for data in garbage:
        rig.client.send_raw(rig.link, 0, data)
        rig.serve(0.05)  # must not raise
    rig.serve(0.1)
    assert rig.link.stats.bad_input > bad
    assert not rig.fleet.armed[1] and rig.fleet.armed[0]
    ack, _ = rig.command(0, mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert ack.result == MAV_RESULT_UNSUPPORTED
    assert by(rig.pump(10), "ATTITUDE", 1)


@pytest.mark.parametrize("cut", [10, -1])
def test_a_truncated_frame_does_not_raise(rig: Rig, cut: int) -> None:
    mav = rig.client.mav
    frame = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0).pack(mav)
    rig.client.send_raw(rig.link, 0, frame[:cut])
    rig.serve(0.1)  # must not raise
    assert by(rig.pump(10), "ATTITUDE", 1)


def test_a_truncated_frame_does_not_swallow_the_next_command(rig: Rig) -> None:
    mav = rig.client.mav
    frame = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0).pack(mav)
    rig.client.send_raw(rig.link, 0, frame[:10])
    rig.serve(0.1)
    rig.client.send_raw(rig.link, 0, mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))
    replies: list[Any] = []
    for _ in range(10):
        replies += rig.serve(0.05)
    assert any(m.get_type() == "COMMAND_ACK" for m in replies), "the valid command after the truncated datagram got no ACK"


def _setpoint(mav: mavlink.MAVLink, frame: int, type_mask: int = 0) -> Any:
    # NED: 3 m north, 4 m east, 5 m up; velocity 1 N, 2 E, 0.5 up; acceleration 0.1 N, 0.2 E, 0.3 down
    return mav.set_position_target_local_ned_encode(0, 1, 1, frame, type_mask, 3.0, 4.0, -5.0, 1.0, 2.0, -0.5, 0.1, 0.2, 0.3, 0.3, 0.2)


@pytest.mark.parametrize("frame", [mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FLU])
def test_a_setpoint_in_another_frame_is_ignored_and_counted(rig: Rig, frame: int) -> None:
    rig.pump(200)
    bad = rig.link.stats.bad_input
    rig.silent_after(0, _setpoint(rig.client.mav, frame))
    assert rig.link.stats.bad_input == bad + 1
    assert rig.fleet.offboard_t_s[0] == -math.inf
    ack, _ = rig.command(0, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)  # Offboard
    assert ack.result == MAV_RESULT_TEMPORARILY_REJECTED


def test_a_local_ned_setpoint_reaches_the_fleet_in_enu(rig: Rig) -> None:
    rig.pump(200)
    bad = rig.link.stats.bad_input
    ned_mask = 1 | 32 | 2048  # ignore x (north), vz (down) and the yaw rate
    rig.silent_after(0, _setpoint(rig.client.mav, mavlink.MAV_FRAME_LOCAL_NED, ned_mask))
    f = rig.fleet
    assert rig.link.stats.bad_input == bad and f.offboard_t_s[0] == pytest.approx(f.t_s)
    np.testing.assert_allclose(f.offboard[0, 0:3], [4.0, 3.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(f.offboard[0, 3:6], [2.0, 1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(f.offboard[0, 6:9], [0.2, 0.1, -0.3], atol=1e-6)
    assert f.offboard[0, 9] == pytest.approx(math.pi / 2 - 0.3, abs=1e-6)
    assert f.offboard_mask[0] == 2 | 32 | 2048  # north is ENU's second axis
    ack, _ = rig.command(0, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
    assert ack.result == MAV_RESULT_ACCEPTED and f.mode[0] == FlightMode.OFFBOARD


# --- datagram size -----------------------------------------------------------------------------------------------


def _all_streams_every_period(rig: Rig, i: int) -> None:
    for stream in DEFAULT_RATES_HZ:
        assert rig.command(i, CMD_SET_MESSAGE_INTERVAL, int(stream), 10_000)[0].result == MAV_RESULT_ACCEPTED


def test_datagrams_stay_within_1400_bytes(rig: Rig) -> None:
    _all_streams_every_period(rig, 0)
    rig.client.sizes.clear()
    samples = rig.pump(100)
    assert max(rig.client.sizes) <= 1400
    counts = Counter(m.get_type() for m, _ in by(samples, "HEARTBEAT", 1) + by(samples, "ATTITUDE", 1) + by(samples, "HOME_POSITION", 1))
    assert counts == {"HEARTBEAT": 100, "ATTITUDE": 100, "HOME_POSITION": 100}


def test_a_period_too_big_for_one_datagram_is_split_without_loss(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    _all_streams_every_period(rig, 0)
    monkeypatch.setattr(fleet_link, "MAX_DATAGRAM_BYTES", 150)
    rig.client.sizes.clear()
    sent = rig.link.stats.datagrams_sent
    samples = rig.pump(50)
    assert max(rig.client.sizes) <= 150
    assert rig.link.stats.datagrams_sent - sent > 100  # more than one datagram per vehicle and period
    types = Counter(m.get_type() for m, _ in samples if m.get_srcSystem() == 1)
    assert all(types[s.name] == 50 for s in DEFAULT_RATES_HZ), types


# --- pacing: the real-time factor --------------------------------------------------------------------------------


class FakeClock:
    """The run's clock: a fleet period costs ``step_cost_s``, a wait for commands as long as it asks."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def _paced_run(rig: Rig, step_periods: float, duration_s: float) -> tuple[fleet_link.RunStats, float]:
    """run() on a fake clock where each fleet step costs ``step_periods`` periods of wall time; (stats, wall time it spent)."""
    clock = FakeClock()
    step, poll = rig.fleet.step, rig.link.poll
    started: list[float] = []

    def slow_step() -> None:
        step()
        if started:  # run()'s warm-up step is not on its clock
            clock.now_s += step_periods * rig.fleet.dt_s

    def waiting_poll(timeout_s: float) -> None:
        if not started:
            started.append(clock.now_s)
        poll(0.0)
        clock.now_s += max(0.0, timeout_s)

    rig.fleet.step, rig.link.poll = slow_step, waiting_poll  # type: ignore[method-assign]
    t0 = clock.now_s
    stats = fleet_link.run(rig.fleet, rig.link, duration_s=duration_s, clock=clock)
    return stats, clock.now_s - t0


def test_a_fleet_that_cannot_keep_up_reports_its_real_pace(rig: Rig) -> None:
    """Each period takes three periods of wall time: the schedule slips (no burst to catch up), and the
    real-time factor counts the slipped time: a third, not the 1.0 that skipping it would claim."""
    stats, wall_s = _paced_run(rig, step_periods=3.0, duration_s=2.0)
    assert stats.sim_s == pytest.approx(2.0, abs=1e-6)
    assert stats.slipped_s > 0 and stats.late_periods > 0
    assert stats.wall_s == pytest.approx(wall_s)
    assert stats.realtime_factor == pytest.approx(1.0 / 3.0, rel=1e-6)
    assert stats.pace(1.0) < fleet_link.KEPT_UP_FRACTION


def test_a_fleet_that_keeps_up_reports_real_time(rig: Rig) -> None:
    stats, wall_s = _paced_run(rig, step_periods=0.4, duration_s=2.0)
    assert stats.slipped_s == 0 and stats.late_periods == 0
    assert stats.wall_s == pytest.approx(wall_s)
    assert stats.realtime_factor == pytest.approx(1.0, rel=1e-6)
