"""Fuzzing: the codec, the tlog reader and every process's UDP port take random bytes and
mutated real packets (ArduSub capture, and our own messages) without crashing, without
growing, and count every datagram they refuse.

Accounting. The codec counts per frame (or per run of bad bytes), so every non-empty
datagram adds at least one to decoded + dropped, and a datagram of one packet, whole or
damaged, almost always exactly one (a damaged frame can expose a well-framed unknown id
inside it, which counts once more). An empty UDP datagram is counted in `received` only.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleettrack.core.types import Estimate, FaultKind, Verdict, VerdictState
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.ports import PortPlan
from fleettrack.tlog import TlogParser, read_tlog

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[1]
CAPTURE = ROOT.parent / "shared" / "data" / "ardusub_small.tlog"
KEY = bytes(range(32))


HAVE_CAPTURE = CAPTURE.exists()
needs_capture = pytest.mark.skipif(
    not HAVE_CAPTURE,
    reason=f"real capture not found at {CAPTURE} (../shared/data beside the repo)")


def _real_packets(limit: int = 3000) -> list[bytes]:
    """Valid packets of a real ArduSub capture (none where the capture is absent)."""
    if not HAVE_CAPTURE:
        return []
    cap = read_tlog(CAPTURE.read_bytes()[:400_000])
    return [r.raw for r in cap.records if r.ok][:limit]


def own_packets(key: bytes | None = None) -> list[bytes]:
    """One of each message the fleet sends, encoded as the fleet would (signed with `key`)."""
    home = Home(47.3977, 8.5456, 488.0)
    lat, lon, alt = home.from_enu(10.0, 20.0, 0.0)
    x = np.array([1.0, 2.0, 8.0, 6.0])
    msgs = [
        (3, ids.SENSOR_COMPONENT, mc.follow_target_msg(1.2, lat, lon, alt, (9.0, 9.0))),
        (ids.TARGET_SYSTEM, 1, mc.global_position_int_msg(1.2, lat, lon, alt)),
        (2, ids.COMPANION_COMPONENT, mc.estimate_to_msg(Estimate(2, 1.2, 0, x, np.eye(4)))),
        (2, ids.COMPANION_COMPONENT, mc.estimate_to_msg(Estimate(2, 1.2, 255, x, np.eye(4)))),
        (2, ids.COMPANION_COMPONENT, mc.verdict_to_msg(
            Verdict(1.2, 2, FaultKind.CN, VerdictState.DETECTED, 2, 3))),
        (ids.GROUND_SYSTEM, 190, mc.truth_msg(1.2, x, home)),
        (ids.GROUND_SYSTEM, 190, mc.drop_msg(1.2, 2, 3, 9000, mc.DropReason.LOSS)),
        (2, ids.AUTOPILOT_COMPONENT,
         mc.dialect.MAVLink_local_position_ned_message(1200, 1, 2, -20, 0, 0, 0)),
        (2, ids.COMPANION_COMPONENT, mc.dialect.MAVLink_set_position_target_local_ned_message(
            1200, 2, 1, 1, 0, 1.0, 2.0, -20.0, 0, 0, 0, 0, 0, 0, 0, 0)),
        (2, ids.COMPANION_COMPONENT, mc.dialect.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)),
        (2, ids.COMPANION_COMPONENT, mc.dialect.MAVLink_command_long_message(
            2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
    ]
    return [mc.Codec(s, c, signing_key=key).encode(m, now_s=time.time()) for s, c, m in msgs]


REAL = _real_packets()
OWN = own_packets()
OWN_SIGNED = own_packets(KEY)
ALL = REAL + OWN + OWN_SIGNED


def mutate(rng: random.Random, packet: bytes) -> bytes:
    """One damaged packet: bit flips, a cut, a byte changed, bytes inserted or removed."""
    p = bytearray(packet)
    op = rng.randrange(6)
    if op == 0:
        for _ in range(rng.randint(1, 4)):
            p[rng.randrange(len(p))] ^= 1 << rng.randrange(8)
    elif op == 1:
        p = p[: rng.randrange(1, len(p))]
    elif op == 2:
        p[rng.randrange(len(p))] = rng.randrange(256)
    elif op == 3:
        at = rng.randrange(len(p))
        p[at:at] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 8)))
    elif op == 4 and len(p) > 2:
        at = rng.randrange(1, len(p))
        del p[at: at + rng.randint(1, 8)]
    else:
        p[1] = rng.randrange(256)  # the length byte
    return bytes(p) or b"\x00"


@st.composite
def damaged(draw) -> bytes:
    packet = draw(st.sampled_from(ALL))
    return mutate(random.Random(draw(st.integers(0, 2**32 - 1))), packet)


def _accounted(c: mc.Codec) -> int:
    return c.counters.decoded + c.counters.dropped


# -- the codec ---------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=1, max_size=600))
def test_codec_takes_random_bytes(data: bytes) -> None:
    for c in (mc.Codec(ids.GROUND_SYSTEM, 190), mc.Codec(ids.GROUND_SYSTEM, 190, signing_key=KEY)):
        out = c.decode(data, now_s=time.time())
        assert c.counters.received == 1
        assert len(out) == c.counters.decoded
        assert _accounted(c) >= 1


@settings(max_examples=400, deadline=None)
@given(data=damaged())
def test_codec_takes_damaged_packets(data: bytes) -> None:
    plain = mc.Codec(ids.GROUND_SYSTEM, 190)
    out = plain.decode(data)
    assert len(out) == plain.counters.decoded <= 1
    assert 1 <= _accounted(plain) <= 3
    signed = mc.Codec(ids.GROUND_SYSTEM, 190, signing_key=KEY)
    out = signed.decode(data, now_s=time.time())
    assert all(m._signed for m in out)  # nothing unsigned or unverified gets through
    assert _accounted(signed) >= 1


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(packets=st.lists(st.sampled_from(ALL), min_size=1, max_size=6),
       cuts=st.lists(st.integers(1, 400), max_size=10))
def test_codec_stream_mode_finds_every_packet_in_odd_chunks(packets: list[bytes],
                                                            cuts: list[int]) -> None:
    data = b"".join(packets)
    whole = mc.Codec(ids.GROUND_SYSTEM, 190)
    want = [bytes(m.get_msgbuf()) for m in whole.feed(data)]
    c = mc.Codec(ids.GROUND_SYSTEM, 190)
    got, at = [], 0
    for n in cuts + [len(data)]:
        got += [bytes(m.get_msgbuf()) for m in c.feed(data[at: at + n])]
        at += n
        assert len(c._stream_buf) <= 280  # at most one incomplete frame is held
        if at >= len(data):
            break
    assert got == want


def test_every_own_packet_decodes_and_every_signed_one_verifies() -> None:
    fresh = own_packets(KEY)  # signed now: a new stream more than a minute old is refused
    plain = mc.Codec(ids.GROUND_SYSTEM, 190, allowed_systems=None)
    assert all(len(plain.decode(p)) == 1 for p in OWN + fresh)
    keyed = mc.Codec(ids.GROUND_SYSTEM, 190, signing_key=KEY)
    now = time.time()
    assert all(len(keyed.decode(p, now_s=now)) == 1 for p in fresh)
    assert all(keyed.decode(p, now_s=now) == [] for p in OWN)
    assert keyed.counters.unsigned == len(OWN)
    assert all(keyed.decode(p, now_s=now) == [] for p in fresh)  # again: replays
    assert keyed.counters.replayed == len(fresh)
    late = mc.Codec(ids.GROUND_SYSTEM, 190, signing_key=KEY)
    assert all(late.decode(p, now_s=now + 61.0) == [] for p in fresh)  # stale new streams
    assert late.counters.replayed == len(fresh)


SIGNED_STREAMS = {(p[5], p[6]) for p in OWN_SIGNED}  # (system, component) of each signer


@pytest.mark.slow  # 20k datagrams, then a memory check (~1.5 s)
def test_codec_memory_stays_flat_under_20k_bad_datagrams() -> None:
    rng = random.Random(7)
    batch = [mutate(rng, rng.choice(ALL)) for _ in range(4500)]
    batch += [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(500)]
    for c in (mc.Codec(ids.GROUND_SYSTEM, 190), mc.Codec(ids.GROUND_SYSTEM, 190, signing_key=KEY)):
        for d in batch:  # warm up caches, loggers
            c.decode(d, now_s=1.7e9)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(3):
            for d in batch:
                c.decode(d, now_s=1.7e9)
        after = tracemalloc.get_traced_memory()[0]
        tracemalloc.stop()
        assert after - before < 256 * 1024, after - before
        assert c.counters.received == 4 * len(batch)
        assert _accounted(c) >= c.counters.received
        # only verified signed streams are kept: at most the genuine signers in the mix
        assert len(c._streams) <= len(SIGNED_STREAMS)


# -- the tlog reader ---------------------------------------------------------------


CAPTURE_HEAD = CAPTURE.read_bytes()[:30_000] if HAVE_CAPTURE else b""


@needs_capture
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_mutations=st.integers(1, 12),
       chunk=st.integers(1, 5000))
@pytest.mark.slow  # 150 damaged captures (~2 s)
def test_tlog_reader_takes_damaged_captures(seed: int, n_mutations: int, chunk: int) -> None:
    rng = random.Random(seed)
    data = bytearray(CAPTURE_HEAD[: rng.randrange(1, len(CAPTURE_HEAD))])
    for _ in range(n_mutations):
        op = rng.randrange(4)
        at = rng.randrange(len(data)) if data else 0
        if op == 0 and data:
            data[at] ^= 1 << rng.randrange(8)
        elif op == 1:
            data[at:at] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64)))
        elif op == 2 and data:
            del data[at: at + rng.randint(1, 64)]
        else:
            data[at:at] = rng.choice(ALL)  # a packet without its timestamp
    data = bytes(data)
    cap = read_tlog(data)
    c = cap.counters
    assert c.records == len(cap.records) == c.decoded + c.bad_crc + c.unknown_msgid + \
        c.undecodable
    framed = sum(8 + len(r.raw) for r in cap.records)
    assert framed + c.skipped_bytes + c.tail_bytes == len(data)
    assert all(r.msg is not None for r in cap.records if r.ok)
    # the incremental parser, fed in odd chunks, finds exactly the same records
    parser = TlogParser()
    recs = []
    for at in range(0, len(data), chunk):
        recs += parser.feed(data[at: at + chunk])
    recs += parser.close()
    assert [(r.t_us, r.raw) for r in recs] == [(r.t_us, r.raw) for r in cap.records]


# -- every process's UDP ports -------------------------------------------------------


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def _port_fuzz(rng: random.Random, n: int) -> list[bytes]:
    """Random bytes, damaged real and own packets, and valid packets from strangers."""
    stranger = mc.Codec(77, 1)
    valid_foreign = stranger.encode(mc.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    out = []
    for k in range(n):
        kind = k % 4
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
        elif kind == 3:
            out.append(rng.choice([valid_foreign, rng.choice(OWN), rng.choice(REAL or OWN)]))
        else:
            out.append(mutate(rng, rng.choice(ALL)))
    return out


def _blast(port: int, datagrams: list[bytes]) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k, d in enumerate(datagrams):
            s.sendto(d, ("127.0.0.1", port))
            if k % 100 == 99:
                time.sleep(0.01)  # paced: the test counts exactly, no kernel drop wanted
    finally:
        s.close()


def _start(args: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with log.open("wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen([sys.executable, *args], stdout=out,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _wait_bound(port: int, timeout_s: float = 60.0) -> None:
    """Until something has bound 127.0.0.1:port (bind fails while it is taken)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return
        finally:
            s.close()
        time.sleep(0.05)
    raise TimeoutError(f"nothing bound port {port}")


def _udp_rx_queues() -> dict[int, int]:
    """Bytes waiting unread in each loopback UDP socket's receive queue, by local port."""
    out: dict[int, int] = {}
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        port = int(fields[1].split(":")[1], 16)
        out[port] = out.get(port, 0) + int(fields[4].split(":")[1], 16)
    return out


def _wait_drained(ports: Iterable[int], timeout_s: float = 30.0) -> None:
    """Until every datagram sent to `ports` has been read by its process."""
    deadline = time.monotonic() + timeout_s
    while any(_udp_rx_queues().get(p, 0) for p in ports):
        if time.monotonic() > deadline:
            raise TimeoutError(f"datagrams still unread on {sorted(ports)}")
        time.sleep(0.02)


@pytest.mark.slow  # a companion and a simulator as processes
def test_every_process_port_takes_fuzz(tmp_path: Path) -> None:
    scenario = tmp_path / "small.toml"
    scenario.write_text((ROOT / "scenarios" / "nominal.toml").read_text().replace(
        "uavs = 8", "uavs = 4"))
    # a companion and a simulator on separate port plans: nothing but the fuzz reaches them
    base_c = free_base_port(4)
    base_s = free_base_port(4, start=base_c + 100)
    comp = _start(["-m", "companion", "--id", "1", "--scenario", str(scenario), "--base-port",
                   str(base_c), "--stats", str(tmp_path / "uav1-stats.json")],
                  tmp_path / "uav1.log")
    sim = _start(["-m", "sim", "--scenario", str(scenario), "--base-port", str(base_s),
                  "--out", str(tmp_path), "--gcs", "none", "--wait-followers", "0.1",
                  "--no-lockstep", "--speed", "1"], tmp_path / "sim.log")
    try:
        pc, ps = PortPlan(base_c), PortPlan(base_s)
        _wait_bound(pc.companion(1))
        _wait_bound(ps.autopilot(4))
        time.sleep(0.3)
        rss0 = {"companion": _rss_kb(comp.pid), "sim": _rss_kb(sim.pid)}
        rng = random.Random(2024)
        targets = {"companion": [pc.companion(1)],
                   "hub": [ps.hub], "autopilots": [ps.autopilot(i) for i in range(1, 5)]}
        sent: dict[int, int] = {}
        for ports in targets.values():
            for port in ports:
                batch = _port_fuzz(rng, 1500)
                _blast(port, batch)
                sent[port] = len(batch)
        _wait_drained(sent)
        rss1 = {"companion": _rss_kb(comp.pid), "sim": _rss_kb(sim.pid)}
        assert comp.poll() is None and sim.poll() is None  # nothing crashed
        for p in (comp, sim):
            p.send_signal(signal.SIGTERM)
        assert comp.wait(timeout=10) == 0 and sim.wait(timeout=10) == 0
    finally:
        for p in (comp, sim):
            if p.poll() is None:
                p.kill()
                p.wait()
    for name in rss0:  # bounded: a few MB at most for ~10k bad datagrams
        assert rss1[name] - rss0[name] < 16 * 1024, (name, rss0, rss1)
    st = json.loads((tmp_path / "uav1-stats.json").read_text())
    c = st["codec"]
    assert st["internal_errors"] == 0
    assert c["received"] == sent[pc.companion(1)]
    assert c["decoded"] + sum(c[k] for k in c if k not in ("received", "decoded")) >= \
        c["received"]
    assert c["bad_frame"] and c["bad_crc"] and c["truncated"] and c["unknown_msgid"]
    assert c["foreign_system"] > 0  # the stranger (system 77)
    sim_stats = json.loads((tmp_path / "sim-stats.json").read_text())
    codecs = {ps.hub: sim_stats["codec"]["hub"]} | {
        ps.autopilot(i): sim_stats["codec"]["autopilots"][str(i)] for i in range(1, 5)}
    for port, cc in codecs.items():
        assert cc["received"] == sent[port], (port, cc)
        assert cc["decoded"] + sum(cc[k] for k in cc if k not in ("received", "decoded")) >= \
            cc["received"]
    # what the sim decoded it also recorded: the fuzz that parsed is in the tlog, nothing more
    cap = read_tlog(tmp_path / "run.tlog", dialect=mc.dialect)
    assert cap.counters.records == sim_stats["records"]
    assert sum(sim_stats["received"].values()) == sum(cc["decoded"] for cc in codecs.values())
