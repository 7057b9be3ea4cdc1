"""MAVLink 2 signing in the bridge: which frames must carry a valid signature, and the check itself.

The decoder (:mod:`service.bridge.decode`) checks CRCs only; for every message it reports whether the
frame was signed and where the frame lies in the receive buffer. :class:`SignatureScreen` looks at
a decoded batch before it is applied and drops the messages that fail the policy:

- ``off``: nothing is checked (signed frames are accepted as they come, as before).
- ``verify``: a signed frame from a system that has a key is checked; a bad signature or an old
  timestamp drops it. Unsigned frames are accepted.
- ``require``: as ``verify``, and unsigned frames from systems that have a key are dropped too.

A key applies to a frame by its system id first, then by the listen address the datagram arrived on,
then the ``*`` key. A frame no key applies to is accepted as before, signed or not (``unverified_no_key``
counts the signed ones: a vehicle signs with a key the bridge was not given). Only signed frames
reach Python; unsigned ones are sorted out by a few array operations per batch.

The check is pymavlink's own (``MAVLink.check_signature``: SHA-256 over key, frame and signature
block, 48 bits compared, and the per-stream timestamp rule), one pymavlink ``MAVLink`` object per
distinct key, so its ``signing.stream_timestamps`` keep one last timestamp per (link id, system,
component) stream and a replayed frame is refused. As in MAVProxy the local signing timestamp starts
at the wall clock, so a stream first heard with a timestamp more than a minute behind it is refused
too. One departure: pymavlink records a frame's timestamp *before* it compares the signature, so a
single forged frame with a far-future timestamp would lock the genuine stream out for good (and
forged new streams would grow its table without bound). The stream's previous timestamp is put
back when the signature fails.

A passphrase becomes a key as MAVProxy's ``signing setup <passphrase>`` makes it (SHA-256 of the
passphrase), so one passphrase configures the vehicle and trajcast alike.
"""

from __future__ import annotations

import base64
import binascii
import enum
import hashlib
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from service.bridge.decode import META_COMPID, META_FRAME_LEN, META_FRAME_OFFSET, META_SIGNED, META_SYSID, SIGNATURE_LEN, DecodedBatch
from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

KEY_BYTES = 32
ANY_SYSTEM = "*"
MAVLINK_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00 UTC: signing timestamps count 10 us units from here
TIMESTAMP_UNITS_PER_S = 100_000
_KEY_FORMS = "hex:<64 hex digits>, base64:<32 bytes in base64> or passphrase:<text> (SHA-256 of the text, as MAVProxy's signing setup)"


class SigningMode(enum.Enum):
    OFF = "off"  # signatures are not checked
    VERIFY = "verify"  # signed frames with a key are checked; unsigned ones accepted
    REQUIRE = "require"  # as verify, and unsigned frames from systems with a key are dropped


class SignatureOutcome(enum.Enum):
    """What the check made of one signed frame."""

    VALID = "valid"
    BAD_SIGNATURE = "bad_signature"  # wrong key, or the frame was altered
    REPLAY = "replay"  # its timestamp is not newer than the stream's last one, or too old for a new stream


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase: SHA-256 of its bytes (MAVProxy encodes ASCII; UTF-8 agrees there)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str) -> bytes:
    """``hex:...``, ``base64:...`` or ``passphrase:...`` -> a 32-byte key (BridgeError saying which form is wrong)."""
    form, sep, value = text.partition(":")
    form = form.strip().lower()
    if not sep or form not in ("hex", "base64", "passphrase"):
        raise BridgeError(f"a signing key must be {_KEY_FORMS}")
    if form == "passphrase":
        if not value:
            raise BridgeError("passphrase: must not be empty")
        return passphrase_key(value)
    try:
        key = bytes.fromhex(value.strip()) if form == "hex" else base64.b64decode(value.strip(), validate=True)
    except (ValueError, binascii.Error) as err:
        raise BridgeError(f"{form}: not valid {form} ({err})") from err
    if len(key) != KEY_BYTES:
        raise BridgeError(f"{form}: the key must be {KEY_BYTES} bytes, got {len(key)}")
    return key


def parse_scope(text: str) -> int | tuple[str, int] | None:
    """What a key applies to: ``"7"`` (a system id) -> 7, ``"*"`` -> None (every system),
    ``"udpin:HOST:PORT"`` (a listen address) -> (host, port)."""
    from service.bridge.config import parse_listen

    text = text.strip()
    if text == ANY_SYSTEM:
        return None
    if text.startswith(("udpin:", "udp:")):
        return parse_listen(text)
    try:
        sysid = int(text, 10)
    except ValueError:
        raise BridgeError(f"{text!r}: a key is for a system id (1..255), {ANY_SYSTEM!r} or a listen address udpin:HOST:PORT") from None
    if not 1 <= sysid <= 255:
        raise BridgeError(f"system id must be in 1..255, got {text!r}")
    return sysid


@dataclass(frozen=True)
class SigningSettings:
    """Keys and mode; :meth:`from_text` builds them from ``{scope: key text}``."""

    mode: SigningMode = SigningMode.OFF
    # the keys are secrets: never in a repr (a logged BridgeSettings shows the mode only)
    by_sysid: Mapping[int, bytes] = field(default_factory=dict, repr=False)
    by_listen: Mapping[tuple[str, int], bytes] = field(default_factory=dict, repr=False)
    any_system: bytes | None = field(default=None, repr=False)

    @classmethod
    def from_text(cls, keys: Mapping[str, str], mode: SigningMode | str = SigningMode.OFF) -> SigningSettings:
        """BridgeError naming the entry at fault: ``keys[7]: hex: the key must be 32 bytes, got 31``."""
        try:
            mode = SigningMode(mode)
        except ValueError:
            raise BridgeError(f"signing mode must be one of {', '.join(m.value for m in SigningMode)}, got {mode!r}") from None
        by_sysid: dict[int, bytes] = {}
        by_listen: dict[tuple[str, int], bytes] = {}
        any_system = None
        for scope_text, key_text in keys.items():
            try:
                scope = parse_scope(str(scope_text))
                key = parse_key(key_text)
            except BridgeError as err:
                raise BridgeError(f"keys[{scope_text}]: {err}") from err
            if scope is None:
                any_system = key
            elif isinstance(scope, int):
                by_sysid[scope] = key
            else:
                by_listen[scope] = key
        if mode is not SigningMode.OFF and not keys:
            raise BridgeError(f"signing mode {mode.value} needs at least one key")
        return cls(mode, by_sysid, by_listen, any_system)

    @property
    def active(self) -> bool:
        return self.mode is not SigningMode.OFF and bool(self.by_sysid or self.by_listen or self.any_system)

    def check_listen(self, listen: Sequence[tuple[str, int]]) -> None:
        """Every listen-address key must name one of the bridge's listen addresses."""
        for host, port in self.by_listen:
            if (host, port) not in listen:
                raise BridgeError(f"signing key for udpin:{host}:{port}: not one of the listen addresses")


@dataclass
class SigningCounters:
    """Messages (decoded frames) the screen has seen, by outcome. dropped_* were not applied."""

    verified: int = 0  # signed, key known, signature and timestamp good: applied
    unverified_no_key: int = 0  # signed, but no key applies: applied unchecked
    dropped_unsigned: int = 0  # require mode: unsigned from a system with a key
    dropped_bad_signature: int = 0  # wrong key or altered frame
    dropped_replay: int = 0  # timestamp not newer than the stream's last, or a new stream too far in the past

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def wall_timestamp(wall_clock: Callable[[], float] = time.time) -> int:
    """Now as a signing timestamp (10 us units since 2015-01-01), as MAVProxy computes it."""
    return int((max(wall_clock(), MAVLINK_EPOCH_UNIX_S) - MAVLINK_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)


class SignatureScreen:
    """Drops the messages of a decoded batch that fail the signing policy. Thread-safe."""

    def __init__(self, settings: SigningSettings, listen: Sequence[tuple[str, int]], wall_clock: Callable[[], float] = time.time) -> None:
        self.settings = settings
        self.counters = SigningCounters()
        self._lock = threading.Lock()
        start = wall_timestamp(wall_clock)
        self._mavs: list[mavlink2.MAVLink] = []  # one per distinct key: its streams' last timestamps
        index_of: dict[bytes, int] = {}  # one key, one checker: a frame replayed via another scope is still a replay

        def checker(key: bytes) -> int:
            if key not in index_of:
                mav = mavlink2.MAVLink(None)
                mav.signing.secret_key = key
                mav.signing.timestamp = start
                index_of[key] = len(self._mavs)
                self._mavs.append(mav)
            return index_of[key]

        self._by_sysid = np.full(256, -1, np.int64)  # sysid -> checker index; -1: none
        for sysid, key in settings.by_sysid.items():
            self._by_sysid[sysid] = checker(key)
        self._by_listener = np.array([checker(settings.by_listen[a]) if a in settings.by_listen else -1 for a in listen], np.int64)
        self._any = checker(settings.any_system) if settings.any_system is not None else -1
        self._logged: set[tuple[str, int]] = set()

    def counts(self) -> dict[str, int]:
        """The counters now (a copy)."""
        with self._lock:
            return self.counters.as_dict()

    def _checker_of(self, meta: NDArray[np.int64], listener: int) -> NDArray[np.int64]:
        """(n,) checker index per message (-1: no key applies): by sysid, then listen address, then ``*``."""
        link = int(self._by_listener[listener]) if 0 <= listener < self._by_listener.size else -1
        fallback = link if link >= 0 else self._any
        if not self.settings.by_sysid:
            return np.full(meta.shape[0], fallback, np.int64)
        k = self._by_sysid[meta[:, META_SYSID]]
        return np.where(k >= 0, k, fallback) if fallback >= 0 else k

    def screen(self, buf: NDArray[np.uint8], batch: DecodedBatch, listener: int = -1) -> DecodedBatch:
        """The batch without the messages that fail the policy (the same batch if none does).
        ``buf`` is the buffer the batch was decoded from (the frames' offsets point into it);
        ``listener`` the index of the listen address it came in on (-1: none, e.g. Bridge.ingest)."""
        meta = batch.meta
        if batch.n == 0:
            return batch
        signed = meta[:, META_SIGNED] != 0
        any_signed = bool(signed.any())
        require = self.settings.mode is SigningMode.REQUIRE
        if not any_signed and not require:
            return batch  # verify mode, nothing signed: the common case costs one reduction
        k = self._checker_of(meta, listener)
        keyed = k >= 0
        drop = ~signed & keyed if require else np.zeros(batch.n, bool)
        n_unsigned = int(drop.sum())
        outcomes: dict[SignatureOutcome, int] = dict.fromkeys(SignatureOutcome, 0)
        n_no_key = 0
        if any_signed:
            rows = np.flatnonzero(signed)
            with self._lock:
                for i in rows.tolist():
                    ki = int(k[i])
                    if ki < 0:
                        n_no_key += 1
                        continue
                    off, length = int(meta[i, META_FRAME_OFFSET]), int(meta[i, META_FRAME_LEN])
                    outcome = self._check(self._mavs[ki], bytearray(buf[off : off + length]), int(meta[i, META_SYSID]), int(meta[i, META_COMPID]))
                    outcomes[outcome] += 1
                    if outcome is not SignatureOutcome.VALID:
                        drop[i] = True
                        self._log_once(outcome.value, int(meta[i, META_SYSID]))
        with self._lock:
            c = self.counters
            c.verified += outcomes[SignatureOutcome.VALID]
            c.dropped_bad_signature += outcomes[SignatureOutcome.BAD_SIGNATURE]
            c.dropped_replay += outcomes[SignatureOutcome.REPLAY]
            c.dropped_unsigned += n_unsigned
            c.unverified_no_key += n_no_key
            if n_unsigned:
                for sysid in np.unique(meta[drop & ~signed, META_SYSID]).tolist():
                    self._log_once("unsigned", sysid)
        if not drop.any():
            return batch
        keep = ~drop
        return DecodedBatch(int(keep.sum()), meta[keep], batch.values[keep], batch.counters)

    @staticmethod
    def _check(mav: mavlink2.MAVLink, frame: bytearray, sysid: int, compid: int) -> SignatureOutcome:
        """pymavlink's check of one whole signed frame; the stream's timestamp is restored if it fails."""
        stamps = mav.signing.stream_timestamps
        stream = (frame[-SIGNATURE_LEN], sysid, compid)
        before = stamps.get(stream)
        if mav.check_signature(frame, sysid, compid):
            return SignatureOutcome.VALID
        after = stamps.get(stream)
        if after == before:  # refused on its timestamp, before the hash was compared
            return SignatureOutcome.REPLAY
        if before is None:  # pymavlink recorded the forged frame's timestamp: undo
            del stamps[stream]
        else:
            stamps[stream] = before
        return SignatureOutcome.BAD_SIGNATURE

    def _log_once(self, reason: str, sysid: int) -> None:
        if (reason, sysid) not in self._logged:
            self._logged.add((reason, sysid))
            log.warning("MAVLink signing: dropping %s frames from system %d (logged once; see the signing counters)", reason, sysid)
