"""A replica that mirrors only its cells and their neighbours (``scale_mirror=cells``): its bridge
gets those cells' frames only (through a real redis-server), the other vehicles' rows come from the
owners' results (round trip, hostile rows refused), the fresher row wins, published positions make a
track, and a GET's peek reads one vehicle of an unmirrored cell into the bridge."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from service.bridge.view import LinkState, VehicleInfo
from service.scale.cells import Cell
from service.scale.ingest import Mirror, frame_sysid
from service.scale.picture import TRACK_KEEP_S, WIDTH, Picture, rows_from_wire, rows_to_wire
from service.scale.results import CellResult, merge, pack, unpack
from sim.fleet.px4 import LandedState
from tests.conftest import RedisServer
from tests.service.bridge.test_bridge import ADDR
from tests.service.scale.test_ingest import SeqVehicle, _flight, _replica
from trajcast.errors import UnknownVehicleError


def row(uid: str = "7:1@127.0.0.1:5", t_s: float | None = 100.0, x: float = 1.0, age_s: float = 0.5) -> VehicleInfo:
    return VehicleInfo(
        uid=uid,
        sysid=int(uid.split(":", maxsplit=1)[0]),
        compid=1,
        address="127.0.0.1:5",
        vehicle_type="paper-quadrotor",
        link_state=LinkState.LIVE,
        armed=True,
        mode="OFFBOARD",
        landed_state=LandedState.IN_AIR,
        mav_type=2,
        autopilot=12,
        position_enu_m=None if t_s is None else (x, 2.0, 30.0),
        velocity_enu_m_s=None if t_s is None else (1.0, math.nan, 0.0),
        position_t_s=t_s,
        setpoint_enu_m=(math.nan, math.nan, 30.0),
        setpoint_velocity_enu_m_s=None,
        setpoint_yaw_rad=None,
        wind_enu_m_s=None,
        last_heartbeat_age_s=0.2,
        data_age_s=age_s,
        messages=42,
        reboots=1,
        out_of_order=0,
        position_source="local" if t_s is not None else "none",
        position_reason=None if t_s is not None else "no position message yet",
        rejected={"out_of_range": 3},
        gps_h_acc_m=1.5,
        home_alt_amsl_m=488.0,
        system_status=4,
    )


def same(a: VehicleInfo, b: VehicleInfo) -> bool:
    """Equal, NaN equal to NaN."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return all(
        (np.allclose(np.asarray(da[k], dtype=float), np.asarray(db[k], dtype=float), equal_nan=True) if isinstance(da[k], tuple) else da[k] == db[k])
        for k in da
    )


def test_a_row_goes_through_a_cell_result_and_comes_back_aged() -> None:
    r = CellResult("a", 50.0, 3, 0.1, vehicles=["7:1@127.0.0.1:5", "8:1@127.0.0.1:5"], cell="0:0")
    r.infos = {"7:1@127.0.0.1:5": row(), "8:1@127.0.0.1:5": row("8:1@127.0.0.1:5", t_s=None)}
    back = unpack(pack(r))
    assert back.infos.keys() == r.infos.keys()
    assert all(same(back.infos[k], r.infos[k]) for k in r.infos)
    m = merge([back], now_s=51.5)  # merged 1.5 s after the owner's cycle: its ages 1.5 s more
    v = m.infos["7:1@127.0.0.1:5"]
    assert v.data_age_s == pytest.approx(2.0) and v.last_heartbeat_age_s == pytest.approx(1.7)
    assert v.position_t_s == 100.0 and v.link_state is LinkState.LIVE


@pytest.mark.parametrize(
    "index,value",
    [(0, 7), (5, "x"), (5, True), (10, 3.5), (13, {}), (15, "flying"), (16, 99), (17, 1), (18, [1]), (19, 1 << 8), (19, "0")],
)
def test_a_hostile_row_is_not_a_row(index: int, value: object) -> None:
    """uid not text, sysid not an integer (nor a bool), mav_type not an integer, a reason not text, a
    link or landed state of none, armed not a bool, rejected not counts, data_age_s masked as null."""
    fields, numbers = rows_to_wire([row()])
    [back] = rows_from_wire(fields, numbers)
    assert same(back, row())
    fields[0][index] = value
    with pytest.raises(ValueError):
        rows_from_wire(fields, numbers)


def test_rows_whose_numbers_do_not_match_are_refused() -> None:
    fields, numbers = rows_to_wire([row(), row("8:1@127.0.0.1:5")])
    with pytest.raises(ValueError):
        rows_from_wire(fields, numbers[:1])
    with pytest.raises(ValueError):
        rows_from_wire([*fields[:1], fields[1][:-1]], numbers)
    assert numbers.shape == (2, WIDTH)
    r = CellResult("a", 50.0, 3, 0.1, infos={"7:1@127.0.0.1:5": row()})
    with pytest.raises(ValueError):
        unpack(pack(r)[:-8])  # the numbers cut short


def test_the_fresher_row_wins_and_published_positions_make_a_track() -> None:
    p = Picture(period_s=1.0)
    for k in range(5):
        p.record({"7:1@127.0.0.1:5": row(t_s=100.0 + k, x=float(k))}, now_s=100.5 + k)
    p.record({"7:1@127.0.0.1:5": row(t_s=104.0, x=4.0)}, now_s=105.5)  # the same sample again: not added twice
    stale_local = row(t_s=90.0, x=-1.0, age_s=15.0)
    [v] = p.vehicles([stale_local], now_s=106.0)
    assert v.position_t_s == 104.0 and v.data_age_s == pytest.approx(1.0)  # published, aged by 0.5 s since the merge
    fresh_local = row(t_s=105.9, x=9.0, age_s=0.05)
    [v] = p.vehicles([fresh_local], now_s=106.0)
    assert v is fresh_local
    assert p.row("7:1@127.0.0.1:5", fresh_local, 106.0) is fresh_local
    assert p.row("7:1@127.0.0.1:5", None, 106.0).position_t_s == 104.0
    with pytest.raises(UnknownVehicleError):
        p.row("9:1@127.0.0.1:5", None, 106.0)
    h = p.history("7:1@127.0.0.1:5", 3.0, 0.5)
    np.testing.assert_allclose(h.t_s, np.arange(101.0, 104.01, 0.5))
    np.testing.assert_allclose(h.pos_enu_m[:, 0], h.t_s - 100.0)  # x = k at t = 100 + k, linear between
    assert np.isnan(h.setpoint_enu_m).all() and not h.wind_known
    assert [v.uid for v in p.vehicles([], now_s=115.0, max_age_s=10.0)] == ["7:1@127.0.0.1:5"]  # Redis away 9.5 s: still listed
    assert p.vehicles([], now_s=116.0, max_age_s=10.0) == []  # 10.5 s: no longer
    p.record({}, now_s=104.0 + TRACK_KEEP_S + 1.0)  # nobody's result holds it, its last sample too old: forgotten
    with pytest.raises(UnknownVehicleError):
        p.history("7:1@127.0.0.1:5", 3.0, 0.5)


def test_a_replica_mirrors_its_cells_only_and_peeks_one_vehicle_of_another(redis_server: RedisServer, redis_prefix: str) -> None:
    near, far = Cell(0, 0), Cell(5, 5)
    where = {7: near, 8: far, 9: far}

    async def main() -> None:
        a, relay_a, _, _, cfg = _replica("a", redis_server.url, redis_prefix, None)
        relay_a.cell_for = lambda uid: where[int(uid.split(":")[0])]
        b, _, full, cb, _ = _replica("b", redis_server.url, redis_prefix, None)
        mine = Mirror(full.client, full.keys, cfg.__class__(url=redis_server.url, replica_id="b", key_prefix=redis_prefix), b, cb, lambda: {near})
        vehicles = {sysid: SeqVehicle(sysid) for sysid in where}
        for v in vehicles.values():
            d = _flight(v, 10)
            a.ingest(d, [ADDR] * len(d))
        assert await relay_a.flush() == 3 * 21
        assert not mine.caught_up(near)  # not read yet
        for _ in range(3):
            await mine.read_once()
        assert [v.sysid for v in b.vehicles()] == [7]  # the far cell's vehicles are not in its bridge
        assert mine.reads(near) and not mine.reads(far)
        assert mine.caught_up(near) and not mine.caught_up(far)
        assert mine.caught_up(Cell(1, 1))  # a cell with no stream has nothing to read
        uid8 = f"8:1@{ADDR[0]}:{ADDR[1]}"
        assert await mine.peek(full.keys.stream(far), uid8) == 21  # vehicle 8's frames, not 9's
        assert sorted(v.sysid for v in b.vehicles()) == [7, 8]
        assert await mine.peek(full.keys.stream(far), uid8) == 0  # nothing new since
        v8 = vehicles[8]
        d = [v8.heartbeat() + v8.local(3000 + 100 * k, (float(k), 2.0, -10.0), (10.0, 0.0, 0.0)) for k in range(3)]
        a.ingest(d, [ADDR] * len(d))
        await relay_a.flush()
        assert await mine.peek(full.keys.stream(far), uid8) == 6  # only what came since
        uid9 = f"9:1@{ADDR[0]}:{ADDR[1]}"
        assert await mine.peek(full.keys.stream(far), uid9) == 21  # another vehicle of the cell: its own frames, from the first
        assert cb.peeked_frames == 48

    asyncio.run(main())


def test_frame_sysid_reads_both_versions() -> None:
    v2 = SeqVehicle(42).heartbeat()
    assert frame_sysid(v2) == 42
    v1 = bytes([0xFE, 9, 0, 17, 1, 0]) + bytes(9) + b"\x00\x00"
    assert frame_sysid(v1) == 17
    assert frame_sysid(b"\x00garbage") == -1
