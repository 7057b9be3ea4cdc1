"""docker/Dockerfile, docker/compose.yaml and .dockerignore kept honest without a Docker engine:
every path they copy exists and reaches the build context, every port, command and TRAJCAST_*
setting is one the project really has (parsed by trajcast's own argparse parser, validated by
ServiceSettings and the app), and the health check, run as written, passes against a real service."""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import httpx
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "docker" / "Dockerfile"
COMPOSE = REPO / "docker" / "compose.yaml"
DOCKERIGNORE = REPO / ".dockerignore"
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
START_TIMEOUT_S = 90.0


# --- a small Dockerfile parser -------------------------------------------------------------------


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str  # the rest of the logical line, continuations joined
    line: int  # where it starts (1-based)

    def exec_form(self) -> list[str] | None:
        """The JSON (exec) form's argv, or None for the shell form."""
        text = self.args.strip()
        if text.startswith("["):
            value = json.loads(text)
            assert isinstance(value, list) and all(isinstance(v, str) for v in value), self
            return value
        return None


def parse_dockerfile(text: str) -> list[Instruction]:
    """Instructions with their arguments: comment lines (also inside a continuation) dropped,
    lines ending in a backslash joined with the next."""
    out: list[Instruction] = []
    buf: list[str] = []
    start = 0
    for n, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if not buf:
            start = n
        if stripped.endswith("\\"):
            buf.append(stripped[:-1].strip())
            continue
        buf.append(stripped)
        keyword, _, args = " ".join(buf).partition(" ")
        out.append(Instruction(keyword.upper(), args.strip(), start))
        buf = []
    assert not buf, f"a continuation runs past the end of the file (from line {start})"
    return out


def stages(instructions: list[Instruction]) -> list[list[Instruction]]:
    """The instructions of each build stage, each starting with its FROM."""
    out: list[list[Instruction]] = []
    for ins in instructions:
        if ins.keyword == "FROM":
            out.append([])
        assert out, f"{ins.keyword} before the first FROM (line {ins.line})"
        out[-1].append(ins)
    return out


def env_of(stage: list[Instruction]) -> dict[str, str]:
    """ENV KEY=VALUE ... (and the legacy ENV KEY VALUE) of one stage, in order."""
    env: dict[str, str] = {}
    for ins in stage:
        if ins.keyword != "ENV":
            continue
        tokens = shlex.split(ins.args)
        if "=" not in tokens[0]:
            env[tokens[0]] = " ".join(tokens[1:])
            continue
        for tok in tokens:
            key, sep, value = tok.partition("=")
            assert sep and key, f"ENV at line {ins.line}: {tok!r} is not KEY=VALUE"
            env[key] = value
    return env


def copy_parts(ins: Instruction) -> tuple[dict[str, str], list[str], str]:
    """COPY/ADD -> (flags, sources, destination)."""
    tokens = ins.exec_form() or shlex.split(ins.args)
    flags = {}
    while tokens and tokens[0].startswith("--"):
        key, _, value = tokens.pop(0)[2:].partition("=")
        flags[key] = value
    assert len(tokens) >= 2, ins
    return flags, tokens[:-1], tokens[-1]


def healthcheck_parts(ins: Instruction) -> tuple[dict[str, str], str]:
    """HEALTHCHECK [OPTIONS] CMD command -> (options, the command as the shell form's string)."""
    options_text, sep, command = ins.args.partition(" CMD ")
    assert sep, f"HEALTHCHECK without CMD (line {ins.line})"
    options = {}
    for tok in shlex.split(options_text):
        key, _, value = tok.removeprefix("--").partition("=")
        options[key] = value
    return options, command.strip()


# --- .dockerignore ---------------------------------------------------------------------------------


def _glob_regex(pattern: str) -> re.Pattern[str]:
    out = ""
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
            continue
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            continue
        out += "[^/]*" if c == "*" else "[^/]" if c == "?" else re.escape(c)
        i += 1
    return re.compile(out)


def ignore_rules(text: str) -> list[tuple[bool, re.Pattern[str]]]:
    """(exclude?, regex) per line, as Docker reads .dockerignore: paths from the context root,
    ``**`` any number of directories, ``!`` re-includes, the last matching rule wins."""
    rules = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = str(PurePosixPath(line.removeprefix("!").strip().lstrip("/")))
        rules.append((not negate, _glob_regex(pattern)))
    return rules


def ignored(rel: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Whether the context path ``rel`` is left out (a rule that matches a parent directory covers it)."""
    parts = PurePosixPath(rel).parts
    prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    verdict = False
    for exclude, rx in rules:
        if any(rx.fullmatch(p) for p in prefixes):
            verdict = exclude
    return verdict


# --- fixtures --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dockerfile() -> list[list[Instruction]]:
    return stages(parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8")))


@pytest.fixture(scope="module")
def final(dockerfile: list[list[Instruction]]) -> list[Instruction]:
    return dockerfile[-1]


# --- compose's variable interpolation (the Compose specification's ${VAR} forms) ---------------------

TEST_API_KEY = "compose-test-key-0123456789"  # what a user exports as TRAJCAST_API_KEY
_VARIABLE = re.compile(r"\$(?:(?P<escaped>\$)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}|(?P<plain>[A-Za-z_][A-Za-z0-9_]*))")


class ComposeVariableError(ValueError):
    """A required variable (``${VAR:?message}``) is unset: ``docker compose`` stops with the message."""


def interpolate(text: str, env: dict[str, str]) -> str:
    """``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?error}`` and ``${VAR?error}``."""

    def one(m: re.Match[str]) -> str:
        if m.group("escaped"):
            return "$"
        name = m.group("braced") or m.group("plain")
        op, arg = m.group("op"), m.group("arg") or ""
        value = env.get(name)
        missing = value is None or (op is not None and op.startswith(":") and value == "")
        if op is not None and op.endswith("-") and missing:
            return arg
        if op is not None and op.endswith("?") and missing:
            raise ComposeVariableError(f"required variable {name} is missing a value: {arg}")
        return value or ""

    return _VARIABLE.sub(one, text)


def interpolated(value: Any, env: dict[str, str]) -> Any:
    if isinstance(value, str):
        return interpolate(value, env)
    if isinstance(value, list):
        return [interpolated(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolated(v, env) for k, v in value.items()}
    return value


@pytest.fixture(scope="module")
def compose_raw() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def compose(compose_raw: dict[str, Any]) -> dict[str, Any]:
    """The compose file as ``docker compose`` runs it with TRAJCAST_API_KEY exported and nothing else."""
    return interpolated(compose_raw, {"TRAJCAST_API_KEY": TEST_API_KEY})


@pytest.fixture(scope="module")
def pyproject() -> dict[str, Any]:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for key in list(os.environ):
        if key.startswith("TRAJCAST_"):
            monkeypatch.delenv(key)
    return monkeypatch


def one(stage: list[Instruction], keyword: str) -> Instruction:
    found = [i for i in stage if i.keyword == keyword]
    assert len(found) == 1, f"expected one {keyword} in the stage, found {len(found)}"
    return found[0]


def image_cmd(final: list[Instruction]) -> list[str]:
    argv = one(final, "CMD").exec_form()
    assert argv is not None, "CMD should be in exec form (the process is PID 1 and gets SIGTERM)"
    return argv


def trajcast_args(argv: list[str]) -> Any:
    """A ``trajcast ...`` argv parsed by the CLI's own parser (SystemExit 2 on anything it rejects)."""
    from trajcast.cli import build_parser

    assert argv[0] == "trajcast", argv
    return build_parser().parse_args(argv[1:])


def settings_from(env: dict[str, str], argv: list[str], monkeypatch: pytest.MonkeyPatch) -> Any:
    """What ``trajcast serve`` would run with: the environment, then its command line."""
    from trajcast.cli.serve import settings_from_args

    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return settings_from_args(trajcast_args(argv))


def service_env(final: list[Instruction], compose: dict[str, Any]) -> dict[str, str]:
    env = {k: v for k, v in env_of(final).items() if k.startswith("TRAJCAST_")}
    env.update({k: str(v) for k, v in compose["services"]["trajcast"]["environment"].items()})
    return env


# --- the Dockerfile -------------------------------------------------------------------------------


def test_two_stages_on_python_slim_with_the_venv_copied(dockerfile: list[list[Instruction]]) -> None:
    assert len(dockerfile) == 2
    build, final = dockerfile
    assert build[0].args.split() == ["python:3.11-slim", "AS", "build"]
    assert final[0].args.split()[0] == "python:3.11-slim"
    from_build = [copy_parts(i) for i in final if i.keyword == "COPY"]
    assert [(f.get("from"), s, d) for f, s, d in from_build] == [("build", ["/opt/venv"], "/opt/venv")]
    assert env_of(final)["PATH"].startswith("/opt/venv/bin:")
    assert not [i for i in final if i.keyword == "RUN" and "pip install" in i.args], "the runtime stage installs nothing"


def test_every_copied_path_exists_and_reaches_the_build_context(dockerfile: list[list[Instruction]], pyproject: dict[str, Any]) -> None:
    rules = ignore_rules(DOCKERIGNORE.read_text(encoding="utf-8"))
    copied: list[str] = []
    for stage in dockerfile:
        for ins in stage:
            if ins.keyword == "ADD":
                pytest.fail(f"ADD at line {ins.line}: use COPY")
            if ins.keyword != "COPY":
                continue
            flags, sources, _ = copy_parts(ins)
            if "from" in flags:
                continue
            for src in sources:
                path = REPO / src
                assert path.exists(), f"COPY {src} (line {ins.line}): no such path in the repository"
                assert not ignored(src, rules), f"COPY {src} (line {ins.line}) is excluded by .dockerignore"
                copied.append(src)
    # what `pip install .` needs: the readme pyproject names, every module of the packages it finds,
    # and the package data (the shipped models above all)
    assert "pyproject.toml" in copied and pyproject["project"]["readme"] in copied
    packages = {p.rstrip("*") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    assert packages <= set(copied), packages - set(copied)
    needed = [p for pkg in packages for p in (REPO / pkg).rglob("*.py") if "__pycache__" not in p.parts]
    for pkg, patterns in pyproject["tool"]["setuptools"]["package-data"].items():
        for pattern in patterns:
            matches = list((REPO / pkg).glob(pattern))
            assert matches or pattern.startswith("web/"), f"package data {pkg}/{pattern} matches nothing"
            needed += matches
    assert any(p.suffix == ".safetensors" for p in needed), "the shipped models are not in the package data"
    for p in needed:
        rel = p.relative_to(REPO).as_posix()
        assert not ignored(rel, rules), f"{rel} is needed by the install but excluded by .dockerignore"
    # and what should stay out does
    for rel in (".venv/bin/python", ".git/HEAD", "out/x.png", "models/__pycache__/x.nbc", "sim/__pycache__/fleet.cpython-311.pyc", "tests/conftest.py"):
        assert ignored(rel, rules), f"{rel} would be sent to the build context"


def test_torch_is_the_pinned_cpu_build_installed_before_the_project(dockerfile: list[list[Instruction]], pyproject: dict[str, Any]) -> None:
    [pin] = [d for d in pyproject["project"]["dependencies"] if re.match(r"torch\s*==", d)]
    version = pin.split("==")[1].strip()
    runs = [i for i in dockerfile[0] if i.keyword == "RUN"]
    torch_runs = [i for i in runs if "torch" in i.args]
    assert len(torch_runs) == 1, torch_runs
    tokens = shlex.split(torch_runs[0].args)
    assert f"torch=={version}" in tokens
    assert tokens[tokens.index("--index-url") + 1] == CPU_INDEX
    project = [i for i in runs if re.search(r"pip install \.(\s|$)", i.args)]
    assert len(project) == 1 and project[0].line > torch_runs[0].line


def test_runs_as_a_non_root_user_set_before_the_command(final: list[Instruction]) -> None:
    user = one(final, "USER")
    name = user.args.split(":")[0]
    assert name not in ("root", "0"), user
    useradd = [i for i in final if i.keyword == "RUN" and "useradd" in i.args]
    assert useradd and f"--uid {name}" in useradd[0].args, "the USER's uid is created by useradd"
    assert user.line < one(final, "CMD").line and user.line < one(final, "HEALTHCHECK").line
    assert not [i for i in final if i.keyword == "RUN" and i.line > user.line], "nothing runs as the user at build time"


def test_the_volume_holds_the_registry_the_database_and_is_the_users(final: list[Instruction], compose: dict[str, Any]) -> None:
    [volume] = shlex.split(one(final, "VOLUME").args)
    env = env_of(final)
    svc = compose["services"]["trajcast"]
    for key in ("TRAJCAST_REGISTRY", "TRAJCAST_FLIGHTS_DB", "NUMBA_CACHE_DIR"):
        assert PurePosixPath(env[key]).is_relative_to(volume), (key, env[key])
    for key in ("TRAJCAST_REGISTRY", "TRAJCAST_FLIGHTS_DB"):
        assert svc["environment"][key] == env[key]
    uid = one(final, "USER").args
    prep = [i for i in final if i.keyword == "RUN" and f"mkdir -p {volume}" in i.args]
    assert prep and f"chown {uid} {volume}" in prep[0].args and prep[0].line < one(final, "VOLUME").line
    # compose mounts its named volume there
    mounts = [m.split(":") for m in svc["volumes"]]
    assert [m[1] for m in mounts] == [volume]
    assert mounts[0][0] in compose["volumes"]


def test_exposed_ports_are_the_service_defaults_and_composes(final: list[Instruction], compose: dict[str, Any]) -> None:
    from service.bridge.config import parse_listen
    from service.settings import ServiceSettings

    exposed = set(one(final, "EXPOSE").args.split())
    http_port = ServiceSettings.model_fields["port"].default
    assert env_of(final)["TRAJCAST_PORT"] == str(http_port)
    args = trajcast_args(image_cmd(final))
    [(_, mavlink_port)] = [parse_listen(x) for x in args.mavlink]
    assert exposed == {str(http_port), f"{mavlink_port}/udp"}
    published = compose["services"]["trajcast"]["ports"]
    assert [p.rsplit(":", 1)[1] for p in published] == [str(http_port)]


def test_the_image_command_parses_and_serves_on_all_interfaces(final: list[Instruction]) -> None:
    args = trajcast_args(image_cmd(final))
    assert args.command == "serve" and args.host == "0.0.0.0" and not args.no_auth
    assert args.mavlink and all(m.startswith("udpin:0.0.0.0:") for m in args.mavlink)


def test_the_image_alone_refuses_to_run_without_credentials(final: list[Instruction], clean_env: pytest.MonkeyPatch) -> None:
    """No silent auth-off: with only the image's settings, `trajcast serve` stops at start-up."""
    from trajcast.errors import ConfigError

    env = {k: v for k, v in env_of(final).items() if k.startswith("TRAJCAST_")}
    assert "TRAJCAST_AUTH" not in env
    with pytest.raises(ConfigError, match="auth is on but no JWKS"):
        settings_from(env, image_cmd(final), clean_env)


def test_every_setting_is_a_real_one_and_validates(final: list[Instruction], compose: dict[str, Any], clean_env: pytest.MonkeyPatch) -> None:
    from service.app import create_app
    from service.settings import ServiceSettings

    prefix = ServiceSettings.model_config["env_prefix"]
    fields = {prefix + name.upper() for name in ServiceSettings.model_fields}
    env = service_env(final, compose)
    named = set(env) | {k for k in compose["services"]["fleet"].get("environment", {}) if k.startswith("TRAJCAST_")}
    assert named - fields == set(), f"not ServiceSettings fields: {sorted(named - fields)}"
    s = settings_from(env, image_cmd(final), clean_env)
    assert s.auth and s.registry == Path("/data/registry") and s.flights_db == Path("/data/flights.sqlite")
    assert s.api_keys == {TEST_API_KEY: "trajcast.read trajcast.write trajcast.admin"}  # the exported key, and only it
    assert s.port == 8000 and s.host == "0.0.0.0" and s.allowed_hosts == []
    assert s.reference == (47.397742, 8.545594, 488.0)
    create_app(s)  # builds the authenticator: the key's scopes are real


def test_compose_ships_no_key_and_stops_without_one(compose_raw: dict[str, Any]) -> None:
    """No fixed key in the file: the only key is ${TRAJCAST_API_KEY}, which compose requires."""
    raw = compose_raw["services"]["trajcast"]["environment"]["TRAJCAST_API_KEYS"]
    with pytest.raises(ComposeVariableError, match="TRAJCAST_API_KEY"):
        interpolated(compose_raw, {})
    with pytest.raises(ComposeVariableError, match="TRAJCAST_API_KEY"):
        interpolated(compose_raw, {"TRAJCAST_API_KEY": ""})
    keys = json.loads(interpolate(raw, {"TRAJCAST_API_KEY": "k" * 20}))
    assert list(keys) == ["k" * 20]
    text = COMPOSE.read_text(encoding="utf-8")
    assert "dev-only-key" not in text and not re.search(r"X-API-Key: [A-Za-z0-9-]{16,}", text)


def test_compose_publishes_on_loopback_unless_told(compose_raw: dict[str, Any]) -> None:
    ports = compose_raw["services"]["trajcast"]["ports"]
    published = interpolated(ports, {"TRAJCAST_API_KEY": TEST_API_KEY})
    assert published == ["127.0.0.1:8000:8000"]
    assert interpolated(ports, {"TRAJCAST_PUBLISH_HOST": "0.0.0.0"}) == ["0.0.0.0:8000:8000"]
    assert "fleet" not in compose_raw["services"] or "ports" not in compose_raw["services"]["fleet"]


def test_compose_variable_interpolation() -> None:
    env = {"A": "1", "E": ""}
    assert interpolate("$A ${A} ${B:-d} ${E:-d} ${E-d} ${B-d} $$A", env) == "1 1 d d  d $A"
    with pytest.raises(ComposeVariableError, match="B is missing a value: say so"):
        interpolate("${B:?say so}", env)
    assert interpolate("${E?x}", env) == ""


# --- the health check ------------------------------------------------------------------------------


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def running_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    """A real ``trajcast serve`` (auth off, loopback) for the health check to ask; its port."""
    port = _free_tcp_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRAJCAST_")}
    env.update(PYTHONPATH=str(REPO), TRAJCAST_REGISTRY=str(tmp_path_factory.mktemp("registry")))
    argv = [sys.executable, "-m", "trajcast.cli", "serve", "--no-auth", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO, env=env)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            assert proc.poll() is None, "trajcast serve ended"
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "trajcast serve did not start"
            time.sleep(0.2)
        yield port
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def _run_healthcheck(command: str, port: int) -> int:
    env = {"PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}", "TRAJCAST_PORT": str(port)}
    return subprocess.run(["/bin/sh", "-c", command], env=env, capture_output=True, timeout=30, check=False).returncode


def test_healthcheck_asks_a_real_route_and_works_as_written(final: list[Instruction], running_service: int, clean_env: pytest.MonkeyPatch) -> None:
    from service.app import create_app
    from service.settings import ServiceSettings

    options, command = healthcheck_parts(one(final, "HEALTHCHECK"))
    assert set(options) <= {"interval", "timeout", "start-period", "start-interval", "retries"}
    assert "curl" not in command and "wget" not in command  # neither is in python:slim
    [path] = re.findall(r"http://127\.0\.0\.1:%s(/[\w/]*)", command)
    paths = create_app(ServiceSettings(auth=False)).openapi()["paths"]
    assert path in paths and "get" in paths[path]
    assert _run_healthcheck(command, running_service) == 0
    assert _run_healthcheck(command, _free_tcp_port()) != 0  # nobody there: unhealthy


# --- compose ---------------------------------------------------------------------------------------


def test_compose_builds_the_image_from_the_repository_root(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"trajcast", "fleet"}
    for name, svc in services.items():
        build = svc["build"]
        context = (COMPOSE.parent / build["context"]).resolve()
        assert context == REPO, (name, context)
        assert (context / build["dockerfile"]).resolve() == DOCKERFILE
    assert services["trajcast"]["image"] == services["fleet"]["image"]


def test_the_fleet_flies_converging_to_the_services_mavlink_listener(final: list[Instruction], compose: dict[str, Any]) -> None:
    from service.bridge.config import parse_listen
    from sim.fleet.scenario import list_scenarios

    fleet = compose["services"]["fleet"]
    args = trajcast_args(fleet["command"])
    assert args.command == "fleet" and args.scenario == "converging" and args.scenario in list_scenarios()
    host, port = args.target
    assert host in compose["services"] and host == "trajcast"
    service_cmd = compose["services"]["trajcast"].get("command", image_cmd(final))
    listen_ports = [parse_listen(x)[1] for x in trajcast_args(service_cmd).mavlink]
    assert port in listen_ports
    assert fleet["depends_on"]["trajcast"]["condition"] == "service_healthy"
    assert fleet["healthcheck"] == {"disable": True}  # the image's check asks port 8000, which only the service has


# --- trajcast fleet --target with a host name (the compose network's service names) ------------------


def test_fleet_target_may_be_a_host_name(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common as mavlink

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.2)
        port = sock.getsockname()[1]
        env = dict(os.environ, PYTHONPATH=str(REPO), NUMBA_NUM_THREADS="1")
        # 3 s of fleet time (three heartbeats) in one of wall time: what is checked is where it sends
        fleet = ("fleet", "--vehicles", "1", "--target", f"udp:localhost:{port}", "--duration", "3", "--speedup", "3", "--bind", "127.0.0.1")
        argv = [sys.executable, "-m", "trajcast.cli", *fleet]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
        parser = mavlink.MAVLink(None)
        heartbeat = None
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            while heartbeat is None and time.monotonic() < deadline and proc.poll() is None:
                try:
                    data, _ = sock.recvfrom(65535)
                except TimeoutError:
                    continue
                heartbeat = next((m for m in parser.parse_buffer(data) or [] if m.get_type() == "HEARTBEAT"), None)
        finally:
            out, err = proc.communicate(timeout=START_TIMEOUT_S)
    assert heartbeat is not None and heartbeat.get_srcSystem() == 1, err
    assert proc.returncode == 0, err
    assert f"sending to udp:localhost:{port} (127.0.0.1)" in out


def test_an_unresolvable_target_is_one_line_and_exit_2(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """No real look-up (that would ask the machine's resolver): getaddrinfo fails as it does for an unknown name."""
    from trajcast import cli

    def fail(*_: object, **__: object) -> list[Any]:
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", fail)
    assert cli.main(["fleet", "--vehicles", "1", "--target", "udp:no-such-service:14550", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["trajcast: error: --target: cannot resolve host 'no-such-service': Name or service not known"]
