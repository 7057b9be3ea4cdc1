"""The bridge's fast MAVLink 1/2 decoder: many UDP datagrams in, one table of messages out.

Why: the bridge must ingest at least 200,000 messages/s on 2 cores without loss, and pymavlink's
``parse_buffer`` manages about 60-85k/s (one Python object per message). Here one compiled call
(numba) walks a whole batch of datagrams and writes the messages of :data:`DECODED_MESSAGES` into
two arrays. ``trajcast.bench.decode`` measures both on the same traffic.

The layouts are not written by hand: payload lengths, per-field wire offsets and types come from
pymavlink's own generated classes (``unpacker.format``, ``ordered_fieldnames``, ``fieldtypes``;
extension fields are the trailing constructor parameters that have a default) when this module is
imported. CRC_EXTRA comes from every message of the ardupilotmega dialect (common plus ArduPilot's), so valid frames that are not
decoded are still recognised and skipped whole. The definition of correct is "what pymavlink's
parser returns for the same frame":

- CRC is X.25 (MCRF4XX) over the bytes after the start marker through the payload, then CRC_EXTRA.
- A payload shorter than the message (MAVLink 2 trailing-zero truncation, or a MAVLink 1 frame
  without the extension fields) is zero-padded; bytes beyond the known length (extensions newer
  than our dialect) are ignored, but the CRC covers everything received.
- Signed frames (incompat flag 0x01) carry 13 signature bytes after the CRC: skipped and counted,
  not verified here. Each message's row says whether its frame was signed and where the whole frame
  lies in the buffer, so the bridge can check the few signed ones (:mod:`service.bridge.signing`).
  A frame with any other incompat flag is dropped (MAVLink 2 spec).

Where we depart from pymavlink, on purpose: when a candidate frame fails (bad CRC, does not fit in
its datagram, unknown incompat flags, unknown message id) we step ONE byte past its start marker and
keep hunting, so valid frames after garbage or inside a corrupted frame's declared extent are still
found (pymavlink skips the whole declared length). A frame whose message id is not in the CRC table
cannot be checked, so its declared length is not trusted either: a garbage start marker with a
random id would otherwise hide up to 280 bytes of valid frames. The price: the bytes of a genuine
frame of a message unknown to that dialect show up as ``garbage_bytes``.

There is no byte-stream variant: frames never span datagrams (UDP).
"""

from __future__ import annotations

import inspect
import logging
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numba
import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # common and ArduPilot's messages (same CRC extras)

logger = logging.getLogger(__name__)

# --- wire constants (MAVLink 1 and 2) ------------------------------------------------------------
MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6  # magic, len, seq, sysid, compid, msgid
HEADER_LEN_V2 = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
CRC_LEN = 2
SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)
IFLAG_SIGNED = 0x01  # the only incompat flag defined
MIN_FRAME_LEN = HEADER_LEN_V1 + CRC_LEN  # a MAVLink 1 frame with an empty payload

# The messages decoded into values; add more by name (any message of the ardupilotmega dialect, which includes common).
DECODED_MESSAGES: tuple[str, ...] = (
    "HEARTBEAT",
    "SYS_STATUS",
    "GPS_RAW_INT",  # its fix_type: whether GLOBAL_POSITION_INT can be trusted
    "ATTITUDE",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "COMMAND_ACK",
    "POSITION_TARGET_LOCAL_NED",
    "AUTOPILOT_VERSION",
    "WIND_COV",
    "HOME_POSITION",
    "GPS_GLOBAL_ORIGIN",  # the geodetic origin of LOCAL_POSITION_NED (the EKF's)
    "EXTENDED_SYS_STATE",
    "WIND",  # ArduPilot's wind estimate (ardupilotmega dialect; PX4 sends WIND_COV)
    # the mission protocol (service.bridge.missions): the vehicle's mission and where it is in it
    "MISSION_CURRENT",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ACK",
    "PARAM_VALUE",  # its name (char[16]) is read from the frame by service.bridge.params; only the numbers here
)

# --- layouts from pymavlink's metadata -----------------------------------------------------------
# Numeric struct codes; a field's index in this string is its type code in the kernel.
NUMERIC_CODES = "BbHhIiQqfd"
T_U8, T_I8, T_U16, T_I16, T_U32, T_I32, T_U64, T_I64, T_F32, T_F64 = range(len(NUMERIC_CODES))
# fieldtypes (C names) -> struct codes, only to cross-check the format against the declared types.
_CTYPE_CODE = {
    "uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i", "uint64_t": "Q", "int64_t": "q",
    "float": "f", "double": "d", "char": "s",
}  # fmt: skip
_FORMAT_TOKEN = re.compile(r"(\d*)([a-zA-Z])")


@dataclass(frozen=True)
class FieldLayout:
    """One field on the wire: byte offset in the payload, struct code and element count."""

    name: str
    offset: int
    code: str  # struct code: B b H h I i Q q f d s
    count: int  # array length, 1 for a scalar

    @property
    def numeric_scalar(self) -> bool:
        return self.count == 1 and self.code in NUMERIC_CODES


@dataclass(frozen=True)
class MessageLayout:
    """The wire layout of one message, derived from its pymavlink class."""

    name: str
    msgid: int
    crc_extra: int
    length: int  # payload bytes with the MAVLink 2 extensions
    base_length: int  # payload bytes without them (what a MAVLink 1 frame carries)
    fields: tuple[FieldLayout, ...]  # in wire order (ordered_fieldnames)
    decoded: tuple[str, ...]  # numeric scalar fields, in pymavlink's fieldnames order


def message_layout(cls: type[mavlink2.MAVLink_message]) -> MessageLayout:
    """Derive a message's wire layout from its generated pymavlink class.

    ``unpacker.format`` ('<' then one token per field in wire order, e.g. ``8B`` for uint8_t[8]) gives
    offsets and types; the extension fields are the trailing ``__init__`` parameters with a default
    (mavgen gives a default to those only), and they come last in both field orders. Raises RuntimeError if
    the metadata disagree with themselves, e.g. after a pymavlink change.
    """
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = _FORMAT_TOKEN.findall(fmt[1:])
    wire_names = list(cls.ordered_fieldnames)
    if not fmt.startswith("<") or len(tokens) != len(wire_names):
        raise RuntimeError(f"{cls.msgname}: struct format {fmt!r} does not match ordered_fieldnames")
    layouts: dict[str, FieldLayout] = {}
    offset = 0
    for name, (count_text, code) in zip(wire_names, tokens, strict=True):
        count = int(count_text or 1)
        layouts[name] = FieldLayout(name, offset, code, count)
        offset += count * struct.calcsize("<" + code)
    if offset != cls.unpacker.size:
        raise RuntimeError(f"{cls.msgname}: field sizes sum to {offset}, unpacker says {cls.unpacker.size}")
    for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        code = layouts[name].code
        if _CTYPE_CODE.get(ctype) != code and not (ctype == "char" and code == "c"):
            raise RuntimeError(f"{cls.msgname}.{name}: type {ctype} but struct code {code}")

    params = list(inspect.signature(cls.__init__).parameters.values())[1:]  # without self
    n_ext = sum(p.default is not inspect.Parameter.empty for p in params)
    extensions = list(cls.fieldnames[len(cls.fieldnames) - n_ext :])
    if [p.name for p in params] != list(cls.fieldnames) or wire_names[len(wire_names) - n_ext :] != extensions:
        raise RuntimeError(f"{cls.msgname}: cannot tell its extension fields")
    base_length = layouts[extensions[0]].offset if extensions else offset

    decoded = tuple(n for n in cls.fieldnames if layouts[n].numeric_scalar)
    return MessageLayout(cls.msgname, int(cls.id), int(cls.crc_extra), offset, base_length, tuple(layouts[n] for n in wire_names), decoded)


_CLASS_BY_NAME = {cls.msgname: cls for cls in mavlink2.mavlink_map.values()}
LAYOUTS: dict[int, MessageLayout] = {}
for _name in DECODED_MESSAGES:
    _layout = message_layout(_CLASS_BY_NAME[_name])
    LAYOUTS[_layout.msgid] = _layout

DECODED_IDS: tuple[int, ...] = tuple(LAYOUTS)
# For each decoded msgid, the field names of values' columns 0..k-1 (pymavlink's spelling).
FIELDS: dict[int, tuple[str, ...]] = {mid: lay.decoded for mid, lay in LAYOUTS.items()}
MAX_FIELDS = max(len(names) for names in FIELDS.values())
logger.debug("decoding %s", ", ".join(f"{lay.name} ({len(lay.decoded)} fields)" for lay in LAYOUTS.values()))


def _tables() -> dict[str, NDArray]:
    """The layouts as dense arrays for the kernel, indexed by msgid (CRC, slot) or slot (fields)."""
    max_id = max(mavlink2.mavlink_map)
    crc_extra = np.full(max_id + 1, -1, np.int16)  # -1: not in the dialect
    for mid, cls in mavlink2.mavlink_map.items():
        crc_extra[mid] = cls.crc_extra
    slot_of_id = np.full(max_id + 1, -1, np.int16)  # -1: known but not decoded
    n_slots = len(DECODED_IDS)
    length = np.zeros(n_slots, np.int64)
    n_fields = np.zeros(n_slots, np.int64)
    offset = np.zeros((n_slots, MAX_FIELDS), np.int64)
    ftype = np.zeros((n_slots, MAX_FIELDS), np.int64)
    for slot, mid in enumerate(DECODED_IDS):
        lay = LAYOUTS[mid]
        by_name = {f.name: f for f in lay.fields}
        slot_of_id[mid] = slot
        length[slot], n_fields[slot] = lay.length, len(lay.decoded)
        for k, name in enumerate(lay.decoded):
            f = by_name[name]
            offset[slot, k], ftype[slot, k] = f.offset, NUMERIC_CODES.index(f.code)
    return {"crc_extra": crc_extra, "slot_of_id": slot_of_id, "length": length, "n_fields": n_fields, "offset": offset, "type": ftype}


_T = _tables()

# --- output layout -------------------------------------------------------------------------------
# Columns of DecodedBatch.meta.
# source: sources[j] of its datagram; version: 1 or 2; signed: 0 or 1; datagram: its index j;
# frame_offset, frame_len: the whole frame (marker to signature) is buf[frame_offset : frame_offset + frame_len].
META_SOURCE, META_SYSID, META_COMPID, META_MSGID, META_SEQ, META_VERSION, META_SIGNED, META_DATAGRAM = range(8)
META_FRAME_OFFSET, META_FRAME_LEN = 8, 9
N_META = 10


@dataclass(frozen=True)
class DecoderCounters:
    """Totals over a decoder's life. Always bytes == garbage_bytes + the bytes of the frames_ok.

    A candidate is a start marker and what follows it. One that fails is counted once, under the
    first check it fails: header cut off (truncated), incompat flags (bad_incompat), declared length
    (truncated), message id (unknown_msgid), CRC (crc_errors).
    """

    datagrams: int  # datagrams seen
    bytes: int  # bytes in them
    frames_ok: int  # frames with a valid CRC (decoded or not)
    decoded: int  # of those, messages of DECODED_IDS written to a batch
    not_decoded: int  # of those, valid frames of other messages of the dialect, skipped whole
    mavlink1: int  # frames_ok that are MAVLink 1
    mavlink2: int  # frames_ok that are MAVLink 2
    signed: int  # frames_ok with a signature (not verified here; see service.bridge.signing)
    crc_errors: int  # candidates of a known message whose CRC fails
    truncated: int  # candidates whose header or declared length runs past the datagram's end
    unknown_msgid: int  # candidates that fit but whose id is not in the CRC table (not trusted)
    bad_incompat: int  # MAVLink 2 candidates with an incompat flag other than signing (dropped)
    garbage_bytes: int  # bytes of no valid frame: skipped while hunting, rejected candidates' markers

    @classmethod
    def from_array(cls, counts: NDArray[np.int64]) -> DecoderCounters:
        return cls(*(int(c) for c in counts))


# The kernel's counters array (N_COUNTERS,) int64 holds the fields above in this order.
COUNTER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(DecoderCounters))
N_COUNTERS = len(COUNTER_NAMES)
C_DATAGRAMS, C_BYTES, C_FRAMES_OK, C_DECODED, C_NOT_DECODED, C_MAVLINK1, C_MAVLINK2 = range(7)
C_SIGNED, C_CRC_ERRORS, C_TRUNCATED, C_UNKNOWN_MSGID, C_BAD_INCOMPAT, C_GARBAGE = range(7, N_COUNTERS)


@dataclass(frozen=True)
class DecodedBatch:
    """The messages of one decode call, in datagram order then order within the datagram."""

    n: int
    meta: NDArray[np.int64]  # (n, N_META), columns META_*
    values: NDArray[np.float64]  # (n, MAX_FIELDS): FIELDS[msgid] in columns 0..k-1, then NaN
    counters: DecoderCounters  # the decoder's totals after this call

    def rows_of(self, msgid: int) -> tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]:
        """Meta rows (m, N_META) and each field's (m,) values of the messages with this id."""
        sel = self.meta[:, META_MSGID] == msgid
        vals = self.values[sel]
        return self.meta[sel], {name: vals[:, k] for k, name in enumerate(FIELDS[msgid])}


# --- the compiled kernel -------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def _crc_accumulate(crc: int, byte: int) -> int:
    """One byte into an X.25 / MCRF4XX CRC (MAVLink's crc_accumulate)."""
    tmp = (byte ^ crc) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@numba.njit(cache=True, inline="always")
def _u16(b: NDArray[np.uint8], i: int) -> int:
    return np.int64(b[i]) | (np.int64(b[i + 1]) << 8)


@numba.njit(cache=True, inline="always")
def _u32(b: NDArray[np.uint8], i: int) -> int:
    return _u16(b, i) | (_u16(b, i + 2) << 16)


@numba.njit(cache=True, inline="always")
def _u64(b: NDArray[np.uint8], i: int) -> np.uint64:
    return np.uint64(_u32(b, i)) | (np.uint64(_u32(b, i + 4)) << np.uint64(32))


@numba.njit(cache=True, inline="always")
def _field_value(b: NDArray[np.uint8], i: int, ftype: int) -> float:
    """The little-endian field of type code ftype at b[i:] as float64 (integers exact up to 2**53)."""
    if ftype == T_F32:  # the commonest first
        value = np.float64(np.uint32(_u32(b, i)).view(np.float32))
    elif ftype == T_U8:
        value = np.float64(b[i])
    elif ftype == T_U16:
        value = np.float64(_u16(b, i))
    elif ftype == T_U32:
        value = np.float64(_u32(b, i))
    elif ftype == T_I32:
        value = np.float64(np.uint32(_u32(b, i)).view(np.int32))
    elif ftype == T_I16:
        value = np.float64(np.uint16(_u16(b, i)).view(np.int16))
    elif ftype == T_I8:
        value = np.float64(np.uint8(b[i]).view(np.int8))
    elif ftype == T_U64:
        value = np.float64(_u64(b, i))
    elif ftype == T_I64:
        value = np.float64(np.uint64(_u64(b, i)).view(np.int64))
    else:  # T_F64
        value = np.uint64(_u64(b, i)).view(np.float64)
    return value


@numba.njit(cache=True, nogil=True)  # receiver threads decode in parallel
def _decode_datagrams(buf, offsets, sizes, sources, crc_extra, slot_of_id, length, n_fields, field_offset, field_type, counters):
    """Decode every frame of every datagram; returns (status, meta, values, n).

    buf (B,) uint8; offsets, sizes (D,) int64; sources (D,) int32; counters (N_COUNTERS,) int64,
    accumulated in place. status -1: a datagram lies outside buf (nothing decoded). meta (cap, N_META)
    and values (cap, MAX_FIELDS) have room for every possible frame; rows n.. are unused.
    """
    n_dgram = offsets.shape[0]
    total = 0
    for j in range(n_dgram):
        if offsets[j] < 0 or sizes[j] < 0 or offsets[j] + sizes[j] > buf.shape[0]:
            return -1, np.empty((0, N_META), np.int64), np.empty((0, MAX_FIELDS)), 0
        total += sizes[j]
    cap = total // MIN_FRAME_LEN + 1
    meta = np.empty((cap, N_META), np.int64)
    values = np.empty((cap, MAX_FIELDS))
    payload = np.zeros(256, np.uint8)  # zero-padded copy of the current payload
    n_ids = crc_extra.shape[0]
    n = 0
    for j in range(n_dgram):
        pos = offsets[j]
        end = pos + sizes[j]
        counters[C_DATAGRAMS] += 1
        counters[C_BYTES] += sizes[j]
        while pos < end:
            magic = buf[pos]
            if magic not in (MAGIC_V1, MAGIC_V2):
                counters[C_GARBAGE] += 1
                pos += 1
                continue
            # A candidate frame at pos: any failure below counts its marker as garbage and
            # resumes the hunt at pos + 1.
            v2 = magic == MAGIC_V2
            header = HEADER_LEN_V2 if v2 else HEADER_LEN_V1
            if end - pos < header + CRC_LEN:
                counters[C_TRUNCATED] += 1
                counters[C_GARBAGE] += 1
                pos += 1
                continue
            plen = np.int64(buf[pos + 1])
            if v2:
                incompat = np.int64(buf[pos + 2])
                if incompat & ~IFLAG_SIGNED:
                    counters[C_BAD_INCOMPAT] += 1
                    counters[C_GARBAGE] += 1
                    pos += 1
                    continue
                signed = incompat & IFLAG_SIGNED
                seq, sysid, compid = buf[pos + 4], buf[pos + 5], buf[pos + 6]
                msgid = np.int64(buf[pos + 7]) | (np.int64(buf[pos + 8]) << 8) | (np.int64(buf[pos + 9]) << 16)
            else:
                signed = 0
                seq, sysid, compid, msgid = buf[pos + 2], buf[pos + 3], buf[pos + 4], np.int64(buf[pos + 5])
            frame_len = header + plen + CRC_LEN + (SIGNATURE_LEN if signed else 0)
            if pos + frame_len > end:
                counters[C_TRUNCATED] += 1
                counters[C_GARBAGE] += 1
                pos += 1
                continue
            extra = crc_extra[msgid] if msgid < n_ids else -1
            if extra < 0:
                counters[C_UNKNOWN_MSGID] += 1
                counters[C_GARBAGE] += 1
                pos += 1
                continue
            crc = 0xFFFF
            for i in range(pos + 1, pos + header + plen):
                crc = _crc_accumulate(crc, buf[i])
            crc = _crc_accumulate(crc, extra)
            at = pos + header + plen
            if crc != (np.int64(buf[at]) | (np.int64(buf[at + 1]) << 8)):
                counters[C_CRC_ERRORS] += 1
                counters[C_GARBAGE] += 1
                pos += 1
                continue

            counters[C_FRAMES_OK] += 1
            counters[C_MAVLINK2 if v2 else C_MAVLINK1] += 1
            if signed:
                counters[C_SIGNED] += 1
            slot = slot_of_id[msgid]
            if slot < 0:
                counters[C_NOT_DECODED] += 1
                pos += frame_len
                continue
            full = length[slot]
            src, base = buf, pos + header  # bytes beyond the known length are never read
            if plen < full:  # zero-pad a short payload
                for i in range(full):
                    payload[i] = buf[base + i] if i < plen else 0
                src, base = payload, 0
            row = meta[n]
            row[META_SOURCE], row[META_SYSID], row[META_COMPID] = sources[j], sysid, compid
            row[META_MSGID], row[META_SEQ], row[META_VERSION] = msgid, seq, 2 if v2 else 1
            row[META_SIGNED], row[META_DATAGRAM] = 1 if signed else 0, j
            row[META_FRAME_OFFSET], row[META_FRAME_LEN] = pos, frame_len
            k_used = n_fields[slot]
            for k in range(k_used):
                values[n, k] = _field_value(src, base + field_offset[slot, k], field_type[slot, k])
            for k in range(k_used, MAX_FIELDS):
                values[n, k] = np.nan
            n += 1
            counters[C_DECODED] += 1
            pos += frame_len
    return 0, meta, values, n


# --- the Python face -----------------------------------------------------------------------------
def pack_datagrams(datagrams: Sequence[bytes]) -> tuple[NDArray[np.uint8], NDArray[np.int64], NDArray[np.int64]]:
    """Concatenate datagrams into (buf (B,) uint8, offsets (D,) int64, sizes (D,) int64)."""
    sizes = np.fromiter((len(d) for d in datagrams), np.int64, len(datagrams))
    offsets = np.zeros(len(datagrams), np.int64)
    np.cumsum(sizes[:-1], out=offsets[1:])
    buf = np.frombuffer(b"".join(datagrams), np.uint8)
    return buf, offsets, sizes


class FrameDecoder:
    """Decodes batches of UDP datagrams; keeps the counters over its life. Not thread-safe."""

    def __init__(self) -> None:
        self._counters = np.zeros(N_COUNTERS, np.int64)

    @property
    def counters(self) -> DecoderCounters:
        return DecoderCounters.from_array(self._counters)

    def decode(self, buf: NDArray[np.uint8], offsets: NDArray[np.int64], sizes: NDArray[np.int64], sources: NDArray[np.int32]) -> DecodedBatch:
        """Decode datagram j = buf[offsets[j] : offsets[j] + sizes[j]], received from source sources[j].

        buf (B,) uint8; offsets, sizes, sources (D,). Raises ValueError if the arrays disagree in
        shape or a datagram lies outside buf.
        """
        buf = np.ascontiguousarray(buf, np.uint8)
        offsets = np.ascontiguousarray(offsets, np.int64)
        sizes = np.ascontiguousarray(sizes, np.int64)
        sources = np.ascontiguousarray(sources, np.int32)
        if buf.ndim != 1 or not offsets.shape == sizes.shape == sources.shape or offsets.ndim != 1:
            raise ValueError(f"buf must be 1-D and offsets, sizes, sources of one shape (D,); got {buf.shape}, {offsets.shape}, {sizes.shape}, {sources.shape}")
        t = _T
        status, meta, values, n = _decode_datagrams(
            buf, offsets, sizes, sources, t["crc_extra"], t["slot_of_id"], t["length"], t["n_fields"], t["offset"], t["type"], self._counters
        )
        if status < 0:
            raise ValueError(f"a datagram lies outside buf ({buf.shape[0]} bytes)")
        return DecodedBatch(int(n), meta[:n], values[:n], self.counters)

    def decode_datagrams(self, datagrams: Sequence[bytes], sources: Sequence[int] | None = None) -> DecodedBatch:
        """Convenience (slower) form of :meth:`decode` for a list of datagrams; sources default to 0."""
        buf, offsets, sizes = pack_datagrams(datagrams)
        src = np.zeros(len(datagrams), np.int32) if sources is None else np.asarray(sources, np.int32)
        return self.decode(buf, offsets, sizes, src)
