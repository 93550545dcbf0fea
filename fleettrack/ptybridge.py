"""A serial line over a pseudo-terminal pair: `python -m fleettrack.ptybridge`.

The far end of a companion's "serial cable" to a simulated autopilot. It opens a pty
pair, prints ``pty <slave path>`` on stdout once it serves (the companion opens that
path as ``serial:/dev/pts/N:921600``), and moves MAVLink between the pty and a UDP
peer: bytes from the pty are cut into whole packets (`StreamFramer`), one datagram each,
sent to `--to`; each datagram from `--to`'s host (any of its ports: the simulator sends
from its hub port too) is written to the pty as it came. Datagrams from other hosts are
counted and dropped (a serial line has one other end), and so are bytes the companion
does not read in time (the line's buffer full). A pty has no baud
rate: the counters (`--stats`, on exit) say how many bytes each way went, to hold
against the line's capacity (921600 baud, 8N1: 92160 bytes/s).

It dies with the launcher that started it (`fleettrack.runtime.die_with_parent`) and
exits on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import selectors
import signal
import socket
import sys
import time
import tty
from pathlib import Path
from types import FrameType

from fleettrack.mavlink.stream import StreamFramer
from fleettrack.ports import parse_udp
from fleettrack.runtime import die_with_parent


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fleettrack.ptybridge",
        description="A pty pair whose far end is a UDP MAVLink peer: a serial autopilot "
        "link for a companion (serial:/dev/pts/N:BAUD) to a UDP autopilot.")
    p.add_argument("--to", required=True, metavar="udp:HOST:PORT",
                   help="the autopilot's UDP endpoint (packets from the pty go there)")
    p.add_argument("--bind", default="0.0.0.0:0", metavar="HOST:PORT",
                   help="the bridge's UDP address (default 0.0.0.0:0, any free port)")
    p.add_argument("--stats", default=None, metavar="PATH",
                   help="write the byte and packet counters as JSON here on exit")
    return p


class _Stop:
    def __init__(self) -> None:
        self.now = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.now = True


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        to = parse_udp(a.to, "--to")
        host, _, port = a.bind.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"--bind must look like HOST:PORT, got {a.bind!r}")
    except ValueError as exc:
        parser.error(str(exc))
    try:
        to = (socket.gethostbyname(to[0]), to[1])
    except OSError as exc:
        parser.error(f"--to {a.to}: cannot resolve the host ({exc})")
    die_with_parent()
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline: bytes through as they are
    os.set_blocking(master, False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, int(port)))
    sock.setblocking(False)
    framer = StreamFramer()
    counts = {"pty_to_udp_bytes": 0, "pty_to_udp_packets": 0, "udp_to_pty_bytes": 0,
              "udp_to_pty_datagrams": 0, "dropped_full_line": 0, "cut_full_line": 0,
              "dropped_strangers": 0}
    sel = selectors.DefaultSelector()
    sel.register(master, selectors.EVENT_READ, "pty")
    sel.register(sock, selectors.EVENT_READ, "udp")
    print(f"pty {os.ttyname(slave)}", flush=True)
    started = time.monotonic()
    while not stop.now:
        for key, _ in sel.select(timeout=0.2):
            if key.data == "pty":
                try:
                    chunk = os.read(master, 65536)
                except BlockingIOError:
                    continue
                for raw in framer.feed(chunk):
                    with contextlib.suppress(OSError):  # the peer's port not up yet
                        sock.sendto(raw, to)
                    counts["pty_to_udp_bytes"] += len(raw)
                    counts["pty_to_udp_packets"] += 1
            else:
                try:
                    data, addr = sock.recvfrom(65536)
                except (BlockingIOError, ConnectionRefusedError):
                    continue
                if addr[0] != to[0]:
                    counts["dropped_strangers"] += 1
                    continue
                try:
                    written = os.write(master, data)
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.EIO):
                        raise
                    counts["dropped_full_line"] += 1
                    continue
                counts["udp_to_pty_bytes"] += written
                counts["udp_to_pty_datagrams"] += 1
                if written < len(data):  # the line's buffer filled mid-packet
                    counts["cut_full_line"] += 1
    if a.stats:
        wall = time.monotonic() - started
        Path(a.stats).write_text(json.dumps(
            counts | {"skipped_bytes": framer.skipped_bytes, "wall_s": wall}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
