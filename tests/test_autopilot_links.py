"""The companion's autopilot links (companion/links.py): serial, TCP, udpin, udpout.

The URL forms and their one-line errors; each link kind on real descriptors (a pty pair,
TCP on loopback, UDP), a byte stream with noise and frames split across reads decoded
and the noise counted, a TCP server that goes away reconnected to; and three companions
that bring their simulated vehicles up, fly and land over a 921600-baud pty, over a TCP
server and on udpin, each bridged to the plain simulator's UDP autopilot port, signed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from link_helpers import PtyBridge, TcpBridge, UdpBridge

from companion.config import config_from_args
from companion.links import (
    DEFAULT_BAUD,
    LinkUrl,
    SerialLink,
    TcpInLink,
    TcpLink,
    UdpInLink,
    make_link,
    parse_link,
)
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
d = mc.dialect


# -- the URL forms -------------------------------------------------------------------


@pytest.mark.parametrize(("text", "url"), [
    ("serial:/dev/ttyUSB0:57600", LinkUrl("serial", "/dev/ttyUSB0", 57600)),
    ("serial:/dev/ttyAMA0", LinkUrl("serial", "/dev/ttyAMA0", DEFAULT_BAUD)),
    ("serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0",
     LinkUrl("serial", "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0", 57600)),
    ("tcp:127.0.0.1:5762", LinkUrl("tcp", "127.0.0.1", 5762)),
    ("tcpin:0.0.0.0:5760", LinkUrl("tcpin", "0.0.0.0", 5760)),
    ("udpin:0.0.0.0:14550", LinkUrl("udpin", "0.0.0.0", 14550)),
    ("udpout:10.0.0.2:14555", LinkUrl("udpout", "10.0.0.2", 14555)),
    ("udp:127.0.0.1:15011", LinkUrl("udpout", "127.0.0.1", 15011)),
    ("127.0.0.1:15011", LinkUrl("udpout", "127.0.0.1", 15011)),
])
def test_the_forms_users_write(text: str, url: LinkUrl) -> None:
    assert parse_link(text) == url
    assert parse_link(str(url)) == url  # printed as it parses


@pytest.mark.parametrize("text", ["tcpout:127.0.0.1:5760", "/dev/ttyUSB0", "tcp:sitl",
                                  "tcp:127.0.0.1:0", "udp:h:70000", "serial:",
                                  "serial:/dev/ttyUSB0:0", "udpin::14550", "x:y:z"])
def test_a_bad_url_is_one_line_naming_every_form(text: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_link(text)
    msg = str(err.value)
    assert "\n" not in msg and repr(text) in msg
    for form in ("serial:DEVICE[:BAUD]", "tcp:HOST:PORT", "tcpin:HOST:PORT",
                 "udpin:HOST:PORT", "udpout:HOST:PORT"):
        assert form in msg


@pytest.mark.io
def test_the_companion_refuses_a_bad_url_before_it_starts() -> None:
    p = subprocess.run([sys.executable, "-m", "companion", "--id", "1", "--scenario",
                        str(PAPER), "--autopilot", "tcpout:127.0.0.1:5760"],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("python -m companion: error: --autopilot must be one of serial:")
    assert "tcpout:127.0.0.1:5760" in last
    cfg = config_from_args(["--id", "3", "--scenario", str(PAPER), "--base-port", "20000"])
    assert cfg.autopilot_link() == LinkUrl("udpout", "127.0.0.1", PortPlan(20000).autopilot(3))


# -- each kind on real descriptors ---------------------------------------------------------


class Host:
    """A node's side of a link: what arrives, decoded as the node decodes it."""

    def __init__(self) -> None:
        self.codec = mc.Codec(1, ids.COMPANION_COMPONENT)
        self.msgs: list = []
        self.chunks = 0
        self.arrived = asyncio.Event()

    def on_link_data(self, data: bytes, stream: bool) -> None:
        self.chunks += 1
        self.msgs += self.codec.feed(data) if stream else self.codec.decode(data)
        self.arrived.set()

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        raise AssertionError("only udpout sends from the node's socket")

    async def until(self, n: int, timeout_s: float = 5.0) -> None:
        async with asyncio.timeout(timeout_s):
            while len(self.msgs) < n:
                self.arrived.clear()
                await self.arrived.wait()


def _frames(n: int, system: int = 1) -> list[bytes]:
    ap = mc.Codec(system, ids.AUTOPILOT_COMPONENT)
    return [ap.encode(d.MAVLink_local_position_ned_message(100 * k, k, 2.0 * k, -3.0, 0, 0, 0))
            for k in range(n)]


async def _run(link, body) -> None:  # noqa: ANN001 - a link and a coroutine function
    await link.open()
    task = asyncio.create_task(link.run())
    try:
        await body()
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        link.close()


async def _until(cond, timeout_s: float = 5.0) -> None:  # noqa: ANN001
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.01)


@pytest.mark.io
def test_serial_over_a_pty_joins_split_frames_and_counts_the_noise() -> None:
    master, slave = os.openpty()
    host = Host()
    link = make_link(LinkUrl("serial", os.ttyname(slave), 921600), host)
    assert isinstance(link, SerialLink)
    frames = _frames(40)
    noise = [b"\x00\x13garbage", b"\xfd\x05\x00", b"\x55" * 300]  # the 2nd: a false start
    stream = b"".join(f + (noise[k % 3] if k % 4 == 0 else b"") for k, f in enumerate(frames))

    async def body() -> None:
        await _until(lambda: link.connected)
        for i in range(0, len(stream), 7):  # odd chunks, each frame split across writes
            os.write(master, stream[i:i + 7])
            if i % 70 == 0:
                await asyncio.sleep(0.002)  # so that the link reads chunks, not the whole
        await host.until(len(frames))
        link.send(frames[0])
        link.send(frames[1])
        got = b""
        async with asyncio.timeout(5):
            while len(got) < len(frames[0]) + len(frames[1]):
                await asyncio.sleep(0.01)
                with contextlib.suppress(BlockingIOError):
                    got += os.read(master, 4096)

        assert got == frames[0] + frames[1]  # whole frames, in order

    os.set_blocking(master, False)
    try:
        asyncio.run(_run(link, body))
    finally:
        os.close(master)
        os.close(slave)
    assert [m.time_boot_ms for m in host.msgs] == [100 * k for k in range(40)]
    assert host.chunks > 10  # it did arrive in pieces
    c = host.codec.counters
    assert c.malformed == 10  # each of the ten noise runs counted once
    assert link.counters["connects"] == 1 and link.counters["sent_frames"] == 2


@pytest.mark.io
def test_a_serial_device_that_goes_away_is_lost_and_its_frames_counted() -> None:
    master, slave = os.openpty()
    host = Host()
    link = make_link(LinkUrl("serial", os.ttyname(slave), 921600), host)
    assert isinstance(link, SerialLink)
    os.close(slave)  # the link's own descriptor keeps the device

    async def body() -> None:
        await _until(lambda: link.connected)
        os.write(master, _frames(1)[0])
        await host.until(1)
        os.close(master)  # the adapter is pulled: the device reads EIO
        await _until(lambda: link.counters["disconnects"] == 1)
        link.send(_frames(1)[0])

    asyncio.run(_run(link, body))
    assert link.counters["connects"] == 1 and link.counters["unsent"] == 1
    assert not link.connected


@pytest.mark.io
def test_a_serial_device_that_is_not_there_yet_is_retried() -> None:
    host = Host()
    link = make_link(LinkUrl("serial", "/nonexistent/ttyUSB9", 921600), host)
    assert isinstance(link, SerialLink)

    async def body() -> None:
        await asyncio.sleep(0.6)
        link.send(_frames(1)[0])  # down: dropped whole, counted

    asyncio.run(_run(link, body))
    assert link.counters["connects"] == 0 and link.counters["unsent"] == 1


@pytest.mark.io
def test_tcp_reconnects_when_the_server_restarts() -> None:
    frames = _frames(6)
    received: list[bytes] = []
    conns: list[asyncio.StreamWriter] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conns.append(writer)
        writer.write(b"noise" + frames[len(conns) - 1])
        await writer.drain()
        while data := await reader.read(4096):
            received.append(data)

    async def main() -> None:
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        host = Host()
        link = make_link(parse_link(f"tcp:127.0.0.1:{port}"), host)
        assert isinstance(link, TcpLink)

        async def body() -> None:
            await host.until(1)
            link.send(frames[3])
            await _until(lambda: b"".join(received) == frames[3])
            server.close()  # SITL stops: its connection closes, the link retries
            conns[0].close()
            await server.wait_closed()
            await _until(lambda: not link.connected)
            link.send(frames[4])  # down: dropped, counted
            again = await asyncio.start_server(serve, "127.0.0.1", port)  # and is back
            await host.until(2)
            link.send(frames[5])
            await _until(lambda: b"".join(received) == frames[3] + frames[5])
            again.close()
            for w in conns:
                w.close()

        await _run(link, body)
        assert [m.time_boot_ms for m in host.msgs] == [0, 100]
        assert host.codec.counters.bad_frame == 2  # each connection's leading noise
        assert link.counters["connects"] == 2 and link.counters["disconnects"] == 1
        assert link.counters["unsent"] == 1

    asyncio.run(main())


@pytest.mark.io
def test_tcpin_takes_the_autopilots_connection_and_a_new_one_replaces_it() -> None:
    frames = _frames(6)

    async def main() -> None:
        with socket.socket() as probe:  # a free port for the link to listen on
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        host = Host()
        link = make_link(parse_link(f"tcpin:127.0.0.1:{port}"), host)
        assert isinstance(link, TcpInLink)

        async def body() -> None:
            link.send(frames[0])  # nobody connected yet: unsent, counted
            r1, w1 = await asyncio.open_connection("127.0.0.1", port)
            w1.write(b"noise" + frames[1][:7])  # a frame split across writes
            await w1.drain()
            await asyncio.sleep(0.05)
            w1.write(frames[1][7:])
            await host.until(1)
            link.send(frames[2])
            assert await r1.readexactly(len(frames[2])) == frames[2]
            # the autopilot reconnects (its side lost the first): the new one replaces it
            r2, w2 = await asyncio.open_connection("127.0.0.1", port)
            w2.write(frames[3])
            await host.until(2)
            assert await r1.read() == b""  # the old connection was closed by the link
            link.send(frames[4])
            assert await r2.readexactly(len(frames[4])) == frames[4]
            w2.close()  # gone: frames are unsent until the next connection
            await _until(lambda: not link.connected)
            link.send(frames[5])
            w1.close()

        await _run(link, body)
        assert [m.time_boot_ms for m in host.msgs] == [100, 300]
        assert host.codec.counters.bad_frame == 1  # the noise
        assert link.counters["connects"] == 2 and link.counters["replaced"] == 1
        assert link.counters["disconnects"] == 1 and link.counters["unsent"] == 2
        assert link.counters["sent_frames"] == 2

    asyncio.run(main())


@pytest.mark.io
def test_tcpin_on_a_held_port_is_one_line_before_it_runs() -> None:
    from fleettrack.runtime import BindError

    async def main() -> None:
        with socket.create_server(("127.0.0.1", 0)) as held:
            port = held.getsockname()[1]
            link = make_link(parse_link(f"tcpin:127.0.0.1:{port}"), Host())
            with pytest.raises(BindError) as err:
                await link.open()
            msg = str(err.value)
            assert "\n" not in msg and f"tcpin:127.0.0.1:{port}" in msg

    asyncio.run(main())


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.mark.io
def test_udpin_answers_whoever_sent_last() -> None:
    port = _free_udp_port()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(5)
    frames = _frames(3)

    async def main() -> None:
        host = Host()
        link = make_link(parse_link(f"udpin:127.0.0.1:{port}"), host)
        assert isinstance(link, UdpInLink)

        async def body() -> None:
            link.send(frames[0])  # nobody has talked yet: nowhere to send
            peer.sendto(frames[1], ("127.0.0.1", port))
            await host.until(1)
            link.send(frames[2])
            got = await asyncio.to_thread(peer.recv, 4096)
            assert got == frames[2]

        await _run(link, body)
        assert link.counters["unsent"] == 1 and link.counters["sent_frames"] == 1
        assert not link.is_peer(peer.getsockname())  # its own socket, not the node's

    try:
        asyncio.run(main())
    finally:
        peer.close()


def test_the_free_clock_takes_telemetry_from_a_stream_link_only() -> None:
    from companion.node import CompanionNode
    from fleettrack.scenario import load_scenario

    node = CompanionNode(config_from_args(["--id", "1", "--scenario", str(PAPER), "--clock",
                                           "free", "--autopilot", "serial:/dev/null:921600"]),
                         load_scenario(PAPER))
    ap = mc.Codec(1, ids.AUTOPILOT_COMPONENT)
    hb = ap.encode(d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR,
                                               d.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 0,
                                               d.MAV_STATE_ACTIVE, 3))
    node.on_datagram(hb, ("127.0.0.1", 9))  # on the node's UDP socket: not the link
    assert node.bringup.view.heartbeat_s is None
    node.on_link_data(b"\x00noise" + hb[:5], True)
    assert node.bringup.view.heartbeat_s is None
    node.on_link_data(hb[5:], True)  # the rest of the frame: now whole
    assert node.bringup.view.heartbeat_s is not None
    assert node.counters["autopilot_messages"] == 1 and node.link_codec.counters.bad_frame == 1
    # a ground station's command, routed to the companion by the autopilot (as ArduPilot
    # routes component 191's messages to its serial port): answered on that link
    land = d.MAVLink_command_long_message(1, ids.COMPANION_COMPONENT, d.MAV_CMD_NAV_LAND, 0,
                                          0, 0, 0, 0, 0, 0, 0)
    unsent, sent = node.link.counters["unsent"], node.counters["sent"]
    node.on_link_data(mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT).encode(land), True)
    assert node.link.counters["unsent"] == unsent + 1  # the ack, on the (not opened) link
    assert node.counters["sent"] == sent + 1


# -- a companion flies over each stream link -----------------------------------------------

ALTITUDE_M = 3.0
FLY_S = 4.0
"""Seconds flown with both vehicles up, before the companions are told to land."""


def _start(args: list[str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:
        return subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)


@pytest.mark.io
@pytest.mark.timeout(120)
def test_companions_fly_over_a_921600_baud_pty_tcp_and_udpin_signed(tmp_path: Path) -> None:
    """Streams, GUIDED, arm, take-off, setpoints, and the landing on SIGTERM, over each link:
    the plain simulator (SITL-like, signed) behind a pty bridge (uav 1), a TCP bridge
    (uav 2) and a UDP router to a udpin port (uav 3). The free clock takes the vehicle's
    telemetry from that link only, and an unsigned or wrongly signed packet would be
    refused by either end."""
    key = tmp_path / "key"
    key.write_text("5a" * 32)
    base = free_base_port(8)
    plan = PortPlan(base)
    serial = PtyBridge(("127.0.0.1", plan.autopilot(1))).start()
    tcp = TcpBridge(("127.0.0.1", plan.autopilot(2))).start()
    udpin_port = _free_udp_port()
    udp = UdpBridge(("127.0.0.1", plan.autopilot(3)), udpin_port, bytes.fromhex("5a" * 32))
    common = ["--scenario", str(PAPER), "--base-port", str(base), "--signing-key", str(key)]
    sim = _start(["-m", "sim", *common, "--plain", "--gcs", "none", "--wait-followers", "0",
                  "--duration", "90", "--out", str(tmp_path)], tmp_path / "sim.log")
    urls = {1: f"serial:{serial.device}:921600", 2: f"tcp:127.0.0.1:{tcp.port}",
            3: f"udpin:127.0.0.1:{udpin_port}"}
    companions = {i: _start(["-m", "companion", "--id", str(i), *common, "--clock", "free",
                             "--autopilot", url, "--altitude", str(ALTITUDE_M),
                             "--land-timeout", "30", "--stats",
                             str(tmp_path / f"uav{i}-stats.json")], tmp_path / f"uav{i}.log")
                  for i, url in urls.items()}
    bridges: dict[int, PtyBridge | TcpBridge | UdpBridge] = {1: serial, 2: tcp, 3: udp.start()}
    try:
        deadline = time.monotonic() + 60
        while not all(b.vehicle.altitude_m >= 0.9 * ALTITUDE_M for b in bridges.values()):
            assert time.monotonic() < deadline, {i: b.vehicle for i, b in bridges.items()}
            assert sim.poll() is None, (tmp_path / "sim.log").read_text()[-2000:]
            time.sleep(0.1)
        time.sleep(FLY_S)
        for p in companions.values():
            p.send_signal(signal.SIGTERM)
        codes = {i: p.wait(timeout=45) for i, p in companions.items()}
        unread = serial.unread_frames()  # sent down after the companion had gone
        deadline = time.monotonic() + 3  # the vehicle's next HEARTBEAT (1 Hz) after it all
        while not all(b.vehicle.disarmed for b in bridges.values()):
            assert time.monotonic() < deadline, {i: b.vehicle for i, b in bridges.items()}
            time.sleep(0.05)
    finally:
        for p in [*companions.values(), sim]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=15)
        for b in bridges.values():
            b.close()
    logs = {i: (tmp_path / f"uav{i}.log").read_text()[-2000:] for i in companions}
    assert codes == {1: 0, 2: 0, 3: 0}, logs
    for i, b in bridges.items():
        stats = json.loads((tmp_path / f"uav{i}-stats.json").read_text())
        phases = [p for _, p in stats["bringup"]]
        assert phases[:7] == ["request_streams", "wait_health", "set_guided", "arm",
                              "takeoff", "climb", "fly"], (i, phases)
        assert phases[-1] == "done" and phases[phases.index("fly") + 1] == "land", (i, phases)
        link = stats["autopilot_link"]
        assert link["url"] == urls[i] and link.get("connects", 1) == 1
        # udpin: its first heartbeats find nobody to answer yet (the autopilot talks first)
        assert link.get("unsent", 0) <= (5 if b is udp else 0), link
        # every frame the companion wrote reached the bridge whole, and every frame the
        # autopilot sent was decoded: nothing lost, nothing refused
        assert len(b.up) == link["sent_frames"] and b.splitter.skipped == 0, (i, link)
        decoded = stats["counters"]["autopilot_messages"]
        if b is serial:
            assert decoded == len(b.down) - unread, (len(b.down), unread)
        else:  # a socket has no "unread" to look at: every frame sent down before the
            # companion's last frame up (50 ms of margin) was decoded
            last_up = b.up[-1][0]
            assert decoded >= sum(t < last_up - 0.05 for t, _ in b.down), (i, decoded)
        codec = stats["autopilot_link_codec"]  # every frame that came decoded and admitted
        assert codec["decoded"] == decoded and sum(codec.values()) == codec["received"] + (
            decoded), codec
        setpoints = Counter(b.up_ids)[d.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT]
        assert setpoints >= 10 * FLY_S * 0.8, (i, Counter(b.up_ids))
        armed_modes = {mode for _, armed, mode in b.vehicle.heartbeats if armed}
        assert {4, 9} <= armed_modes  # flown in GUIDED, landed in LAND
    assert tcp.accepted == 1
