"""The network-namespace harness as pytest fixtures (fleettrack.netns; root only).

`needs_netns` skips a test, with the reason, where namespaces cannot be made (not
root, no `ip`); `make_netns(n)` a harness of n companions (the `netns` fixture of
tests/conftest.py: three, removed after the test whatever happened), after removing
what crashed runs left behind. The UDP helpers run real sockets inside the namespaces.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from fleettrack.netns import Netns, NetnsPlan, cleanup_stale, new_prefix, unavailable

needs_netns = pytest.mark.skipif(unavailable() is not None,
                                 reason=f"no network namespaces here: {unavailable()}")

ECHO = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], int(sys.argv[2])))
print("ready", flush=True)
while True:
    data, addr = s.recvfrom(65536)
    s.sendto(data, addr)
"""

PROBE = """
import socket, sys
src, dst = sys.argv[1], sys.argv[2]
port, count, timeout = int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((src, 0))
s.settimeout(timeout)
got = 0
for k in range(count):
    s.sendto(b"probe %d" % k, (dst, port))
    try:
        while s.recvfrom(100)[0] != b"probe %d" % k:
            pass
        got += 1
    except TimeoutError:
        pass
print(got)
"""


def make_netns(n: int) -> Netns:
    cleanup_stale()
    return Netns(NetnsPlan(new_prefix(), n))


def start_echo(net: Netns, ns: str, address: str, port: int = 7777) -> subprocess.Popen[bytes]:
    """A UDP echo server in `ns` on `address`:`port`, serving when this returns."""
    p = net.popen(ns, [sys.executable, "-c", ECHO, address, str(port)], stdout=subprocess.PIPE)
    assert p.stdout is not None and p.stdout.readline() == b"ready\n"
    return p


def echoes_within(net: Netns, ns: str, src: str, dst: str, within_s: float = 5.0) -> int:
    """1 once a datagram from `src` comes back from `dst`'s echo, trying until `within_s`
    has passed (a restored link carries again at once, but not always by the first
    probe), else 0."""
    deadline = time.monotonic() + within_s
    while True:
        if echoes(net, ns, src, dst) == 1:
            return 1
        if time.monotonic() >= deadline:
            return 0


def echoes(net: Netns, ns: str, src: str, dst: str, count: int = 1, port: int = 7777,
           timeout_s: float = 0.3) -> int:
    """How many of `count` datagrams sent from `src` in `ns` came back from `dst`'s echo."""
    done = net.run(ns, [sys.executable, "-c", PROBE, src, dst, str(port), str(count),
                        str(timeout_s)])
    assert done.returncode == 0, done.stderr
    return int(done.stdout)
