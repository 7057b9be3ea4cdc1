"""The model commands as a user runs them: real ``trajcast`` subprocesses on small data.

simulate -> train (dataset, flight) -> models list/show -> finetune -> predict -> evaluate, bad
arguments (one line on stderr, exit code != 0, no traceback; processes forked from a warm interpreter,
``cli_forked`` in tests/conftest.py), and ``reproduce --quick``. The workspace's commands (simulate,
train, finetune: about 25 s) and the reproduce run (about a minute) do not depend on any other test:
tests/conftest.py starts them in the background right after collection, and the tests here check
what they printed and wrote.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.flight import Flight
from tests.conftest import CLI_MODELS_DATASET, CLI_MODELS_FIELD, CLI_MODELS_FLIGHT, CLI_MODELS_REGISTRY, REPRODUCE_TIMEOUT_S, BackgroundRun

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PRED_HEADER = "t,x,y,z,x_lo,x_hi,y_lo,y_hi,z_lo,z_hi"
MODE_KEYS = ("one-step", "open-loop")
BASELINE_KEYS = ("tracking", "persistence", "constant-velocity", "delayed-setpoint")
STAT_KEYS = ("rmse_m", "mean_m", "max_m", "mse_m2", "n")
WORKSPACE_COMMANDS = ["simulate", "simulate flight", "simulate field", "train dataset", "train flight", "finetune"]
WORKSPACE_TIMEOUT_S = 2 * REPRODUCE_TIMEOUT_S  # it runs after the reproduce run

Run = subprocess.CompletedProcess[str]


def _ok(proc: Run) -> Run:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def _one_line_error(proc: Run, needle: str) -> None:
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("trajcast: error: "), lines[0]
    assert needle in lines[0], lines[0]


@dataclass
class Workspace:
    """A small dataset, flight CSVs, and a registry with three models trained through the CLI."""

    root: Path
    registry: Path
    dataset: Path
    flight: Path  # a 2 s paper-quadrotor flight at 100 Hz
    field: Path  # a 3 s bebop-like flight of field trajectory 1
    runs: dict[str, Run] = field(default_factory=dict)

    def reg(self) -> list[str]:
        return ["--registry", str(self.registry)]


@pytest.fixture(scope="module")
def ws(cli_models_runs: BackgroundRun) -> Workspace:
    """The workspace's six commands (tests/conftest.py: _cli_models_commands), each a fresh interpreter,
    run one after the other in the background since collection: all must have succeeded."""
    root = cli_models_runs.folder
    w = Workspace(root, root / CLI_MODELS_REGISTRY, root / CLI_MODELS_DATASET, root / CLI_MODELS_FLIGHT, root / CLI_MODELS_FIELD)
    w.runs = cli_models_runs.wait(WORKSPACE_TIMEOUT_S)
    assert list(w.runs) == WORKSPACE_COMMANDS, {name: (run.returncode, run.stderr[-2000:]) for name, run in w.runs.items()}
    for run in w.runs.values():
        _ok(run)
    return w


# --- the happy path ------------------------------------------------------------------------------------


def test_simulate_train_and_finetune_register_models(ws: Workspace) -> None:
    assert "wrote 4 flights x 200 samples" in ws.runs["simulate"].stdout
    assert ws.flight.is_file() and ws.field.is_file()
    out = ws.runs["train dataset"].stdout
    assert out.startswith("saved cli-quad@1 (delta-mlp, preset quick, step 0.01 s)"), out
    out = ws.runs["train flight"].stdout
    assert out.startswith("saved cli-csv@1 (paper-mlp, preset quick, step 0.01 s)"), out
    out = ws.runs["finetune"].stdout
    first, *gate = out.strip().splitlines()
    assert first.startswith("saved cli-bebop@1 (delta-mlp, preset quick-finetune, step 0.01 s)") and first.endswith("fine-tuned from cli-quad@1"), out
    assert gate[0].startswith("gate, open-loop RMSE on the middle 20% of each flight") and "<- saved" in "\n".join(gate), out
    for spec in ("cli-quad/1", "cli-csv/1", "cli-bebop/1"):
        assert (ws.registry / spec / "weights.safetensors").is_file() and (ws.registry / spec / "metadata.json").is_file()


def test_models_list(ws: Workspace, cli: Callable[..., Run]) -> None:
    table = _ok(cli("models", "list", *ws.reg())).stdout.splitlines()
    assert table[0].split()[:4] == ["model", "source", "family", "step"]
    rows = {line.split()[0]: line.split() for line in table[1:]}
    assert rows["cli-quad@1"][1:3] == ["user", "delta-mlp"]
    assert rows["cli-csv@1"][1:3] == ["user", "paper-mlp"]
    assert rows["cli-bebop@1"][1:3] == ["user", "delta-mlp"] and "cli-quad@1" in rows["cli-bebop@1"]
    assert all(float(rows[spec][3]) == 0.01 for spec in ("cli-quad@1", "cli-csv@1", "cli-bebop@1"))


def test_models_show(ws: Workspace, cli: Callable[..., Run]) -> None:
    shown = json.loads(_ok(cli("models", "show", "cli-bebop", *ws.reg())).stdout)
    assert shown["spec"] == "cli-bebop@1" and shown["source"] == "user" and shown["problem"] is None
    assert Path(shown["path"]) == ws.registry / "cli-bebop" / "1"
    meta = shown["metadata"]
    assert meta["family"] == "delta-mlp" and meta["parent"] == "cli-quad@1" and meta["dt_s"] == 0.01
    # the gate held out the flight's middle: it trained on the two parts around it
    assert meta["training_data"]["n_flights"] == 2 and meta["training_data"]["sources"] == [str(ws.field)]
    assert meta["gate"]["chosen"] == "fine-tuned" and meta["gate"]["new_model_serves"]
    assert {"hparams", "scaler", "calibration", "weights_sha256", "metadata_sha256"} <= set(meta)
    base = json.loads((ws.registry / "cli-quad" / "1" / "metadata.json").read_text())
    assert base["parent"] is None
    assert base["dataset"] == {"path": str(ws.dataset), "profile": "paper-quadrotor", "scenario": "smooth-turn", "seed": 0}
    assert base["training_data"]["n_flights"] == 4 and base["training_data"]["n_samples"] == 800
    assert meta["scaler"] == base["scaler"]  # fine-tuning keeps the base's scaling


def _read_pred(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    return lines[0].split(","), np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


@pytest.mark.parametrize("spec", ["cli-csv@1", "cli-bebop"])
def test_predict_open_loop_writes_one_row_per_input_row(spec: str, ws: Workspace, cli: Callable[..., Run]) -> None:
    out = ws.root / f"pred-{spec}.csv"
    proc = _ok(cli("predict", "--vehicle-type", spec, "--flight", str(ws.flight), "--mode", "open-loop", "--out", str(out), *ws.reg()))
    flight = Flight.from_csv(ws.flight)
    assert f"wrote {flight.n_samples} rows (open-loop" in proc.stdout
    header, table = _read_pred(out)
    assert ",".join(header) == PRED_HEADER
    assert table.shape == (flight.n_samples, len(header))
    np.testing.assert_allclose(table[:, 0], flight.t_s, atol=1e-9)
    assert np.all(np.isfinite(table))
    np.testing.assert_allclose(table[0, 1:4], flight.pos_m[0], atol=1e-6)  # open loop starts at the true position
    xyz, lo, hi = table[:, 1:4], table[:, 4:10:2], table[:, 5:10:2]
    assert np.all(lo <= xyz + 1e-9) and np.all(xyz <= hi + 1e-9)
    np.testing.assert_allclose(lo[0], hi[0], atol=1e-6)  # the known position has no interval
    assert np.all(hi[-1] - lo[-1] > 0)


def test_predict_resamples_a_50_hz_flight_to_the_model_step(ws: Workspace, cli: Callable[..., Run]) -> None:
    f100 = Flight.from_csv(ws.flight)
    k = slice(None, None, 2)
    f50 = Flight(f100.t_s[k], f100.pos_d_m[k], f100.psi_d_rad[k], f100.pos_m[k], f100.wind_m_s[k])
    path = ws.root / "flight-50hz.csv"
    f50.to_csv(path)
    out = ws.root / "pred-50hz.csv"
    _ok(cli("predict", "--vehicle-type", "cli-quad", "--flight", str(path), "--mode", "one-step", "--out", str(out), *ws.reg()))
    header, table = _read_pred(out)
    assert ",".join(header) == PRED_HEADER
    n = round((f50.t_s[-1] - f50.t_s[0]) / 0.01) + 1
    assert table.shape[0] == n == 2 * f50.n_samples - 1
    np.testing.assert_allclose(np.diff(table[:, 0]), 0.01, atol=1e-6)
    assert table[0, 0] == pytest.approx(f50.t_s[0])


def test_evaluate_json_has_both_modes_and_the_baselines(ws: Workspace, cli: Callable[..., Run]) -> None:
    result = json.loads(_ok(cli("evaluate", "--vehicle-type", "cli-bebop", "--flight", str(ws.field), "--flight", str(ws.flight), "--json", *ws.reg())).stdout)
    assert result["model"] == "cli-bebop@1" and result["n_flights"] == 2
    assert result["duration_s"] == pytest.approx(Flight.from_csv(ws.field).duration_s + Flight.from_csv(ws.flight).duration_s, abs=1e-6)
    n = Flight.from_csv(ws.field).n_samples + Flight.from_csv(ws.flight).n_samples - 2
    for mode in MODE_KEYS:
        entry = result[mode]
        assert set(entry["model"]) == set(STAT_KEYS) and entry["model"]["n"] == n
        assert set(entry["baselines"]) == set(BASELINE_KEYS)
        for stats in entry["baselines"].values():
            assert set(stats) == set(STAT_KEYS) and stats["n"] == n and 0 <= stats["mean_m"] <= stats["rmse_m"] <= stats["max_m"]
        assert 0.0 <= entry["interval_coverage"] <= 1.0
    # the tracking baseline does not depend on the mode
    assert result["one-step"]["baselines"]["tracking"] == result["open-loop"]["baselines"]["tracking"]


# --- bad arguments --------------------------------------------------------------------------------------

PREDICT = ("predict", "--out", "{out}", "--vehicle-type")
BAD_CASES = {
    "unknown vehicle type": ([*PREDICT, "no-such-vehicle", "--flight", "{flight}", "--mode", "open-loop"], "no model for vehicle type 'no-such-vehicle'"),
    "unknown version": ([*PREDICT, "cli-quad@7", "--flight", "{flight}", "--mode", "open-loop"], "model cli-quad@7 not found"),
    "missing flight file": ([*PREDICT, "cli-quad", "--flight", "{root}/missing.csv", "--mode", "open-loop"], "flight log not found"),
    "bad mode": ([*PREDICT, "cli-quad", "--flight", "{flight}", "--mode", "sideways"], "invalid choice: 'sideways'"),
    "unknown arch": (
        ["train", "--vehicle-type", "cli-x", "--dataset", "{dataset}", "--arch", "transformer", "--preset", "quick"],
        "unknown model architecture 'transformer'",
    ),
    "corrupt csv": ([*PREDICT, "cli-quad", "--flight", "{root}/corrupt.csv", "--mode", "one-step"], "not a number"),
    "corrupt weights": ([*PREDICT, "cli-csv", "--flight", "{flight}", "--mode", "one-step", "--registry", "{root}/broken-reg"], "corrupt or has been modified"),
    "unknown base": (
        ["finetune", "--vehicle-type", "cli-y", "--base", "no-such-base@1", "--flight", "{field}", "--preset", "quick"],
        "model no-such-base@1 not found",
    ),
}


@pytest.fixture(scope="module")
def bad_runs(ws: Workspace, cli_forked: Callable[..., Run]) -> dict[str, Run]:
    """Every bad command run once, each in its own process forked from a warm interpreter (conftest's
    ForkServer: a fresh interpreter would spend seconds importing torch first; the happy paths above
    run every one of these commands in one)."""
    text = ws.flight.read_text().splitlines()
    fields = text[5].split(",")
    fields[6] = "1.2.3"
    (ws.root / "corrupt.csv").write_text("\n".join([*text[:5], ",".join(fields), *text[6:]]) + "\n")
    broken = ws.root / "broken-reg"
    shutil.copytree(ws.registry, broken)
    weights = broken / "cli-csv" / "1" / "weights.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x10
    weights.write_bytes(bytes(data))
    subst = {"flight": str(ws.flight), "field": str(ws.field), "dataset": str(ws.dataset), "root": str(ws.root), "out": str(ws.root / "bad-pred.csv")}

    def run(case: str) -> Run:
        args = [a.format(**subst) for a in BAD_CASES[case][0]]
        if "--registry" not in args:
            args += ws.reg()
        return cli_forked(*args, cwd=ws.root)

    return {case: run(case) for case in BAD_CASES}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_arguments_give_one_line_and_a_nonzero_exit(case: str, bad_runs: dict[str, Run], ws: Workspace) -> None:
    _one_line_error(bad_runs[case], BAD_CASES[case][1])
    assert not (ws.root / "bad-pred.csv").exists()


def test_failed_commands_register_nothing(bad_runs: dict[str, Run], ws: Workspace) -> None:
    assert bad_runs
    assert sorted(p.name for p in ws.registry.iterdir()) == ["cli-bebop", "cli-csv", "cli-quad"]
    assert all(sorted(p.name for p in (ws.registry / t).iterdir()) == ["1"] for t in ("cli-bebop", "cli-csv", "cli-quad"))


# --- reproduce --quick (last: it has been running since the tests were collected) ------------------------------------


def test_reproduce_quick_writes_results_and_figures(reproduce_quick: Any) -> None:  # conftest.ReproduceRun
    rc = reproduce_quick.proc.wait(timeout=REPRODUCE_TIMEOUT_S)
    stderr = reproduce_quick.stderr.read_text()
    assert rc == 0, stderr
    assert "Traceback" not in stderr
    out = reproduce_quick.out
    stdout = reproduce_quick.stdout.read_text()
    assert stdout.startswith("# trajcast reproduce (--quick)") and f"wrote results.json, results.md and figures to {out}" in stdout
    results = json.loads((out / "results.json").read_text())
    md = (out / "results.md").read_text()
    assert results["config"]["quick"] is True and results["config"]["preset"] == "quick"
    for figure in ("figure5_mse_vs_T", "figure6_one-step", "figure6_open-loop", "figure9_hybrid", "figure10_sim-only", "figure11_real-only"):
        png = out / f"{figure}.png"
        assert png.is_file() and png.read_bytes()[:8] == PNG_MAGIC, figure
    for key in ("simulation", "hybrid_bebop"):
        rows = results[key]["rows"]
        labels = [r["model"] for r in rows]
        for b in BASELINE_KEYS:
            assert f"baseline: {b}" in labels, (key, b)
        for r in rows:
            for mode in MODE_KEYS:
                assert set(STAT_KEYS) <= set(r[mode]), (key, r["model"])
        assert all(f"| {label} |" in md for label in labels)
    variants = {r.get("variant") for r in results["hybrid_bebop"]["rows"]}
    assert {"hybrid", "sim-only", "real-only"} <= variants
    assert "real flights not available" in results["hybrid_real"]["skipped"] and "note: real flights not available" in stdout
    f5 = results["figure5"]
    assert f5["T"] == [1, 5, 22] and all(len(v) == 3 for v in f5["lstm_mse_m2"].values())
    assert {"data", "figure 5", "figure 6", "hybrid bebop-like"} <= set(results["stage_seconds"])
