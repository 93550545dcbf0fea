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
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Iterable
from pathlib import Path
from typing import Any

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
    # One codec per (system, component) stream, as each sender has: its signing timestamps
    # rise packet by packet. Codecs of their own could stamp two packets of one stream
    # within the same 10 us tick, and the second would rightly be refused as a replay.
    codecs = {(s, c): mc.Codec(s, c, signing_key=key) for s, c, _ in msgs}
    return [codecs[s, c].encode(m, now_s=time.time()) for s, c, m in msgs]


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
@pytest.mark.io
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


# -- numbers that enter: commands, scenarios, captures ------------------------------------

EXTREME = (1e39, -1e39, 1e300, -1e300, 1e-300, -1e-300, 3.5e38, 1e30, 1e12, 1e6, 1e-9,
           0.0, -0.0, -1.0, 2**63 - 1, -(2**63), float("nan"), float("inf"), float("-inf"))
"""Values an attacker or a typo gives: beyond float32, tiny, negative, not finite."""


def _one_line(message: str) -> None:
    assert message and "\n" not in message and "Traceback" not in message, message


@pytest.mark.parametrize("path", ["cli", "mqtt", "web"])
def test_bias_beyond_float32_is_refused_naming_the_field_and_range(path: str) -> None:
    """`inject bias 2 --x 1e39` killed the simulator at its next step; now every command
    path refuses it with one line naming x and its range."""
    from fleettrack.telemetry.topics import FaultCommandError, parse_fault_command
    from fleettrack.web.commands import RequestError, fault_command
    from tools.inject import command_from_words

    with pytest.raises((FaultCommandError, RequestError)) as exc:
        if path == "cli":
            command_from_words(["bias", "2"], x=1e39)
        elif path == "mqtt":
            parse_fault_command(json.dumps(
                {"v": 1, "id": "a", "action": "inject", "kind": "bias", "uav": 2, "x": 1e39}))
        else:
            fault_command({"action": "inject", "kind": "bias", "uav": 2, "x": 1e39})
    message = str(exc.value)
    _one_line(message)
    assert "x" in message and "[-10000, 10000] m" in message and "1e+39" in message


@pytest.mark.io
def test_inject_command_line_refuses_bias_beyond_float32() -> None:
    """The real command: exit 2 and one line, before any broker is asked."""
    proc = subprocess.run([sys.executable, "-m", "fleettrack", "inject", "bias", "2", "--x",
                           "1e39", "--mqtt", "mqtt://127.0.0.1:1", "--timeout", "1"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "x: must be in [-10000, 10000] m" in lines[0], proc.stderr


_CMD_KINDS = ("bias", "drift", "noise", "loss", "loc", "stuck", "cn")


@settings(max_examples=600, deadline=None, derandomize=True)
@given(kind=st.sampled_from(_CMD_KINDS), field=st.sampled_from(("x", "y", "factor", "p",
                                                                 "duration_s")),
       value=st.one_of(st.sampled_from(EXTREME), st.floats(), st.integers(-2**70, 2**70),
                       st.integers(-10**400, 10**400)))
def test_mutated_command_payloads_are_refused_in_one_line_or_fit_the_limits(
        kind: str, field: str, value: float) -> None:
    from fleettrack.core.limits import LIMITS
    from fleettrack.faults import BY_NAME
    from fleettrack.telemetry.topics import FaultCommandError, parse_fault_command

    payload: dict = {"v": 1, "id": "f", "action": "inject", "kind": kind, "uav": 2}
    payload.update({"bias": {"x": 5.0}, "drift": {"x": 0.5}, "noise": {"factor": 4.0},
                    "loss": {"p": 0.5}, "cn": {"peer": 3}}.get(kind, {}))
    payload[field] = value
    try:
        raw = json.dumps(payload)
    except ValueError:
        return
    try:
        cmd = parse_fault_command(raw)
    except FaultCommandError as exc:
        _one_line(str(exc))
        assert str(exc).startswith(f"{exc.field}: ")
        return
    row = BY_NAME[kind].magnitude
    if row and BY_NAME[kind].vector:
        assert LIMITS[row].contains(cmd.x) and LIMITS[row].contains(cmd.y)
    if row == "noise_factor":
        assert cmd.factor is not None and LIMITS[row].contains(cmd.factor)
    if cmd.duration_s is not None:
        assert LIMITS["fault_duration_s"].contains(cmd.duration_s)
    for v in (cmd.x, cmd.y, cmd.p or 0.0, cmd.factor or 0.0, cmd.duration_s or 0.0):
        assert abs(v) <= mc.FLT_MAX  # every number fits the float32 it may travel as


def _numeric_leaves(obj: object, path: tuple = ()) -> Iterable[tuple]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numeric_leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numeric_leaves(v, (*path, i))
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield path


def _base_scenario() -> dict:
    import tomllib

    data = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())
    data["faults"].append({"type": "bias", "uav": 2, "start_s": 30.0, "x_m": 10.0})
    data["faults"].append({"type": "noise", "uav": 6, "start_s": 40.0, "end_s": 50.0,
                           "factor": 4.0})
    data["home"] = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}
    data["target"].update({"init_sigma_m": 10.0, "init_sigma_mps": 3.0})
    data["links"] = {"loss_p": 0.0, "latency_ms": 0.0}
    return data


BASE_SCENARIO = _base_scenario()
SCENARIO_NUMBERS = sorted(_numeric_leaves(BASE_SCENARIO), key=str)
NASTY_NAMES = ("../../x", "a/b", "x\0y", "..", ".", "a\\b", "n" * 500, "ok-name")


def _set(data: dict, path: tuple, value: object) -> None:
    node: Any = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


@pytest.mark.heavy
@settings(max_examples=1000, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(changes=st.lists(st.tuples(st.sampled_from(SCENARIO_NUMBERS),
                                  st.one_of(st.sampled_from(EXTREME), st.floats(),
                                            st.integers(-2**63, 2**63 - 1),
                                            st.integers(-10**400, 10**400),
                                            *[st.floats(0.01, 100.0)] * 4,
                                            *[st.integers(1, 8)] * 2)),
                        min_size=1, max_size=3),
       name=st.sampled_from(NASTY_NAMES + ("fuzz",) * 12),
       long_description=st.sampled_from((False,) * 9 + (True,)))
def test_mutated_scenarios_are_refused_in_one_line_or_build_their_world(
        changes: list, name: str, long_description: bool) -> None:
    """Mutated scenario numbers (and names, descriptions): every refusal is one line naming
    a field, and every accepted scenario is physical, fits in memory and builds its world
    and its followers without error."""
    import copy
    import dataclasses
    import warnings

    from fleettrack.core.follower import Follower
    from fleettrack.core.limits import LIMITS, MEMORY_MAX_BYTES
    from fleettrack.evaluation.batch import run_batch
    from fleettrack.scenario import ScenarioError
    from fleettrack.scenario.spec import parse_scenario
    from fleettrack.scenario.world import generate

    data = copy.deepcopy(BASE_SCENARIO)
    for path, value in changes:
        _set(data, path, value)
    data["name"] = name
    if long_description:
        data["description"] = "d" * 1_000_000
    try:
        sc = parse_scenario(data)
    except ScenarioError as exc:
        _one_line(str(exc))
        return
    assert "/" not in sc.name and "\0" not in sc.name and sc.name not in (".", "..")
    assert len(sc.description) <= 10_000
    assert sc.steps * sc.n_uavs * 45 * 8 <= MEMORY_MAX_BYTES
    for v in (*sc.target.position_m, *sc.target.velocity_mps):
        assert abs(v) <= LIMITS["position_m"].hi
    assert LIMITS["home_alt_m"].contains(sc.home.alt_m)
    short = dataclasses.replace(sc, duration_s=min(sc.duration_s, 20 * sc.dt_s))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow in the world is a failure too
        world = generate(short, 1, 1)
        assert np.all(np.isfinite(world.truth)) and np.all(np.isfinite(world.z))
        x0, P0 = short.prior()
        for uav in range(1, short.n_uavs + 1):
            Follower(short.follower_config(uav), x0, P0, 0.0)
        result = run_batch(world)  # and the engine flies it (montecarlo's, held to the core)
        assert np.all(np.isfinite(result.err2))


@pytest.mark.io
@pytest.mark.parametrize("command", ["score", "rerun"])
def test_dev_zero_is_refused_within_a_second(command: str) -> None:
    """`score /dev/zero` and `rerun /dev/zero` read until the OOM killer came (13.8 and
    23.1 GB). The process here runs under a 2 GiB address-space limit, so the old code
    fails fast (MemoryError) instead of eating the machine."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 * 2**30, 2 * 2**30))

    proc = subprocess.run([sys.executable, "-m", "fleettrack", command, "/dev/zero"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT,
                          preexec_fn=limit)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "/dev/zero" in lines[0] and "not a capture" in lines[0], lines
    # and the refusal itself takes well under a second (timed in this process: the
    # subprocess's time is mostly its imports)
    from fleettrack.tlog.runs import check_one_run

    started = time.perf_counter()
    with pytest.raises(ValueError, match="is a device, not a capture"):
        check_one_run("/dev/zero", command=command)
    assert time.perf_counter() - started <= 1.0


def test_a_file_of_zeros_is_refused_without_reading_it_whole(tmp_path: Path) -> None:
    from fleettrack.tlog.runs import check_capture_file, check_one_run

    path = tmp_path / "zeros.tlog"
    with path.open("wb") as fh:
        fh.truncate(64 * 2**20)  # 64 MiB of zeros, sparse
    started = time.perf_counter()
    with pytest.raises(ValueError, match="does not start like a capture"):
        check_one_run(path)
    assert time.perf_counter() - started <= 1.0
    with pytest.raises(ValueError, match="is a directory"):
        check_capture_file(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="is a pipe"):
        check_capture_file(fifo)  # (never opened: a FIFO with no writer would block)


@pytest.mark.parametrize("raw", [
    "[" * 200_000 + "]" * 200_000,  # nested 200k deep
    '{"v": 1, "action": "inject", "kind": "bias", "uav": 2, "x": ' + "9" * 5000 + "}",
    '{"v": 1, "action": "inject", "kind": "bias", "uav": 2, "x": 1e400}',
    '{"v": 1, "action": "inject", "kind": "bias", "uav": 2, "x": 1' + "0" * 400 + "}",
    "{" + " " * (2 << 20) + "}",  # 2 MiB
])
def test_payloads_python_cannot_read_are_refused_in_one_line(raw: str) -> None:
    """They got no acknowledgement: json raised RecursionError or ValueError past decode."""
    from fleettrack.telemetry.topics import PayloadError, parse_fault_command

    with pytest.raises(PayloadError) as exc:
        parse_fault_command(raw)
    _one_line(str(exc.value))


def _mutated_payloads(rng: random.Random, n: int) -> Iterable[bytes]:
    """Valid cmd/fault payloads of every kind, with bytes flipped, cut, inserted, numbers
    swapped for extreme ones."""
    bases = [json.dumps(p).encode() for p in (
        {"v": 1, "id": "a", "action": "inject", "kind": "bias", "uav": 2, "x": 10.0},
        {"v": 1, "id": "b", "action": "inject", "kind": "drift", "uav": 3, "y": 0.5},
        {"v": 1, "id": "c", "action": "inject", "kind": "cn", "uav": 3, "peer": 4},
        {"v": 1, "id": "d", "action": "inject", "kind": "noise", "uav": 1, "factor": 5.0,
         "duration_s": 10.0},
        {"v": 1, "id": "e", "action": "inject", "kind": "loss", "uav": 1, "p": 0.5},
        {"v": 1, "id": "f", "action": "clear", "kind": "all"},
    )]
    numbers = [repr(v).encode() for v in EXTREME if math.isfinite(v)] + [b"9" * 5000,
                                                                          b"1" + b"0" * 400]
    for _ in range(n):
        p = bytearray(rng.choice(bases))
        op = rng.randrange(4)
        if op == 0:
            p[rng.randrange(len(p))] = rng.randrange(256)
        elif op == 1:
            p = p[: rng.randrange(1, len(p))]
        elif op == 2:
            at = rng.randrange(len(p))
            p[at:at] = rng.choice([b"[", b"{", b'"', b",", b"-", b"e9", b"\\u0000"])
        else:
            digits = [m for m in re.finditer(rb"-?\d+(\.\d+)?", bytes(p))]
            if digits:
                m = rng.choice(digits)
                p[m.start():m.end()] = rng.choice(numbers)
        yield bytes(p)


def test_mutated_command_payloads_get_an_answer_every_time() -> None:
    """20,000 mutated cmd/fault payloads (seeded): each parses to a command whose numbers
    fit float32, or is refused with a one-line `PayloadError`; nothing else escapes."""
    from fleettrack.telemetry.topics import PayloadError, parse_fault_command

    accepted = 0
    for raw in _mutated_payloads(random.Random(29), 20_000):
        try:
            cmd = parse_fault_command(raw)
        except PayloadError as exc:
            _one_line(str(exc))
            continue
        accepted += 1
        for v in (cmd.x, cmd.y, cmd.p or 0.0, cmd.factor or 0.0, cmd.duration_s or 0.0):
            assert abs(v) <= mc.FLT_MAX
    assert 100 < accepted < 19_000  # the mutations exercise both sides


def _scenario_file(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


NOMINAL = (ROOT / "scenarios" / "nominal.toml").read_text()


@pytest.mark.parametrize("case", ["dev-zero", "deep", "nul", "huge", "binary", "too-big",
                                  "name", "dt-1e-9", "duration-1e12", "alpha-1e-300",
                                  "far"])
def test_bad_scenario_files_are_refused_in_one_line(tmp_path: Path, case: str) -> None:
    from fleettrack.scenario import ScenarioError, load_scenario

    path: Path | str
    if case == "dev-zero":
        path = "/dev/zero"
    else:
        text: str | bytes = {
            "deep": "a = " + "[" * 100_000 + "]" * 100_000,
            "nul": NOMINAL.replace('model = "cv"', 'model = "cv"\nfrom_tlog = "a\\u0000b"'),
            "huge": "# " + "x" * (2 << 20),
            "binary": b"\xff\xfe" * 100,
            "too-big": NOMINAL.replace("dt_s = 0.1", "dt_s = 0.001")
            .replace("duration_s = 120.0", "duration_s = 1000000.0"),
            "name": NOMINAL.replace('name = "nominal"', 'name = "../../x"'),
            "dt-1e-9": NOMINAL.replace("dt_s = 0.1", "dt_s = 1e-9"),
            "duration-1e12": NOMINAL.replace("duration_s = 120.0", "duration_s = 1e12"),
            "alpha-1e-300": NOMINAL.replace("alpha = 0.0001", "alpha = 1e-300"),
            # 10 m/s for 2e5 s, with its random walk: far beyond what a follower believes
            "far": NOMINAL.replace("dt_s = 0.1", "dt_s = 1.0")
            .replace("duration_s = 120.0", "duration_s = 200000.0")
            .replace("loc_timeout_s = 0.35", "loc_timeout_s = 3.5")
            .replace("cn_timeout_s = 0.35", "cn_timeout_s = 3.5"),
        }[case]
        path = _scenario_file(tmp_path, "bad.toml", text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    _one_line(str(exc.value))
    if case == "too-big":
        assert "GiB" in str(exc.value) and "1000000000 steps" in str(exc.value)
    if case == "far":
        assert "the target may reach" in str(exc.value), exc.value


@pytest.mark.io
@pytest.mark.parametrize(("argv", "expected"), [
    (["-m", "sim", "--scenario", "{short}", "--duration", "2"], "shorter than one step"),
    (["-m", "sim", "--scenario", "{name}"], "name: must be printable"),
    (["-m", "companion", "--id", "1", "--scenario", "{name}"], "name: must be printable"),
    (["-m", "fleettrack", "montecarlo", "{short}", "--duration", "2", "--runs", "1"],
     "shorter than one step"),
    (["-m", "fleettrack", "montecarlo", "{nominal}", "--runs", "1000000"],
     "x 1000000 run(s) need about"),
])
def test_the_process_entry_points_run_the_same_checks_as_up(tmp_path: Path, argv: list[str],
                                                             expected: str) -> None:
    """`python -m sim` had none of `up`'s checks: dt_s = 10 with --duration 2 raised an
    IndexError, a name of ../../x wrote outside runs/. Each now exits 2 with one line."""
    files = {
        "short": _scenario_file(tmp_path, "short.toml", NOMINAL.replace("dt_s = 0.1", "dt_s = 10")
                                .replace("duration_s = 120.0", "duration_s = 100.0")
                                .replace("score_from_s = 20.0", "score_from_s = 0.0")
                                .replace("loc_timeout_s = 0.35", "loc_timeout_s = 20")),
        "name": _scenario_file(tmp_path, "name.toml",
                               NOMINAL.replace('name = "nominal"', 'name = "../../x"')),
        "nominal": ROOT / "scenarios" / "nominal.toml",
    }
    args = [a.format(**{k: str(v) for k, v in files.items()}) for a in argv]
    if args[1] == "sim":
        args += ["--out", str(tmp_path / "out")]
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error" in lines[0] and expected in lines[0], proc.stderr
    assert not list(tmp_path.parent.glob("x-*")), "wrote outside its directory"


def test_observations_beyond_physical_ranges_are_counted_and_dropped() -> None:
    """A FOLLOW_TARGET at an altitude of 1e38 m or with a variance of 1e30 m^2 is a bad
    value to the codec; one 2000 km from home is refused by the conversion."""
    home = Home(47.3977, 8.5456, 488.0)
    rx = mc.Codec(3, ids.COMPANION_COMPONENT)
    tx = mc.Codec(3, ids.SENSOR_COMPONENT)
    lat, lon, alt = home.from_enu(10.0, 20.0, 0.0)
    good = mc.follow_target_msg(1.0, lat, lon, alt, (9.0, 9.0))
    assert len(rx.decode(tx.encode(good))) == 1
    for bad in (mc.follow_target_msg(1.0, lat, lon, 1e38, (9.0, 9.0)),
                mc.follow_target_msg(1.0, lat, lon, alt, (1e30, 9.0))):
        assert rx.decode(tx.encode(bad)) == []
    assert rx.counters.bad_value == 2
    far = home.from_enu(2e6, 0.0, 0.0)
    (msg,) = rx.decode(tx.encode(mc.follow_target_msg(1.0, far[0], far[1], alt, (9.0, 9.0))))
    with pytest.raises(ValueError, match="outside"):
        mc.observation_from_follow_target(msg, home)
    assert mc.observation_from_follow_target(rx.decode(tx.encode(good))[0], home).z_m == \
        pytest.approx((10.0, 20.0), abs=0.05)
