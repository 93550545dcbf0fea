"""The companion's link to its autopilot, named the way MAVProxy, mavlink-router and MAVSDK
name one (`--autopilot URL`):

    serial:DEVICE[:BAUD]   a UART (/dev/ttyAMA0, /dev/ttyUSB0), BAUD default 57600
    tcp:HOST:PORT          a TCP client (SITL serves 5760, 5762, 5763); reconnects for ever
    tcpin:HOST:PORT        a TCP server on HOST:PORT (as MAVProxy's tcpin): the autopilot,
                           or a router, connects; a new connection replaces the last
    udpin:HOST:PORT        listen on HOST:PORT; send to whoever sent the last datagram
    udpout:HOST:PORT       send to HOST:PORT from the companion's own UDP socket (its port
                           of the port plan) and take what comes back from that address
    udp:HOST:PORT          the same as udpout, as is a bare HOST:PORT

One class per kind behind `AutopilotLink`, registered once in `LINK_KINDS`: the node
only opens, runs, sends frames and is handed bytes. Byte streams (serial, TCP) deliver
chunks that the node's codec splits into frames (`Codec.feed`: a frame split across
reads is joined, noise between frames is counted and skipped); datagram links deliver
whole datagrams (`Codec.decode`). A stream link holds at most `BACKLOG_S` of its line
unsent; a frame that does not fit, or that finds the link down, is dropped whole and
counted (`unsent`), never cut.
"""

from __future__ import annotations

import asyncio
import logging
import random
import socket
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, cast

from fleettrack.ratelog import RateLimitedLog
from fleettrack.runtime import BindError, resolve_udp, udp_socket

log = logging.getLogger(__name__)

DEFAULT_BAUD = 57600
"""ArduPilot's telemetry ports, MAVProxy's and MAVSDK's default; companion UARTs are
usually set faster (SERIALn_BAUD 921): name the rate in the URL."""
MAX_BAUD = 10_000_000
TCP_BYTES_S = 1_000_000
"""The backlog bound of a TCP link, in bytes per second of it."""
BACKLOG_S = 1.0
"""Most of its line's second a stream link queues before it drops frames."""
CONNECT_TIMEOUT_S = 5.0
RETRY_FIRST_S, RETRY_MAX_S = 0.25, 2.0
"""Reconnect backoff: doubled per failure, capped, jittered; reset once connected."""

Addr = tuple[str, int]


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed --autopilot URL. For serial, `host` is the device and `port` the baud."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host and self.kind != "serial" else self.host
        return f"{self.kind}:{host}:{self.port}"


class LinkHost(Protocol):
    """What a link needs of the node it serves."""

    def on_link_data(self, data: bytes, stream: bool) -> None:
        """Bytes from the autopilot: a chunk of a stream, or one whole datagram."""

    def sendto(self, data: bytes, addr: Addr) -> None:
        """Send from the node's own UDP socket (the udpout link's way out)."""


class AutopilotLink(Protocol):
    url: LinkUrl
    counters: Counter[str]

    async def open(self) -> None:
        """Before the process's tasks run: resolve or bind (BindError, OSError)."""

    async def run(self) -> None:
        """The link's task: keep it up (reconnect) until cancelled; a cancelled link stays
        open (the node lands on exit over it) until `close`."""

    def send(self, frame: bytes) -> None:
        """One whole encoded frame to the autopilot, or dropped and counted."""

    def is_peer(self, addr: Any) -> bool:
        """Whether a datagram on the node's own socket came from the autopilot."""

    def close(self) -> None: ...


# -- the URL forms --------------------------------------------------------------


def _host_port(rest: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError("HOST:PORT with a port 1..65535")
    return host.strip("[]"), int(port)


def _device_baud(rest: str) -> tuple[str, int]:
    device, sep, baud = rest.rpartition(":")
    if not sep or not baud.isdigit():  # no baud given (or a device name with a colon)
        device, baud = rest, str(DEFAULT_BAUD)
    if not device:
        raise ValueError("a device, e.g. serial:/dev/ttyAMA0:921600")
    if not 0 < int(baud) <= MAX_BAUD:
        raise ValueError(f"a baud rate 1..{MAX_BAUD}")
    return device, int(baud)


@dataclass(frozen=True, slots=True)
class LinkKind:
    name: str
    form: str
    parse: Callable[[str], tuple[str, int]]
    make: Callable[[LinkUrl, LinkHost], AutopilotLink]


def parse_link(text: str, what: str = "--autopilot") -> LinkUrl:
    """'serial:/dev/ttyUSB0:57600', 'tcp:HOST:PORT', 'udpin:...', 'udpout:...', 'udp:...' or
    'HOST:PORT' -> LinkUrl; ValueError naming every accepted form otherwise."""
    scheme, sep, rest = text.partition(":")
    kind = LINK_KINDS.get(ALIASES.get(scheme, scheme)) if sep else None
    if kind is None and text.count(":") == 1:  # a bare HOST:PORT
        kind, rest = LINK_KINDS["udpout"], text
    problem = "" if kind is not None else ": unknown link kind"
    if kind is not None:
        try:
            host, port = kind.parse(rest)
            return LinkUrl(kind.name, host, port)
        except ValueError as exc:
            problem = f": {kind.name} needs {exc}"
    forms = ", ".join(k.form for k in LINK_KINDS.values())
    raise ValueError(f"{what} must be one of {forms} (udp: is udpout:), got {text!r}{problem}")


def make_link(url: LinkUrl, host: LinkHost) -> AutopilotLink:
    return LINK_KINDS[url.kind].make(url, host)


async def _forever() -> None:
    await asyncio.get_running_loop().create_future()


# -- datagrams --------------------------------------------------------------------


class UdpOutLink:
    """udpout: the node's own socket, to one address; what comes from it is the autopilot's."""

    def __init__(self, url: LinkUrl, host: LinkHost):
        self.url, self.host = url, host
        self.counters: Counter[str] = Counter()
        self.peer: Addr | None = None

    async def open(self) -> None:
        self.peer = await resolve_udp(self.url.host, self.url.port)

    async def run(self) -> None:
        await _forever()

    def send(self, frame: bytes) -> None:
        if self.peer is None:
            self.counters["unsent"] += 1
            return
        self.host.sendto(frame, self.peer)
        self.counters["sent_frames"] += 1
        self.counters["sent_bytes"] += len(frame)

    def is_peer(self, addr: Any) -> bool:
        return self.peer is not None and addr == self.peer

    def close(self) -> None:
        pass


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: UdpInLink):
        self.link = link

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.link.received(data, addr)


class UdpInLink:
    """udpin: a socket of its own bound to HOST:PORT; replies go to the last sender (as
    MAVProxy's and MAVSDK's udpin: the autopilot, or a router, talks first)."""

    def __init__(self, url: LinkUrl, host: LinkHost):
        self.url, self.host = url, host
        self.counters: Counter[str] = Counter()
        self.peer: Addr | None = None
        self._transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        try:
            sock = udp_socket(self.url.host, self.url.port, role="autopilot link")
        except BindError:
            raise BindError(f"cannot bind --autopilot {self.url.kind}:{self.url.host}:"
                            f"{self.url.port}: the port is held, or the address is not "
                            "this machine's") from None
        self._transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
            lambda: _Datagrams(self), sock=sock)

    async def run(self) -> None:
        await _forever()

    def received(self, data: bytes, addr: Any) -> None:
        if addr != self.peer:
            log.info("autopilot link %s: peer %s", self.url, addr)
        self.peer = addr
        self.counters["received_bytes"] += len(data)
        self.host.on_link_data(data, False)

    def send(self, frame: bytes) -> None:
        if self.peer is None or self._transport is None:
            self.counters["unsent"] += 1  # nobody has talked to us yet
            return
        self._transport.sendto(frame, self.peer)
        self.counters["sent_frames"] += 1
        self.counters["sent_bytes"] += len(frame)

    def is_peer(self, addr: Any) -> bool:
        return False

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()


# -- byte streams -----------------------------------------------------------------


class _StreamLink:
    """A link over a byte stream that can go away: connect, read until lost, reconnect with
    capped, jittered backoff. Subclasses connect, write and drop their connection."""

    def __init__(self, url: LinkUrl, host: LinkHost, backlog_bytes: int):
        self.url, self.host = url, host
        self.counters: Counter[str] = Counter()
        self.backlog_bytes = backlog_bytes
        self.connected = False
        self._lost: asyncio.Future[None] | None = None
        self._warn = RateLimitedLog(log)

    async def open(self) -> None:
        """A first attempt, so that the first frames find the link up; `run` retries."""
        await self._attempt()

    async def run(self) -> None:
        delay = RETRY_FIRST_S
        while True:
            if not self.connected and not await self._attempt():
                await asyncio.sleep(delay * random.uniform(0.5, 1.0))
                delay = min(2 * delay, RETRY_MAX_S)
                continue
            delay = RETRY_FIRST_S
            assert self._lost is not None
            # cancelled (the process ends): the connection stays for the landing on
            # exit, and `close` sends what is queued, then closes
            await self._lost
            self.counters["disconnects"] += 1
            log.warning("autopilot link %s: lost; reconnecting", self.url)
            self.connected = False
            self._drop()

    async def _attempt(self) -> bool:
        self._lost = asyncio.get_running_loop().create_future()
        try:
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                await self._connect()
        except (OSError, TimeoutError, ValueError) as exc:
            self._warn.warning("autopilot link %s: cannot open (%s); retrying", self.url,
                               exc or type(exc).__name__)
            self._drop()
            return False
        self.connected = True
        self.counters["connects"] += 1
        log.info("autopilot link %s: open", self.url)
        return True

    def lost(self, exc: BaseException | None = None) -> None:
        if exc is not None:
            log.info("autopilot link %s: %s", self.url, exc)
        self.connected = False  # from now on frames are unsent, not written to nowhere
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(None)

    def received(self, data: bytes) -> None:
        self.counters["received_bytes"] += len(data)
        self.host.on_link_data(data, True)

    def send(self, frame: bytes) -> None:
        if not self.connected or self._backlog() + len(frame) > self.backlog_bytes:
            self.counters["unsent"] += 1
            return
        self._write(frame)
        self.counters["sent_frames"] += 1
        self.counters["sent_bytes"] += len(frame)

    def is_peer(self, addr: Any) -> bool:
        return False

    def close(self) -> None:
        self._drop()
        self.connected = False

    async def _connect(self) -> None:
        raise NotImplementedError

    def _write(self, frame: bytes) -> None:
        raise NotImplementedError

    def _backlog(self) -> int:
        raise NotImplementedError

    def _drop(self) -> None:
        raise NotImplementedError


class _TcpStream(asyncio.Protocol):
    def __init__(self, link: TcpLink):
        self.link = link

    def data_received(self, data: bytes) -> None:
        self.link.received(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link.lost(exc)


class TcpLink(_StreamLink):
    """tcp: a client of HOST:PORT (SITL's serial ports over TCP); a restarted server is
    reconnected to."""

    def __init__(self, url: LinkUrl, host: LinkHost):
        super().__init__(url, host, int(TCP_BYTES_S * BACKLOG_S))
        self._transport: asyncio.WriteTransport | None = None

    async def _connect(self) -> None:
        transport, _ = await asyncio.get_running_loop().create_connection(
            lambda: _TcpStream(self), self.url.host, self.url.port)
        sock = transport.get_extra_info("socket")
        if sock is not None:  # frames go out as they are written
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._transport = cast(asyncio.WriteTransport, transport)  # uvloop's: no subclass

    def _write(self, frame: bytes) -> None:
        assert self._transport is not None
        self._transport.write(frame)

    def _backlog(self) -> int:
        return self._transport.get_write_buffer_size() if self._transport is not None else 0

    def _drop(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class _TcpInStream(asyncio.Protocol):
    def __init__(self, link: TcpInLink):
        self.link = link
        self.transport: asyncio.WriteTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.WriteTransport, transport)
        self.link.accepted(self)

    def data_received(self, data: bytes) -> None:
        if self.link.current is self:  # a replaced connection's late bytes are not news
            self.link.received(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.link.current is self:
            self.link.lost(exc)


class TcpInLink(_StreamLink):
    """tcpin: listen on HOST:PORT and take the autopilot's connection (as MAVProxy's
    tcpin): one at a time, a new one replacing the last (an autopilot that reconnected
    after losing its side); while none is up, frames are unsent and counted."""

    def __init__(self, url: LinkUrl, host: LinkHost):
        super().__init__(url, host, int(TCP_BYTES_S * BACKLOG_S))
        self.current: _TcpInStream | None = None
        self._server: asyncio.AbstractServer | None = None

    async def open(self) -> None:
        try:
            self._server = await asyncio.get_running_loop().create_server(
                lambda: _TcpInStream(self), self.url.host, self.url.port,
                reuse_address=True)
        except OSError as exc:
            raise BindError(f"cannot listen on --autopilot tcpin:{self.url.host}:"
                            f"{self.url.port}: {exc.strerror or exc} (the port is held, or "
                            "the address is not this machine's)") from None
        log.info("autopilot link %s: listening", self.url)

    async def run(self) -> None:
        await _forever()  # the server accepts on its own

    def accepted(self, stream: _TcpInStream) -> None:
        assert stream.transport is not None
        if self.current is not None:  # replaced: the old one is closed, not waited for
            self.counters["replaced"] += 1
            self._drop()
        sock = stream.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.current = stream
        self.connected = True
        self.counters["connects"] += 1
        log.info("autopilot link %s: connection from %s", self.url,
                 stream.transport.get_extra_info("peername"))

    def lost(self, exc: BaseException | None = None) -> None:
        super().lost(exc)
        self.counters["disconnects"] += 1
        log.warning("autopilot link %s: connection lost; listening", self.url)
        self.current = None

    def _write(self, frame: bytes) -> None:
        assert self.current is not None and self.current.transport is not None
        self.current.transport.write(frame)

    def _backlog(self) -> int:
        if self.current is None or self.current.transport is None:
            return 0
        return self.current.transport.get_write_buffer_size()

    def _drop(self) -> None:
        stream, self.current = self.current, None
        if stream is not None and stream.transport is not None:
            stream.transport.close()

    def close(self) -> None:
        super().close()
        if self._server is not None:
            self._server.close()
            self._server = None


class SerialLink(_StreamLink):
    """serial: a UART through pyserial, opened non-blocking, its descriptor on the event
    loop; a device that goes away (a USB adapter pulled) is opened again when it is back.
    At 10 bits per byte (8N1) the line carries baud / 10 bytes per second."""

    def __init__(self, url: LinkUrl, host: LinkHost):
        super().__init__(url, host, max(1, int(url.port / 10 * BACKLOG_S)))
        self._port: Any = None
        self._out = bytearray()

    async def _connect(self) -> None:
        import serial  # only this link needs pyserial

        try:
            port = serial.Serial(self.url.host, self.url.port, timeout=0, write_timeout=0,
                                 exclusive=True)
        except (serial.SerialException, ValueError) as exc:
            raise OSError(str(exc)) from None
        self._port = port
        self._out.clear()
        asyncio.get_running_loop().add_reader(port.fileno(), self._readable)

    def _readable(self) -> None:
        import serial

        try:
            data = self._port.read(4096)
        except (serial.SerialException, OSError) as exc:  # gone: EIO, or readable and empty
            self._unwatch()
            self.lost(exc)
            return
        if data:
            self.received(data)

    def _writable(self) -> None:
        import serial

        try:  # the descriptor is writable: this write never waits
            n = self._port.write(bytes(self._out[:4096]))
        except (serial.SerialException, OSError) as exc:
            self._unwatch()
            self.lost(exc)
            return
        del self._out[:n]
        if not self._out:
            asyncio.get_running_loop().remove_writer(self._port.fileno())

    def _write(self, frame: bytes) -> None:
        if not self._out:
            asyncio.get_running_loop().add_writer(self._port.fileno(), self._writable)
        self._out += frame

    def _backlog(self) -> int:
        return len(self._out)

    def _unwatch(self) -> None:
        if self._port is not None and self._port.fd is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(self._port.fileno())
            loop.remove_writer(self._port.fileno())

    def _drop(self) -> None:
        if self._port is not None:
            self._unwatch()
            if self._out and self.connected:  # closing: what is queued still goes, bounded
                try:
                    self._port.write_timeout = 0.2
                    self._port.write(bytes(self._out))
                except Exception:  # noqa: BLE001 - a closing port's trouble is no news
                    self.counters["unsent_bytes"] += len(self._out)
            self._port.close()
            self._port = None
        self._out.clear()


LINK_KINDS: dict[str, LinkKind] = {k.name: k for k in (
    LinkKind("serial", "serial:DEVICE[:BAUD]", _device_baud, SerialLink),
    LinkKind("tcp", "tcp:HOST:PORT", _host_port, TcpLink),
    LinkKind("tcpin", "tcpin:HOST:PORT", _host_port, TcpInLink),
    LinkKind("udpin", "udpin:HOST:PORT", _host_port, UdpInLink),
    LinkKind("udpout", "udpout:HOST:PORT", _host_port, UdpOutLink),
)}
"""Every autopilot link kind, by its URL scheme."""
ALIASES = {"udp": "udpout"}
"""Other schemes for a kind: `udp:` is udpout here (mavutil's `udp:` master listens)."""
