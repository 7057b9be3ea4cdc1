"""The README's shell snippets, run as a reader would: those marked ``<!-- readme-test: shell -->``
in order in a scratch directory, then those marked ``<!-- readme-test: demo -->`` against a real
``trajcast demo`` (the same commands, ``localhost:8000`` pointed at the demo's port, and curl made to
fail on an HTTP error so that a wrong example cannot pass). The shell snippets (a fine-tune, two
evaluations: about 35 s) depend on no other test: tests/conftest.py runs them in the background from
the start of the session (readme_shell_runs), and the test checks what they did, then goes on in
their directory."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import README, README_SNIPPET_TIMEOUT_S, REPRODUCE_TIMEOUT_S, BackgroundRun, readme_env, readme_snippets

DEMO_START_S = 90.0
SNIPPET_TIMEOUT_S = README_SNIPPET_TIMEOUT_S
SHELL_TIMEOUT_S = 3 * REPRODUCE_TIMEOUT_S  # the snippets run after the other background runs


def _run(script: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    argv = ["bash", "-euo", "pipefail", "-c", script]
    done = subprocess.run(argv, cwd=cwd, env=readme_env(), capture_output=True, text=True, timeout=SNIPPET_TIMEOUT_S, check=False)
    _check_snippet(script, done)
    return done


def _check_snippet(script: str, done: subprocess.CompletedProcess[str]) -> None:
    assert done.returncode == 0, f"README snippet failed ({done.returncode}):\n{script}\n--- stdout\n{done.stdout[-3000:]}\n--- stderr\n{done.stderr[-3000:]}"


def test_the_readme_marks_snippets_of_both_kinds() -> None:
    assert len(readme_snippets("shell")) >= 1 and len(readme_snippets("demo")) >= 3
    text = README.read_text(encoding="utf-8")
    quickstart = text[text.index("## Quickstart") :].split("\n## ")[0]
    assert "make demo" in quickstart and "make test" in quickstart


def test_readme_snippets_run(readme_shell_runs: BackgroundRun) -> None:
    scripts, runs = readme_snippets("shell"), readme_shell_runs.wait(SHELL_TIMEOUT_S)
    for k, script in enumerate(scripts):
        assert k < len(runs), f"README snippet {k + 1} did not run: an earlier one failed"
        _check_snippet(script, runs[f"shell snippet {k + 1}"])
    tmp_path = readme_shell_runs.folder  # their scratch directory: the demo's snippets read what they wrote
    model_list = _run("trajcast models list --registry out/registry", tmp_path).stdout
    assert "my-quad" in model_list

    log_path = tmp_path / "demo.log"
    with log_path.open("w") as log:  # a file, not a pipe: nothing blocks the demo when no one reads
        demo = subprocess.Popen(
            [sys.executable, "-m", "trajcast.cli", "demo", "--port", "0", "--dir", str(tmp_path / "demo")],
            cwd=tmp_path,
            env=readme_env(),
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
        for snippet in readme_snippets("demo"):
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
