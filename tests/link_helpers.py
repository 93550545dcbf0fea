"""Bridges from a byte stream to the simulator's UDP autopilot port, as mavlink-router or
ser2net put a UART or a TCP port in front of an autopilot: a pseudo-terminal pair (the
companion opens the slave as its serial device) or a TCP server (the companion connects).

The stream side is split into whole frames (`framing.packet_length`), each sent as one
datagram; datagrams from the autopilot are written to the stream as they are. One
thread per bridge, on a selector; every frame each way is counted with its time, and
the autopilot's HEARTBEAT and LOCAL_POSITION_NED are read (unverified) to follow the
vehicle: armed, mode, altitude.
"""

from __future__ import annotations

import contextlib
import os
import pty
import selectors
import socket
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import framing

d = mc.dialect
LINE_BYTES_S = 921600 / 10
"""A 921600-baud UART's capacity, 8N1: ten bits on the line per byte."""


class FrameSplitter:
    """Whole MAVLink packets out of a byte stream; bytes that start none are skipped."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        out = []
        while len(self.buf) >= framing.MIN_PROBE:
            n = framing.packet_length(self.buf, 0)
            if n is None:
                del self.buf[0]
                self.skipped += 1
                continue
            if len(self.buf) < n:
                break
            out.append(bytes(self.buf[:n]))
            del self.buf[:n]
        return out


@dataclass
class Vehicle:
    """What the autopilot said on the bridge: (monotonic time, armed, custom mode) per
    HEARTBEAT, and the last altitude above home from LOCAL_POSITION_NED."""

    heartbeats: list[tuple[float, bool, int]] = field(default_factory=list)
    altitude_m: float = 0.0

    @property
    def disarmed(self) -> bool:
        return bool(self.heartbeats) and not self.heartbeats[-1][1]


class Bridge:
    """The stream side (`_stream_fd`) to UDP `autopilot` (HOST, PORT) and back."""

    def __init__(self, autopilot: tuple[str, int]):
        self.autopilot = autopilot
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.splitter = FrameSplitter()
        self.up: list[tuple[float, int]] = []  # (time, bytes) per frame, companion -> autopilot
        self.down: list[tuple[float, int]] = []  # per frame, autopilot -> companion
        self.up_ids: list[int] = []
        self.vehicle = Vehicle()
        self._parser = d.MAVLink(None)
        self._parser.robust_parsing = True
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.udp, selectors.EVENT_READ, self._from_autopilot)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> Bridge:
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.1):
                key.data()

    def _from_autopilot(self) -> None:
        try:
            data = self.udp.recv(65536)
        except OSError:
            return
        self.down_datagram(data)

    def down_datagram(self, data: bytes) -> None:
        now = time.monotonic()
        if self._write_stream(data):
            for frame in framing.split_frames(data):
                self.down.append((now, len(frame)))
        for m in self._parser.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                armed = bool(m.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
                self.vehicle.heartbeats.append((now, armed, m.custom_mode))
            elif m.get_type() == "LOCAL_POSITION_NED":
                self.vehicle.altitude_m = -m.z

    def from_stream(self, data: bytes) -> None:
        now = time.monotonic()
        for frame in self.splitter.feed(data):
            self.up.append((now, len(frame)))
            self.up_ids.append(framing.frame_msgid(frame))
            with contextlib.suppress(OSError):
                self.udp.sendto(frame, self.autopilot)

    def _write_stream(self, data: bytes) -> bool:
        """Whether `data` went into the stream (else it is not counted as sent)."""
        raise NotImplementedError

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.udp.close()


class PtyBridge(Bridge):
    """A pseudo-terminal pair in raw mode at `baud`: the companion opens `device`."""

    def __init__(self, autopilot: tuple[str, int], baud: int = 921600):
        super().__init__(autopilot)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        attrs = termios.tcgetattr(self.slave)
        speed = getattr(termios, f"B{baud}")
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        self.device = os.ttyname(self.slave)
        self.paused = False
        os.set_blocking(self.master, False)
        self._sel.register(self.master, selectors.EVENT_READ, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return
        self.from_stream(data)

    def _write_stream(self, data: bytes) -> bool:
        if self.paused:
            return False
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view:  # the companion reads it: a full pty buffer only waits
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise AssertionError("nobody reads the pty for 1 s") from None
                time.sleep(0.001)
                continue
            view = view[n:]
        return True

    def unread_frames(self) -> int:
        """Pause the way down, and count the frames written to the pty that nobody read
        (once the companion has exited: they were sent, not lost)."""
        self.paused = True
        time.sleep(0.05)  # a write under way ends
        os.set_blocking(self.slave, False)
        rest = FrameSplitter()
        n = 0
        while True:
            try:
                data = os.read(self.slave, 65536)
            except BlockingIOError:
                return n
            if not data:  # raw mode with VMIN 0: nothing more
                return n
            n += len(rest.feed(data))

    def close(self) -> None:
        super().close()
        os.close(self.master)
        os.close(self.slave)


class TcpBridge(Bridge):
    """A TCP server on 127.0.0.1 (`port`), one client at a time (a new one replaces it)."""

    def __init__(self, autopilot: tuple[str, int], port: int = 0):
        super().__init__(autopilot)
        self.server = socket.create_server(("127.0.0.1", port))
        self.server.setblocking(False)
        self.port = self.server.getsockname()[1]
        self.client: socket.socket | None = None
        self.accepted = 0
        self._sel.register(self.server, selectors.EVENT_READ, self._accept)

    def _accept(self) -> None:
        conn, _ = self.server.accept()
        if self.client is not None:
            self._sel.unregister(self.client)
            self.client.close()
        conn.setblocking(True)
        self.client = conn
        self.accepted += 1
        self._sel.register(conn, selectors.EVENT_READ, self._readable)

    def _readable(self) -> None:
        assert self.client is not None
        try:
            data = self.client.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._sel.unregister(self.client)
            self.client.close()
            self.client = None
            return
        self.from_stream(data)

    def _write_stream(self, data: bytes) -> bool:
        if self.client is None:
            return False
        try:
            self.client.sendall(data)
        except OSError:
            return False
        return True

    def drop_client(self) -> None:
        """Close the connection, as a restarted SITL does."""
        if self.client is not None:
            self.client.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        super().close()
        if self.client is not None:
            self.client.close()
        self.server.close()


class UdpBridge(Bridge):
    """What a router does for a companion on `udpin:`: the autopilot's datagrams to the
    companion's port, the companion's back, from one socket. A first HEARTBEAT of its own
    (signed with `key`, if any) opens the autopilot's streams to it, as a station's does."""

    def __init__(self, autopilot: tuple[str, int], companion_port: int,
                 key: bytes | None = None):
        super().__init__(autopilot)
        self.companion = ("127.0.0.1", companion_port)
        self.key = key
        self.heard = False  # from the companion: until then its port may not be bound yet
        self._sel.modify(self.udp, selectors.EVENT_READ, self._datagram)

    def start(self) -> Bridge:
        gcs = mc.Codec(255, 190, signing_key=self.key)
        hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0,
                                         d.MAV_STATE_ACTIVE, 3)
        self._kick = gcs.encode(hb, now_s=time.time())
        return super().start()

    def _loop(self) -> None:
        while not self.down and not self._stop.is_set():  # until the autopilot streams
            with contextlib.suppress(OSError):
                self.udp.sendto(self._kick, self.autopilot)
            for key, _ in self._sel.select(timeout=0.2):
                key.data()
        super()._loop()

    def _datagram(self) -> None:
        try:
            data, addr = self.udp.recvfrom(65536)
        except OSError:
            return
        if addr == self.autopilot:
            self.down_datagram(data)
        elif addr == self.companion:
            self.heard = True
            self.from_stream(data)

    def _write_stream(self, data: bytes) -> bool:
        """Sent always (udpin waits to be spoken to); counted once the companion spoke."""
        try:
            self.udp.sendto(data, self.companion)
        except OSError:  # the companion not there (yet, or any more)
            return False
        return self.heard


def bytes_per_s(frames: list[tuple[float, int]], t0: float, t1: float) -> float:
    return sum(n for t, n in frames if t0 <= t < t1) / (t1 - t0)
