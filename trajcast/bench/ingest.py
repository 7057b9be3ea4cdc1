"""``trajcast bench ingest``: sustained MAVLink ingest on loopback, the bridge against plain pymavlink.

Traffic: one second of real fleet telemetry (``sim.fleet.link``: PX4 Onboard rates, one datagram
per vehicle per 0.01 s period) is captured once, then replayed in a loop by sender processes, each
vehicle from its own UDP socket, at real-time pace. Sizes are given in vehicles (1,000 vehicles is
about 207,500 msg/s). For each size the same senders feed, in turn:

- the bridge (:class:`service.bridge.bridge.Bridge`: batched receive, compiled decoder and apply);
- plain pymavlink: ``recvfrom`` then ``MAVLink.parse_buffer`` per datagram (one parser per source),
  and the newest message of each type kept per vehicle.

Loss is 1 - (frames parsed / frames sent); the kernel's UDP receive-buffer drops
(``/proc/net/snmp`` RcvbufErrors) are reported beside it. CPU is per process over the run.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.bridge.decode import META_DATAGRAM, FrameDecoder
from trajcast.bench.common import print_table
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

log = logging.getLogger(__name__)

CAPTURE_VEHICLES = 250  # distinct vehicles in the capture at most (sysids 1..250); copies are re-sent from other sockets
PERIODS = 100  # one second at 0.01 s
SENDERS = 2
DRAIN_S = 1.0
SETTLE_S = 0.5


@dataclass
class Capture:
    """One second of fleet traffic: per period, (vehicle index, datagram, frames in it)."""

    periods: list[list[tuple[int, bytes, int]]]
    frames_per_s: float  # of all n_vehicles
    n_vehicles: int


def capture_traffic(n_vehicles: int = CAPTURE_VEHICLES) -> Capture:
    from sim.fleet.link import FleetLink
    from sim.fleet.scenario import load_scenario
    from sim.fleet.stack import Fleet

    scenario = load_scenario("smooth-turn", n_vehicles, DEFAULT_VEHICLE_TYPE)
    fleet = Fleet(scenario.vehicles, scenario.wind)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    link = FleetLink(fleet, [rx.getsockname()] * n_vehicles, bind_host="127.0.0.1")
    index = {s.getsockname(): k for k, s in enumerate(link.socks)}
    decoder = FrameDecoder()
    try:
        while fleet.t_s < 25.0:  # airborne, streams in phase
            fleet.step()
            link.send_due()
            drain(rx)
        periods: list[list[tuple[int, bytes, int]]] = []
        for _ in range(PERIODS):
            fleet.step()
            link.send_due()
            got = drain(rx)
            batch = decoder.decode_datagrams([d for d, _ in got])
            frames = np.bincount(batch.meta[:, META_DATAGRAM], minlength=len(got)) if got else np.zeros(0, int)
            frames = frames + _undecoded_frames(got, batch.meta[:, META_DATAGRAM])
            periods.append([(index[a], d, int(frames[j])) for j, (d, a) in enumerate(got)])
    finally:
        link.close()
        rx.close()
    total = sum(f for p in periods for _, _, f in p)
    return Capture(periods, float(total), n_vehicles)


def _undecoded_frames(got: list[tuple[bytes, Any]], decoded_datagram: np.ndarray) -> np.ndarray:
    """Frames of messages the decoder skips (GPS_RAW_INT): count them with pymavlink."""
    out = np.zeros(len(got), dtype=int)
    parser = mavlink.MAVLink(None)
    for j, (d, _) in enumerate(got):
        n_all = len(parser.parse_buffer(d) or [])
        out[j] = n_all - int(np.sum(decoded_datagram == j))
    return out


def drain(sock: socket.socket) -> list[tuple[bytes, Any]]:
    out = []
    while True:
        try:
            out.append(sock.recvfrom(65535))
        except BlockingIOError:
            return out


def _sender(capture: Capture, n_vehicles: int, first: int, target: tuple[str, int], duration_s: float, start_at: float, result: Any) -> None:
    """Replay the capture for vehicles first..first+n_vehicles-1 (copies of the captured ones)."""
    socks = []
    for _ in range(n_vehicles):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    # per period: (socket, datagram, frames) for this sender's vehicles
    plan = []
    for period in capture.periods:
        rows = []
        for k in range(n_vehicles):
            v = (first + k) % capture.n_vehicles
            rows.extend((socks[k], d, f) for (vi, d, f) in period if vi == v)
        plan.append(rows)
    while time.time() < start_at:
        time.sleep(0.001)
    cpu0 = time.process_time()
    t0 = time.monotonic()
    sent_frames = sent_dgrams = errors = late = 0
    k = 0
    while True:
        due = t0 + k * 0.01
        now = time.monotonic()
        if now - t0 >= duration_s:
            break
        if now < due:
            time.sleep(due - now)
        elif now - due > 0.01:
            late += 1
        for sock, data, frames in plan[k % PERIODS]:
            try:
                sock.sendto(data, target)
                sent_frames += frames
                sent_dgrams += 1
            except OSError:
                errors += 1
        k += 1
    wall = time.monotonic() - t0
    result.put({"frames": sent_frames, "datagrams": sent_dgrams, "errors": errors, "late": late, "cpu_s": time.process_time() - cpu0, "wall_s": wall})
    for s in socks:
        s.close()


def _rcvbuf_errors() -> int:
    try:
        lines = Path("/proc/net/snmp").read_text().splitlines()
    except OSError:
        return -1
    udp = [line.split() for line in lines if line.startswith("Udp:")]
    if len(udp) < 2 or "RcvbufErrors" not in udp[0]:
        return -1
    return int(udp[1][udp[0].index("RcvbufErrors")])


def _run_senders(capture: Capture, n_vehicles: int, target: tuple[str, int], duration_s: float) -> list[dict[str, Any]]:
    ctx = mp.get_context("fork")
    result = ctx.Queue()
    per = [n_vehicles // SENDERS + (1 if k < n_vehicles % SENDERS else 0) for k in range(SENDERS)]
    start_at = time.time() + SETTLE_S + 0.5
    procs = []
    first = 0
    for n in per:
        if n == 0:
            continue
        p = ctx.Process(target=_sender, args=(capture, n, first, target, duration_s, start_at, result), daemon=True)
        p.start()
        procs.append(p)
        first += n
    reports = [result.get(timeout=duration_s + 60) for _ in procs]
    for p in procs:
        p.join(timeout=10)
    return reports


class _PlainReceiver:
    """Plain pymavlink: one parser per source address, the newest message of each type per vehicle."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.parsers: dict[Any, mavlink.MAVLink] = {}
        self.latest: dict[tuple[Any, int, int, str], Any] = {}
        self.frames = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            parser = self.parsers.get(addr)
            if parser is None:
                parser = self.parsers[addr] = mavlink.MAVLink(None)
                parser.robust_parsing = True
            for msg in parser.parse_buffer(data) or []:
                self.frames += 1
                self.latest[(addr, msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())] = msg

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.sock.close()


def bench_ingest(sizes: list[int], seconds: float, receivers: int = 4) -> list[dict[str, Any]]:
    logging.getLogger("service.bridge").setLevel(logging.ERROR)  # copies of a sysid from many sockets are "conflicts"
    capture = capture_traffic(min(CAPTURE_VEHICLES, max(sizes)))  # small runs need no 250-vehicle capture
    per_vehicle = capture.frames_per_s / capture.n_vehicles
    rows = []
    for n in sizes:
        for impl in ("bridge", "pymavlink"):
            kernel0 = _rcvbuf_errors()
            cpu0 = time.process_time()
            t0 = time.monotonic()
            if impl == "bridge":
                bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)], drop_after_s=600.0, receivers=receivers))
                bridge.start()  # compiles (or loads) the kernels first
                frames0, applied0, tracked0 = 0, 0, 0
                target = bridge.listen_addresses[0]
                reports = _run_senders(capture, n, target, seconds)
                time.sleep(DRAIN_S)
                received = bridge.decoder_counters()["frames_ok"] - frames0
                applied = int(bridge.store.counters[0]) - applied0
                vehicles = len(bridge.vehicles()) - tracked0  # minus the warm-up ones
                bridge.stop()
            else:
                plain = _PlainReceiver()
                plain.thread.start()
                target = plain.sock.getsockname()
                reports = _run_senders(capture, n, target, seconds)
                time.sleep(DRAIN_S)
                received = plain.frames
                applied = plain.frames
                vehicles = len({(a, s, c) for (a, s, c, _) in plain.latest})
                plain.close()
            wall = time.monotonic() - t0
            cpu = time.process_time() - cpu0
            sent = sum(r["frames"] for r in reports)
            send_wall = max(r["wall_s"] for r in reports)
            rows.append(
                {
                    "implementation": impl,
                    "vehicles": n,
                    "offered_msg_per_s": n * per_vehicle,
                    "sent_msg_per_s": sent / send_wall,
                    "received_msg_per_s": received / send_wall,
                    "applied": applied,  # applied to the tracks (the bridge decodes the messages it uses; GPS_RAW_INT etc. are only checked)
                    "applied_msg_per_s": applied / send_wall,
                    "loss_pct": 100.0 * (1.0 - received / sent) if sent else 0.0,
                    "kernel_drops": _rcvbuf_errors() - kernel0 if kernel0 >= 0 else -1,
                    "vehicles_tracked": vehicles,
                    "receiver_cpu_pct": 100.0 * cpu / wall,
                    "sender_cpu_pct": 100.0 * sum(r["cpu_s"] for r in reports) / send_wall,
                    "sender_late_periods": sum(r["late"] for r in reports),
                    "datagrams_per_s": sum(r["datagrams"] for r in reports) / send_wall,
                }
            )
            log.info("ingest %s %d vehicles: %s", impl, n, rows[-1])
    return rows


COLUMNS = (  # header, format spec, row key
    ("implementation", "<", "implementation"),
    ("vehicles", ">", "vehicles"),
    ("offered msg/s", ">,.0f", "offered_msg_per_s"),
    ("sent msg/s", ">,.0f", "sent_msg_per_s"),
    ("received msg/s", ">,.0f", "received_msg_per_s"),
    ("applied msg/s", ">,.0f", "applied_msg_per_s"),
    ("loss %", ">.2f", "loss_pct"),
    ("kernel drops", ">", "kernel_drops"),
    ("tracked", ">", "vehicles_tracked"),
    ("rx CPU %", ">.0f", "receiver_cpu_pct"),
    ("tx CPU %", ">.0f", "sender_cpu_pct"),
    ("datagrams/s", ">,.0f", "datagrams_per_s"),
)


def print_rows(rows: list[dict[str, Any]]) -> None:
    """The table of :func:`bench_ingest` (CLI output)."""
    print_table([c[0] for c in COLUMNS], [[r[c[2]] for c in COLUMNS] for r in rows], [c[1] for c in COLUMNS])
