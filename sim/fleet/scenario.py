"""Fleet scenarios: files that declare the simulated vehicles of ``trajcast fleet``.

A scenario is a TOML file (shipped ones live in ``sim/fleet/scenarios/``, named by their stem)::

    description = "..."
    reference = [47.397742, 8.545594, 488.0]   # lat_deg, lon_deg, alt_m: origin of the ENU
                                               # offsets below (default: PX4 SITL's home)
    [wind]                                     # optional; default calm
    w20_m_s = 2.0                              # Dryden turbulence (the paper's xi), per vehicle
    static_m_s = [1.0, 0.0, 0.0]               # steady wind, ENU
    seed = 7

    [[vehicle]]
    sysid = 1                                  # default: position in the list + 1
    profile = "paper-quadrotor"                # default: --profile
    home_enu_m = [0.0, 0.0, 0.0]               # home, ENU from the reference (or home = [lat, lon, alt])
    start_s = 0.0                              # arms and takes off then
    path = [[25.0, 0.0, 0.0, 30.0], ...]       # [t_s, east_m, north_m, up_m] from home, fleet time;
                                               # flown straight between points, then it lands
    # or: mission = "smooth-turn", seed = 3, duration_s = 600.0
    # or neither: idle on the ground until a client flies it

    [expect]                                   # optional: what the scenario is built to show
    loss_of_separation = { sysids = [1, 2], t_s = 60.1, h_sep_m = 50.0, v_sep_m = 15.0 }

Vehicles beyond a scenario's own (``--vehicles`` larger) fly smooth-turn missions near the
reference; the built-in name ``smooth-turn`` means only such vehicles, and no scenario means idle
vehicles that wait for a client, like PX4 SITL.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.fleet.script import SetpointTable
from sim.fleet.stack import FleetVehicle
from sim.frames import LocalFrame
from sim.mobility import SmoothTurnConfig, smooth_turn
from sim.params import VehicleParams, load_profile
from sim.wind import DrydenConfig, DrydenWind, StaticWindMode
from trajcast.errors import FleetError, ProfileError

SCENARIO_DIR = Path(__file__).with_name("scenarios")
PX4_SITL_HOME = (47.397742, 8.545594, 488.0)  # lat_deg, lon_deg, alt_m
TABLE_DT_S = 0.1  # scripted missions are sampled this often and interpolated linearly
MAX_VEHICLES = 255  # one MAVLink system id each
IDLE_SPACING_M = 5.0  # idle vehicles stand in a row to the east, this far apart
MISSION_SPACING_M = 60.0  # smooth-turn vehicles start on a grid, this far apart
SMOOTH_TURN_DEFAULT_S = 600.0
SMOOTH_TURN_START_S = 2.0


@dataclass(frozen=True)
class SeparationLoss:
    sysids: tuple[int, int]
    t_s: float
    h_sep_m: float
    v_sep_m: float


@dataclass
class FleetScenario:
    name: str
    description: str
    reference: tuple[float, float, float]
    vehicles: list[FleetVehicle]
    wind: DrydenWind
    expect_loss: SeparationLoss | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(*self.reference)


def list_scenarios() -> list[str]:
    return sorted(["smooth-turn", *(p.stem for p in SCENARIO_DIR.glob("*.toml"))])


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FleetError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise FleetError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return [_number(v, f"{where}[{k}]") for k, v in enumerate(value)]


def path_table(points: list[list[float]], yaw_rad: float, where: str) -> SetpointTable:
    """Waypoints [t_s, e, n, u] (strictly increasing t) -> a table flown straight between them
    with each leg's velocity as feed-forward."""
    if len(points) < 2:
        raise FleetError(f"{where}: a path needs at least 2 points")
    p = np.array([_vector(pt, 4, f"{where}[{k}]") for k, pt in enumerate(points)])
    if np.any(np.diff(p[:, 0]) <= 0):
        raise FleetError(f"{where}: the times (first column) must increase strictly")
    n = math.ceil((p[-1, 0] - p[0, 0]) / TABLE_DT_S - 1e-9) + 1  # the last sample at or after the last waypoint
    t = p[0, 0] + TABLE_DT_S * np.arange(n)  # np.interp holds the final point beyond it
    pos = np.column_stack([np.interp(t, p[:, 0], p[:, k]) for k in (1, 2, 3)])
    leg_vel = np.diff(p[:, 1:], axis=0) / np.diff(p[:, 0])[:, None]  # (legs, 3)
    leg = np.clip(np.searchsorted(p[:, 0], t, side="right") - 1, 0, len(leg_vel) - 1)
    vel = leg_vel[leg]
    refs = np.zeros((t.size, 11))
    refs[:, 0:3], refs[:, 3:6], refs[:, 9] = pos, vel, yaw_rad
    return SetpointTable(float(t[0]), TABLE_DT_S, refs)


def smooth_turn_table(seed: int, duration_s: float, start_s: float) -> SetpointTable:
    """A smooth-turn mission (the paper's mobility model) starting above home."""
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise FleetError(f"smooth-turn duration_s must be positive, got {duration_s}")
    traj = smooth_turn(SmoothTurnConfig(), duration_s, TABLE_DT_S, [np.random.default_rng(seed)])
    refs = traj.as_refs()[0].copy()
    refs[:, :2] -= refs[0, :2]
    return SetpointTable(start_s + 20.0, TABLE_DT_S, refs)  # time to climb first


def _home(entry: dict[str, Any], frame: LocalFrame, where: str) -> tuple[float, float, float]:
    if "home" in entry:
        lat, lon, alt = _vector(entry["home"], 3, f"{where}.home")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise FleetError(f"{where}.home: latitude/longitude out of range: {lat}, {lon}")
        return lat, lon, alt
    offset = _vector(entry.get("home_enu_m", [0.0, 0.0, 0.0]), 3, f"{where}.home_enu_m")
    lat, lon, alt = frame.to_geodetic(np.array(offset))
    return float(lat), float(lon), float(alt)


def _profile(name: str, cache: dict[str, VehicleParams], where: str) -> VehicleParams:
    if name not in cache:
        try:
            cache[name] = load_profile(name)
        except ProfileError as err:
            raise FleetError(f"{where}.profile: {err}") from err
    return cache[name]


def _wind(spec: dict[str, Any], n: int) -> DrydenWind:
    if not spec:
        return DrydenWind.calm(n)
    known = {"w20_m_s", "static_m_s", "seed"}
    if unknown := set(spec) - known:
        raise FleetError(f"wind: unknown field {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    w20 = _number(spec.get("w20_m_s", 0.0), "wind.w20_m_s")
    static = np.array(_vector(spec.get("static_m_s", [0.0, 0.0, 0.0]), 3, "wind.static_m_s"))
    seed = int(_number(spec.get("seed", 0), "wind.seed"))
    rngs = [np.random.default_rng([seed, k]) for k in range(n)]
    try:
        wind = DrydenWind.draw(DrydenConfig(w20_m_s=w20, static_mode=StaticWindMode.NONE, static_choices_m_s=()), rngs)
    except Exception as err:
        raise FleetError(f"wind: {err}") from err
    wind.static_m_s[:] = static
    return wind


def load_scenario(name_or_path: str | Path | None, n_vehicles: int | None, profile: str) -> FleetScenario:
    """A scenario by shipped name or file path (None: idle vehicles), with ``n_vehicles`` in all
    (None: the scenario's own count)."""
    cache: dict[str, VehicleParams] = {}
    default_params = _profile(profile, cache, "--profile")
    data: dict[str, Any] = {}
    name = "idle" if name_or_path is None else str(name_or_path)
    if name_or_path is not None and name != "smooth-turn":
        path = Path(name_or_path)
        if not path.suffix:
            path = SCENARIO_DIR / f"{name}.toml"
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as err:
            raise FleetError(f"unknown fleet scenario {name!r} (shipped: {', '.join(list_scenarios())})") from err
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise FleetError(f"cannot read fleet scenario {path}: {err}") from err
        name = path.stem
    known = {"description", "reference", "wind", "vehicle", "expect"}
    if unknown := set(data) - known:
        raise FleetError(f"{name}: unknown field {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    ref = tuple(_vector(data.get("reference", list(PX4_SITL_HOME)), 3, f"{name}.reference"))
    try:
        frame = LocalFrame(*ref)
    except ValueError as err:
        raise FleetError(f"{name}.reference: {err}") from err
    for table in ("wind", "expect"):
        if table in data and not isinstance(data[table], dict):
            raise FleetError(f"{name}.{table}: expected a table, got {data[table]!r}")
    vehicles: list[FleetVehicle] = []
    entries = data.get("vehicle", [])
    if not isinstance(entries, list):
        raise FleetError(f"{name}.vehicle: expected [[vehicle]] tables")
    vehicle_fields = {"sysid", "profile", "home", "home_enu_m", "start_s", "path", "mission", "seed", "duration_s", "yaw_deg"}
    for k, entry in enumerate(entries):
        where = f"{name}.vehicle[{k}]"
        if not isinstance(entry, dict):
            raise FleetError(f"{where}: expected a [[vehicle]] table, got {entry!r}")
        if unknown := set(entry) - vehicle_fields:
            raise FleetError(f"{where}: unknown field {sorted(unknown)[0]!r}")
        sysid_value = entry.get("sysid", k + 1)
        if isinstance(sysid_value, bool) or not isinstance(sysid_value, int):
            raise FleetError(f"{where}.sysid: expected an integer, got {sysid_value!r}")
        sysid = sysid_value
        params = _profile(str(entry["profile"]), cache, where) if "profile" in entry else default_params
        start = _number(entry.get("start_s", 0.0), f"{where}.start_s")
        yaw = math.pi / 2 - math.radians(_number(entry.get("yaw_deg", 0.0), f"{where}.yaw_deg"))  # heading -> ENU yaw
        if "path" in entry and "mission" in entry:
            raise FleetError(f"{where}: give a path or a mission, not both")
        table = None
        if "path" in entry:
            table = path_table(entry["path"], yaw, f"{where}.path")
        elif "mission" in entry:
            if entry["mission"] != "smooth-turn":
                raise FleetError(f"{where}.mission: unknown mission {entry['mission']!r} (known: smooth-turn)")
            seed = int(_number(entry.get("seed", sysid), f"{where}.seed"))
            table = smooth_turn_table(seed, _number(entry.get("duration_s", SMOOTH_TURN_DEFAULT_S), f"{where}.duration_s"), start)
        lat, lon, alt = _home(entry, frame, where)
        vehicles.append(FleetVehicle(sysid, params, lat, lon, alt, start, table, yaw))
    n_total = len(vehicles) if n_vehicles is None else n_vehicles
    if n_vehicles is None and not vehicles:
        n_total = 1  # idle, the built-in smooth-turn or a file without vehicles: one vehicle
    if n_total < len(vehicles):
        vehicles = vehicles[:n_total]
    used = {v.sysid for v in vehicles}
    extra = n_total - len(vehicles)
    if n_total > MAX_VEHICLES:
        raise FleetError(f"at most {MAX_VEHICLES} vehicles per fleet (one MAVLink system id each), asked for {n_total}")
    free = (s for s in range(1, 256) if s not in used)
    cols = max(1, math.ceil(math.sqrt(extra))) if extra else 1
    for j in range(extra):
        sysid = next(free)
        if name == "idle":
            offset = np.array([IDLE_SPACING_M * j, 0.0, 0.0])
            table = None
        else:  # smooth-turn missions on a grid south of the reference
            offset = np.array([MISSION_SPACING_M * (j % cols), -MISSION_SPACING_M * (1 + j // cols), 0.0])
            table = smooth_turn_table(sysid, SMOOTH_TURN_DEFAULT_S, SMOOTH_TURN_START_S)
        lat, lon, alt = frame.to_geodetic(offset)
        vehicles.append(FleetVehicle(sysid, default_params, float(lat), float(lon), float(alt), SMOOTH_TURN_START_S if table else 0.0, table))
    sysids = [v.sysid for v in vehicles]
    if len(set(sysids)) != len(sysids) or not all(1 <= s <= 255 for s in sysids):
        raise FleetError(f"{name}: system ids must be unique and in 1..255, got {sysids}")
    expect = None
    if "expect" in data:
        los = data["expect"].get("loss_of_separation")
        if los is not None and not isinstance(los, dict):
            raise FleetError(f"{name}.expect.loss_of_separation: expected a table, got {los!r}")
        if los is not None:
            pair = los.get("sysids", [])
            if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in pair)):
                raise FleetError(f"{name}.expect.loss_of_separation.sysids: expected two system ids, got {pair!r}")
            expect = SeparationLoss(
                (int(pair[0]), int(pair[1])),
                _number(los.get("t_s"), f"{name}.expect.loss_of_separation.t_s"),
                _number(los.get("h_sep_m", 50.0), f"{name}.expect.loss_of_separation.h_sep_m"),
                _number(los.get("v_sep_m", 15.0), f"{name}.expect.loss_of_separation.v_sep_m"),
            )
    if expect is not None and not set(expect.sysids) <= set(sysids):
        expect = None  # the pair is not in this (truncated) fleet
    return FleetScenario(name, str(data.get("description", "")), ref, vehicles, _wind(data.get("wind", {}), len(vehicles)), expect)


def home_offsets_enu_m(scenario: FleetScenario) -> NDArray[np.float64]:
    """(B, 3) each vehicle's home in the scenario's reference ENU frame."""
    frame = scenario.frame
    return np.array([frame.to_enu_m(v.home_lat_deg, v.home_lon_deg, v.home_alt_m) for v in scenario.vehicles])
