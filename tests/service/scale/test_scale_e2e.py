"""Three replicas and two fleets on loopback, sharing a real redis-server: every vehicle forecast, each
converging pair (one across a cell border, one inside a cell) alerted once and shown alike by every
replica; then the owner of the border pair's cell is killed with SIGKILL: its cells are owned again
within 3 s, the plan declared through it is still there, no vehicle leaves the picture and no alert
is raised twice. Then Redis itself restarts: the replicas keep answering (503 with Retry-After where
they must, never another 5xx), reconnect, and put back what Redis lost."""

from __future__ import annotations

import json
import re
import signal
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from tests.conftest import RedisClusterNodes, RedisServer
from tests.service.scale.conftest import HEADERS, Deployment, Replica, wait_for

DATA = Path(__file__).parent / "data"
FLEET_A, FLEET_B = DATA / "fleet_a.toml", DATA / "fleet_b.toml"
PAIRS = {(1, 2), (11, 12)}  # by system id: A's across the border x = 0, B's inside cell (1, 3)
N_VEHICLES = 6
LEASE_S = 1.5  # the replicas' scale_lease_s (conftest)
PERIOD_S = 1.0  # their live period
FAILOVER_LIMIT_S = 3.0  # the issue's bound on a lost replica's cells passing on
FLEET_UP_S = 90.0  # fleets started until every replica forecasts every vehicle: interpreters, take-off, 2 s of history


def sysid(uid: str) -> int:
    return int(uid.split(":", 1)[0])


@dataclass
class Watch:
    """What every replica showed, poll by poll."""

    alerting: dict[str, dict[tuple[int, int], list[bool]]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(list)))
    pairs_seen: dict[str, set[tuple[int, int]]] = field(default_factory=lambda: defaultdict(set))
    duplicates: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # a vehicle without a forecast in a replica's picture
    max_age_s: float = 0.0  # the oldest forecast any replica showed (now - the cycle that made it)
    errors: list[str] = field(default_factory=list)
    trace: dict[str, list[str]] = field(default_factory=lambda: defaultdict(list))  # what each poll saw of the border pair

    def poll(self, r: Replica, check_vehicles: bool = True) -> None:
        try:
            conflicts = r.get("/v1/conflicts?horizon_s=10").json()["conflicts"]
            alerts = r.get("/v1/conflicts/alerts").json()["alerts"]
            dep = r.get("/v1/deployment").json()
        except (httpx.HTTPError, KeyError, ValueError) as err:
            self.errors.append(f"{r.name}: {err!r}")
            return
        now = time.time()
        pairs = [tuple(sorted((sysid(c["a"]), sysid(c["b"])))) for c in conflicts]
        alerted = [tuple(sorted((sysid(a["a"]), sysid(a["b"])))) for a in alerts]
        for what, found in (("conflicts", pairs), ("alerts", alerted)):
            if len(found) != len(set(found)):
                self.duplicates.append(f"{r.name} {what}: {found}")
        self.pairs_seen[r.name].update(pairs + alerted)  # type: ignore[arg-type]
        where = {sysid(v["id"]): (v["cell"], v["owner"]) for v in dep.get("vehicles", [])}
        self.trace[r.name].append(f"{now:.1f} conflict {(1, 2) in pairs} alert {(1, 2) in alerted} v1={where.get(1)} v2={where.get(2)}")
        for p in PAIRS:
            self.alerting[r.name][p].append(p in alerted)
        if check_vehicles:
            got = {sysid(v["id"]): v for v in dep["vehicles"]}
            for sid, v in got.items():
                if not v["forecast"]:
                    self.missing.append(f"{r.name}: vehicle {sid} at {now:.1f}")
                elif v["worked_t_s"] is not None:
                    self.max_age_s = max(self.max_age_s, now - v["worked_t_s"])
            if len(got) != N_VEHICLES:
                self.missing.append(f"{r.name}: {len(got)} vehicles at {now:.1f}")

    def runs(self, name: str, pair: tuple[int, int]) -> list[tuple[bool, int]]:
        """The alert of a pair on a replica as runs (alerting?, polls)."""
        out: list[tuple[bool, int]] = []
        for on in self.alerting[name][pair]:
            if out and out[-1][0] == on:
                out[-1] = (on, out[-1][1] + 1)
            else:
                out.append((on, 1))
        return out

    def raised(self, name: str, pair: tuple[int, int]) -> int:
        """How many times the pair's alert went up on that replica."""
        seq = self.alerting[name][pair]
        return sum(1 for k, on in enumerate(seq) if on and (k == 0 or not seq[k - 1]))


def all_forecast(d: Deployment, n: int = N_VEHICLES) -> bool:
    for r in d.survivors():
        dep = r.get("/v1/deployment").json()
        vs = dep.get("vehicles", [])
        if dep.get("redis") != "up" or len(vs) != n or not all(v["forecast"] for v in vs):
            return False
    return True


def alerting(r: Replica) -> set[tuple[int, int]]:
    """The pairs a replica alerts now (tracked levels)."""
    return {tuple(sorted((sysid(a["a"]), sysid(a["b"])))) for a in r.get("/v1/conflicts/alerts").json()["alerts"]}  # type: ignore[misc]


def test_three_replicas_survive_the_loss_of_one(redis_server: RedisServer, redis_prefix: str, deployment) -> None:
    d = deployment(redis_server.url, redis_prefix, 3, [(FLEET_A, [0, 1]), (FLEET_B, [1, 2])], skip_s=38.0)
    wait_for("every vehicle forecast on every replica", lambda: all_forecast(d), FLEET_UP_S, 0.5)
    watch = Watch()
    deadline = time.monotonic() + 40.0
    while not all(alerting(r) == PAIRS for r in d.replicas):
        assert time.monotonic() < deadline, {r.name: alerting(r) for r in d.replicas}
        for r in d.replicas:
            watch.poll(r)
        time.sleep(0.2)

    # every key of the deployment is under its prefix (the session's server holds other tests' keys
    # too, each under a prefix of its own)
    keys = _keys(redis_server)
    assert any(k.startswith(f"{redis_prefix}:{{cell:") for k in keys) and any(k.startswith(f"{redis_prefix}:{{g}}:") for k in keys)
    assert f"{redis_prefix}:{{jobs}}:stream" in keys  # the job queue, made by the workers
    assert all(re.match(r"t[0-9a-f]{12}:", k) for k in keys), sorted(k for k in keys if not re.match(r"t[0-9a-f]{12}:", k))[:20]

    # each replica mirrors its cells and their neighbours only: the five cells are too far apart for one
    # replica's to cover them all, yet every replica shows every vehicle, its track and its live forecast
    unmirrored = 0
    before = {r.name: r.get("/v1/deployment").json()["counters"] for r in d.replicas}
    time.sleep(4.0 * PERIOD_S)
    for r in d.replicas:
        dep = r.get("/v1/deployment").json()
        assert dep["mirror"] == "cells"
        # the other cells' results came over pub/sub: their keys are read only when a message was missed
        feed = dep["counters"]["results_from_feed"] - before[r.name]["results_from_feed"]
        keys_read = dep["counters"]["results_from_keys"] - before[r.name]["results_from_keys"]
        assert feed >= 3 * (5 - len(dep["cells_owned"])) and keys_read <= feed / 4, (r.name, feed, keys_read)
        listed = {v["id"]: v for v in r.get("/v1/vehicles").json()["vehicles"]}
        tracks = {f["properties"]["id"] for f in r.get("/v1/vehicles?format=geojson").json()["features"] if f["properties"]["kind"] == "track"}
        for v in dep["vehicles"]:
            if v["cell"] in dep["cells_mirrored"]:
                continue
            unmirrored += 1
            shown = listed[v["id"]]
            assert shown["position_enu_m"] is not None and shown["data_age_s"] < 3.0 * PERIOD_S + 1.0, (r.name, shown)
            assert v["id"] in tracks, (r.name, v["id"], "no track")
            fc = r.get(f"/v1/vehicles/{v['id']}/forecast?horizon_s=10")
            if fc.status_code != 200:
                print(f"{r.name}: {v} -> {fc.status_code}; its deployment now:", r.get("/v1/deployment").json())
            assert fc.status_code == 200, (r.name, v["id"], fc.text)
    assert unmirrored > 0

    # the victim: the owner of the cell of the border pair's lower id (vehicle 1): it reports that pair
    dep = d.replicas[0].get("/v1/deployment").json()
    cell_1 = next(v["cell"] for v in dep["vehicles"] if sysid(v["id"]) == 1)
    owners = {c["cell"]: c["owner"] for c in dep["cells"]}
    victim = next(r for r in d.replicas if r.name == owners[cell_1])
    victim_cells = {c for c, o in owners.items() if o == victim.name}
    vehicle_3 = next(v["id"] for v in dep["vehicles"] if sysid(v["id"]) == 3)
    now = time.time()
    plan = {"waypoints": [{"t_s": now + k * 10.0, "position_m": [-450.0, 400.0 + k, 25.0]} for k in range(8)]}
    assert httpx.put(f"{victim.base}/v1/vehicles/{vehicle_3}/plan", json=plan, headers=HEADERS, timeout=5).status_code == 200

    victim.proc.send_signal(signal.SIGKILL)
    killed, killed_wall = time.monotonic(), time.time()
    victim.proc.wait(timeout=10)
    survivors = d.survivors()
    taken_s = None
    while taken_s is None:
        now_cells = {c["cell"]: c["owner"] for c in survivors[0].get("/v1/deployment", timeout_s=2.0).json()["cells"]}
        if all(now_cells.get(c) not in (None, victim.name) for c in victim_cells):
            taken_s = time.monotonic() - killed
        assert time.monotonic() - killed < 15.0, f"the victim's cells {victim_cells} are still {now_cells}"
        time.sleep(0.05)
    print(f"cells of {victim.name} ({sorted(victim_cells)}) owned again after {taken_s:.2f} s")
    assert taken_s <= FAILOVER_LIMIT_S

    for r in survivors:  # the plan declared through the victim outlives it
        assert r.get(f"/v1/vehicles/{vehicle_3}").json()["has_plan"] is True
    until = time.monotonic() + 25.0  # on past the border pair's loss (fleet time 61.8 s) and into its end
    while time.monotonic() < until:
        for r in survivors:
            watch.poll(r)
        time.sleep(0.25)

    print(f"oldest forecast shown: {watch.max_age_s:.2f} s; polls with errors: {len(watch.errors)}")
    assert not watch.errors, watch.errors[:5]
    assert not watch.duplicates, watch.duplicates[:5]
    assert not watch.missing, watch.missing[:5]
    for r in d.replicas:
        assert watch.pairs_seen[r.name] <= PAIRS, (r.name, watch.pairs_seen[r.name])
    for r in survivors:
        for p in PAIRS:
            if watch.raised(r.name, p) != 1:
                print(f"killed at {killed_wall:.1f}; what {r.name} showed of the pair (1, 2):", *watch.trace[r.name], sep="\n  ")
            assert watch.raised(r.name, p) == 1, (r.name, p, watch.runs(r.name, p), f"killed at {killed_wall:.1f}", watch.trace[r.name])
    # the forecasts shown are never older than the lease and the results' life (a lost cell's vehicles
    # keep their last forecast until the next owner's cycle)
    assert watch.max_age_s <= LEASE_S + LEASE_S / 3 + 3 * PERIOD_S + 1.0


def test_replicas_ride_out_a_redis_restart(tmp_path: Path, redis_prefix: str, deployment) -> None:
    server = RedisServer(tmp_path).start()  # its own: this test restarts it
    try:
        d = deployment(server.url, redis_prefix, 2, [(FLEET_A, [0, 1])], skip_s=38.0)
        wait_for("every vehicle forecast on both replicas", lambda: all_forecast(d, 3), FLEET_UP_S, 0.5)
        r1, r2 = d.replicas
        vehicle_3 = next(v["id"] for v in r1.get("/v1/deployment").json()["vehicles"] if sysid(v["id"]) == 3)
        now = time.time()
        plan = {"waypoints": [{"t_s": now + k * 10.0, "position_m": [-450.0, 400.0 + k, 25.0]} for k in range(8)]}
        assert httpx.put(f"{r1.base}/v1/vehicles/{vehicle_3}/plan", json=plan, headers=HEADERS, timeout=5).status_code == 200
        wait_for("the plan on r2", lambda: r2.get(f"/v1/vehicles/{vehicle_3}").json()["has_plan"], 5.0, 0.1)
        before = _plans_in_redis(server, redis_prefix)
        hostile = [
            (vehicle_3, json.dumps({"waypoints": [{"t_s": now, "position_m": [0.0, 0.0, 0.0]}]}).replace("[0.0,", "[1e999,"), 422),  # inf
            (vehicle_3, {"waypoints": [{"t_s": now + 1, "position_m": [0, 0, 0]}, {"t_s": now, "position_m": [0, 0, 0]}]}, 422),
            (vehicle_3, {"waypoints": [{"t_s": "soon", "position_m": [0, 0, 0]}]}, 422),
            ("9:1@127.0.0.1:1}{g", plan, 404),  # an id that is no vehicle, hash tag and all
        ]
        for uid, body, status in hostile:
            data = body if isinstance(body, str) else json.dumps(body)
            resp = httpx.put(f"{r1.base}/v1/vehicles/{uid}/plan", content=data, headers={**HEADERS, "Content-Type": "application/json"}, timeout=5)
            assert resp.status_code == status, (uid, body, resp.status_code, resp.text)
        assert _plans_in_redis(server, redis_prefix) == before  # nothing of them reached Redis

        server.stop()
        statuses: dict[str, list[int]] = defaultdict(list)
        bad: list[str] = []
        until = time.monotonic() + 5.0
        while time.monotonic() < until:
            for r in d.replicas:
                for path in ("/v1/vehicles", "/v1/conflicts?horizon_s=10", f"/v1/vehicles/{vehicle_3}", "/v1/deployment", "/readyz"):
                    resp = r.get(path, timeout_s=10.0)
                    statuses[path].append(resp.status_code)
                    if resp.status_code >= 500 and not (resp.status_code == 503 and "retry-after" in resp.headers):
                        bad.append(f"{r.name} {path}: {resp.status_code} {resp.text[:200]}")
                resp = httpx.put(f"{r.base}/v1/vehicles/{vehicle_3}/plan", json=plan, headers=HEADERS, timeout=10)
                statuses["PUT plan"].append(resp.status_code)
                if resp.status_code != 503 or "retry-after" not in resp.headers or "Redis" not in resp.json()["detail"]:
                    bad.append(f"{r.name} PUT plan while Redis is down: {resp.status_code} {resp.text[:200]}")
            time.sleep(0.2)
        assert not bad, bad[:5]
        assert set(statuses["/v1/vehicles"]) == {200} and set(statuses["/v1/conflicts?horizon_s=10"]) == {200}
        assert set(statuses["/v1/deployment"]) == {503}  # it reads the leases from Redis

        server.start()  # the same port, empty: what the replicas held must come back
        wait_for("both replicas back on Redis, every vehicle forecast", lambda: all_forecast(d, 3), 30.0, 0.5)
        wait_for("the plan back in Redis", lambda: _plan_in_redis(server, redis_prefix, vehicle_3), 10.0, 0.2)
        assert r2.get(f"/v1/vehicles/{vehicle_3}").json()["has_plan"] is True
        owners = {c["owner"] for c in r1.get("/v1/deployment").json()["cells"]}
        assert None not in owners and owners <= {"r1", "r2"}
        d.stop()
        assert all(r.proc.returncode == 0 for r in d.replicas), [(r.name, r.proc.returncode) for r in d.replicas]
    finally:
        server.stop()


def _plan_in_redis(server: RedisServer, prefix: str, uid: str) -> bool:
    import redis

    client = redis.Redis.from_url(server.url)
    try:
        return client.hget(f"{prefix}:{{g}}:plans", uid) is not None
    finally:
        client.close()


def test_replicas_on_a_redis_cluster(tmp_path: Path, redis_prefix: str, deployment) -> None:
    """The same on a real three-node Redis Cluster: a cell's keys share a slot, the replicas share the picture."""
    import redis

    cluster = RedisClusterNodes(tmp_path / "cluster").start()
    try:
        d = deployment(cluster.url, redis_prefix, 2, [(FLEET_A, [0, 1])], skip_s=45.0, TRAJCAST_REDIS_CLUSTER="true")
        wait_for("every vehicle forecast on both replicas", lambda: all_forecast(d, 3), FLEET_UP_S, 0.5)
        wait_for("the converging pair on both", lambda: all(alerting(r) == {(1, 2)} for r in d.replicas), 40.0, 0.5)
        r1, r2 = d.replicas
        vehicle_3 = next(v["id"] for v in r1.get("/v1/deployment").json()["vehicles"] if sysid(v["id"]) == 3)
        plan = {"waypoints": [{"t_s": time.time() + k * 10.0, "position_m": [-450.0, 400.0 + k, 25.0]} for k in range(4)]}
        assert httpx.put(f"{r1.base}/v1/vehicles/{vehicle_3}/plan", json=plan, headers=HEADERS, timeout=5).status_code == 200
        wait_for("the plan on r2", lambda: r2.get(f"/v1/vehicles/{vehicle_3}").json()["has_plan"], 5.0, 0.1)
        node = redis.Redis(port=cluster.nodes[0].port)
        try:
            cells = {c["cell"] for c in r1.get("/v1/deployment").json()["cells"]}
            assert len(cells) >= 2
            for tag in cells:
                keys = [f"{redis_prefix}:{{{tag}}}:{part}" for part in ("in", "lease", "result")]
                assert len({node.cluster("keyslot", k) for k in keys}) == 1, keys
            slots = {node.cluster("keyslot", f"{redis_prefix}:{{{tag}}}:in") for tag in cells}
            assert len(slots) == len(cells)  # cells spread over slots (and so over shards)
        finally:
            node.close()
        d.stop()  # before the cluster: they give their cells back
        assert all(r.proc.returncode == 0 for r in d.replicas), [(r.name, r.proc.returncode) for r in d.replicas]
    finally:
        cluster.stop()


def _keys(server: RedisServer) -> list[str]:
    """Every key of the server."""
    import redis

    client = redis.Redis.from_url(server.url)
    try:
        return [k.decode() for k in client.scan_iter(count=1000)]
    finally:
        client.close()


def _plans_in_redis(server: RedisServer, prefix: str) -> dict[bytes, bytes]:
    import redis

    client = redis.Redis.from_url(server.url)
    try:
        return client.hgetall(f"{prefix}:{{g}}:plans")
    finally:
        client.close()
