"""``trajcast bench missions``: forecasts of vehicles flying missions, with the mission known or not.

Simulated vehicles of ``trajcast fleet`` (the paper-quadrotor profile, calm air) each fly a random
mission of its own in PX4's Mission mode: a takeoff to 15-40 m, six waypoints 40-150 m apart (some
flown through, some with a hold), a speed change to 3-10 m/s on the way, and a landing. Every 10 s
of each flight, from 2 s of history at 10 Hz, the shipped model forecasts 60 s ahead four ways: its
setpoints from the rest of the mission (``service.live.missions``, the forecast's ``mission`` intent),
from the setpoints streamed so far (the reference it reports, moved on with its velocity), or from
nothing (the motion); beside "at the last setpoint" and constant velocity at the same times.

With ``--write`` the first half of the vehicles fits the ``mission`` rows of the intent spread and
widens its ``setpoints`` and ``none`` rows where mission traffic needs more than the smooth turns of
``trajcast bench intent --write`` (run first); stored in service/intent_spread.json. The other half
is scored with the table (without ``--write``, the shipped one): RMSE and the share of flown
positions inside the 90 % interval at 10, 30, 60 s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.bench.intent import LEADS_REPORTED_S, Samples, forecast_all, print_tables, score
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

HISTORY_S = 2.0
HISTORY_HZ = 10.0
HORIZON_S = 60.0
STEP_S = 1.0
EVERY_S = 10.0
MAX_FLIGHT_S = 420.0
HOME = (47.397742, 8.545594, 488.0)


def _random_mission(rng: np.random.Generator) -> list[Any]:
    from sim.fleet.mission import NavItem, NavKind, SpeedKind

    alt = float(rng.uniform(15.0, 40.0))
    items = [NavItem(NavKind.TAKEOFF, (0.0, 0.0, alt))]
    p = np.zeros(2)
    heading = float(rng.uniform(-math.pi, math.pi))
    for k in range(6):
        heading += float(rng.uniform(-2.0, 2.0))
        p = p + rng.uniform(40.0, 150.0) * np.array([math.cos(heading), math.sin(heading)])
        if k == 2:
            items.append(NavItem(NavKind.CHANGE_SPEED, speed_kind=SpeedKind.GROUNDSPEED, speed_m_s=float(rng.uniform(3.0, 10.0))))
        hold = float(rng.choice([0.0, 0.0, 3.0]))
        items.append(
            NavItem(NavKind.WAYPOINT, (float(p[0]), float(p[1]), alt + float(rng.uniform(-5.0, 5.0))), hold_s=hold, acceptance_m=float(rng.choice([2.0, 5.0])))
        )
    items.append(NavItem(NavKind.LAND, (float(p[0]), float(p[1]), math.nan)))
    return items


def _as_mission_items(plan: list[Any]) -> tuple[list[Any], NDArray[np.float64]]:
    """The fleet's NavItems as the bridge's MissionItems (local positions, already in ENU)."""
    from pymavlink.dialects.v20 import common as mavlink

    from service.bridge.missions import MissionItem

    items, enu = [], []
    for seq, it in enumerate(plan):
        speed = it.speed_m_s if it.speed_m_s > 0 else -1.0
        p1 = it.hold_s if int(it.kind) != mavlink.MAV_CMD_DO_CHANGE_SPEED else float(int(it.speed_kind))
        p2 = it.acceptance_m if int(it.kind) != mavlink.MAV_CMD_DO_CHANGE_SPEED else speed
        items.append(MissionItem(seq, mavlink.MAV_FRAME_LOCAL_NED, int(it.kind), p1, p2, 0.0, math.nan, 0.0, 0.0, 0.0, True))
        p = list(it.pos_enu_m)
        if int(it.kind) == mavlink.MAV_CMD_NAV_LAND and math.isnan(p[2]):
            p[2] = 0.0  # the ground: the fleet's is flat at home's height
        enu.append(p)
    return items, np.array(enu, dtype=float)


def fly(n_vehicles: int, seed: int) -> dict[str, Any]:
    """Fly the missions; record t, position, reference (pos, vel) and the current item at 10 Hz."""
    from sim.fleet.px4 import FlightMode
    from sim.fleet.stack import Fleet, FleetVehicle
    from sim.params import load_profile
    from sim.wind import DrydenWind

    rng = np.random.default_rng(seed)
    profile = load_profile(DEFAULT_VEHICLE_TYPE)
    fleet = Fleet([FleetVehicle(k + 1, profile, *HOME) for k in range(n_vehicles)], DrydenWind.calm(n_vehicles))
    plans = [_random_mission(rng) for _ in range(n_vehicles)]
    for i, plan in enumerate(plans):
        fleet.load_mission(i, plan)
        fleet.arm(i, True)
        fleet.set_mode(i, FlightMode.MISSION)
    every = round(1.0 / (HISTORY_HZ * 0.01))
    rec: dict[str, list[Any]] = {"t": [], "pos": [], "ref": [], "seq": [], "mission": []}
    k = 0
    while fleet.t_s < MAX_FLIGHT_S and (fleet.armed.any() or k == 0):
        fleet.step()
        if k % every == 0:
            rec["t"].append(fleet.t_s)
            rec["pos"].append(fleet.pos_m.copy())
            rec["ref"].append(fleet.ref[:, 0:6].copy())
            rec["seq"].append(fleet.missions.seq.copy())
            rec["mission"].append(fleet.mode == FlightMode.MISSION)
        k += 1
    out = {key: np.array(v) for key, v in rec.items()}
    out["plans"] = plans
    return out


def samples(n_vehicles: int, seed: int, flown: dict[str, Any] | None = None) -> Samples:
    """Forecast inputs and truth every EVERY_S of each mission (of ``flown``, else :func:`fly`'s)."""
    from service.forecast import ForecastInput
    from service.intent import IntentSource, history_velocity_m_s
    from service.live.missions import mission_params, mission_reference

    f = fly(n_vehicles, seed) if flown is None else flown
    t, pos, ref, seq, in_mission = f["t"], f["pos"], f["ref"], f["seq"], f["mission"]
    n_hist = round(HISTORY_S * HISTORY_HZ) + 1
    lead = STEP_S * np.arange(1, math.floor(HORIZON_S / STEP_S + 1e-9) + 1)
    params = mission_params({})
    sources = (IntentSource.DECLARED_PLAN, IntentSource.MISSION, IntentSource.SETPOINTS, IntentSource.NONE)
    inputs: dict[str, list[Any]] = {s.value: [] for s in sources}
    truth, last_sp, cv, speed = [], [], [], []
    keys: list[tuple[int, float]] = []
    for i, plan in enumerate(f["plans"]):
        items, enu = _as_mission_items(plan)
        for j in range(n_hist, t.size):
            now = t[j - 1]
            if round(now * HISTORY_HZ) % round(EVERY_S * HISTORY_HZ) or not in_mission[j - 1, i] or pos[j - 1, i, 2] < 3.0 or now + HORIZON_S > t[-1]:
                continue
            h = slice(j - n_hist, j)
            th, ph, sp = t[h], pos[h, i], ref[h, i, 0:3]
            v_h = float(np.linalg.norm(history_velocity_m_s(th, ph)[:2]))
            common = {"horizon_s": HORIZON_S, "step_s": STEP_S}
            mref = mission_reference(ph[-1], v_h, items, enu, int(seq[j - 1, i]), params, HORIZON_S)
            if mref is None:
                continue
            ahead = mref[0] > 1e-9
            t_plan = now + np.arange(1.0, HORIZON_S + 1e-9, 1.0)  # the operator's declared plan: where the vehicle was to be every 1 s
            ip = np.clip(np.searchsorted(t, t_plan - 1e-6), 0, t.size - 1)
            inputs[IntentSource.DECLARED_PLAN.value].append(
                ForecastInput(th, ph, sp, plan_t_s=t_plan, plan_m=ref[ip, i, 0:3], intent=IntentSource.DECLARED_PLAN, **common)
            )
            inputs[IntentSource.MISSION.value].append(
                ForecastInput(th, ph, sp, plan_t_s=now + mref[0][ahead], plan_m=mref[1][ahead], intent=IntentSource.MISSION, **common)
            )
            inputs[IntentSource.SETPOINTS.value].append(ForecastInput(th, ph, sp, setpoint_vel_m_s=ref[j - 1, i, 3:6], intent=IntentSource.SETPOINTS, **common))
            inputs[IntentSource.NONE.value].append(ForecastInput(th, ph, ph.copy(), intent=IntentSource.NONE, **common))
            idx = np.clip(np.searchsorted(t, now + lead - 1e-6), 0, t.size - 1)
            truth.append(pos[idx, i])
            keys.append((i, float(now)))
            last_sp.append(sp[-1])
            v = (ph[-1] - ph[-2]) / (th[-1] - th[-2])
            cv.append(ph[-1] + lead[:, None] * v)
            speed.append(v_h)
    return Samples(inputs, np.array(truth), np.array(last_sp), np.array(cv), np.array(speed), lead, keys)


DEFAULT_VEHICLES = 36
FIT_SEED = 21


def run(n_vehicles: int = DEFAULT_VEHICLES, fit_seed: int = FIT_SEED, test_seed: int = 22, write: bool = False) -> dict[str, Any]:
    from service.intent import SPREAD_FILE, spread_table

    if write:  # fitted on the first half (and the intent bench's fit flights) and stored; else the shipped table is scored
        from trajcast.bench.intent import DEFAULT_FLIGHTS
        from trajcast.bench.intent import FIT_SEED as FLIGHTS_SEED
        from trajcast.bench.intent_fit import fit_and_write

        table = fit_and_write(DEFAULT_FLIGHTS, n_vehicles, FLIGHTS_SEED, fit_seed)
    else:
        table = spread_table()
    if table is None:
        raise RuntimeError(f"no intent spread table at {SPREAD_FILE}: run trajcast bench intent --write first")
    test = samples(n_vehicles, test_seed)
    return {
        "vehicles": n_vehicles,
        "forecasts_per_source": int(test.truth_m.shape[0]),
        "leads_s": list(LEADS_REPORTED_S),
        "written": str(SPREAD_FILE) if write else None,
        "model_interval_only": score(test, forecast_all(test, False)),
        "with_intent_spread": score(test, forecast_all(test, table)),
    }


def print_report(r: dict[str, Any]) -> None:
    print(f"missions: {r['forecasts_per_source']} forecasts of {r['vehicles']} simulated vehicles flying random missions (the test half)")
    print_tables(r)
    if r["written"]:
        print(f"\nthe mission rows of the intent spread written to {r['written']}")
