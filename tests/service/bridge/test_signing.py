"""MAVLink 2 signing in the bridge: frames signed by pymavlink, sent over real UDP to a started bridge.

Each test sends datagrams one by one from its own socket and waits until the bridge has read them
all, then looks at what was applied (the vehicles and their message counts) and at the counters.
"""

from __future__ import annotations

import base64
import socket
import struct
import time
from collections.abc import Callable, Iterator

import httpx
import pytest
from pydantic import ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.bridge.decode import HEADER_LEN_V2
from service.bridge.signing import SigningMode, SigningSettings, parse_key, passphrase_key, wall_timestamp
from service.bridge.view import VehicleInfo
from service.settings import ServiceSettings
from tests.conftest import free_udp_port
from tests.service.conftest import READ_KEY, Running
from trajcast.errors import BridgeError

WAIT_S = 10.0
KEY_7 = passphrase_key("seven's secret")
KEY_OTHER = bytes(range(32))
ONE_MINUTE = 60 * 100_000  # signing timestamp units (10 us)


class Sender:
    """One MAVLink system sending from its own UDP socket, signing with ``key`` if given."""

    def __init__(self, sysid: int, key: bytes | None = None, link_id: int = 0, timestamp: int | None = None) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = wall_timestamp() if timestamp is None else timestamp
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.t_ms = 0

    def position(self, alt_m: float) -> bytes:
        """A GLOBAL_POSITION_INT frame at alt_m (each later than the last on the vehicle's clock)."""
        self.t_ms += 100
        msg = self.mav.global_position_int_encode(self.t_ms, 473_977_420, 85_455_940, int(alt_m * 1000), 0, 0, 0, 0, 0)
        frame = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def fix(self) -> bytes:
        """A GPS_RAW_INT with a 3-D fix: the GLOBAL_POSITION_INT after it can anchor the frame."""
        frame = bytes(self.mav.gps_raw_int_encode(self.t_ms * 1000, 3, 473_977_420, 85_455_940, 100_000, 100, 100, 0, 0, 10).pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def close(self) -> None:
        self.sock.close()


def wait_until(cond: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


class Link:
    """A started bridge and the datagrams sent to it."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge
        self.sent = 0

    def send(self, sender: Sender, *frames: bytes, listener: int = 0) -> None:
        for f in frames:
            sender.sock.sendto(f, self.bridge.listen_addresses[listener])
            self.sent += 1
            wait_until(lambda: self.bridge.counters.datagrams >= self.sent, f"datagram {self.sent} to be read")  # in order, one by one

    def vehicle(self, sysid: int) -> VehicleInfo | None:
        return next((v for v in self.bridge.vehicles() if v.sysid == sysid), None)

    def messages(self, sysid: int) -> int:
        v = self.vehicle(sysid)
        return 0 if v is None else v.messages

    def counts(self) -> dict[str, int]:
        return self.bridge.stats()["signing"]


@pytest.fixture
def start() -> Iterator[Callable[..., Link]]:
    bridges: list[Bridge] = []

    def _start(keys: dict[str, str], mode: str, listen: list[tuple[str, int]] | None = None) -> Link:
        settings = BridgeSettings(listen=listen or [("127.0.0.1", 0)], receivers=1, signing=SigningSettings.from_text(keys, mode))
        bridge = Bridge(settings)
        bridge.start()
        bridges.append(bridge)
        return Link(bridge)

    yield _start
    for b in bridges:
        b.stop()


def hexkey(key: bytes) -> str:
    return "hex:" + key.hex()


def retamper(frame: bytes, at: int) -> bytes:
    """The frame with payload byte ``at`` flipped and its CRC recomputed, so only the signature can tell."""
    b = bytearray(frame)
    b[HEADER_LEN_V2 + at] ^= 0x55
    end = HEADER_LEN_V2 + b[1]
    msgid = b[7] | (b[8] << 8) | (b[9] << 16)
    crc = mavlink2.x25crc(bytes(b[1:end]))
    crc.accumulate(bytes([mavlink2.mavlink_map[msgid].crc_extra]))
    b[end : end + 2] = struct.pack("<H", crc.crc)
    return bytes(b)


# --- keys ----------------------------------------------------------------------------------------
def test_passphrase_gives_mavproxys_key() -> None:
    """The key of ``signing setup <passphrase>`` in MAVProxy (its own function, installed here)."""
    from MAVProxy.modules.mavproxy_signing import SigningModule

    for phrase in ("correct horse", "x", "a much longer passphrase with spaces 123"):
        assert passphrase_key(phrase) == SigningModule.passphrase_to_key(None, phrase)  # type: ignore[arg-type]
        assert parse_key(f"passphrase:{phrase}") == passphrase_key(phrase)


def test_hex_and_base64_keys_are_the_bytes() -> None:
    assert parse_key(hexkey(KEY_OTHER)) == KEY_OTHER
    assert parse_key("base64:" + base64.b64encode(KEY_OTHER).decode()) == KEY_OTHER


def test_keys_are_not_in_the_settings_repr() -> None:
    """A logged BridgeSettings (or SigningSettings) shows the mode, never a key's bytes."""
    signing = SigningSettings.from_text({"7": hexkey(KEY_OTHER), "*": hexkey(KEY_OTHER)}, SigningMode.REQUIRE)
    text = repr(BridgeSettings(listen=[], signing=signing))
    assert "require" in text.lower()
    assert repr(KEY_OTHER) not in text and KEY_OTHER.hex() not in text


# --- verify mode -----------------------------------------------------------------------------------
def test_correctly_signed_frames_are_applied(start: Callable[..., Link]) -> None:
    link = start({"7": "passphrase:seven's secret"}, "verify")
    v = Sender(7, KEY_7)
    link.send(v, v.fix(), *(v.position(100.0 + k) for k in range(5)))
    info = link.vehicle(7)
    assert info is not None and info.messages == 6
    assert info.position_enu_m is not None
    assert link.counts()["verified"] == 6
    assert sum(n for k, n in link.counts().items() if k.startswith("dropped")) == 0
    v.close()


def test_forged_signature_is_dropped(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "verify")
    forger = Sender(7, KEY_OTHER)
    link.send(forger, forger.position(100.0), forger.position(101.0))
    assert link.vehicle(7) is None
    assert link.counts()["dropped_bad_signature"] == 2 and link.counts()["verified"] == 0
    assert link.bridge.stats()["apply"]["applied"] == 0
    forger.close()


def test_tampered_payload_is_dropped(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "verify")
    v = Sender(7, KEY_7)
    fix = v.fix()  # packed first: signing time stamps must increase
    good = v.position(100.0)
    bad = retamper(v.position(200.0), at=12)  # inside alt: a CRC-valid frame the decoder accepts
    link.send(v, fix, good, bad)
    assert link.bridge.decoder_counters()["frames_ok"] == 3  # all passed the CRC
    assert link.messages(7) == 2
    assert (link.counts()["verified"], link.counts()["dropped_bad_signature"]) == (2, 1)
    info = link.vehicle(7)
    assert info is not None and info.position_enu_m is not None and abs(info.position_enu_m[2]) < 1.0  # 100 m is the origin's height: 200 m never applied
    v.close()


def test_replayed_frame_is_dropped(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "verify")
    v = Sender(7, KEY_7)
    first, second = v.position(100.0), v.position(101.0)
    link.send(v, first, second, first, second)
    attacker = Sender(7)  # the same frames from another address are replays too
    link.send(attacker, first, second)
    assert link.messages(7) == 2
    assert link.counts()["dropped_replay"] == 4 and link.counts()["verified"] == 2
    link.send(v, v.position(102.0))  # the vehicle's next frame still goes through
    assert link.messages(7) == 3
    v.close()
    attacker.close()


def test_new_stream_more_than_a_minute_in_the_past_is_dropped(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "verify")
    old = Sender(7, KEY_7, timestamp=wall_timestamp() - 2 * ONE_MINUTE)  # a recording from two minutes ago
    link.send(old, old.position(100.0))
    assert link.vehicle(7) is None and link.counts()["dropped_replay"] == 1
    recent = Sender(7, KEY_7, link_id=1, timestamp=wall_timestamp() - ONE_MINUTE // 2)
    link.send(recent, recent.position(100.0))
    assert link.messages(7) == 1 and link.counts()["verified"] == 1
    old.close()
    recent.close()


def test_forged_frame_with_a_future_timestamp_does_not_lock_the_vehicle_out(start: Callable[..., Link]) -> None:
    """pymavlink alone records a frame's timestamp before comparing its signature: one forged frame
    stamped far ahead would make every genuine frame of the stream an 'old timestamp'."""
    link = start({"7": hexkey(KEY_7)}, "verify")
    v = Sender(7, KEY_7)
    link.send(v, v.position(100.0))
    forger = Sender(7, KEY_OTHER, link_id=0, timestamp=(1 << 48) - 10)  # same stream (link 0, 7, 1)
    link.send(forger, forger.position(500.0))
    link.send(v, v.position(101.0), v.position(102.0))
    assert link.messages(7) == 3
    assert link.counts()["dropped_bad_signature"] == 1 and link.counts()["dropped_replay"] == 0
    v.close()
    forger.close()


def test_unsigned_frames_are_accepted_in_verify_mode(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "verify")
    plain = Sender(7)
    link.send(plain, plain.position(100.0), plain.position(101.0))
    assert link.messages(7) == 2 and link.counts()["dropped_unsigned"] == 0
    plain.close()


# --- require mode --------------------------------------------------------------------------------
def test_require_drops_unsigned_from_systems_with_keys_only(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "require")
    plain7, plain8, signed7 = Sender(7), Sender(8), Sender(7, KEY_7)
    link.send(plain7, plain7.position(100.0), plain7.position(101.0))
    assert link.vehicle(7) is None and link.counts()["dropped_unsigned"] == 2
    link.send(plain8, plain8.position(100.0), plain8.position(101.0))  # no key for 8: unaffected
    assert link.messages(8) == 2
    link.send(signed7, signed7.position(100.0))
    assert link.messages(7) == 1 and link.counts()["verified"] == 1
    for s in (plain7, plain8, signed7):
        s.close()


def test_require_with_any_key_drops_every_unsigned_frame(start: Callable[..., Link]) -> None:
    link = start({"*": hexkey(KEY_OTHER)}, "require")
    plain, signed, wrong = Sender(30), Sender(31, KEY_OTHER), Sender(32, KEY_7)
    link.send(plain, plain.position(1.0))
    link.send(signed, signed.position(1.0))
    link.send(wrong, wrong.position(1.0))
    assert [v.sysid for v in link.bridge.vehicles()] == [31]
    c = link.counts()
    assert (c["dropped_unsigned"], c["verified"], c["dropped_bad_signature"]) == (1, 1, 1)
    for s in (plain, signed, wrong):
        s.close()


def test_signed_frames_of_systems_without_a_key_are_applied_and_counted(start: Callable[..., Link]) -> None:
    link = start({"7": hexkey(KEY_7)}, "require")
    other = Sender(9, KEY_OTHER)  # signs with a key the bridge was not given
    link.send(other, other.position(1.0), other.position(2.0))
    assert link.messages(9) == 2
    assert link.counts()["unverified_no_key"] == 2 and link.counts()["dropped_bad_signature"] == 0
    other.close()


def test_key_per_listen_address(start: Callable[..., Link]) -> None:
    """A key for one listen address guards what arrives there, whoever sent to the other one first."""
    link = start({"udpin:127.0.0.2:0": hexkey(KEY_OTHER)}, "require", listen=[("127.0.0.1", 0), ("127.0.0.2", 0)])
    plain = Sender(40)
    link.send(plain, plain.position(1.0), listener=0)  # unguarded address: applied
    assert link.messages(40) == 1
    link.send(plain, plain.position(2.0), listener=1)  # guarded one, unsigned: dropped
    assert link.messages(40) == 1 and link.counts()["dropped_unsigned"] == 1
    signed = Sender(41, KEY_OTHER)
    link.send(signed, signed.position(1.0), listener=1)
    assert link.messages(41) == 1 and link.counts()["verified"] == 1
    plain.close()
    signed.close()


def test_signing_off_accepts_forged_frames_as_before(start: Callable[..., Link]) -> None:
    """The control: with the mode off the same forged frames are applied (what the bridge did before)."""
    link = start({"7": hexkey(KEY_7)}, "off")
    forger = Sender(7, KEY_OTHER)
    link.send(forger, forger.position(100.0))
    assert link.messages(7) == 1 and link.counts()["dropped_bad_signature"] == 0
    forger.close()


# --- settings --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("keys", "mode", "needle"),
    [
        ({"7": "hex:abcd"}, "verify", r"keys\[7\]: hex: the key must be 32 bytes, got 2"),
        ({"7": "hex:zz"}, "verify", r"keys\[7\]: hex: not valid hex"),
        ({"7": "base64:!!!"}, "verify", r"keys\[7\]: base64: not valid base64"),
        ({"7": "secret"}, "verify", r"keys\[7\]: a signing key must be hex:"),
        ({"7": "passphrase:"}, "verify", r"keys\[7\]: passphrase: must not be empty"),
        ({"300": hexkey(KEY_7)}, "verify", r"keys\[300\]: system id must be in 1\.\.255"),
        ({"seven": hexkey(KEY_7)}, "verify", r"keys\[seven\]: 'seven': a key is for a system id"),
        ({"udpin:1.2.3.4": hexkey(KEY_7)}, "verify", r"keys\[udpin:1\.2\.3\.4\]: listen address must look like"),
        ({}, "require", r"signing mode require needs at least one key"),
        ({"7": hexkey(KEY_7)}, "strict", r"signing mode must be one of off, verify, require"),
    ],
)
def test_bad_signing_settings_name_the_entry(keys: dict[str, str], mode: str, needle: str) -> None:
    with pytest.raises(BridgeError, match=needle):
        SigningSettings.from_text(keys, mode)


def test_listen_address_key_must_be_a_listen_address() -> None:
    signing = SigningSettings.from_text({"udpin:127.0.0.1:14551": hexkey(KEY_7)}, "verify")
    with pytest.raises(BridgeError, match=r"udpin:127\.0\.0\.1:14551: not one of the listen addresses"):
        BridgeSettings(listen=[("127.0.0.1", 14550)], signing=signing)


def _settings_error(**kwargs: object) -> str:
    with pytest.raises(ValidationError) as info:
        ServiceSettings(auth=False, **kwargs)  # type: ignore[arg-type]
    return str(info.value)


def test_service_settings_validate_signing_at_start_up(monkeypatch: pytest.MonkeyPatch) -> None:
    secret = KEY_7.hex()
    text = _settings_error(mavlink_signing_mode="verify", mavlink_signing_keys={"7": f"hex:{secret}", "8": "hex:00"})
    assert "mavlink_signing_keys" in text and "keys[8]: hex: the key must be 32 bytes, got 1" in text
    assert secret not in text  # the good key is not echoed in the error
    text = _settings_error(mavlink_signing_mode="require")
    assert "mavlink_signing_mode" in text and "signing mode require needs at least one key" in text
    assert "mavlink_signing_mode" in _settings_error(mavlink_signing_mode="sometimes")
    text = _settings_error(mavlink=["udpin:127.0.0.1:14550"], mavlink_signing_keys={"udpin:127.0.0.1:14999": f"hex:{secret}"})
    assert "udpin:127.0.0.1:14999: not one of the listen addresses" in text
    monkeypatch.setenv("TRAJCAST_MAVLINK_SIGNING_MODE", "require")
    monkeypatch.setenv("TRAJCAST_MAVLINK_SIGNING_KEYS", '{"*": "passphrase:fleet"}')
    s = ServiceSettings(auth=False)
    assert s.mavlink_signing_mode is SigningMode.REQUIRE and s.bridge_settings().signing.any_system == passphrase_key("fleet")
    assert "fleet" not in repr(s)


# --- the service -----------------------------------------------------------------------------------
def test_service_wires_signing_into_its_bridge_and_metrics(serve: Callable[..., Running]) -> None:
    """TRAJCAST_MAVLINK_SIGNING_* through ServiceSettings and bridge_settings to the bridge; the
    outcomes on /metrics."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], mavlink_signing_mode="require", mavlink_signing_keys={"7": "passphrase:seven's secret"})
    signed, forger, plain = Sender(7, KEY_7), Sender(7, KEY_OTHER), Sender(7)
    for sender in (forger, plain, signed):
        sender.sock.sendto(sender.position(100.0), ("127.0.0.1", port))

    def metric(outcome: str) -> float:
        text = httpx.get(f"{s.base}/metrics").text
        line = next((x for x in text.splitlines() if x.startswith(f'trajcast_mavlink_signing_total{{outcome="{outcome}"}}')), None)
        return float(line.split()[-1]) if line else -1.0

    wait_until(lambda: metric("verified") == 1.0, "the signed frame on /metrics")
    assert (metric("dropped_bad_signature"), metric("dropped_unsigned"), metric("dropped_replay")) == (1.0, 1.0, 0.0)
    vehicles = httpx.get(f"{s.base}/v1/vehicles", headers=s.headers(READ_KEY)).json()["vehicles"]
    assert [v["sysid"] for v in vehicles] == [7]  # the signed sender only (each sender is its own address)
    for sender in (signed, forger, plain):
        sender.close()
