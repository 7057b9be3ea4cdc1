"""Runs the background commands of a test session (tests/conftest.py, "started as soon as the tests are
collected"): ``python tests/background_runs.py PLAN.json``.

The plan is a JSON list of steps, ``{"dir": ..., "commands": [{"argv", "cwd", "env", "timeout_s"}, ...]}``,
run one after the other, each step's commands in order. Command k of a step writes ``DIR/k.stdout``
and ``DIR/k.stderr``, then ``DIR/k.rc``: its exit code (negative: the signal that ended it), or
``timeout`` when it was killed after ``timeout_s``; written last and atomically, so a reader that sees
it sees the whole output. A step ends at its first command that does not exit 0 (a later one would
read what that one did not write); ``DIR/done`` says the step has ended, however it ended.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_step(step: dict[str, Any]) -> None:
    folder = Path(step["dir"])
    folder.mkdir(parents=True, exist_ok=True)
    try:
        for k, command in enumerate(step["commands"]):
            with (folder / f"{k}.stdout").open("wb") as out, (folder / f"{k}.stderr").open("wb") as err:
                proc = subprocess.Popen(command["argv"], cwd=command["cwd"], env=command["env"], stdin=subprocess.DEVNULL, stdout=out, stderr=err)
                try:
                    code: int | str = proc.wait(timeout=command["timeout_s"])
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    code = "timeout"
            _write_atomic(folder / f"{k}.rc", str(code))
            if code != 0:
                break
    finally:
        _write_atomic(folder / "done", "")


def main(plan_path: str) -> None:
    for step in json.loads(Path(plan_path).read_text()):
        run_step(step)


if __name__ == "__main__":
    main(sys.argv[1])
