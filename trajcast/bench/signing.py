"""The cost of MAVLink 2 signing in the bridge: decode + :class:`SignatureScreen` per message.

The same PX4-like capture as :mod:`trajcast.bench.decode` (50 vehicles), decoded in batches
of 256 datagrams, four ways: no screen (signing off), the screen in verify mode on unsigned traffic
(the fast path: one array reduction per batch), require mode on unsigned traffic from systems with
keys (every message dropped by array operations), and every frame signed by pymavlink with the key
the screen holds (each one checked in Python by pymavlink's ``check_signature``).
"""

from __future__ import annotations

import logging

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from service.bridge.decode import FrameDecoder, pack_datagrams
from service.bridge.signing import SignatureScreen, SigningMode, SigningSettings, passphrase_key, wall_timestamp
from trajcast.bench.common import best_of
from trajcast.bench.decode import realistic_capture

logger = logging.getLogger(__name__)
BATCH_DATAGRAMS = 256
REPEATS = 3
KEY = passphrase_key("bench")


def _signed(datagrams: list[bytes]) -> list[bytes]:
    """The capture re-packed signed: each frame decoded by pymavlink and packed again by a signing sender."""
    parsers: dict[int, mavlink2.MAVLink] = {}
    senders: dict[int, mavlink2.MAVLink] = {}
    out = []
    for d in datagrams:
        sysid = d[5]
        parser = parsers.setdefault(sysid, mavlink2.MAVLink(None))
        sender = senders.get(sysid)
        if sender is None:
            sender = senders[sysid] = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
            sender.signing.secret_key, sender.signing.sign_outgoing, sender.signing.timestamp = KEY, True, wall_timestamp()
        out.append(b"".join(bytes(m.pack(sender)) for m in parser.parse_buffer(d) or ()))
    return out


def bench_signing(n_messages: int = 100_000) -> list[dict[str, object]]:
    """msg/s and microseconds per message of decode + screen, per case."""
    datagrams, sources = realistic_capture(n_messages)
    signed = _signed(datagrams)
    rows: list[dict[str, object]] = []
    cases = (
        ("signing off", datagrams, None),
        ("verify, unsigned traffic", datagrams, SigningMode.VERIFY),
        ("require, unsigned from keyed systems (dropped)", datagrams, SigningMode.REQUIRE),
        ("verify, every frame signed", signed, SigningMode.VERIFY),
    )
    for case, dgrams, mode in cases:
        buf, offsets, sizes = pack_datagrams(dgrams)
        src = np.asarray(sources, np.int32)
        FrameDecoder().decode(buf, offsets, sizes, src)  # compile / warm up
        kept = [0]

        def run(buf=buf, offsets=offsets, sizes=sizes, src=src, mode=mode, kept=kept) -> None:
            dec = FrameDecoder()
            screen = SignatureScreen(SigningSettings(mode, any_system=KEY), [("0.0.0.0", 0)]) if mode is not None else None  # fresh replay state
            kept[0] = 0
            for s in range(0, len(offsets), BATCH_DATAGRAMS):
                sl = slice(s, s + BATCH_DATAGRAMS)
                batch = dec.decode(buf, offsets[sl], sizes[sl], src[sl])
                if screen is not None:
                    batch = screen.screen(buf, batch, 0)
                kept[0] += batch.n

        seconds = best_of(run, REPEATS)
        n = int(FrameDecoder().decode(buf, offsets, sizes, src).n)
        rows.append({"case": case, "messages": n, "applied": kept[0], "seconds": seconds, "msg_per_s": n / seconds, "us_per_msg": 1e6 * seconds / n})
        logger.info("%s: %.0f msg/s", case, n / seconds)
    return rows


if __name__ == "__main__":
    import json

    for r in bench_signing():
        print(json.dumps(r))
