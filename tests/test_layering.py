"""The import graph's layers, read from the source with ``ast`` (imports inside functions included).

- the core packages ``sim``, ``models`` and ``service`` import no module of the shell
  (``trajcast.cli``, ``trajcast.bench``);
- what every package shares (``trajcast/__init__.py``, ``errors.py``, ``defaults.py``) imports none
  of ``sim``, ``models``, ``service``, ``trajcast.cli``, ``trajcast.bench``;
- the simulated fleet (``sim/fleet/``) is used by no other core module, except its PX4 flight-mode and
  landed-state names (``sim.fleet.px4``), which the bridge, the live cycle and the UTM views read.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CORE = ("sim", "models", "service")
SHELL = ("trajcast.cli", "trajcast.bench")
SHARED = ("trajcast/__init__.py", "trajcast/errors.py", "trajcast/defaults.py")
FLEET = "sim.fleet"
# (a folder of importers, the module they may import)
FLEET_ALLOWED = {("service/bridge/", "sim.fleet.px4"), ("service/live/", "sim.fleet.px4"), ("service/utm/", "sim.fleet.px4")}


def imports(source: str, module: str) -> Iterator[tuple[int, list[str]]]:
    """(line, dotted names) of every import statement in ``source``, anywhere in the file: ``import
    a.b, c`` gives [a.b, c]; ``from a import b`` gives [a, a.b] (b may be a module); relative
    imports are resolved against ``module``, the importing module's dotted name."""
    package = module.split(".")[:-1]  # a package's __init__ too: service.conflicts.__init__ -> service.conflicts
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            yield node.lineno, [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            yield node.lineno, [name, *(f"{name}.{alias.name}" for alias in node.names if alias.name != "*")]


def is_within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(source: str, module: str, forbidden: tuple[str, ...]) -> list[str]:
    """``FILE:LINE imports NAME`` for each import statement of ``source`` that reaches into ``forbidden``."""
    path = module.replace(".", "/") + ".py"
    out = []
    for line, names in imports(source, module):
        bad = next((n for n in names if any(is_within(n, f) for f in forbidden)), None)
        if bad is not None:
            out.append(f"{path}:{line} imports {bad}")
    return out


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(REPO).with_suffix("").parts)


def _sources(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (REPO / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def _violations(paths: list[Path], forbidden: tuple[str, ...]) -> list[str]:
    return [v for path in paths for v in violations(path.read_text(encoding="utf-8"), _module_name(path), forbidden)]


def test_the_core_imports_nothing_of_the_shell() -> None:
    paths = _sources(*CORE)
    assert len(paths) > 50  # the packages were found
    assert _violations(paths, SHELL) == []


def test_what_every_package_shares_imports_no_package() -> None:
    assert _violations([REPO / p for p in SHARED], (*CORE, *SHELL)) == []


def test_only_the_bridge_uses_the_simulated_fleet_and_only_its_px4_names() -> None:
    found = []
    for path in _sources(*CORE):
        rel = path.relative_to(REPO).as_posix()
        if rel.startswith("sim/fleet/"):
            continue  # the fleet's own modules
        for line, names in imports(path.read_text(encoding="utf-8"), _module_name(path)):
            fleet = [n for n in names if is_within(n, FLEET)]
            if not fleet:
                continue
            module = fleet[0]  # the statement's module: `from sim.fleet.px4 import X` -> sim.fleet.px4
            if not any(rel.startswith(folder) and is_within(module, allowed) for folder, allowed in FLEET_ALLOWED):
                found.append(f"{rel}:{line} imports {module}")
    assert found == []


@pytest.mark.parametrize(
    ("source", "module", "expected"),
    [
        ("def f():\n    from trajcast.cli.models import x\n", "service.app", ["service/app.py:2 imports trajcast.cli.models"]),
        ("import trajcast.bench.common as c\n", "sim.kernel", ["sim/kernel.py:1 imports trajcast.bench.common"]),
        ("from trajcast import bench\n", "models.train", ["models/train.py:1 imports trajcast.bench"]),
        ("from trajcast import errors, defaults\nimport trajcast\n", "models.train", []),
        ("from trajcast.clients import x\n", "models.train", []),  # a name that only starts alike
    ],
)
def test_the_check_sees_every_form_of_import(source: str, module: str, expected: list[str]) -> None:
    assert violations(source, module, SHELL) == expected


def test_relative_imports_are_resolved_against_the_importing_module() -> None:
    found = list(imports("from .engine import detect\nfrom .. import app\n", "service.conflicts.live"))
    assert found == [(1, ["service.conflicts.engine", "service.conflicts.engine.detect"]), (2, ["service", "service.app"])]
    found = list(imports("from .alerts import x\n", "service.conflicts.__init__"))
    assert found == [(1, ["service.conflicts.alerts", "service.conflicts.alerts.x"])]
