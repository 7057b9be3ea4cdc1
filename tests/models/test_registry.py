import errno
import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

import trajcast
from models import registry as reg_mod
from models.registry import (
    BUILTIN_DIR,
    FORMAT_VERSION,
    METADATA_FILE,
    WEIGHTS_FILE,
    ArtifactInfo,
    Registry,
    default_root,
    open_registry,
    parse_spec,
)
from trajcast.errors import RegistryError

REPO = Path(__file__).resolve().parents[2]


def _meta(**extra: object) -> dict[str, object]:
    return {"family": "gru", "hparams": {"hidden": 8, "layers": 1}, "dt_s": 0.1, **extra}


def _weights(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "enc.weight": torch.randn(4, 3, generator=g),
        "enc.bias": torch.randn(4, generator=g, dtype=torch.float64),
        "steps": torch.tensor(7, dtype=torch.int64),
    }


@pytest.fixture
def reg(tmp_path: Path) -> Registry:
    return Registry(tmp_path / "user", builtin=tmp_path / "builtin")


def _builtin(tmp_path: Path, vehicle_type: str = "bebop-like", count: int = 2) -> Registry:
    """Write ``count`` versions of a type into tmp_path/builtin, as if shipped with the package."""
    shipper = Registry(tmp_path / "builtin", builtin=None)
    for i in range(count):
        shipper.save(vehicle_type, _weights(100 + i), _meta(metrics={"rmse_m": 1.0 + i}))
    return shipper


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k, t in a.items():
        assert t.dtype == b[k].dtype and t.shape == b[k].shape, k
        assert torch.equal(t, b[k]), k


def _rewrite_metadata(path: Path, change) -> None:
    """Edit metadata.json and recompute its hash, as a deliberate (not accidental) forger would."""
    meta = json.loads((path / METADATA_FILE).read_text())
    change(meta)
    meta["metadata_sha256"] = reg_mod._metadata_digest(meta)
    (path / METADATA_FILE).write_text(json.dumps(meta))


# ---- round trip and versions


def test_save_then_load_is_bit_identical_and_keeps_metadata(reg: Registry) -> None:
    w = _weights()
    extra = {"scaler": {"mean": [0.5, -1.25], "std": [2.0, 3.0]}, "training_data": "out/ds", "metrics": {"rmse_m": 0.123456789}}
    info = reg.save("paper-quadrotor", w, _meta(**extra))
    assert info == ArtifactInfo("paper-quadrotor", 1, reg.root / "paper-quadrotor" / "1", "user", {})
    assert info.spec == "paper-quadrotor@1" and info.ok
    assert sorted(p.name for p in info.path.iterdir()) == [METADATA_FILE, WEIGHTS_FILE]

    loaded, linfo = reg.load("paper-quadrotor")
    _assert_same(loaded, w)
    m = linfo.metadata
    assert m == info.metadata
    assert {k: m[k] for k in ("family", "hparams", "dt_s", *extra)} == {**_meta(), **extra}
    assert m["vehicle_type"] == "paper-quadrotor" and m["version"] == 1 and m["format_version"] == FORMAT_VERSION
    assert m["trajcast_version"] == trajcast.__version__
    assert m["created_utc"].endswith("+00:00")
    assert m["weights_sha256"] == hashlib.sha256((info.path / WEIGHTS_FILE).read_bytes()).hexdigest()
    canon = json.dumps({k: v for k, v in m.items() if k != "metadata_sha256"}, sort_keys=True, separators=(",", ":"))
    assert m["metadata_sha256"] == hashlib.sha256(canon.encode()).hexdigest()


def test_saves_contiguous_copies_of_views_and_shared_tensors(reg: Registry) -> None:
    base = torch.arange(12.0).reshape(3, 4)
    w = {"t": base.t(), "tied_a": base, "tied_b": base, "row": base[1]}
    reg.save("x", w, _meta())
    loaded, _ = reg.load("x")
    _assert_same(loaded, {k: v.contiguous() for k, v in w.items()})
    assert base.t().is_contiguous() is False  # the caller's tensors are untouched


def test_versions_increment_and_specs_pick_one(reg: Registry) -> None:
    for i in range(3):
        assert reg.save("quad", _weights(i), _meta(metrics={"i": i})).version == i + 1
    reg.save("other", _weights(9), _meta())
    assert reg.versions("quad") == [1, 2, 3] and reg.latest_version("quad") == 3
    assert reg.vehicle_types() == ["other", "quad"]
    assert reg.resolve("quad").version == 3
    w2, info2 = reg.load("quad@2")
    assert info2.version == 2 and info2.metadata["metrics"] == {"i": 1}
    _assert_same(w2, _weights(1))
    assert [i.spec for i in reg.list()] == ["other@1", "quad@1", "quad@2", "quad@3"]
    assert [i.spec for i in reg.list("quad")] == ["quad@1", "quad@2", "quad@3"]
    with pytest.raises(RegistryError, match=r"quad@7 not found.*versions of quad: 1, 2, 3"):
        reg.load("quad@7")
    with pytest.raises(RegistryError, match=r"no model for vehicle type 'nope'.*known types: other, quad"):
        reg.resolve("nope")


# ---- builtin fallback and precedence


def test_builtin_is_the_fallback_and_user_versions_take_precedence(tmp_path: Path) -> None:
    _builtin(tmp_path, "bebop-like", count=2)
    reg = Registry(tmp_path / "user", builtin=tmp_path / "builtin")
    info = reg.resolve("bebop-like")
    assert (info.source, info.version) == ("builtin", 2)
    _assert_same(reg.load("bebop-like@1")[0], _weights(100))

    mine = reg.save("bebop-like", _weights(5), _meta(parent="bebop-like@2"))
    assert mine.version == 3 and mine.source == "user"  # above builtin's highest: specs stay unambiguous
    assert mine.path.parent.parent == reg.root
    assert not (tmp_path / "builtin" / "bebop-like" / "3").exists()
    assert reg.resolve("bebop-like").spec == "bebop-like@3"
    assert reg.resolve("bebop-like@2").source == "builtin"
    assert reg.versions("bebop-like") == [1, 2, 3]
    assert [(i.spec, i.source) for i in reg.list()] == [("bebop-like@1", "builtin"), ("bebop-like@2", "builtin"), ("bebop-like@3", "user")]

    # A later release shipping a higher builtin version does not displace the user's latest.
    Registry(tmp_path / "builtin", builtin=None).save("bebop-like", _weights(6), _meta())
    (tmp_path / "builtin" / "bebop-like" / "3").rename(tmp_path / "builtin" / "bebop-like" / "9")
    _rewrite_metadata(tmp_path / "builtin" / "bebop-like" / "9", lambda m: m.update(version=9))
    assert reg.resolve("bebop-like").spec == "bebop-like@3"
    assert reg.resolve("bebop-like@9").source == "builtin"
    assert reg.resolve("bebop-like@3").source == "user"
    assert reg.save("bebop-like", _weights(7), _meta()).version == 10


def test_missing_builtin_dir_and_default_builtin_location(tmp_path: Path) -> None:
    assert Path(reg_mod.__file__).parent / "pretrained" == BUILTIN_DIR
    reg = Registry(tmp_path / "user", builtin=tmp_path / "absent")
    assert reg.list() == [] and reg.versions("quad") == [] and reg.latest_version("quad") is None
    with pytest.raises(RegistryError, match="registry is empty"):
        reg.load("quad")
    assert Registry(tmp_path / "user", builtin=None).list() == []


# ---- corruption and tampering


def test_flipped_byte_in_weights_is_refused(reg: Registry) -> None:
    info = reg.save("quad", _weights(), _meta())
    wpath = info.path / WEIGHTS_FILE
    data = bytearray(wpath.read_bytes())
    data[-3] ^= 0x01
    wpath.write_bytes(bytes(data))
    with pytest.raises(RegistryError, match=r"quad@1 .*corrupt or has been modified: weights\.safetensors does not match"):
        reg.load("quad")
    assert reg.resolve("quad").version == 1  # metadata alone is still intact


def test_tampered_metric_is_refused_and_reported_in_listing(reg: Registry) -> None:
    info = reg.save("quad", _weights(), _meta(metrics={"rmse_m": 0.5}))
    reg.save("quad", _weights(1), _meta())
    mpath = info.path / METADATA_FILE
    meta = json.loads(mpath.read_text())
    meta["metrics"]["rmse_m"] = 0.05
    mpath.write_text(json.dumps(meta, indent=2))
    for call in (reg.load, reg.resolve):
        with pytest.raises(RegistryError, match=r"quad@1 .*corrupt or has been modified: metadata\.json does not match"):
            call("quad@1")
    listing = reg.list()
    assert [(i.spec, i.ok) for i in listing] == [("quad@1", False), ("quad@2", True)]
    assert listing[0].metadata == {} and "metadata.json does not match" in (listing[0].problem or "")


def test_truncated_weights_are_refused(reg: Registry) -> None:
    info = reg.save("quad", _weights(), _meta())
    wpath = info.path / WEIGHTS_FILE
    wpath.write_bytes(wpath.read_bytes()[:-10])
    with pytest.raises(RegistryError, match=r"corrupt or has been modified: weights\.safetensors"):
        reg.load("quad")
    # With the hash "fixed" too, the safetensors parser still refuses the file.
    _rewrite_metadata(info.path, lambda m: m.update(weights_sha256=hashlib.sha256(wpath.read_bytes()).hexdigest()))
    with pytest.raises(RegistryError, match=r"quad@1 .*weights\.safetensors cannot be parsed as safetensors"):
        reg.load("quad")


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda p: (p / WEIGHTS_FILE).unlink(), r"incomplete: weights\.safetensors missing"),
        (lambda p: (p / METADATA_FILE).unlink(), r"incomplete: metadata\.json missing"),
        (lambda p: (p / METADATA_FILE).write_text('{"family": "gru",'), r"metadata\.json is not valid JSON"),
        (lambda p: (p / METADATA_FILE).write_text("[1, 2]"), r"JSON list, not an object"),
        (lambda p: (p / METADATA_FILE).write_text('{"family": "gru"}'), r"no metadata_sha256"),
        (lambda p: _rewrite_metadata(p, lambda m: m.update(format_version=99)), r"format_version 99 is not supported.*newer trajcast"),
        (lambda p: _rewrite_metadata(p, lambda m: m.update(version=5)), r"describes quad@5.*moved or copied"),
    ],
)
def test_broken_artifacts_are_refused(reg: Registry, damage, message: str) -> None:
    info = reg.save("quad", _weights(), _meta())
    damage(info.path)
    with pytest.raises(RegistryError, match=message):
        reg.load("quad")
    [listed] = reg.list()
    assert not listed.ok and listed.problem and "quad@1" in listed.problem


# ---- atomicity


def test_half_written_tmp_dir_and_stray_entries_are_ignored(reg: Registry) -> None:
    reg.save("quad", _weights(), _meta())
    half = reg.root / "quad" / ".tmp-xyz"
    half.mkdir()
    (half / WEIGHTS_FILE).write_bytes(b"\x00" * 5)
    for stray in ("notes", "02", "0"):
        (reg.root / "quad" / stray).mkdir()
    (reg.root / "quad" / "3").write_text("a file, not a version directory")
    (reg.root / ".tmp-abc").mkdir()
    assert reg.versions("quad") == [1]
    assert reg.resolve("quad").version == 1
    assert [i.spec for i in reg.list()] == ["quad@1"]
    assert reg.save("quad", _weights(1), _meta()).version == 2


def test_crash_at_rename_leaves_nothing_visible(reg: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_rename(src: object, dst: object) -> None:
        raise OSError(errno.EIO, "simulated I/O failure")

    monkeypatch.setattr(reg_mod.os, "rename", failing_rename)
    with pytest.raises(RegistryError, match=r"cannot save quad@1: renaming .*\.tmp-.* failed: simulated I/O failure"):
        reg.save("quad", _weights(), _meta())
    assert list((reg.root / "quad").iterdir()) == []
    assert reg.list() == [] and reg.versions("quad") == []


def test_interrupt_mid_write_removes_the_temp_dir(reg: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    real_write = reg_mod._write_file

    def write_then_die(path: Path, data: bytes) -> None:
        real_write(path, data[: len(data) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(reg_mod, "_write_file", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        reg.save("quad", _weights(), _meta())
    assert list((reg.root / "quad").iterdir()) == []


def test_version_taken_during_save_moves_to_the_next(reg: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    real_rename = os.rename
    rival = Registry(reg.root, builtin=None)

    def racing_rename(src: str, dst: str) -> None:
        monkeypatch.setattr(reg_mod.os, "rename", real_rename)
        rival.save("quad", _weights(1), _meta(writer="rival"))  # takes the version this save picked
        real_rename(src, dst)

    monkeypatch.setattr(reg_mod.os, "rename", racing_rename)
    mine = reg.save("quad", _weights(0), _meta(writer="me"))
    assert mine.version == 2
    assert [(i.version, i.metadata["writer"]) for i in reg.list()] == [(1, "rival"), (2, "me")]
    _assert_same(reg.load("quad@2")[0], _weights(0))
    assert [p.name for p in (reg.root / "quad").iterdir() if p.name.startswith(".tmp-")] == []


_WORKER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import torch
    from models.registry import Registry

    root, tag, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    (root.parent / f"ready-{tag}").touch()
    while len(list(root.parent.glob("ready-*"))) < 2:  # start both writers together
        time.sleep(0.005)
    reg = Registry(root, builtin=None)
    for i in range(n):
        w = {"w": torch.full((16,), float(i)), "tag": torch.tensor([ord(c) for c in tag])}
        reg.save("quad", w, {"family": "gru", "hparams": {}, "dt_s": 0.1, "writer": tag, "i": i})
    """
)


def test_two_processes_saving_at_once_get_distinct_complete_versions(tmp_path: Path) -> None:
    root, n = tmp_path / "reg", 5
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs = [
        subprocess.Popen([sys.executable, "-c", _WORKER, str(root), tag, str(n)], env=env, cwd=REPO, stderr=subprocess.PIPE, text=True) for tag in ("a", "b")
    ]
    for p in procs:
        _, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
    reg = Registry(root, builtin=None)
    listing = reg.list()
    assert [i.version for i in listing] == list(range(1, 2 * n + 1))
    assert all(i.ok for i in listing)
    for tag in ("a", "b"):
        mine = sorted(i.metadata["i"] for i in listing if i.metadata["writer"] == tag)
        assert mine == list(range(n))
    for info in listing:
        w, _ = reg.load(info.spec)
        assert torch.equal(w["w"], torch.full((16,), float(info.metadata["i"])))
        assert "".join(map(chr, w["tag"].tolist())) == info.metadata["writer"]
    assert [p.name for p in (root / "quad").iterdir() if p.name.startswith(".tmp-")] == []


_KILLED_WORKER = textwrap.dedent(
    """
    import os, sys, time, torch
    from pathlib import Path
    from models import registry as reg_mod

    def stuck_rename(src, dst):  # killed here: both files written into .tmp-*, not yet renamed
        Path(sys.argv[2]).write_text("writing")
        time.sleep(600)

    reg_mod.os.rename = stuck_rename
    reg_mod.Registry(sys.argv[1], builtin=None).save("quad", {"w": torch.zeros(4)}, {"family": "gru", "hparams": {}, "dt_s": 0.1})
    """
)


def test_a_save_killed_before_its_rename_leaves_a_temporary_directory_that_start_up_removes(tmp_path: Path) -> None:
    root, marker = tmp_path / "reg", tmp_path / "marker"
    reg = Registry(root, builtin=None)
    reg.save("quad", _weights(1), _meta())
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WORKER, str(root), str(marker)], env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.communicate(timeout=10)
    (left,) = [p for p in (root / "quad").iterdir() if p.name.startswith(reg_mod.TMP_PREFIX)]
    assert sorted(p.name for p in left.iterdir()) == [METADATA_FILE, WEIGHTS_FILE]
    assert reg.versions("quad") == [1]  # readers ignore it
    assert reg.clean_stale_tmp() == []  # too young: it could be a concurrent writer's
    old = time.time() - 2 * reg_mod.STALE_TMP_AGE_S
    os.utime(left, (old, old))
    (root / f"{reg_mod.TMP_PREFIX}active.json-x").write_text("{")  # write_atomic's leftover beside the types
    os.utime(root / f"{reg_mod.TMP_PREFIX}active.json-x", (old, old))
    assert sorted(reg.clean_stale_tmp()) == sorted([left, root / f"{reg_mod.TMP_PREFIX}active.json-x"])
    assert not left.exists() and reg.versions("quad") == [1]
    assert reg.save("quad", _weights(2), _meta()).version == 2
    assert Registry(tmp_path / "none", builtin=None).clean_stale_tmp() == []  # no root yet: nothing to do


def test_write_atomic_replaces_the_whole_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "d" / "active.json"
    reg_mod.write_atomic(path, b"one")
    reg_mod.write_atomic(path, b"two")
    assert path.read_bytes() == b"two"
    assert [p.name for p in path.parent.iterdir()] == ["active.json"]


# ---- names, specs, metadata validation


def test_parse_spec() -> None:
    assert parse_spec("bebop-like") == ("bebop-like", None)
    assert parse_spec("bebop-like@3") == ("bebop-like", 3)
    assert parse_spec("a.b_c-9@12") == ("a.b_c-9", 12)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("foo@", r"'foo@': no version after '@'"),
        ("foo@x", r"'foo@x': version 'x' is not an integer"),
        ("foo@-1", r"version '-1' is not an integer"),
        ("foo@0", r"'foo@0': versions start at 1"),
        ("@3", r"'@3': no vehicle type before '@'"),
        ("foo@1@2", r"more than one '@'"),
        ("", r"empty model spec"),
        ("Foo", r"invalid vehicle type name 'Foo'"),
        ("../etc@1", r"invalid vehicle type name '\.\./etc'"),
    ],
)
def test_bad_specs_are_rejected(reg: Registry, spec: str, message: str) -> None:
    with pytest.raises(RegistryError, match=message):
        parse_spec(spec)
    with pytest.raises(RegistryError, match=message):
        reg.load(spec)


@pytest.mark.parametrize("name", ["", "Quad", "-quad", ".quad", "a/b", "quad ", "a" * 65, "quad\n"])
def test_bad_vehicle_type_names_are_rejected(reg: Registry, name: str) -> None:
    with pytest.raises(RegistryError, match=r"invalid vehicle type name"):
        reg.save(name, _weights(), _meta())
    with pytest.raises(RegistryError, match=r"invalid vehicle type name"):
        reg.versions(name)
    assert not reg.root.exists()


@pytest.mark.parametrize(
    ("meta", "message"),
    [
        ({"hparams": {}, "dt_s": 0.1}, r"lacks the required key 'family'"),
        ({"family": "gru", "dt_s": 0.1}, r"lacks the required key 'hparams'"),
        ({"family": "gru", "hparams": {}}, r"lacks the required key 'dt_s'"),
        (_meta(family=""), r"'family' must be a non-empty string"),
        (_meta(hparams=[1]), r"'hparams' must be a dict"),
        (_meta(dt_s=0), r"'dt_s' must be a positive number"),
        (_meta(dt_s=True), r"'dt_s' must be a positive number"),
        (_meta(dt_s="0.1"), r"'dt_s' must be a positive number"),
        (_meta(version=4), r"sets version, which the registry writes itself"),
        (_meta(metrics={"loss": float("nan")}), r"cannot be stored as JSON"),
        (_meta(scaler=object()), r"cannot be stored as JSON"),
    ],
)
def test_bad_metadata_is_rejected(reg: Registry, meta: dict[str, object], message: str) -> None:
    with pytest.raises(RegistryError, match=rf"metadata for quad.*{message}|{message}"):
        reg.save("quad", _weights(), meta)
    assert not (reg.root / "quad").exists()


def test_bad_state_dicts_are_rejected(reg: Registry) -> None:
    with pytest.raises(RegistryError, match="empty"):
        reg.save("quad", {}, _meta())
    with pytest.raises(RegistryError, match=r"'b' is a int, not a torch.Tensor"):
        reg.save("quad", {"a": torch.zeros(2), "b": 3}, _meta())  # type: ignore[dict-item]
    with pytest.raises(RegistryError, match=r"'s' has layout"):
        reg.save("quad", {"s": torch.eye(2).to_sparse()}, _meta())


def test_int_dt_is_stored_as_float(reg: Registry) -> None:
    assert reg.save("quad", _weights(), _meta(dt_s=1)).metadata["dt_s"] == 1.0
    assert isinstance(reg.resolve("quad").metadata["dt_s"], float)


# ---- default root


def test_open_registry_honours_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRAJCAST_REGISTRY", str(tmp_path / "env-root"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert default_root() == tmp_path / "env-root"
    reg = open_registry(None, builtin=None)
    assert reg.root == tmp_path / "env-root"
    reg.save("quad", _weights(), _meta())
    assert (tmp_path / "env-root" / "quad" / "1" / WEIGHTS_FILE).is_file()
    assert open_registry(tmp_path / "explicit").root == tmp_path / "explicit"
    assert open_registry(str(tmp_path / "explicit")).builtin == BUILTIN_DIR

    monkeypatch.delenv("TRAJCAST_REGISTRY")
    assert default_root() == tmp_path / "xdg" / "trajcast" / "models"
    monkeypatch.setenv("XDG_DATA_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_root() == tmp_path / "home" / ".local" / "share" / "trajcast" / "models"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert open_registry().root == tmp_path / "home" / ".local" / "share" / "trajcast" / "models"
