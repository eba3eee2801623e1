"""The one transport seam: send and receive MAVLink bytes (docs/design.md §2).

Connection strings follow pymavlink: `udpin:HOST:PORT` (listen; reply to the pinned peer),
`udpout:HOST:PORT` (send there, receive the answers), `tcp:HOST:PORT` (client), a serial
device `/dev/ttyACM0,921600`. `MemoryTransport.pair()` gives two connected ends for tests.
Every implementation is an async context manager; `send` never blocks; `recv` gives the
bytes and the address they came from (None where the link has no addresses).

Peer pinning (`admits`, `pin`): a listening UDP link replies only to the address its owner
pinned after a frame from there proved good (the owner decides what is good: a CRC, the
expected system, a signature); datagrams from other addresses are not admitted while the
pinned peer is alive. The other links have one peer by construction and admit everything.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import AsyncIterator
from typing import Protocol

from companion.errors import TransportError

_QUEUE_MAX = 10_000
Address = tuple[str, int]


class Transport(Protocol):
    stream: bool  # byte stream (partial frames possible) rather than datagrams

    def send(self, data: bytes) -> None: ...

    async def recv(self) -> tuple[bytes, Address | None]: ...

    def admits(self, source: Address | None, t_s: float) -> bool: ...

    def pin(self, source: Address | None, t_s: float) -> None: ...


class QueuedTransport:
    """Received chunks in a bounded queue; overflow drops the oldest and counts it. One
    peer by construction: every source is admitted, pinning is a no-op."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[bytes, Address | None]] = asyncio.Queue(_QUEUE_MAX)
        self.dropped = 0

    def _put(self, data: bytes, source: Address | None = None) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait((data, source))

    async def recv(self) -> tuple[bytes, Address | None]:
        return await self.queue.get()

    def admits(self, source: Address | None, t_s: float) -> bool:
        return True

    def pin(self, source: Address | None, t_s: float) -> None:
        return None


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.owner._put(data, (str(addr[0]), int(addr[1])))


class UdpTransport(QueuedTransport):
    """`listen`: bind `host:port` and reply to the pinned peer; else send to `host:port`.
    A pinned peer is replaced only after `peer_timeout_s` without a `pin` from it."""

    stream = False

    def __init__(self, host: str, port: int, listen: bool, peer_timeout_s: float = 2.0) -> None:
        super().__init__()
        self.listen = listen
        self.addr = (host, port)
        self.peer: Address | None = None if listen else (host, port)
        self.peer_timeout_s = peer_timeout_s
        self._peer_seen_s = -float("inf")
        self._tr: asyncio.DatagramTransport | None = None
        self.sent = 0

    def admits(self, source: Address | None, t_s: float) -> bool:
        if not self.listen or self.peer is None or source == self.peer:
            return True
        return t_s - self._peer_seen_s > self.peer_timeout_s  # the pinned peer went silent

    def pin(self, source: Address | None, t_s: float) -> None:
        if self.listen and source is not None:
            self.peer = source
            self._peer_seen_s = t_s

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        kw = {"local_addr": self.addr} if self.listen else {"remote_addr": self.addr}
        try:
            self._tr, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), **kw)  # type: ignore[arg-type]
        except OSError as exc:
            raise TransportError(
                f"cannot open UDP {self.addr[0]}:{self.addr[1]}: {exc.strerror}"
            ) from exc

    def send(self, data: bytes) -> None:
        if self._tr is None or self.peer is None:
            return  # nobody to talk to yet (udpin before the first datagram)
        if self.listen:
            self._tr.sendto(data, self.peer)
        else:
            self._tr.sendto(data)
        self.sent += 1

    def close(self) -> None:
        if self._tr is not None:
            self._tr.close()


class TcpTransport(QueuedTransport):
    stream = True

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.addr = (host, port)
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    async def open(self) -> None:
        try:
            reader, self._writer = await asyncio.open_connection(*self.addr)
        except OSError as exc:
            raise TransportError(
                f"cannot connect TCP {self.addr[0]}:{self.addr[1]}: {exc.strerror}"
            ) from exc
        self._task = asyncio.create_task(self._pump(reader), name="tcp-reader")

    async def _pump(self, reader: asyncio.StreamReader) -> None:
        while data := await reader.read(4096):
            self._put(data)

    def send(self, data: bytes) -> None:
        if self._writer is not None and not self._writer.is_closing():
            self._writer.write(data)

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._writer is not None:
            self._writer.close()


class SerialTransport(QueuedTransport):
    """pyserial in a reader thread (serial I/O has no asyncio API in the standard library)."""

    stream = True

    def __init__(self, device: str, baud: int) -> None:
        super().__init__()
        self.device, self.baud = device, baud
        self._port: object | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    async def open(self) -> None:
        import serial  # type: ignore[import-untyped]

        try:
            port = serial.Serial(self.device, self.baud, timeout=0.1)
        except (OSError, serial.SerialException) as exc:
            raise TransportError(f"cannot open serial {self.device}: {exc}") from exc
        self._port = port
        loop = asyncio.get_running_loop()

        def pump() -> None:
            while not self._stop.is_set():
                data = port.read(4096)
                if data:
                    loop.call_soon_threadsafe(self._put, bytes(data))

        self._thread = threading.Thread(target=pump, name="serial-reader", daemon=True)
        self._thread.start()

    def send(self, data: bytes) -> None:
        if self._port is not None:
            self._port.write(data)  # type: ignore[attr-defined]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._port is not None:
            self._port.close()  # type: ignore[attr-defined]


class MemoryTransport(QueuedTransport):
    """One end of an in-memory pair (tests)."""

    stream = False

    def __init__(self) -> None:
        super().__init__()
        self.other: MemoryTransport | None = None

    @staticmethod
    def pair() -> tuple[MemoryTransport, MemoryTransport]:
        a, b = MemoryTransport(), MemoryTransport()
        a.other, b.other = b, a
        return a, b

    def send(self, data: bytes) -> None:
        if self.other is not None:
            self.other._put(data)


def parse_url(
    url: str, peer_timeout_s: float = 2.0
) -> UdpTransport | TcpTransport | SerialTransport:
    """Transport for a pymavlink-style connection string (not yet opened)."""
    kind, _, rest = url.partition(":")
    if kind in ("udpin", "udpout", "udp", "tcp"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise TransportError(f"connection string {url!r}: expected {kind}:HOST:PORT")
        if kind == "tcp":
            return TcpTransport(host, int(port))
        return UdpTransport(host, int(port), kind in ("udpin", "udp"), peer_timeout_s)
    if url.startswith("/dev/") or url.upper().startswith("COM"):
        device, _, baud = url.partition(",")
        if baud and not baud.isdigit():
            raise TransportError(f"connection string {url!r}: baud rate must be an integer")
        return SerialTransport(device, int(baud or 57600))
    raise TransportError(f"connection string {url!r}: use udpin:, udpout:, tcp: or a serial device")


@contextlib.asynccontextmanager
async def open_transport(
    url: str, peer_timeout_s: float = 2.0
) -> AsyncIterator[UdpTransport | TcpTransport | SerialTransport]:
    tr = parse_url(url, peer_timeout_s)
    await tr.open()
    try:
        yield tr
    finally:
        tr.close()
