"""What every process shell shares: the event loop policy and the signing key file."""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Coroutine
from pathlib import Path
from typing import Any


def run_async(main: Coroutine[Any, Any, Any]) -> Any:
    """asyncio.run on uvloop where available: a large win for UDP-heavy processes."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency on Linux/macOS
        return asyncio.run(main)
    return uvloop.run(main)


def load_signing_key(path: str | None) -> bytes | None:
    """A MAVLink 2 signing key: a file of 32 raw bytes or 64 hex characters."""
    if path is None:
        return None
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"--signing-key {path}: cannot read: {exc.strerror}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if len(data) == 32:
        return data
    raise ValueError(f"--signing-key {path}: need 32 raw bytes or 64 hex characters, "
                     f"got {len(data)} bytes")


log = logging.getLogger(__name__)

RECEIVE_BUFFER_BYTES = 8 << 20
"""Socket receive buffer: a burst of a few thousand datagrams must not overflow it."""


def udp_socket(host: str, port: int, rcvbuf: int = RECEIVE_BUFFER_BYTES) -> socket.socket:
    """A bound, non-blocking UDP socket with a large receive buffer.

    The kernel caps SO_RCVBUF at net.core.rmem_max; as root SO_RCVBUFFORCE lifts
    the cap. Either way, what the kernel granted is logged at debug level.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
            break
        except OSError:
            continue
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(exc.errno, f"cannot bind UDP {host}:{port}: {exc.strerror} "
                      "(is another fleet running? try another --base-port)") from None
    sock.setblocking(False)
    log.debug("udp %s:%d rcvbuf %d", host, port,
              sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    return sock
