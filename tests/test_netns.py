"""The network-namespace harness: what it makes, its faults as network events, its
teardown (also after a kill -9), and the pty serial bridge."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import termios
import time
import tty
from pathlib import Path

import pytest

from fleettrack.mavlink.codec import Codec
from fleettrack.mavlink.stream import StreamFramer
from fleettrack.netns import (
    CutSchedule,
    LinkCut,
    Netns,
    NetnsPlan,
    cleanup,
    leftovers,
    namespaces,
    new_prefix,
    stale_prefixes,
)
from tests.netns_fixture import echoes, echoes_within, make_netns, needs_netns, start_echo

REPO = Path(__file__).resolve().parents[1]


def _nothing_left(prefix: str) -> None:
    assert leftovers(prefix) == {"namespaces": [], "processes": [], "root_links": [],
                                 "root_rules": []}


# -- the plan, pure

def test_the_plan_names_every_namespace_once_and_keeps_addresses_inside() -> None:
    plan = NetnsPlan("ft42x00ab", 8)
    assert plan.namespaces[:2] == ["ft42x00ab-air", "ft42x00ab-sim"]
    assert len(set(plan.namespaces)) == 10
    assert [plan.address(i) for i in (1, 8)] == ["10.77.0.1", "10.77.0.8"]
    for argv in plan.setup():  # every command names a namespace of the run: none in root
        assert argv[:3] == ["ip", "-n", argv[2]] and argv[2].startswith("ft42x00ab-")
    # a pair cut drops at both ends, each only what comes from the other
    rules = plan.pair(3, 4, cut=True)
    assert [r[3] for r in rules] == ["ft42x00ab-c4", "ft42x00ab-c3"]
    assert rules[0][8:10] == ["-s", "10.77.0.3"] and rules[1][8:10] == ["-s", "10.77.0.4"]
    assert plan.pair(3, 4, cut=True, both=False) == rules[:1]  # 3 -> 4 only: 4 drops


def test_the_scenarios_cn_faults_become_cuts_each_made_and_lifted_once() -> None:
    from fleettrack.scenario import load_scenario

    paper = load_scenario(REPO / "scenarios" / "paper.toml")  # CN 3-4 and LOC 5 from 20 s
    schedule = CutSchedule.of(paper.faults)
    assert schedule.due(0.0) == [] and schedule.due(19.9) == []
    ((on, cut),) = schedule.due(20.0)
    assert on and (cut.i, cut.j, cut.both) == (3, 4, True)
    assert schedule.due(20.1) == [] and schedule.due(120.0) == []
    timed = CutSchedule((LinkCut(1, 2, 1.0, 2.0, both=False),))
    assert [on for on, _ in timed.due(1.5) + timed.due(1.6) + timed.due(2.0)] == [True, False]


@pytest.mark.parametrize(("make", "words"), [
    (lambda: NetnsPlan("fleet", 3), "ft<pid>x<hex>"),
    (lambda: NetnsPlan("ft1x0", 0), "1..250"),
    (lambda: NetnsPlan("ft1x0", 3).address(4), "1..3"),
    (lambda: NetnsPlan("ft1x0", 3).pair(2, 2, cut=True), "two companions"),
    (lambda: NetnsPlan("ft1x0", 3).loss(1, 1.5, on=True), "(0, 1]"),
    (lambda: NetnsPlan("ft1x0", 3).rate(1, 10), ">= 8000"),
])
def test_bad_plans_and_faults_say_what_to_pass(make, words: str) -> None:
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace("]", r"\]")
                       .replace(".", r"\.")):
        make()


@pytest.mark.io
def test_a_prefix_is_stale_only_when_its_process_is_gone() -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    gone = new_prefix(int(dead.stdout))
    mine = new_prefix()
    names = [f"{gone}-air", f"{gone}-c1", f"{mine}-air", "someone-elses", "ft12-x"]
    assert stale_prefixes(names) == [gone]


def test_the_framer_cuts_whole_packets_from_odd_chunks_and_skips_noise() -> None:
    tx = Codec(3, 1)
    packets = [tx.encode(tx.mav.heartbeat_encode(6, 8, 0, 0, 4)) for _ in range(5)]
    packets.append(tx.encode(tx.mav.statustext_encode(6, b"netns")))
    stream = b"\x00\x01" + packets[0] + b"junk" + b"".join(packets[1:])
    framer = StreamFramer()
    out = []
    for k in range(0, len(stream), 7):  # seven bytes at a time, across packet boundaries
        out += framer.feed(stream[k:k + 7])
    assert out == packets
    assert framer.skipped_bytes == 6 and framer.packets == 6


# -- the harness, as root

@pytest.mark.io
@needs_netns
def test_the_harness_exists_while_open_and_nothing_is_left_after() -> None:
    with make_netns(3) as net:
        prefix = net.plan.prefix
        assert set(net.plan.namespaces) <= set(namespaces())
        links = net.run(net.plan.companion(2), ["ip", "-o", "link"]).stdout
        assert "air0@" in links and "wire0@" in links
        bridge = net.run(net.plan.air, ["ip", "-o", "link", "show", "master", "br0"]).stdout
        assert [f"c{i}@" in bridge for i in (1, 2, 3)] == [True] * 3
        net.cut(1, 2)
        net.loss(3, 0.25)
        rules = net.run(net.plan.companion(3), ["iptables-save"]).stdout
        assert "--probability 0.25" in rules and prefix in rules
        start_echo(net, net.plan.companion(1), net.plan.address(1))
        assert leftovers(prefix)["processes"]
    _nothing_left(prefix)
    cleanup(prefix)  # idempotent


@pytest.mark.io
@needs_netns
def test_udp_passes_between_namespaces_and_stops_when_the_veth_is_down(netns: Netns) -> None:
    plan = netns.plan
    c1, a1 = plan.companion(1), plan.address(1)
    for i in (2, 3):
        start_echo(netns, plan.companion(i), plan.address(i))
    start_echo(netns, plan.sim, plan.sim_address)
    assert echoes(netns, c1, a1, plan.address(2)) == 1
    assert echoes(netns, c1, a1, plan.sim_address) == 1  # the wire to the simulator
    netns.cut(2)  # follower 2 off the air: nobody hears it, its wire stays up
    assert echoes(netns, c1, a1, plan.address(2)) == 0
    assert echoes(netns, c1, a1, plan.address(3)) == 1
    assert echoes(netns, plan.companion(2), plan.address(2), plan.sim_address) == 1
    netns.restore(2)
    assert echoes_within(netns, c1, a1, plan.address(2)) == 1
    netns.cut(1, 3)  # one link: 1-3 gone, 1-2 kept
    assert echoes(netns, c1, a1, plan.address(3)) == 0
    assert echoes(netns, c1, a1, plan.address(2)) == 1
    netns.restore(1, 3)
    assert echoes_within(netns, c1, a1, plan.address(3)) == 1


@pytest.mark.io
@needs_netns
def test_no_neighbour_message_goes_round_the_air_through_the_simulator(netns: Netns) -> None:
    plan = netns.plan
    start_echo(netns, plan.companion(2), plan.address(2))
    netns.cut(2)
    # a companion that routes a neighbour's address over its wire: the simulator forwards
    # nothing, so the cut holds
    netns.run(plan.companion(1), ["ip", "route", "replace", f"{plan.address(2)}/32",
                                  "dev", "wire0"])
    assert echoes(netns, plan.companion(1), plan.address(1), plan.address(2)) == 0


@pytest.mark.io
@needs_netns
def test_loss_drops_about_its_share_and_rate_bounds_the_bytes(netns: Netns) -> None:
    plan = netns.plan
    start_echo(netns, plan.companion(2), plan.address(2))
    netns.loss(1, 0.5)  # what 1 receives over the air: half its echoes, by the kernel's dice
    got = echoes(netns, plan.companion(1), plan.address(1), plan.address(2), count=200,
                 timeout_s=0.02)
    assert 60 <= got <= 140
    netns.loss(1, None)
    assert echoes(netns, plan.companion(1), plan.address(1), plan.address(2), count=20) == 20
    netns.rate(2, 64_000)
    qdisc = netns.run(plan.companion(2), ["tc", "qdisc", "show", "dev", "air0"]).stdout
    assert "tbf" in qdisc and "64Kbit" in qdisc
    netns.rate(2, None)
    assert "tbf" not in netns.run(plan.companion(2), ["tc", "qdisc", "show", "dev",
                                                      "air0"]).stdout


KEEP_OPEN = """
import sys, time, subprocess
from fleettrack.netns import Netns, NetnsPlan, new_prefix
net = Netns(NetnsPlan(new_prefix(), 2)).__enter__()
net.loss(1, 0.5)
net.popen(net.plan.companion(1), ["sleep", "300"])
print(net.plan.prefix, flush=True)
time.sleep(300)
"""


@pytest.mark.io
@needs_netns
def test_a_harness_killed_with_minus_9_is_removed_by_its_prefix() -> None:
    p = subprocess.Popen([sys.executable, "-c", KEEP_OPEN], stdout=subprocess.PIPE,
                         text=True, cwd=REPO, env=os.environ | {"PYTHONPATH": str(REPO)})
    try:
        assert p.stdout is not None
        prefix = p.stdout.readline().strip()
        assert prefix.startswith("ft")
        found = leftovers(prefix)
        assert len(found["namespaces"]) == 4 and len(found["processes"]) == 1
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
        p.stdout.close()
    assert stale_prefixes(namespaces()).count(prefix) == 1
    assert sorted(cleanup(prefix)) == sorted(found["namespaces"])
    _nothing_left(prefix)


# -- the pty bridge (a serial line to a UDP autopilot)

def _bridge(tmp_path: Path, to: tuple[str, int], prefix: list[str] | None = None
            ) -> tuple[subprocess.Popen[str], str]:
    argv = [*(prefix or []), sys.executable, "-m", "fleettrack.ptybridge",
            "--to", f"udp:{to[0]}:{to[1]}", "--stats", str(tmp_path / "bridge.json")]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=REPO,
                         env=os.environ | {"PYTHONPATH": str(REPO)})
    assert p.stdout is not None
    word, path = p.stdout.readline().split()
    assert word == "pty" and path.startswith("/dev/pts/")
    return p, path


def _read_exactly(fd: int, n: int, timeout_s: float = 5.0) -> bytes:
    out = b""
    deadline = time.monotonic() + timeout_s
    import select

    while len(out) < n and time.monotonic() < deadline:
        if select.select([fd], [], [], 0.1)[0]:
            out += os.read(fd, n - len(out))
    return out


@pytest.mark.io
def test_the_pty_bridge_carries_packets_both_ways_whole(tmp_path: Path) -> None:
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.bind(("127.0.0.1", 0))
    autopilot.settimeout(5)
    bridge, path = _bridge(tmp_path, autopilot.getsockname())
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        termios.tcsetattr(fd, termios.TCSANOW, termios.tcgetattr(fd))
        tx = Codec(1, 191)
        packets = [tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4)) for _ in range(3)]
        stream = b"".join(packets)
        for k in range(0, len(stream), 5):  # a serial line's dribble
            os.write(fd, stream[k:k + 5])
        got = [autopilot.recvfrom(1000) for _ in packets]
        assert [data for data, _ in got] == packets  # one datagram per packet
        ap = Codec(1, 1)
        reply = ap.encode(ap.mav.heartbeat_encode(2, 3, 81, 4, 4))
        autopilot.sendto(reply, got[0][1])
        assert _read_exactly(fd, len(reply)) == reply
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.2", 0))
        stranger.sendto(reply, got[0][1])  # not the autopilot's host: dropped
        autopilot.sendto(packets[0], got[0][1])
        assert _read_exactly(fd, len(packets[0])) == packets[0]
        stranger.close()
    finally:
        os.close(fd)
        bridge.terminate()
        assert bridge.wait(timeout=5) == 0
        assert bridge.stdout is not None
        bridge.stdout.close()
        autopilot.close()
    stats = json.loads((tmp_path / "bridge.json").read_text())
    assert stats["pty_to_udp_packets"] == 3 and stats["udp_to_pty_datagrams"] == 2
    assert stats["dropped_strangers"] == 1


@pytest.mark.io
@needs_netns
def test_the_netns_command_lists_faults_and_removes_a_run(netns: Netns,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    from fleettrack.cli import main

    plan, prefix = netns.plan, netns.plan.prefix
    start_echo(netns, plan.companion(2), plan.address(2))
    c1, a1 = plan.companion(1), plan.address(1)
    assert main(["netns", "list"]) == 0
    assert f"{prefix}  3 companions  running" in capsys.readouterr().err
    assert main(["netns", "cut", prefix, "2"]) == 0
    assert echoes(netns, c1, a1, plan.address(2)) == 0
    assert main(["netns", "restore", prefix, "2"]) == 0
    assert echoes_within(netns, c1, a1, plan.address(2)) == 1
    assert main(["netns", "cut", prefix, "1", "2"]) == 0
    assert echoes(netns, c1, a1, plan.address(2)) == 0
    assert main(["netns", "restore", prefix, "1", "2"]) == 0
    assert echoes_within(netns, c1, a1, plan.address(2)) == 1
    assert main(["netns", "loss", prefix, "1", "0.3"]) == 0
    assert main(["netns", "loss", prefix, "1", "0.6"]) == 0  # replaces, never adds up
    rules = netns.run(c1, ["iptables-save"]).stdout
    assert rules.count("statistic") == 1 and "0.6" in rules
    assert main(["netns", "loss", prefix, "1", "0"]) == 0
    assert "statistic" not in netns.run(c1, ["iptables-save"]).stdout
    assert main(["netns", "rate", prefix, "2", "128000"]) == 0
    assert main(["netns", "rate", prefix, "2", "none"]) == 0
    capsys.readouterr()
    assert main(["netns", "cut", prefix, "4"]) == 2
    assert "companion must be 1..3, got 4" in capsys.readouterr().err
    assert main(["netns", "cut", "ft1x0", "1"]) == 2
    assert "no netns run ft1x0" in capsys.readouterr().err
    assert main(["netns", "cleanup", prefix]) == 0
    _nothing_left(prefix)


@pytest.mark.parametrize("extra", [["--mqtt", "mqtt://127.0.0.1:1883"], ["--web", "0"]])
def test_up_netns_refuses_what_needs_a_route_out_in_one_line(
        extra: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from fleettrack.cli import main
    from fleettrack.netns import unavailable

    assert main(["up", str(REPO / "scenarios" / "paper.toml"), "--netns", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--netns" in err
    assert ("without MQTT" in err) if unavailable() is None else (unavailable() in err)
