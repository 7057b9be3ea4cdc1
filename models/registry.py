"""A versioned, per-vehicle-type registry of model artifacts.

An artifact is a flat ``state_dict`` (``dict[str, torch.Tensor]``) plus a JSON metadata dict. The
registry does not know what model the weights belong to: another module builds the model from the
metadata (``family``, ``hparams``, ...). Every failure raises :class:`trajcast.errors.RegistryError`
with a message naming the artifact or path at fault.

Layout on disk::

    <root>/<vehicle_type>/<version>/weights.safetensors
    <root>/<vehicle_type>/<version>/metadata.json

* ``vehicle_type`` matches ``[a-z0-9][a-z0-9._-]{0,63}``; ``version`` is a positive integer written
  without leading zeros, assigned 1, 2, 3, ... per vehicle type. Other entries of a type directory
  (``.tmp-*`` directories of writes in progress, non-integer names, files) are not artifacts and
  are ignored by every lookup.
* A spec names an artifact: ``NAME`` (the latest version of that type) or ``NAME@VERSION``.

Metadata. The caller supplies ``family`` (str), ``hparams`` (dict) and ``dt_s`` (positive number);
anything else (``scaler``, ``training_data``, ``parent``, ``metrics``, ...) is stored unchanged as
JSON. The registry adds ``vehicle_type``, ``version``, ``created_utc`` (ISO 8601, UTC),
``trajcast_version``, ``format_version``, ``weights_sha256`` (of the weights file's bytes) and
``metadata_sha256`` (of the canonical JSON, ``sort_keys`` and separators ``(",", ":")``, of the
metadata without that one field); a caller may not set these keys. Reading an artifact's metadata
verifies ``metadata_sha256`` and that the stored name and version match the directory; loading its
weights verifies ``weights_sha256`` too. Weights are read with ``safetensors.torch.load_file``,
never with pickle.

Two sources. ``Registry(root, builtin)`` reads a writable user root and a read-only directory of
artifacts shipped with the package (``BUILTIN_DIR``, same layout, possibly absent):

* The latest version of a type is the highest version in the user root if the type has any
  version there, else the highest in builtin. A user's own artifacts thus take precedence over
  shipped ones, even when a later package release ships a higher builtin version. If that latest
  artifact is unreadable, ``NAME`` fails with the reason rather than quietly using an older one.
* ``NAME@VERSION`` is looked up in the user root, then in builtin.
* Saving always writes to the user root, and the new version is one more than the highest version
  of that type in *either* source, so a type that so far exists only in builtin continues above
  builtin's numbers and ``NAME@VERSION`` names a single artifact.
* ``Registry.list`` shows the artifacts of both sources, each marked ``"user"`` or ``"builtin"``.

Atomic writes. Both files are written into a fresh ``<root>/<vehicle_type>/.tmp-*`` directory and
fsynced; the directory is then renamed to ``<version>`` in one ``os.rename``. A reader sees either
the whole artifact or none of it. If the rename fails because another writer has just taken that
version, the save moves on to the next free version (a bounded number of times). On any failure
the temporary directory is removed; one left behind by a killed process is ignored by readers and
removed by :meth:`Registry.clean_stale_tmp` once it is a minute old (the service calls it at start).
Small files beside the artifacts (the service's ``active.json``) are replaced with
:func:`write_atomic`: a temporary file in the same directory, fsynced, renamed, the directory fsynced.
"""

from __future__ import annotations

import builtins
import errno
import hashlib
import json
import logging
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NoReturn

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

import trajcast
from trajcast.defaults import data_dir
from trajcast.errors import RegistryError, RegistryStorageError

log = logging.getLogger(__name__)

BUILTIN_DIR = Path(__file__).parent / "pretrained"
WEIGHTS_FILE = "weights.safetensors"
METADATA_FILE = "metadata.json"
TMP_PREFIX = ".tmp-"
FORMAT_VERSION = 1
USER = "user"
BUILTIN = "builtin"
#: Keys the registry writes itself; a caller's metadata may not contain them.
REGISTRY_KEYS = ("vehicle_type", "version", "created_utc", "trajcast_version", "format_version", "weights_sha256", "metadata_sha256")
#: Keys every caller's metadata must contain.
REQUIRED_KEYS = ("family", "hparams", "dt_s")
#: How many versions a save tries when concurrent writers keep taking the one it picked.
MAX_SAVE_ATTEMPTS = 64
#: A ``.tmp-*`` entry untouched this long is a killed writer's leftover (see :meth:`Registry.clean_stale_tmp`).
STALE_TMP_AGE_S = 60.0

_NAME_RE = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
_VERSION_DIR_RE = re.compile(r"[1-9][0-9]*")
_SPEC_VERSION_RE = re.compile(r"[0-9]+")


@dataclass(frozen=True)
class ArtifactInfo:
    """One artifact: where it is, which source it comes from and its (verified) metadata.

    In a listing, an artifact that cannot be read has ``metadata == {}`` and ``problem`` saying
    why; everywhere else ``problem`` is ``None``.
    """

    vehicle_type: str
    version: int
    path: Path
    source: str
    metadata: dict[str, Any] = field(compare=False)
    problem: str | None = None

    @property
    def spec(self) -> str:
        """``NAME@VERSION``, the spec naming exactly this artifact."""
        return f"{self.vehicle_type}@{self.version}"

    @property
    def ok(self) -> bool:
        return self.problem is None


# --------------------------------------------------------------------------------------------
# Names, specs and the default root


def validate_vehicle_type(name: object) -> str:
    """Return ``name`` if it is a valid vehicle type name, else raise RegistryError."""
    if not isinstance(name, str):
        raise RegistryError(f"vehicle type must be a string, got {type(name).__name__}")
    if not _NAME_RE.fullmatch(name):
        raise RegistryError(f"invalid vehicle type name {name!r}: use 1 to 64 characters from a-z, 0-9, '.', '_', '-', starting with a letter or digit")
    return name


def parse_spec(spec: object) -> tuple[str, int | None]:
    """Split ``NAME`` or ``NAME@VERSION`` into ``(name, version)``; version ``None`` means latest."""
    if not isinstance(spec, str):
        raise RegistryError(f"model spec must be a string, got {type(spec).__name__}")
    if not spec:
        raise RegistryError("empty model spec: expected NAME or NAME@VERSION")
    if spec.count("@") > 1:
        raise RegistryError(f"invalid model spec {spec!r}: more than one '@'; expected NAME or NAME@VERSION")
    name, at, version_text = spec.partition("@")
    if not name:
        raise RegistryError(f"invalid model spec {spec!r}: no vehicle type before '@'; expected NAME@VERSION")
    try:
        validate_vehicle_type(name)
    except RegistryError as e:
        raise RegistryError(f"invalid model spec {spec!r}: {e}") from None
    if not at:
        return name, None
    if not version_text:
        raise RegistryError(f"invalid model spec {spec!r}: no version after '@'; write {name} for the latest version")
    if not _SPEC_VERSION_RE.fullmatch(version_text):
        raise RegistryError(f"invalid model spec {spec!r}: version {version_text!r} is not an integer")
    version = int(version_text)
    if version < 1:
        raise RegistryError(f"invalid model spec {spec!r}: versions start at 1")
    return name, version


def default_root() -> Path:
    """``$TRAJCAST_REGISTRY`` if set, else ``$XDG_DATA_HOME/trajcast/models``, else ``~/.local/share/trajcast/models``."""
    env = os.environ.get("TRAJCAST_REGISTRY")
    if env:
        return Path(env).expanduser()
    return data_dir() / "models"


def open_registry(root: str | Path | None = None, builtin: Path | None = BUILTIN_DIR) -> Registry:
    """The registry at ``root``, or at :func:`default_root` when ``root`` is ``None`` or empty."""
    return Registry(Path(root).expanduser() if root else default_root(), builtin=builtin)


# --------------------------------------------------------------------------------------------
# Hashing, JSON and file helpers


def _canonical_json(metadata: Mapping[str, Any]) -> bytes:
    return json.dumps(metadata, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")


def _metadata_digest(metadata: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of ``metadata`` without its ``metadata_sha256`` field."""
    return hashlib.sha256(_canonical_json({k: v for k, v in metadata.items() if k != "metadata_sha256"})).hexdigest()


def _file_digest(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _reject_constant(name: str) -> NoReturn:
    raise ValueError(f"{name} is not valid JSON")


def _write_file(path: Path, data: bytes) -> None:
    with path.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    """Make a directory's entries durable; best effort (not every platform can open a directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as e:
        log.debug("cannot open %s to fsync it: %s", path, e)
        return
    try:
        os.fsync(fd)
    except OSError as e:
        log.debug("cannot fsync directory %s: %s", path, e)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` durably: a temporary file in the same directory, fsynced, renamed
    over ``path``, then the directory fsynced. A reader (or a crash) sees the old file or the new one,
    never a part of either. OSError on failure (the temporary file is removed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{path.name}-", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _version_dirs(type_dir: Path) -> dict[int, Path]:
    """The version directories of one vehicle type in one source, by version."""
    try:
        entries = builtins.list(type_dir.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return {}
    except OSError as e:
        raise RegistryStorageError(f"cannot read registry directory {type_dir}: {e.strerror or e}") from e
    found: dict[int, Path] = {}
    for entry in entries:
        if _VERSION_DIR_RE.fullmatch(entry.name) and entry.is_dir():
            found[int(entry.name)] = entry
        else:
            log.debug("ignoring %s: not a version directory", entry)
    return found


def _check_caller_metadata(vehicle_type: str, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The caller's metadata as JSON values, after checking the required keys."""
    if not isinstance(metadata, Mapping):
        raise RegistryError(f"metadata for {vehicle_type} must be a mapping, got {type(metadata).__name__}")
    try:
        meta = json.loads(json.dumps(dict(metadata), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise RegistryError(f"metadata for {vehicle_type} cannot be stored as JSON: {e}") from e
    reserved = [k for k in REGISTRY_KEYS if k in meta]
    if reserved:
        raise RegistryError(
            f"metadata for {vehicle_type} sets {', '.join(reserved)}, which the registry writes itself; remove them (record lineage under 'parent')"
        )
    for key in REQUIRED_KEYS:
        if key not in meta:
            raise RegistryError(f"metadata for {vehicle_type} lacks the required key {key!r}")
    if not isinstance(meta["family"], str) or not meta["family"]:
        raise RegistryError(f"metadata for {vehicle_type}: 'family' must be a non-empty string, got {meta['family']!r}")
    if not isinstance(meta["hparams"], dict):
        raise RegistryError(f"metadata for {vehicle_type}: 'hparams' must be a dict, got {type(meta['hparams']).__name__}")
    dt_s = meta["dt_s"]
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float) or not math.isfinite(dt_s) or dt_s <= 0:
        raise RegistryError(f"metadata for {vehicle_type}: 'dt_s' must be a positive number of seconds, got {dt_s!r}")
    meta["dt_s"] = float(dt_s)
    return meta


def _cpu_copies(vehicle_type: str, state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Contiguous CPU copies that share no storage, as safetensors requires."""
    if not isinstance(state_dict, Mapping):
        raise RegistryError(f"state_dict for {vehicle_type} must be a mapping of name to tensor, got {type(state_dict).__name__}")
    if not state_dict:
        raise RegistryError(f"state_dict for {vehicle_type} is empty: there are no weights to save")
    out: dict[str, torch.Tensor] = {}
    for key, tensor in state_dict.items():
        if not isinstance(key, str):
            raise RegistryError(f"state_dict for {vehicle_type}: key {key!r} is not a string")
        if not isinstance(tensor, torch.Tensor):
            raise RegistryError(f"state_dict for {vehicle_type}: {key!r} is a {type(tensor).__name__}, not a torch.Tensor")
        if tensor.layout != torch.strided:
            raise RegistryError(f"state_dict for {vehicle_type}: {key!r} has layout {tensor.layout}; only dense tensors can be saved")
        try:
            out[key] = tensor.detach().to("cpu").clone(memory_format=torch.contiguous_format)
        except (RuntimeError, NotImplementedError) as e:
            raise RegistryError(f"state_dict for {vehicle_type}: cannot copy {key!r} to the CPU: {e}") from e
    return out


# --------------------------------------------------------------------------------------------
# The registry


class Registry:
    """Artifacts in a writable user ``root`` and a read-only ``builtin`` directory (see the module docstring)."""

    def __init__(self, root: str | Path, builtin: str | Path | None = BUILTIN_DIR) -> None:
        self.root = Path(root).expanduser()
        self.builtin = Path(builtin).expanduser() if builtin is not None else None

    def __repr__(self) -> str:
        return f"Registry(root={str(self.root)!r}, builtin={str(self.builtin) if self.builtin else None!r})"

    # ---- lookups

    def _sources(self) -> Iterator[tuple[str, Path]]:
        yield USER, self.root
        if self.builtin is not None:
            yield BUILTIN, self.builtin

    def _where(self) -> str:
        return f"{self.root}" + (f" or builtin {self.builtin}" if self.builtin is not None else "")

    def _versions_by_source(self, vehicle_type: str) -> dict[str, dict[int, Path]]:
        return {source: _version_dirs(base / vehicle_type) for source, base in self._sources()}

    def vehicle_types(self) -> builtins.list[str]:
        """Every vehicle type with at least one version in either source, sorted."""
        names: set[str] = set()
        for _, base in self._sources():
            try:
                entries = builtins.list(base.iterdir())
            except (FileNotFoundError, NotADirectoryError):
                continue
            except OSError as e:
                raise RegistryStorageError(f"cannot read registry directory {base}: {e.strerror or e}") from e
            for entry in entries:
                if _NAME_RE.fullmatch(entry.name) and entry.is_dir():
                    if _version_dirs(entry):
                        names.add(entry.name)
                else:
                    log.debug("ignoring %s: not a vehicle type directory", entry)
        return sorted(names)

    def versions(self, vehicle_type: str) -> builtins.list[int]:
        """All versions of ``vehicle_type`` in either source, ascending (empty if it has none)."""
        validate_vehicle_type(vehicle_type)
        found: set[int] = set()
        for dirs in self._versions_by_source(vehicle_type).values():
            found.update(dirs)
        return sorted(found)

    def latest_version(self, vehicle_type: str) -> int | None:
        """The user root's highest version of the type if it has any, else builtin's; None if neither has one."""
        validate_vehicle_type(vehicle_type)
        by_source = self._versions_by_source(vehicle_type)
        for source in (USER, BUILTIN):
            if by_source.get(source):
                return max(by_source[source])
        return None

    def _locate(self, spec: str) -> tuple[str, int, Path, str]:
        """``(vehicle_type, version, directory, source)`` of the artifact a spec names."""
        name, version = parse_spec(spec)
        by_source = self._versions_by_source(name)
        if version is None:
            for source in (USER, BUILTIN):
                dirs = by_source.get(source)
                if dirs:
                    latest = max(dirs)
                    return name, latest, dirs[latest], source
            known = self.vehicle_types()
            hint = f"; known types: {', '.join(known)}" if known else "; the registry is empty"
            raise RegistryError(f"no model for vehicle type {name!r} in {self._where()}{hint}")
        for source in (USER, BUILTIN):
            dirs = by_source.get(source, {})
            if version in dirs:
                return name, version, dirs[version], source
        have = sorted({v for dirs in by_source.values() for v in dirs})
        hint = f"versions of {name}: {', '.join(map(str, have))}" if have else f"no versions of {name} exist"
        raise RegistryError(f"model {name}@{version} not found in {self._where()}; {hint}")

    def _read(self, vehicle_type: str, version: int, path: Path, source: str, *, verify_weights: bool) -> ArtifactInfo:
        label = f"artifact {vehicle_type}@{version} ({source}, {path})"
        meta_path, weights_path = path / METADATA_FILE, path / WEIGHTS_FILE
        missing = [p.name for p in (weights_path, meta_path) if not p.is_file()]
        if missing:
            raise RegistryError(f"{label} is incomplete: {' and '.join(missing)} missing")
        try:
            text = meta_path.read_text(encoding="utf-8")
        except OSError as e:
            raise RegistryError(f"{label}: cannot read {METADATA_FILE}: {e.strerror or e}") from e
        except UnicodeDecodeError as e:
            raise RegistryError(f"{label}: {METADATA_FILE} is not UTF-8 text: {e}") from e
        try:
            meta = json.loads(text, object_pairs_hook=_no_duplicate_keys, parse_constant=_reject_constant)
        except ValueError as e:  # json.JSONDecodeError, a duplicate key, NaN or Infinity
            raise RegistryError(f"{label}: {METADATA_FILE} is not valid JSON: {e}") from e
        if not isinstance(meta, dict):
            raise RegistryError(f"{label}: {METADATA_FILE} holds a JSON {type(meta).__name__}, not an object")
        stored = meta.get("metadata_sha256")
        if not isinstance(stored, str):
            raise RegistryError(f"{label}: {METADATA_FILE} has no metadata_sha256; it was not written by the registry or has been modified")
        if _metadata_digest(meta) != stored:
            raise RegistryError(f"{label} is corrupt or has been modified: {METADATA_FILE} does not match its metadata_sha256")
        fmt = meta.get("format_version")
        if fmt != FORMAT_VERSION:
            newer = isinstance(fmt, int) and fmt > FORMAT_VERSION
            why = "a newer trajcast; upgrade to read it" if newer else "an unknown writer"
            raise RegistryError(f"{label}: format_version {fmt!r} is not supported (this trajcast reads {FORMAT_VERSION}); written by {why}")
        if meta.get("vehicle_type") != vehicle_type or meta.get("version") != version:
            raise RegistryError(
                f"{label}: {METADATA_FILE} describes {meta.get('vehicle_type')}@{meta.get('version')}; "
                "the directory was moved or copied, which the registry does not allow"
            )
        missing_keys = [k for k in (*REQUIRED_KEYS, "weights_sha256") if k not in meta]
        if missing_keys:
            raise RegistryError(f"{label}: {METADATA_FILE} lacks {', '.join(missing_keys)}")
        if verify_weights:
            try:
                digest = _file_digest(weights_path)
            except OSError as e:
                raise RegistryError(f"{label}: cannot read {WEIGHTS_FILE}: {e.strerror or e}") from e
            if digest != meta["weights_sha256"]:
                raise RegistryError(f"{label} is corrupt or has been modified: {WEIGHTS_FILE} does not match weights_sha256 in {METADATA_FILE}")
        return ArtifactInfo(vehicle_type, version, path, source, meta)

    def resolve(self, spec: str) -> ArtifactInfo:
        """The artifact a spec names, with its metadata verified (the weights are verified by :meth:`load`)."""
        return self._read(*self._locate(spec), verify_weights=False)

    def load(self, spec: str) -> tuple[dict[str, torch.Tensor], ArtifactInfo]:
        """The weights and info of the artifact a spec names; both files are verified against their hashes."""
        info = self._read(*self._locate(spec), verify_weights=True)
        weights_path = info.path / WEIGHTS_FILE
        try:
            tensors = load_file(str(weights_path), device="cpu")
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            raise RegistryError(f"artifact {info.spec} ({info.source}, {info.path}): {WEIGHTS_FILE} cannot be parsed as safetensors: {e}") from e
        log.debug("loaded %s from %s", info.spec, info.path)
        return tensors, info

    # ---- writing

    def _next_version(self, vehicle_type: str) -> int:
        return max(self.versions(vehicle_type), default=0) + 1

    def save(self, vehicle_type: str, state_dict: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]) -> ArtifactInfo:
        """Store a new version of ``vehicle_type`` in the user root and return its info."""
        validate_vehicle_type(vehicle_type)
        caller_meta = _check_caller_metadata(vehicle_type, metadata)
        tensors = _cpu_copies(vehicle_type, state_dict)
        try:
            blob = safetensors_bytes(tensors)
        except (SafetensorError, ValueError, TypeError, RuntimeError) as e:
            raise RegistryError(f"cannot serialise the weights of {vehicle_type} as safetensors: {e}") from e
        base = {
            **caller_meta,
            "vehicle_type": vehicle_type,
            "created_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "trajcast_version": trajcast.__version__,
            "format_version": FORMAT_VERSION,
            "weights_sha256": hashlib.sha256(blob).hexdigest(),
        }
        type_dir = self.root / vehicle_type
        try:
            if not type_dir.is_dir():
                type_dir.mkdir(parents=True, exist_ok=True)
                _fsync_dir(self.root)  # the new type directory's entry, before versions go into it
            tmp = Path(tempfile.mkdtemp(prefix=TMP_PREFIX, dir=type_dir))
        except OSError as e:
            raise RegistryError(f"cannot save {vehicle_type}: cannot create a directory in {type_dir}: {e.strerror or e}") from e
        try:
            return self._commit(vehicle_type, type_dir, tmp, blob, base)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _commit(self, vehicle_type: str, type_dir: Path, tmp: Path, blob: bytes, base: dict[str, Any]) -> ArtifactInfo:
        try:
            _write_file(tmp / WEIGHTS_FILE, blob)
        except OSError as e:
            raise RegistryError(f"cannot save {vehicle_type}: writing {tmp / WEIGHTS_FILE} failed: {e.strerror or e}") from e
        version = self._next_version(vehicle_type)
        for _ in range(MAX_SAVE_ATTEMPTS):
            meta = {**base, "version": version}
            meta["metadata_sha256"] = _metadata_digest(meta)
            text = json.dumps(meta, indent=2, sort_keys=True, ensure_ascii=False) + "\n"
            target = type_dir / str(version)
            try:
                _write_file(tmp / METADATA_FILE, text.encode("utf-8"))
                _fsync_dir(tmp)
            except OSError as e:
                raise RegistryError(f"cannot save {vehicle_type}: writing {tmp / METADATA_FILE} failed: {e.strerror or e}") from e
            try:
                os.rename(tmp, target)
            except OSError as e:
                if e.errno in (errno.EEXIST, errno.ENOTEMPTY) and target.exists():
                    log.debug("version %s of %s was taken by another writer; trying the next", version, vehicle_type)
                    version = max(version + 1, self._next_version(vehicle_type))
                    continue
                raise RegistryError(f"cannot save {vehicle_type}@{version}: renaming {tmp} to {target} failed: {e.strerror or e}") from e
            _fsync_dir(type_dir)
            log.info("saved model %s@%s to %s", vehicle_type, version, target)
            return ArtifactInfo(vehicle_type, version, target, USER, meta)
        raise RegistryError(f"cannot save {vehicle_type}: other writers took {MAX_SAVE_ATTEMPTS} versions in a row while this one was saving")

    def clean_stale_tmp(self, min_age_s: float = STALE_TMP_AGE_S) -> builtins.list[Path]:
        """Remove the ``.tmp-*`` entries of the user root's type directories (and of the root itself,
        where :func:`write_atomic` puts its temporary files) not modified for ``min_age_s`` seconds:
        writes that a killed process left behind. A write in progress takes well under a second, so
        the age keeps a concurrent writer's directory safe. Returns what was removed; logged."""
        now = time.time()
        removed: builtins.list[Path] = []
        try:
            dirs = [self.root, *(e for e in self.root.iterdir() if _NAME_RE.fullmatch(e.name) and e.is_dir())]
        except (FileNotFoundError, NotADirectoryError):
            return removed
        except OSError as e:
            log.warning("cannot look for stale temporary files in %s: %s", self.root, e.strerror or e)
            return removed
        for base in dirs:
            try:
                entries = [e for e in base.iterdir() if e.name.startswith(TMP_PREFIX)]
            except OSError as e:
                log.warning("cannot look for stale temporary files in %s: %s", base, e.strerror or e)
                continue
            for entry in entries:
                try:
                    if now - entry.lstat().st_mtime < min_age_s:
                        continue
                    if entry.is_dir() and not entry.is_symlink():
                        shutil.rmtree(entry)
                    else:
                        entry.unlink()
                except FileNotFoundError:
                    continue
                except OSError as e:
                    log.warning("cannot remove stale temporary %s: %s", entry, e.strerror or e)
                    continue
                removed.append(entry)
        if removed:
            log.warning("removed %d stale temporary write(s) left by an interrupted save: %s", len(removed), ", ".join(str(p) for p in removed))
        return removed

    # ---- listing (last: the method name shadows the builtin within the class body)

    def list(self, vehicle_type: str | None = None) -> builtins.list[ArtifactInfo]:
        """Every artifact of both sources (or of one type), sorted by type, version, then user before builtin.

        Metadata is verified; an artifact that cannot be read is listed with ``metadata={}`` and
        ``problem`` set instead of failing the listing. Weights are verified only by :meth:`load`.
        """
        types = [validate_vehicle_type(vehicle_type)] if vehicle_type is not None else self.vehicle_types()
        infos: builtins.list[ArtifactInfo] = []
        for name in types:
            for source, dirs in self._versions_by_source(name).items():
                for version, path in dirs.items():
                    try:
                        infos.append(self._read(name, version, path, source, verify_weights=False))
                    except RegistryError as e:
                        log.debug("listing %s@%s: %s", name, version, e)
                        infos.append(ArtifactInfo(name, version, path, source, {}, problem=str(e)))
        infos.sort(key=lambda i: (i.vehicle_type, i.version, i.source != USER))
        return infos
