"""The README's shell snippets, run as a reader would: those marked ``<!-- readme-test: shell -->``
in order in a scratch directory, then those marked ``<!-- readme-test: demo -->`` against a real
``trajcast demo`` (the same commands, ``localhost:8000`` pointed at the demo's port, and curl made to
fail on an HTTP error so that a wrong example cannot pass)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
BLOCK = re.compile(r"<!-- readme-test: (shell|demo) -->\n```sh\n(.*?)```", re.S)
DEMO_START_S = 90.0
SNIPPET_TIMEOUT_S = 300.0


def snippets(kind: str) -> list[str]:
    return [body for k, body in BLOCK.findall(README.read_text(encoding="utf-8")) if k == kind]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # trajcast and python3 of this venv
    env.pop("TRAJCAST_REGISTRY", None)
    return env


def _run(script: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    argv = ["bash", "-euo", "pipefail", "-c", script]
    done = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=SNIPPET_TIMEOUT_S, check=False)
    assert done.returncode == 0, f"README snippet failed ({done.returncode}):\n{script}\n--- stdout\n{done.stdout[-3000:]}\n--- stderr\n{done.stderr[-3000:]}"
    return done


def test_the_readme_marks_snippets_of_both_kinds() -> None:
    assert len(snippets("shell")) >= 1 and len(snippets("demo")) >= 3
    text = README.read_text(encoding="utf-8")
    quickstart = text[text.index("## Quickstart") :].split("\n## ")[0]
    assert "make demo" in quickstart and "make test" in quickstart


def test_readme_snippets_run(tmp_path: Path) -> None:
    for script in snippets("shell"):
        _run(script, tmp_path)
    model_list = _run("trajcast models list --registry out/registry", tmp_path).stdout
    assert "my-quad" in model_list

    log_path = tmp_path / "demo.log"
    with log_path.open("w") as log:  # a file, not a pipe: nothing blocks the demo when no one reads
        demo = subprocess.Popen(
            [sys.executable, "-m", "trajcast.cli", "demo", "--port", "0", "--dir", str(tmp_path / "demo")],
            cwd=tmp_path,
            env=_env(),
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
        )
    try:
        base = _demo_url(demo, log_path)
        deadline = time.monotonic() + DEMO_START_S
        while time.monotonic() < deadline:  # the snippets ask about vehicle 1 and live conflicts
            vehicles = httpx.get(f"{base}/v1/vehicles", timeout=10).json()["vehicles"]
            live = httpx.get(f"{base}/v1/conflicts", timeout=10).json()["t_now_s"] > 0
            if live and any(v["sysid"] == 1 and v["position_enu_m"] for v in vehicles):
                break
            time.sleep(0.5)
        else:
            pytest.fail("the demo's vehicles did not appear")
        host = base.removeprefix("http://")
        outputs = []
        for snippet in snippets("demo"):
            script = snippet.replace("localhost:8000", host).replace("curl -s ", "curl -s --fail-with-body ")
            outputs.append(_run(script, tmp_path).stdout)
        first = _json_documents(outputs[0])  # curl prints the bodies back to back
        assert [d.get("status") for d in first[:1]] == ["ok"] and len(first) == 5
        forecast = first[-1]
        assert forecast["model"].startswith("paper-quadrotor@") and len(forecast["positions_m"]) == 4
        job = _json_documents(outputs[2])[0]
        assert job["state"] in ("queued", "running", "succeeded"), job
        # "then GET /v1/jobs/{id} until succeeded": the demo's process ends only once its running job
        # has (training cannot be interrupted), so it is waited for here, not in the stop's timeout
        deadline = time.monotonic() + SNIPPET_TIMEOUT_S
        while job["state"] in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.5)
            job = httpx.get(f"{base}/v1/jobs/{job['id']}", timeout=10).json()
        assert job["state"] == "succeeded", job
    finally:
        demo.send_signal(signal.SIGTERM)
        try:
            demo.wait(timeout=30)
        except subprocess.TimeoutExpired:
            demo.kill()
            raise
    assert demo.returncode == 0


def _json_documents(text: str) -> list[dict[str, object]]:
    decoder, docs, at = json.JSONDecoder(), [], 0
    while at < len(text.rstrip()):
        doc, end = decoder.raw_decode(text, at)
        docs.append(doc)
        at = end + (len(text[end:]) - len(text[end:].lstrip()))
    return docs


def _demo_url(demo: subprocess.Popen[str], log_path: Path) -> str:
    deadline = time.monotonic() + DEMO_START_S
    while time.monotonic() < deadline and demo.poll() is None:
        found = re.search(r"http://127\.0\.0\.1:(\d+)/", log_path.read_text(errors="replace"))
        if found and int(found.group(1)) != 0:
            return f"http://127.0.0.1:{found.group(1)}"
        time.sleep(0.2)
    pytest.fail("the demo printed no URL:\n" + log_path.read_text(errors="replace")[-3000:])
