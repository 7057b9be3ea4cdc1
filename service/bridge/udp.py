"""The bridge's UDP side: the sockets of its listen addresses and the threads that read them.

Each listen address gets ``receivers`` sockets on one port (SO_REUSEPORT: the kernel spreads
senders over them by address, so each adds a receive buffer to absorb bursts, and their threads
decode in parallel). A thread reads its socket in batches, non-blocking ``recvfrom_into`` into one
buffer until the socket is empty, and hands each batch to the bridge with the source index of
every datagram. Requests to vehicles go out from the socket a vehicle is heard
on (:meth:`UdpListeners.send`).
"""

from __future__ import annotations

import logging
import select
import socket
import threading
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from trajcast.errors import BridgeError

log = logging.getLogger(__name__)

BATCH_BYTES = 4 << 20  # one receive batch at most: 4 MiB
BATCH_DATAGRAMS = 8192
MAX_DATAGRAM = 65535


# What a reader thread hands over: a batch (socket index, buffer, offsets, sizes, source indexes;
# datagram k is buf[offsets[k] : offsets[k] + sizes[k]]), a new source address (-> its index, or -1:
# its datagram is dropped), a receive error.
OnBatch = Callable[[int, NDArray[np.uint8], NDArray[np.int64], NDArray[np.int64], NDArray[np.int32]], None]
NewSource = Callable[[tuple[str, int], int], int]
OnError = Callable[[int, OSError], None]


class UdpListeners:
    """The sockets (:meth:`open`, :meth:`close`) and their reader threads (:meth:`start`)."""

    def __init__(self, listen: Sequence[tuple[str, int]], receivers: int, rcvbuf_bytes: int) -> None:
        self._listen = list(listen)
        self._receivers = receivers
        self._rcvbuf_bytes = rcvbuf_bytes
        self._socks: list[socket.socket] = []
        self._listener_of: list[int] = []  # socket index -> listen address index

    @property
    def sockets(self) -> int:
        return len(self._socks)

    def listener_of(self, sock_index: int) -> int:
        """The index of the listen address socket sock_index serves."""
        return self._listener_of[sock_index]

    @property
    def addresses(self) -> list[tuple[str, int]]:
        """One (host, port) per listen address (its receivers share the port)."""
        seen: dict[int, tuple[str, int]] = {}
        for sock, k in zip(self._socks, self._listener_of, strict=True):
            seen.setdefault(k, sock.getsockname())
        return [seen[k] for k in sorted(seen)]

    def open(self) -> None:
        """Bind every socket; BridgeError naming the address if one cannot (the others stay open: close them)."""
        for k, (host, port) in enumerate(self._listen):
            bound = port
            for _ in range(self._receivers):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    if self._receivers > 1:
                        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                    _set_rcvbuf(sock, self._rcvbuf_bytes)
                    sock.bind((host, bound))
                except OSError as err:
                    sock.close()
                    raise BridgeError(f"cannot listen on udpin:{host}:{port}: {err}") from err
                bound = sock.getsockname()[1]  # port 0: the others join the port the first one got
                sock.setblocking(False)
                self._socks.append(sock)
                self._listener_of.append(k)

    def start(
        self, known: Mapping[tuple[str, int], int], new_source: NewSource, on_batch: OnBatch, on_error: OnError, stop: threading.Event
    ) -> list[threading.Thread]:
        """One reader thread per socket, until ``stop`` is set; ``known`` maps source addresses to
        their indexes (read without a lock; new_source gives the others)."""
        threads = []
        for k, sock in enumerate(self._socks):
            args = (k, sock, known, new_source, on_batch, on_error, stop)
            t = threading.Thread(target=_receive_loop, args=args, name=f"mavlink-rx-{k}", daemon=True)
            t.start()
            threads.append(t)
        return threads

    def send(self, sock_index: int, data: bytes, addr: tuple[str, int]) -> None:
        """Send a datagram from socket sock_index (OSError if it cannot)."""
        self._socks[sock_index].sendto(data, addr)

    def close(self) -> None:
        for s in self._socks:
            s.close()
        self._socks.clear()
        self._listener_of.clear()


def _receive_loop(
    sock_index: int,
    sock: socket.socket,
    known: Mapping[tuple[str, int], int],
    new_source: NewSource,
    on_batch: OnBatch,
    on_error: OnError,
    stop: threading.Event,
) -> None:
    buf = bytearray(BATCH_BYTES)
    mv = memoryview(buf)
    arr = np.frombuffer(buf, dtype=np.uint8)
    offsets = np.zeros(BATCH_DATAGRAMS, dtype=np.int64)
    sizes = np.zeros(BATCH_DATAGRAMS, dtype=np.int64)
    sources = np.zeros(BATCH_DATAGRAMS, dtype=np.int32)
    limit = BATCH_BYTES - MAX_DATAGRAM
    while not stop.is_set():
        try:
            ready, _, _ = select.select([sock], [], [], 0.2)
        except (OSError, ValueError):  # closed under us during stop
            return
        if not ready:
            continue
        n = off = 0
        while n < BATCH_DATAGRAMS and off <= limit:
            try:
                nbytes, addr = sock.recvfrom_into(mv[off:], MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as err:
                on_error(sock_index, err)
                break
            src = known.get(addr)
            if src is None:
                src = new_source(addr, sock_index)
                if src < 0:  # dropped (counted by new_source)
                    continue
            offsets[n], sizes[n], sources[n] = off, nbytes, src
            off += nbytes
            n += 1
        if n:
            on_batch(sock_index, arr, offsets[:n], sizes[:n], sources[:n])


def _set_rcvbuf(sock: socket.socket, size: int) -> None:
    """Ask for a big receive buffer; as root SO_RCVBUFFORCE passes net.core.rmem_max."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, size)
            return
        except PermissionError:
            pass
        except OSError as err:
            log.debug("SO_RCVBUFFORCE failed: %s", err)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
