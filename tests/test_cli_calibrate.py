"""``trajcast calibrate`` as a user runs it: a real Crazyflie flight in, a profile that ``simulate``
and ``fleet`` fly and a physics model that ``evaluate`` scores out; bad input as one line."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from sim.fleet.scenario import load_scenario
from sim.flight import Flight
from sim.params import load_profile

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _ok(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def _one_line_error(proc, needle: str) -> None:
    assert proc.returncode == 2, proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("trajcast: error: "), proc.stderr
    assert needle in lines[0], lines[0]


def test_calibrate_a_real_flight_then_simulate_fly_and_evaluate_it(cli, shared_flights: Path, tmp_path: Path) -> None:
    nano = shared_flights / "nanobench"
    out, reg = tmp_path / "crazyflie.toml", tmp_path / "reg"
    args = ["calibrate", "--flight", str(nano / "B2_circle_medium_rep1.csv"), "--out", str(out), "--vehicle-type", "crazyflie"]
    proc = _ok(cli(*args, "--registry", str(reg), "--plot", str(tmp_path / "fig"), "--json"))
    report = json.loads(proc.stdout)
    assert report["model"] == "crazyflie@1"
    rm = report["rmse_m"]
    assert rm["calibrated"] < rm["delayed_setpoint"] < rm["tracking"]
    assert set(report["parameters"]) >= {"kp_xy_1_s2", "setpoint_latency_s", "velocity_feedforward_gain"}
    assert all(np.isfinite(p["std"]) for p in report["parameters"].values())
    fig = Path(report["figures"][0])
    assert fig.read_bytes()[:8] == PNG_MAGIC

    profile = load_profile(out)
    assert profile.name == "crazyflie" and profile.kp_pos_1_s2[0] == pytest.approx(report["parameters"]["kp_xy_1_s2"]["value"])
    _ok(cli("simulate", "--profile", str(out), "--flights", "2", "--duration", "3", "--out", str(tmp_path / "ds")))
    scenario = load_scenario(None, 2, str(out))  # what `trajcast fleet --profile FILE` flies
    assert all(v.params == profile for v in scenario.vehicles)

    ev = _ok(cli("evaluate", "--vehicle-type", "crazyflie", "--registry", str(reg), "--flight", str(nano / "B3_figure8_slow_rep1.csv"), "--json"))
    result = json.loads(ev.stdout)
    assert result["delayed_setpoint"]["fitted_on"] == "the model's training flights"
    assert result["step_s"] == 0.1
    ol = result["open-loop"]
    assert ol["model"]["rmse_m"] < ol["baselines"]["delayed-setpoint"]["rmse_m"] < ol["baselines"]["tracking"]["rmse_m"]
    one = result["one-step"]
    assert one["model"]["rmse_m"] < one["baselines"]["constant-velocity"]["rmse_m"]  # at the model's own step


def _csv(path: Path, t: np.ndarray, sp: np.ndarray, pos: np.ndarray) -> Path:
    Flight(t, sp, np.zeros(t.size), pos, np.zeros((t.size, 3))).to_csv(path)
    return path


def test_bad_input_is_one_line(cli, cli_forked, tmp_path: Path) -> None:
    t = np.arange(0, 20.0, 0.01)
    sp = np.tile([1.0, 2.0, 10.0], (t.size, 1))
    hover = _csv(tmp_path / "hover.csv", t, sp, sp + 0.01)
    out = str(tmp_path / "p.toml")
    moving = np.column_stack([np.sin(t), np.cos(t), 1 + 0 * t])
    no_sp = tmp_path / "nosp.csv"
    no_sp.write_text("t,x,y,z\n" + "\n".join(f"{a},{b},{c},{d}" for a, (b, c, d) in zip(t, moving, strict=True)))
    nan = _csv(tmp_path / "nan.csv", t, moving, moving)
    lines = nan.read_text().splitlines()
    lines[100] = lines[100].replace(lines[100].split(",")[5], "nan", 1)
    nan.write_text("\n".join(lines) + "\n")
    cases = [
        ((hover, out), "a hover identifies nothing"),
        ((no_sp, out), "missing column 'x_d'"),
        ((nan, out), "non-finite"),
        ((hover, str(tmp_path / "p.json")), "--out must name a .toml file"),
    ]
    # the last case in a fresh interpreter (the calibration above needs ../shared/flights, which may be
    # absent), beside the others, each in a process forked from a warm one (tests/conftest.py)
    *forked, (fresh, _) = cases
    with ThreadPoolExecutor(1) as pool:
        in_fresh = pool.submit(cli, "calibrate", "--flight", str(fresh[0]), "--out", fresh[1])
        procs = [cli_forked("calibrate", "--flight", str(flight), "--out", out_path) for (flight, out_path), _ in forked]
        procs.append(in_fresh.result())
    for proc, (_, needle) in zip(procs, cases, strict=True):
        _one_line_error(proc, needle)
    assert not (tmp_path / "p.toml").exists()


@pytest.mark.parametrize(
    ("command", "log", "needle"),
    [
        (["calibrate", "--out", "{tmp}/sub.toml"], "ardupilot/ardusub_00025.tlog", "no usable position: no LOCAL_POSITION_NED; 724 GLOBAL_POSITION_INT"),
        (["finetune", "--vehicle-type", "cube", "--registry", "{tmp}/reg"], "px4/sample_log_small.ulg", "no position setpoints: none of trajectory_setpoint"),
        (["train", "--vehicle-type", "cube", "--registry", "{tmp}/reg"], "px4/sample_appended_multiple.ulg", "xy_valid = 0 in all 95 samples"),
    ],
)
def test_a_real_log_without_what_is_needed_is_one_line_and_exit_2(shared_logs: Path, tmp_path: Path, capsys, command, log, needle) -> None:
    # in this process (trajcast.cli.main, the entry point's own handler): a fresh interpreter per case
    # would add seconds of imports for the same code path
    from trajcast.cli import main

    code = main([*(a.format(tmp=tmp_path) for a in command), "--flight", str(shared_logs / log)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith(f"trajcast: error: {shared_logs / log}: "), err
    assert needle in err and "is it a MAVLink telemetry log" not in err and "Traceback" not in err
