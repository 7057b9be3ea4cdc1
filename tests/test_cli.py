"""The command line as a user runs it: real subprocesses, real files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.dataset import Dataset
from tests.conftest import BackgroundRun

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BASE = Path(__file__).resolve().parents[1] / "sim" / "profiles" / "paper-quadrotor.toml"
BENCH_SIM_TIMEOUT_S = 3000.0  # it runs after the other background runs (tests/conftest.py)


def _one_line_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]


def test_simulate_then_plot(tmp_path: Path, cli) -> None:
    out = tmp_path / "ds"
    proc = cli("simulate", "--profile", "paper-quadrotor", "--flights", "3", "--duration", "2", "--seed", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "wrote 3 flights x 200 samples" in proc.stdout
    ds = Dataset.load(out)
    assert ds.pos_m.shape == (3, 200, 3) and np.all(np.isfinite(ds.pos_m))
    png = tmp_path / "f.png"
    proc = cli("plot", "flight", str(out), "--flight", "2", "--out", str(png))
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000


def test_fig4_csv_and_plot(tmp_path: Path, cli) -> None:
    proc = cli("simulate", "--scenario", "paper-fig4", "--flights", "1", "--format", "csv", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    csv = tmp_path / "flight_0000.csv"
    assert csv.read_text().splitlines()[0] == "t,x_d,y_d,z_d,psi_d,x,y,z,w_x,w_y,w_z"
    proc = cli("plot", "flight", str(csv), "--out", str(tmp_path / "fig4.png"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "fig4.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["simulate", "--profile", "nope", "--out", "x"], "unknown profile 'nope'"),
        (["simulate", "--duration", "-3", "--out", "x"], "must be a positive number of seconds"),
        (["simulate", "--duration", "nan", "--out", "x"], "must be a positive number of seconds"),
        (["simulate", "--flights", "0", "--out", "x"], "must be >= 1"),
        (["simulate", "--scenario", "mars", "--flights", "1", "--out", "x"], "unknown scenario 'mars'"),
        (["simulate"], "--out"),
        (["plot", "flight", "missing.csv", "--out", "x.png"], "flight file not found"),
        (["bench", "nothing"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(args: list[str], needle: str, cli, tmp_path: Path) -> None:
    _one_line_error(cli(*args, cwd=tmp_path), needle)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: t.replace("kd_pos_1_s = [12.88, 12.88, 12.88]\n", ""), "missing field 'kd_pos_1_s'"),
        (lambda t: t.replace("mass_kg = 1.2", "mass_kg = nan"), "'mass_kg' must be finite"),
    ],
)
def test_bad_profile_file_is_one_line_and_nonzero(tmp_path: Path, edit, needle: str, cli) -> None:
    bad = tmp_path / "broken.toml"
    bad.write_text(edit(BASE.read_text()))
    _one_line_error(cli("simulate", "--profile", str(bad), "--flights", "1", "--out", str(tmp_path / "o")), needle)
    assert not (tmp_path / "o").exists()


def test_bench_sim_reports_both_implementations(bench_sim_run: BackgroundRun) -> None:
    """``trajcast bench sim --quick --json``, run in the background since collection (tests/conftest.py)."""
    (proc,) = bench_sim_run.wait(BENCH_SIM_TIMEOUT_S).values()
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    rows = report["rows"]
    impls = {(r["vehicles"], r["implementation"]) for r in rows if r["case"].startswith("step")}
    for b in (1, 100, 10_000):
        assert (b, "batched kernel") in impls and (b, "per-vehicle reference") in impls
    assert all(r["vehicle_steps_per_s"] > 0 for r in rows if r["case"].startswith("step"))
    assert report["peak_rss_mib"] > 0


def test_sim_does_not_import_torch() -> None:
    code = "import sys, sim.dataset, sim.simulator, sim.plot; import trajcast.cli; print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout.strip() == "False"


@pytest.mark.parametrize(
    "args",
    [["--version"], ["simulate", "--duration", "nan", "--out", "x"], ["flights", "list"], ["fleet", "--vehicles", "2", "--target", "udp:127.0.0.1:9"]],
    ids=["exit-0", "bad-input", "cwd-and-env", "signal"],
)
def test_the_fork_server_runs_a_command_as_a_fresh_interpreter_does(args: list[str], cli, cli_forked, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """tests/conftest.py's ``cli_forked``, which the bad-input tests of the commands that import torch use:
    the same exit code, stdout and stderr as a fresh interpreter, in the same working directory and
    environment; a run past its timeout is killed and raises TimeoutExpired, as subprocess.run does."""
    monkeypatch.setenv("TRAJCAST_FLIGHTS_DB", str(tmp_path / "nowhere.sqlite"))
    if args[0] == "fleet":  # runs until stopped
        for run in (cli, cli_forked):
            with pytest.raises(subprocess.TimeoutExpired):
                run(*args, cwd=tmp_path, timeout_s=1.0)
        return
    fresh, forked = cli(*args, cwd=tmp_path), cli_forked(*args, cwd=tmp_path)
    assert (forked.returncode, forked.stdout, forked.stderr) == (fresh.returncode, fresh.stdout, fresh.stderr)
    assert forked.args == fresh.args
