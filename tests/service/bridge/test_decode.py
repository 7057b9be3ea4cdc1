"""FrameDecoder against pymavlink: its parser's output is the definition of correct.

Frames are encoded by pymavlink (v20 dialect for MAVLink 2, v10 for MAVLink 1, its own signing),
decoded by ours and by ``parse_buffer``, and compared field by field: exactly for integers, bit for
bit (as float32 -> float64) for floats. The layouts are also checked against the XML through
pymavlink's own parser (mavparse), an independent route to the same offsets.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest
from pymavlink.dialects.v10 import ardupilotmega as mavlink1  # the decoder's dialect: common plus ArduPilot's
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator import mavparse

from service.bridge import decode as d

CLASSES_V2 = {cls.msgname: cls for cls in mavlink2.mavlink_map.values()}
CLASSES_V1 = {cls.msgname: cls for cls in mavlink1.mavlink_map.values()}
_INT_BYTES = {f"{sign}int{8 * size}_t": (size, sign == "") for sign in ("", "u") for size in (1, 2, 4, 8)}  # -> (bytes, signed)
SECRET_KEY = bytes(range(32))


# --- helpers -------------------------------------------------------------------------------------
def _random_float(rng: np.random.Generator, ctype: str) -> float:
    u = rng.random()
    if u < 0.08:
        return float(rng.choice([math.nan, math.inf, -math.inf, -0.0, 1e-40]))  # 1e-40: a float32 subnormal
    value = rng.normal() * 10.0 ** rng.uniform(-3, 7)
    return float(np.float32(value)) if ctype == "float" else float(value)


def _random_scalar(rng: np.random.Generator, ctype: str) -> object:
    if ctype in ("float", "double"):
        return _random_float(rng, ctype)
    if ctype == "char":
        return bytes([int(rng.integers(33, 127))])
    size, signed = _INT_BYTES[ctype]
    return int.from_bytes(rng.bytes(size), "little", signed=signed)


def random_args(cls: type, rng: np.random.Generator, zero_wire_tail: int = 0) -> list[object]:
    """Random constructor arguments in fieldnames order; the last zero_wire_tail fields in wire
    order are zero (so MAVLink 2 truncates them off the payload)."""
    zero = set(cls.ordered_fieldnames[len(cls.ordered_fieldnames) - zero_wire_tail :]) if zero_wire_tail else set()
    args: list[object] = []
    for i, (name, ctype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
        n = cls.array_lengths[cls.orders[i]]
        if ctype == "char":
            args.append(b"" if name in zero else bytes(int(c) for c in rng.integers(33, 127, max(n, 1))))
        elif n:
            args.append([0] * n if name in zero else [_random_scalar(rng, ctype) for _ in range(n)])
        else:
            args.append((0.0 if ctype in ("float", "double") else 0) if name in zero else _random_scalar(rng, ctype))
    return args


def encode(name: str, version: int, rng: np.random.Generator, *, signed: bool = False, zero_wire_tail: int = 0) -> bytes:
    """One frame of message name, with random header fields, packed by pymavlink."""
    module, classes = (mavlink1, CLASSES_V1) if version == 1 else (mavlink2, CLASSES_V2)
    mav = module.MAVLink(None, srcSystem=int(rng.integers(1, 256)), srcComponent=int(rng.integers(0, 256)))
    mav.seq = int(rng.integers(0, 256))
    if signed:
        mav.signing.secret_key = SECRET_KEY
        mav.signing.link_id = 3
        mav.signing.timestamp = 123_456
        mav.signing.sign_outgoing = True
    args = random_args(classes[name], rng, zero_wire_tail)
    return getattr(mav, name.lower() + "_encode")(*args).pack(mav)


def reference(frame: bytes) -> object:
    """pymavlink's parse of one clean frame."""
    msgs = mavlink2.MAVLink(None).parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def expected_row(frame: bytes, source: int, datagram: int) -> tuple[np.ndarray, np.ndarray]:
    """(meta (N_META,), values (MAX_FIELDS,)) that the decoder must return for a clean frame."""
    msg = reference(frame)
    mid = msg.get_msgId()
    v2 = frame[0] == d.MAGIC_V2
    meta = np.zeros(d.N_META, np.int64)
    meta[d.META_SOURCE], meta[d.META_SYSID], meta[d.META_COMPID] = source, msg.get_srcSystem(), msg.get_srcComponent()
    meta[d.META_MSGID], meta[d.META_SEQ], meta[d.META_VERSION] = mid, msg.get_seq(), 2 if v2 else 1
    meta[d.META_SIGNED], meta[d.META_DATAGRAM] = int(v2 and bool(frame[2] & d.IFLAG_SIGNED)), datagram
    meta[d.META_FRAME_OFFSET], meta[d.META_FRAME_LEN] = -1, len(frame)  # the offset is checked against the bytes (assert_rows)
    values = np.full(d.MAX_FIELDS, np.nan)
    values[: len(d.FIELDS[mid])] = [float(getattr(msg, name)) for name in d.FIELDS[mid]]
    return meta, values


def same_float(a: float, b: float) -> bool:
    """Equal as IEEE values, signed zeros told apart, NaN equal to NaN."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def same_meta(got: np.ndarray, want: np.ndarray) -> bool:
    """Meta rows equal but for the frame offset (expected_row cannot know where the frame lies)."""
    cols = np.arange(d.N_META) != d.META_FRAME_OFFSET
    return bool(np.array_equal(got[cols], want[cols]))


def assert_rows(batch: d.DecodedBatch, frames: list[tuple[bytes, int, int]], datagrams: list[bytes] | None = None) -> None:
    """The batch holds exactly these (frame, source, datagram) in order, field by field; given the
    datagrams decoded, each row's frame offset and length must cut exactly its frame out of them."""
    assert batch.n == len(frames)
    buf = d.pack_datagrams(datagrams)[0] if datagrams is not None else None
    for i, (frame, source, datagram) in enumerate(frames):
        meta, values = expected_row(frame, source, datagram)
        assert same_meta(batch.meta[i], meta), (batch.meta[i], meta)
        if buf is not None:
            at = int(batch.meta[i, d.META_FRAME_OFFSET])
            assert buf[at : at + int(batch.meta[i, d.META_FRAME_LEN])].tobytes() == frame
        mid = int(meta[d.META_MSGID])
        for k, name in enumerate(d.FIELDS[mid]):
            assert same_float(batch.values[i, k], values[k]), (d.LAYOUTS[mid].name, name, batch.values[i, k], values[k])
        assert np.isnan(batch.values[i, len(d.FIELDS[mid]) :]).all()


def with_crc(header_and_payload: bytes, crc_extra: int) -> bytes:
    """Append the MAVLink CRC (pymavlink's x25crc over the bytes after the marker, then crc_extra)."""
    crc = mavlink2.x25crc(header_and_payload[1:])
    crc.accumulate(bytes([crc_extra]))
    return header_and_payload + struct.pack("<H", crc.crc)


def v2_header(msgid: int, payload_len: int, incompat: int = 0) -> bytes:
    """A hand-built MAVLink 2 header (seq 0, sysid 1, compid 1), for frames pymavlink will not produce."""
    return struct.pack("<BBBBBBBHB", d.MAGIC_V2, payload_len, incompat, 0, 0, 1, 1, msgid & 0xFFFF, msgid >> 16)


@pytest.fixture
def decoder() -> d.FrameDecoder:
    return d.FrameDecoder()


# --- metadata ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def xml_messages() -> dict[int, object]:
    """Every message of ardupilotmega.xml and the files it includes, as pymavlink generated them."""
    folder = os.path.dirname(mavlink2.__file__)
    todo, seen, messages = ["ardupilotmega.xml"], set(), {}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        xml = mavparse.MAVXML(os.path.join(folder, name), mavparse.PROTOCOL_2_0)
        messages.update({m.id: m for m in xml.message})
        todo.extend(xml.include)
    assert {"common.xml", "standard.xml", "minimal.xml"} <= seen
    return messages


def test_layouts_of_every_message_of_the_dialect_match_the_xml(xml_messages: dict[int, object]) -> None:
    assert set(xml_messages) == set(mavlink2.mavlink_map)
    for mid, cls in mavlink2.mavlink_map.items():
        lay, xml = d.message_layout(cls), xml_messages[mid]
        assert (lay.msgid, lay.crc_extra, lay.length, lay.base_length) == (mid, xml.crc_extra, xml.wire_length, xml.wire_min_length), lay.name
        assert {f.name: f.offset for f in lay.fields} == xml.field_offsets, lay.name


def test_fields_are_the_numeric_scalars_in_pymavlink_order() -> None:
    assert tuple(CLASSES_V2[name].id for name in d.DECODED_MESSAGES) == d.DECODED_IDS
    for mid in d.DECODED_IDS:
        cls = mavlink2.mavlink_map[mid]
        scalars = tuple(n for i, (n, t) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)) if cls.array_lengths[cls.orders[i]] == 0 and t != "char")
        assert d.FIELDS[mid] == scalars
    assert max(len(f) for f in d.FIELDS.values()) == d.MAX_FIELDS
    assert "q" not in d.FIELDS[mavlink2.MAVLINK_MSG_ID_HOME_POSITION]
    assert "uid2" not in d.FIELDS[mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION]
    assert d.FIELDS[mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED][:3] == ("time_boot_ms", "coordinate_frame", "type_mask")
    assert d.FIELDS[mavlink2.MAVLINK_MSG_ID_WIND] == ("direction", "speed", "speed_z")  # ArduPilot's


def test_the_dialect_keeps_commons_crc_extras() -> None:
    """ArduPilot's dialect includes common unchanged: a PX4 frame checks the same in it."""
    from pymavlink.dialects.v20 import common

    assert all(mavlink2.mavlink_map[mid].crc_extra == cls.crc_extra for mid, cls in common.mavlink_map.items())


# --- every message, each wire form -----------------------------------------------------------------
@pytest.mark.parametrize("form", ["v1", "v2", "v2-signed"])
@pytest.mark.parametrize("name", d.DECODED_MESSAGES)
def test_every_decoded_message_matches_pymavlink(name: str, form: str, decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng([d.DECODED_MESSAGES.index(name), len(form)])
    if form == "v1" and name not in CLASSES_V1:
        pytest.skip(f"{name} has no MAVLink 1 form")
    version = 1 if form == "v1" else 2
    frames = [encode(name, version, rng, signed=form == "v2-signed") for _ in range(40)]
    sources = rng.integers(0, 5, len(frames))
    batch = decoder.decode_datagrams(frames, sources)
    assert_rows(batch, [(f, int(s), j) for j, (f, s) in enumerate(zip(frames, sources, strict=True))], frames)
    c = batch.counters
    assert (c.frames_ok, c.decoded, c.crc_errors, c.garbage_bytes) == (40, 40, 0, 0)
    assert (c.mavlink1, c.mavlink2, c.signed) == ((40, 0, 0) if form == "v1" else (0, 40, 40 if form == "v2-signed" else 0))


def test_several_frames_per_datagram_mixed_versions_and_sources(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(7)
    datagrams, expected, sources = [], [], []
    for j in range(150):
        source = int(rng.integers(0, 8))
        parts = []
        for _ in range(int(rng.integers(1, 21))):
            name = str(rng.choice(d.DECODED_MESSAGES))
            form = rng.integers(0, 3)
            frame = encode(name, 1 if form == 0 else 2, rng, signed=form == 2, zero_wire_tail=int(rng.integers(0, 3)))
            parts.append(frame)
            expected.append((frame, source, j))
        datagrams.append(b"".join(parts))
        sources.append(source)
    batch = decoder.decode_datagrams(datagrams, sources)
    assert_rows(batch, expected, datagrams)
    c = batch.counters
    assert c.datagrams == 150 and c.bytes == sum(map(len, datagrams)) and c.garbage_bytes == 0
    assert c.mavlink1 > 0 and c.mavlink2 > 0 and c.signed > 0 and c.mavlink1 + c.mavlink2 == c.frames_ok == len(expected)
    # pymavlink, one parser per source, sees the same messages in the same order
    parsers = {s: mavlink2.MAVLink(None) for s in set(sources)}
    theirs = [m for dg, s in zip(datagrams, sources, strict=True) for m in parsers[s].parse_buffer(dg)]
    assert [m.get_msgId() for m in theirs] == batch.meta[:, d.META_MSGID].tolist()


def test_rows_of_selects_one_message_type(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(8)
    frames = [encode(str(rng.choice(["ATTITUDE", "HEARTBEAT"])), 2, rng) for _ in range(30)]
    batch = decoder.decode_datagrams([b"".join(frames)])
    meta, cols = batch.rows_of(mavlink2.MAVLINK_MSG_ID_ATTITUDE)
    attitudes = [reference(f) for f in frames if f[7] == mavlink2.MAVLINK_MSG_ID_ATTITUDE]
    assert meta.shape == (len(attitudes), d.N_META) and set(cols) == set(d.FIELDS[mavlink2.MAVLINK_MSG_ID_ATTITUDE])
    assert cols["time_boot_ms"].tolist() == [m.time_boot_ms for m in attitudes]
    assert d.FrameDecoder().decode_datagrams([]).n == 0


def test_trailing_zero_truncation_zero_pads(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(11)
    frames = []
    for name in d.DECODED_MESSAGES:
        cls = CLASSES_V2[name]
        for tail in range(1, len(cls.ordered_fieldnames) + 1):
            frame = encode(name, 2, rng, zero_wire_tail=tail)
            assert frame[1] < d.LAYOUTS[cls.id].length  # pymavlink did truncate it
            frames.append(frame)
    batch = decoder.decode_datagrams([b"".join(frames)])
    assert_rows(batch, [(f, 0, 0) for f in frames])


def test_mavlink1_frames_lack_extensions_which_read_as_zero(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(12)
    frame = encode("SYS_STATUS", 1, rng)
    lay = d.LAYOUTS[mavlink2.MAVLINK_MSG_ID_SYS_STATUS]
    assert frame[1] == lay.base_length < lay.length
    batch = decoder.decode_datagrams([frame])
    assert_rows(batch, [(frame, 0, 0)])
    extensions = [f.name for f in lay.fields if f.offset >= lay.base_length]
    assert extensions == ["onboard_control_sensors_present_extended", "onboard_control_sensors_enabled_extended", "onboard_control_sensors_health_extended"]
    _, cols = batch.rows_of(lay.msgid)
    assert all(cols[name].tolist() == [0.0] for name in extensions)


def test_payload_longer_than_known_is_cut_but_crc_covers_it(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(13)
    frames = []
    for name in ("ATTITUDE", "SYS_STATUS", "HOME_POSITION"):
        cls = CLASSES_V2[name]
        full = encode(name, 2, rng)
        payload = full[d.HEADER_LEN_V2 : -d.CRC_LEN] + bytes(d.LAYOUTS[cls.id].length - full[1]) + rng.bytes(7)  # newer extensions
        header = bytes([d.MAGIC_V2, len(payload)]) + full[2 : d.HEADER_LEN_V2]
        frames.append(with_crc(header + payload, cls.crc_extra))
    batch = decoder.decode_datagrams(frames)
    assert_rows(batch, [(f, 0, j) for j, f in enumerate(frames)])


def test_unknown_incompat_flags_drop_the_frame(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(14)
    attitude = CLASSES_V2["ATTITUDE"]
    payload = attitude.unpacker.pack(1, 0.5, 0.25, 0.125, 1.0, 2.0, 3.0)
    bad = with_crc(v2_header(attitude.id, len(payload), incompat=0x02) + payload, attitude.crc_extra)
    good = encode("ATTITUDE", 2, rng)
    batch = decoder.decode_datagrams([bad + good])
    assert_rows(batch, [(good, 0, 0)], [bad + good])
    assert batch.counters.bad_incompat == 1 and batch.counters.garbage_bytes == len(bad)


def test_valid_but_undecoded_and_unknown_messages(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(15)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    servo = mav.servo_output_raw_encode(*range(1, 11)).pack(mav)  # in the CRC table, not decoded
    # An id outside the common dialect whose declared length covers the next valid frame: we cannot
    # check it, so it must not hide that frame.
    good = encode("GLOBAL_POSITION_INT", 2, rng)
    unknown = v2_header(60_000, len(good) + 5)
    datagram = servo + unknown + good + bytes(5 + d.CRC_LEN)  # the unknown frame's declared extent fits
    batch = decoder.decode_datagrams([datagram])
    assert_rows(batch, [(good, 0, 0)], [datagram])
    c = batch.counters
    assert (c.frames_ok, c.not_decoded, c.decoded, c.unknown_msgid) == (2, 1, 1, 1)
    assert c.bytes == c.garbage_bytes + len(servo) + len(good)


# --- damaged input -------------------------------------------------------------------------------
def test_truncated_datagram_at_the_end(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(16)
    frames = [encode(str(n), 2, rng, signed=bool(rng.integers(0, 2))) for n in ("ATTITUDE", "WIND_COV", "HEARTBEAT")]
    datagrams, expected = [], []
    for j, cut in enumerate((1, 2, 5, 12, len(frames[2]) - 1)):
        datagrams.append(b"".join(frames)[:-cut])
        expected += [(frames[0], 0, j), (frames[1], 0, j)]
    datagrams.append(frames[0][:3])  # the header itself cut
    batch = decoder.decode_datagrams(datagrams)
    assert_rows(batch, expected, datagrams)
    c = batch.counters
    assert c.truncated >= 6 and c.crc_errors == 0
    assert c.bytes == c.garbage_bytes + 5 * (len(frames[0]) + len(frames[1]))


def test_empty_input_and_empty_datagrams(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(17)
    none = decoder.decode(np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32))
    assert none.n == 0 and none.meta.shape == (0, d.N_META) and none.values.shape == (0, d.MAX_FIELDS)
    frame = encode("EXTENDED_SYS_STATE", 2, rng)
    batch = decoder.decode_datagrams([b"", frame, b"", b""], [4, 5, 6, 7])
    assert_rows(batch, [(frame, 5, 1)], [b"", frame, b"", b""])
    assert batch.counters.datagrams == 4 and batch.counters.garbage_bytes == 0


def test_datagrams_outside_buf_are_refused(decoder: d.FrameDecoder) -> None:
    buf = np.zeros(10, np.uint8)
    one = np.zeros(1, np.int32)
    with pytest.raises(ValueError, match="outside"):
        decoder.decode(buf, np.array([5]), np.array([6]), one)
    with pytest.raises(ValueError, match="outside"):
        decoder.decode(buf, np.array([-1]), np.array([2]), one)
    with pytest.raises(ValueError, match="shape"):
        decoder.decode(buf, np.array([0, 1]), np.array([1]), one)
    assert decoder.counters.datagrams == 0


def test_every_byte_value_as_garbage(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(18)
    everything = bytes(range(256)) + bytes(range(255, -1, -1))
    good = encode("LOCAL_POSITION_NED", 2, rng)
    good1 = encode("LOCAL_POSITION_NED", 1, rng)
    datagrams = [everything, everything + good, good1 + everything + good, everything * 3]
    batch = decoder.decode_datagrams(datagrams)
    assert_rows(batch, [(good, 0, 1), (good1, 0, 2), (good, 0, 2)], datagrams)
    c = batch.counters
    assert c.garbage_bytes == 6 * len(everything) and c.bytes == c.garbage_bytes + 2 * len(good) + len(good1)
    # each marker byte (0xFD, 0xFE) in the garbage was a candidate that failed somehow
    assert c.crc_errors + c.truncated + c.unknown_msgid + c.bad_incompat == 6 * 2 * 2


def test_random_noise_yields_no_phantoms(decoder: d.FrameDecoder) -> None:
    rng = np.random.default_rng(19)
    noise = rng.integers(0, 256, 300_000).astype(np.uint8)
    noise[rng.random(noise.size) < 0.05] = d.MAGIC_V2  # many candidates
    noise[rng.random(noise.size) < 0.05] = d.MAGIC_V1
    sizes = np.full(300, 1000, np.int64)
    batch = decoder.decode(noise, np.arange(300, dtype=np.int64) * 1000, sizes, np.zeros(300, np.int32))
    # about 30,000 candidates; each passes its 16-bit CRC with chance 1/65536 at most
    assert batch.n <= 3
    assert batch.counters.crc_errors > 1000 and batch.counters.garbage_bytes >= noise.size - 3 * 300


def test_fuzz_garbage_and_bit_flips(decoder: d.FrameDecoder) -> None:
    """Thousands of frames with garbage between and inside them and random bit flips: every frame
    left intact is decoded exactly once, in order, with pymavlink's values. Signature bytes are not
    covered by the CRC (and not verified), so damage there leaves the frame intact."""
    rng = np.random.default_rng(2024)
    names = (*d.DECODED_MESSAGES, "SERVO_OUTPUT_RAW", "VFR_HUD")  # two valid but not decoded
    datagrams: list[bytes] = []
    sources: list[int] = []
    intact: list[tuple[bytes, int, int]] = []  # (frame, source, datagram) of untouched decoded frames
    n_frames = n_touched = 0
    for j in range(400):
        source = int(rng.integers(0, 4))
        out = bytearray()
        for _ in range(int(rng.integers(1, 21))):
            name = str(rng.choice(names))
            form = int(rng.integers(0, 3))
            clean = encode(name, 1 if form == 0 else 2, rng, signed=form == 2, zero_wire_tail=int(rng.integers(0, 2)))
            covered = len(clean) - (d.SIGNATURE_LEN if form == 2 else 0)  # bytes the CRC protects, CRC included
            frame = bytearray(clean)
            n_frames += 1
            if rng.random() < 0.25:  # garbage before the frame, rich in start markers
                junk = rng.integers(0, 256, int(rng.integers(1, 40))).astype(np.uint8)
                junk[rng.random(junk.size) < 0.2] = rng.choice([d.MAGIC_V1, d.MAGIC_V2])
                out += junk.tobytes()
            touched = False
            if rng.random() < 0.15:  # bit flips inside the frame
                for _ in range(int(rng.integers(1, 4))):
                    at = int(rng.integers(0, len(frame)))
                    frame[at] ^= 1 << int(rng.integers(0, 8))
                    touched |= at < covered
            if rng.random() < 0.05:  # garbage inside the frame
                at = int(rng.integers(1, len(frame)))
                frame[at:at] = rng.bytes(int(rng.integers(1, 10)))
                touched |= at < covered
            out += frame
            n_touched += touched
            if not touched and CLASSES_V2[name].id in d.LAYOUTS:
                intact.append((clean, source, j))
        datagrams.append(bytes(out))
        sources.append(source)
    batch = decoder.decode_datagrams(datagrams, sources)

    # Walk the decoded rows: each must be the next intact frame, or an extra (a flipped frame whose
    # CRC matched by chance: about 1 in 65536 per damaged candidate).
    expected = [expected_row(*e) for e in intact]
    i = extras = 0
    for r in range(batch.n):
        if i < len(expected) and same_meta(batch.meta[r], expected[i][0]) and np.array_equal(batch.values[r], expected[i][1], equal_nan=True):
            i += 1
        else:
            extras += 1
    assert i == len(expected), f"intact frame {i} of {len(expected)} missing"
    assert extras <= 2
    c = batch.counters
    assert n_touched > 200 and c.crc_errors > 100 and c.garbage_bytes > 1000 and c.not_decoded > 0
    assert c.truncated + c.unknown_msgid + c.bad_incompat > 0
    assert c.frames_ok <= n_frames - n_touched + 2
