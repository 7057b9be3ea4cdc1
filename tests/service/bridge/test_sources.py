"""The source table's forgetting, and vehicle ids: a source just added is never forgotten before its first datagram is
applied (the receive threads and ingest() add a source, then apply its batch under the bridge's lock a
moment later: an upkeep between the two once made the vehicle "refused: source gone"), and one with no
vehicle is forgotten after its idle time."""

from __future__ import annotations

from service.bridge.sources import SourceTable


def test_a_source_just_added_outlives_an_upkeep_before_its_first_datagram() -> None:
    t = SourceTable(max_sources=8, rate_msg_s=100.0, burst_msgs=100.0)
    src = t.add(("127.0.0.1", 5000), -1)
    assert t.forget_idle(now_s=1000.0, idle_s=60.0) == 0  # no datagram applied yet: kept, its idle time starts now
    assert t.entry(src) is not None and ("127.0.0.1", 5000) in t.index
    assert t.forget_idle(now_s=1059.0, idle_s=60.0) == 0
    assert t.forget_idle(now_s=1061.0, idle_s=60.0) == 1  # never heard from, no vehicle: forgotten after idle_s
    assert t.entry(src) is None and ("127.0.0.1", 5000) not in t.index


def test_a_source_heard_is_forgotten_only_when_idle_and_without_vehicles() -> None:
    t = SourceTable(max_sources=8, rate_msg_s=100.0, burst_msgs=100.0)
    src = t.add(("127.0.0.1", 5001), 0)
    t.last_s[src] = 500.0  # as the bridge does when it applies a batch
    t.vehicles[src] = 1
    assert t.forget_idle(now_s=1000.0, idle_s=60.0) == 0  # it has a vehicle
    t.vehicles[src] = 0
    assert t.forget_idle(now_s=559.0, idle_s=60.0) == 0
    assert t.forget_idle(now_s=561.0, idle_s=60.0) == 1


def test_a_vehicle_id_parses_back() -> None:
    from service.bridge.vehicles import parse_uid, vehicle_uid

    uid = vehicle_uid(7, 1, ("127.0.0.1", 14550))
    assert uid == "7:1@127.0.0.1:14550" and parse_uid(uid) == (7, 1, ("127.0.0.1", 14550))
    assert parse_uid(vehicle_uid(250, 191, ("::1", 5))) == (250, 191, ("::1", 5))
    for bad in ("7:1", "7@h:1", "x:1@h:1", "7:1@h:port", "7:1@:1", ""):
        assert parse_uid(bad) is None, bad
