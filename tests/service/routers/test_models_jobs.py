"""Which model version serves, and fine-tune jobs, across the service's life: a fine-tune never
changes the served version unless asked to; an unusable active.json never stops the service; job
records outlive the process (and a job it was running is reported interrupted); a killed save's
temporary directory is removed at start. Real uvicorn on loopback, real fine-tunes (``quick``
preset), real files."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import get_args

import httpx
import numpy as np
import pytest

from models import pipeline
from models.registry import REGISTRY_KEYS, TMP_PREFIX, open_registry
from service.forecast import ActiveVersions
from service.jobs import APPLICATION_ID, INTERRUPTED, Job, JobState, JobStore, JobStoreError, open_job_store
from service.schemas.responses import JobOut
from tests.service.conftest import ADMIN_KEY, READ_KEY, Running

REPO = Path(__file__).resolve().parents[3]
TIMEOUT = httpx.Timeout(30.0)
JOB_TIMEOUT_S = 180.0


def forecast_body(vehicle_type: str = "paper-quadrotor", **changes: object) -> dict[str, object]:
    t = [0.0, 0.5, 1.0]
    body: dict[str, object] = {
        "vehicle_type": vehicle_type,
        "history": {"t_s": t, "positions_m": [[0.0, 0.0, 10.0]] * 3, "setpoints_m": [[0.0, 0.0, 10.0]] * 3},
        "plan": {"waypoints": [{"t_s": 11.0, "position_m": [50.0, 0.0, 10.0]}]},
        "horizon_s": 20.0,
        "step_s": 2.0,
    }
    body.update(changes)
    return body


def forecast(base: str, headers: dict[str, str], **changes: object) -> dict[str, object]:
    r = httpx.post(f"{base}/v1/forecasts", json=forecast_body(**changes), headers=headers, timeout=TIMEOUT)  # type: ignore[arg-type]
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def flight_csv(tmp_path: Path) -> bytes:
    from sim.dataset import generate
    from sim.params import load_profile

    ds = generate(load_profile("paper-quadrotor"), 1, 20.0, seed=3, scenario="paper-field1")
    path = tmp_path / "flight.csv"
    ds.flight(0).to_csv(path)
    return path.read_bytes()


def wait_job(base: str, job_id: str, headers: dict[str, str], timeout_s: float = JOB_TIMEOUT_S) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/v1/jobs/{job_id}", headers=headers, timeout=TIMEOUT).json()
        if job["state"] in ("succeeded", "failed"):
            return job  # type: ignore[no-any-return]
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout_s} s")


def submit(base: str, headers: dict[str, str], body: bytes, vehicle_type: str = "paper-quadrotor", **query: str) -> str:
    params = {"base": "paper-quadrotor@1", "format": "csv", **query}
    headers = {**headers, "content-type": "text/csv"}
    r = httpx.post(f"{base}/v1/models/{vehicle_type}/finetune", params=params, content=body, headers=headers, timeout=TIMEOUT)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def served(s: Running, vehicle_type: str = "paper-quadrotor") -> list[int]:
    models = httpx.get(f"{s.base}/v1/models/{vehicle_type}", headers=s.headers(READ_KEY), timeout=TIMEOUT).json()["models"]
    return [m["version"] for m in models if m["active"]]


# --- fine-tune and activation -----------------------------------------------------------------------------------


def test_a_finetune_of_a_type_with_versions_leaves_the_served_version_and_forecast_alone(
    serve: Callable[..., Running], tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    """paper-quadrotor has builtin version 1 and no active.json entry: a job saving @2 used to make
    "the latest version" serve @2 without activation. Now @1 keeps serving, value for value; @2 is
    different (by name it serves); activate=true switches once the job has succeeded, and a failing
    job with activate=true changes nothing."""
    s = serve(finetune_preset="quick")
    admin, read = s.headers(ADMIN_KEY), s.headers(READ_KEY)
    before = forecast(s.base, read)
    assert before["model"] == "paper-quadrotor@1"
    csv = flight_csv(tmp_path)

    job = wait_job(s.base, submit(s.base, admin, csv), read)
    assert job["state"] == "succeeded" and job["result"] == "paper-quadrotor@2" and job["activate"] is False, job
    after = forecast(s.base, read)
    assert after["model"] == "paper-quadrotor@1"
    assert after["positions_m"] == before["positions_m"]
    assert served(s) == [1]
    assert json.loads((s.settings.registry / "active.json").read_text()) == {"paper-quadrotor": 1}  # pinned before the save
    new = forecast(s.base, read, version=2)
    assert new["model"] == "paper-quadrotor@2"
    moved_m = float(np.max(np.linalg.norm(np.array(new["positions_m"]) - np.array(before["positions_m"]), axis=1)))
    record_property("finetuned_forecast_moved_m", round(moved_m, 3))
    assert moved_m > 0  # the fine-tune changed the model: serving it would have shown

    failing = wait_job(s.base, submit(s.base, admin, b"t,x\n1,2\n", activate="true"), read)
    assert failing["state"] == "failed" and failing["activate"] is True and failing["result"] is None, failing
    assert forecast(s.base, read)["model"] == "paper-quadrotor@1"

    job = wait_job(s.base, submit(s.base, admin, csv, activate="true"), read)
    assert job["state"] == "succeeded" and job["result"] == "paper-quadrotor@3", job
    assert forecast(s.base, read)["model"] == "paper-quadrotor@3"
    assert served(s) == [3]
    assert json.loads((s.settings.registry / "active.json").read_text()) == {"paper-quadrotor": 3}


def test_a_new_types_first_version_serves_as_its_only_one(serve: Callable[..., Running], tmp_path: Path) -> None:
    """Nothing served the type before; its first version serves (no entry is written for it)."""
    s = serve(finetune_preset="quick")
    read = s.headers(READ_KEY)
    job = wait_job(s.base, submit(s.base, s.headers(ADMIN_KEY), flight_csv(tmp_path), vehicle_type="my-quad"), read)
    assert job["state"] == "succeeded" and job["result"] == "my-quad@1", job
    assert forecast(s.base, read, vehicle_type="my-quad")["model"] == "my-quad@1"
    assert not (s.settings.registry / "active.json").exists()


# --- an unusable active.json --------------------------------------------------------------------------------------


def _two_versions_with_1_active(root: Path) -> None:
    """paper-quadrotor@2 in the user root (the builtin @1 with its weights moved a little), @1 activated:
    the good state, with active.json and its last good copy."""
    registry = open_registry(root)
    tm = pipeline.load(registry, "paper-quadrotor@1")
    state = {k: v + 0.01 if v.is_floating_point() else v for k, v in tm.model.state_dict().items()}
    meta = {k: v for k, v in tm.metadata.items() if k not in REGISTRY_KEYS}
    assert registry.save("paper-quadrotor", state, meta).version == 2
    ActiveVersions(root / "active.json").set("paper-quadrotor", 1)
    assert (root / "active.json.bak").is_file()


BAD_ACTIVE = {
    "empty": b"",
    "truncated": b'{"paper-quadrotor": ',
    "garbage": b"\x00\xff\xfe not json",
    "a list": b"[1, 2]",
    "a string version": b'{"paper-quadrotor": "1"}',
    "version 0": b'{"paper-quadrotor": 0}',
    "a bad type name": b'{"Paper Quadrotor": 1}',
}


@pytest.mark.parametrize("content", BAD_ACTIVE.values(), ids=BAD_ACTIVE.keys())
def test_an_unusable_active_json_is_reported_and_the_last_good_state_serves(serve: Callable[..., Running], tmp_path: Path, content: bytes) -> None:
    root = tmp_path / "registry"
    _two_versions_with_1_active(root)
    (root / "active.json").write_bytes(content)
    s = serve()  # it used to stop here: the lifespan raised, exit 3
    read = s.headers(READ_KEY)
    assert httpx.get(f"{s.base}/readyz", timeout=TIMEOUT).status_code == 200
    assert forecast(s.base, read)["model"] == "paper-quadrotor@1"  # not the latest, @2
    listing = httpx.get(f"{s.base}/v1/models", headers=read, timeout=TIMEOUT).json()
    (warning,) = listing["warnings"]
    assert "active.json" in warning and "unusable" in warning and "last good copy" in warning
    # activating rewrites the file and the warning is gone
    r = httpx.post(f"{s.base}/v1/models/paper-quadrotor/activate", json={"version": 2}, headers=s.headers(ADMIN_KEY), timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert httpx.get(f"{s.base}/v1/models", headers=read, timeout=TIMEOUT).json()["warnings"] == []
    assert json.loads((root / "active.json").read_text()) == json.loads((root / "active.json.bak").read_text()) == {"paper-quadrotor": 2}


def test_an_unusable_active_json_without_a_good_copy_still_starts(serve: Callable[..., Running], tmp_path: Path) -> None:
    root = tmp_path / "registry"
    _two_versions_with_1_active(root)
    (root / "active.json").write_bytes(b'{"paper-quadrotor": 1')
    (root / "active.json.bak").write_bytes(b"")
    s = serve()
    read = s.headers(READ_KEY)
    assert forecast(s.base, read)["model"] == "paper-quadrotor@2"  # nothing good is left: the latest
    (warning,) = httpx.get(f"{s.base}/v1/models", headers=read, timeout=TIMEOUT).json()["warnings"]
    assert "no last good copy" in warning


def test_active_versions_write_durably_and_keep_a_last_good_copy(tmp_path: Path) -> None:
    path = tmp_path / "reg" / "active.json"
    active = ActiveVersions(path)
    assert active.as_dict() == {} and active.warnings == []
    active.set("a", 2)
    assert active.pin("a", 5) is False and active.pin("b", 1) is True
    assert json.loads(path.read_text()) == json.loads(path.with_name("active.json.bak").read_text()) == {"a": 2, "b": 1}
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(TMP_PREFIX)] == []
    assert ActiveVersions(path).as_dict() == {"a": 2, "b": 1}
    path.write_text('{"a": 2, "b"')  # truncated by hand
    reread = ActiveVersions(path)
    assert reread.as_dict() == {"a": 2, "b": 1} and len(reread.warnings) == 1


# --- job records across restarts ------------------------------------------------------------------------------------


def _free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_job_records_survive_a_kill_and_the_jobs_it_was_running_are_reported_interrupted(serve: Callable[..., Running], tmp_path: Path) -> None:
    """`trajcast serve` runs three jobs one at a time; it is killed (SIGKILL) as soon as the first has
    succeeded, the second running and the third queued. A new service on the same registry lists all
    three: the first succeeded, the third (and the second, unless it had just finished) failed,
    interrupted by the restart."""
    root = tmp_path / "registry"
    port = _free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(REPO), "TRAJCAST_REGISTRY": str(root), "TRAJCAST_FINETUNE_PRESET": "quick"}
    log_path = tmp_path / "serve.log"
    with log_path.open("wb") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "trajcast.cli", "serve", "--no-auth", "--port", str(port)], stdout=log_file, stderr=log_file, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text(errors="replace")
            time.sleep(0.2)
        csv = flight_csv(tmp_path)
        ids = [submit(base, {}, csv, vehicle_type="restart-quad") for _ in range(3)]
        first = wait_job(base, ids[0], {})
        assert first["state"] == "succeeded", first
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    s = serve(registry=root)
    read = s.headers(READ_KEY)
    listed = httpx.get(f"{s.base}/v1/jobs", headers=read, timeout=TIMEOUT).json()["jobs"]
    assert [j["id"] for j in listed] == ids[::-1]  # newest first
    jobs = {j["id"]: j for j in listed}
    assert jobs[ids[0]]["state"] == "succeeded" and jobs[ids[0]]["result"] == "restart-quad@1"
    assert jobs[ids[2]]["state"] == "failed" and jobs[ids[2]]["message"] == INTERRUPTED and jobs[ids[2]]["finished_s"] is not None
    assert jobs[ids[1]]["state"] == "succeeded" or jobs[ids[1]]["message"] == INTERRUPTED
    assert httpx.get(f"{s.base}/v1/jobs/{ids[2]}", headers=read, timeout=TIMEOUT).json() == jobs[ids[2]]
    assert httpx.get(f"{s.base}/v1/jobs/nope", headers=read, timeout=TIMEOUT).status_code == 404
    assert httpx.get(f"{s.base}/v1/jobs?limit=0", headers=read, timeout=TIMEOUT).status_code == 422
    assert (root / "jobs.sqlite").is_file()


def test_the_job_store_marks_what_a_dead_process_left_and_refuses_foreign_files(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    done = Job("a", "t", "t@1", state=JobState.SUCCEEDED, result="t@2", created_s=1.0)
    running = Job("b", "t", "t@1", activate=True, state=JobState.RUNNING, stage="training", created_s=2.0)
    for job in (done, running):
        store.add(job)
    assert store.get("b") == running and store.counts()["running"] == 1
    assert JobStore(path).get("b").state == JobState.RUNNING  # type: ignore[union-attr]  # the owner is alive: left alone
    store.close()
    reopened = JobStore(path)
    assert reopened.get("a") == done
    b = reopened.get("b")
    assert b is not None and b.state == JobState.FAILED and b.message == INTERRUPTED and b.activate is True
    assert [j.id for j in reopened.list()] == ["b", "a"]
    reopened.close()
    other = tmp_path / "other.sqlite"
    import sqlite3

    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE x (y)")
    with pytest.raises(JobStoreError, match="not a trajcast job database"):
        JobStore(other)
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"\x00" * 10 + b"not sqlite" * 100)
    fallback = open_job_store(garbage)  # the service starts, with jobs in memory and a warning
    assert fallback.path is None and len(fallback.warnings) == 1 and str(garbage) in fallback.warnings[0]


def test_a_schema_1_job_database_is_migrated_in_place(tmp_path: Path) -> None:
    """A jobs.sqlite from before fine-tune methods and the gate: its jobs read as the paper method,
    without a gate, and new jobs store both."""
    import sqlite3

    path = tmp_path / "jobs.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute(
            "CREATE TABLE jobs (job_id TEXT PRIMARY KEY, vehicle_type TEXT NOT NULL, base TEXT NOT NULL, activate INTEGER NOT NULL, "
            "state TEXT NOT NULL, stage TEXT NOT NULL, progress REAL NOT NULL, message TEXT, result TEXT, created_s REAL NOT NULL, "
            "started_s REAL, finished_s REAL)"
        )
        conn.execute("INSERT INTO jobs VALUES ('old', 't', 't@1', 0, 'succeeded', 'done', 1.0, NULL, 't@2', 1.0, 1.5, 2.0)")
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        conn.execute("PRAGMA user_version = 1")
    store = JobStore(path)
    old = store.get("old")
    assert old is not None and old.method == "paper" and old.gate is None and old.result == "t@2"
    store.add(Job("new", "t", "t@1", gate=json.dumps({"chosen": "physics"})))
    store.close()
    again = JobStore(path)
    new = again.get("new")
    assert new is not None and new.method == "calibrated" and json.loads(new.gate or "{}") == {"chosen": "physics"}
    again.close()
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 2


def test_job_states_in_the_schema_are_the_enums() -> None:
    assert set(get_args(JobOut.model_fields["state"].annotation)) == {s.value for s in JobState}


# --- a killed save's leftovers --------------------------------------------------------------------------------------


def test_stale_temporary_directories_are_removed_at_start(serve: Callable[..., Running], tmp_path: Path) -> None:
    root = tmp_path / "registry"
    stale = root / "paper-quadrotor" / f"{TMP_PREFIX}killed"
    stale.mkdir(parents=True)
    (stale / "weights.safetensors").write_bytes(b"half")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    fresh = root / "paper-quadrotor" / f"{TMP_PREFIX}writing"  # a concurrent writer's: too young to touch
    fresh.mkdir()
    s = serve()
    assert not stale.exists() and fresh.is_dir()
    assert forecast(s.base, s.headers(READ_KEY))["model"] == "paper-quadrotor@1"
