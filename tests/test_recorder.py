"""Nothing lost: the simulator's tlog against its own counters, after SIGTERM and SIGKILL.

The runs are the ones of tests/test_process_faults.py (one fleet, shared session fixture):
run 2 ended with SIGTERM mid-run, run 1 with SIGKILL of the simulator. What the tlog holds
and how the counters reconcile with it is documented in sim/stats.py.
"""

from __future__ import annotations

import json
import tomllib
from collections import Counter

import pytest

# As pytest imports it (tests/ on sys.path), so that its story is flown once for both modules.
import test_process_faults as faults

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.ids import RUN_END_STATUSTEXT_ID
from fleettrack.scenario.spec import parse_scenario
from fleettrack.sim.streams import DEFAULT_INTERVALS_S
from fleettrack.tlog import read_tlog
from fleettrack.tlog.reader import TIMESTAMP_LEN

restart_fleet = faults.restart_fleet
RestartStory = faults.RestartStory
N = faults.N

pytestmark = [pytest.mark.timeout(240), pytest.mark.fleet]

DIALECT = mc.dialect
MAX_PACKET = 280


def _types(capture) -> Counter[str]:
    return Counter(r.msg.get_type() for r in capture.records if r.ok)


def test_sigterm_tlog_reconciles_exactly_with_sim_stats(restart_fleet: RestartStory) -> None:
    d = restart_fleet.run2
    stats = json.loads((d / "sim-stats.json").read_text())
    cap = read_tlog(d / "run.tlog", dialect=DIALECT)
    c = cap.counters
    assert c.records == c.decoded == stats["records"] == len(cap.records)
    assert (c.bad_crc, c.unknown_msgid, c.undecodable, c.skipped_bytes) == (0, 0, 0, 0)
    assert not c.truncated_tail and stats["unrecordable"] == 0
    sent = Counter(stats["sent"])
    unrec = Counter(stats["sent_unrecorded"])
    received = Counter(stats["received"])
    expected = sent - unrec + received
    assert _types(cap) == expected
    # the split by direction holds too: what the companions sent is what the sim received
    from_companions = Counter(r.msg.get_type() for r in cap.records
                              if r.compid == ids.COMPANION_COMPONENT and 1 <= r.sysid <= N)
    assert from_companions == received
    assert received["FLEET_ESTIMATE"] > 1000 and received["SET_POSITION_TARGET_LOCAL_NED"] > 200
    # the ground link's vehicle streams, the hub's stage announcements and its answers
    # to the companions' heartbeats (the scenario digest, a TUNNEL) are the only
    # unrecorded output; the target's GPS stream is recorded
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "TUNNEL"} <= set(unrec) <= {
        "HEARTBEAT", "GLOBAL_POSITION_INT", "FLEET_SYNC", "TUNNEL", *DEFAULT_INTERVALS_S,
        "STATUSTEXT"}
    target_gpi = sum(1 for r in cap.records if r.ok and r.sysid == ids.TARGET_SYSTEM
                     and r.msg.get_type() == "GLOBAL_POSITION_INT")
    assert target_gpi > 0
    # forwarded estimates are not recorded again: forwarded = routed x degree - drops
    # (the small scenario's graph is regular)
    degree = parse_scenario(tomllib.loads(faults.SMALL_SCENARIO)).graph.degree()
    drops = stats["drops"]
    routed = received["FLEET_ESTIMATE"] - drops.get("foreign", 0)
    drop_records = _types(cap)["FLEET_DROP"]
    assert sum(v for k, v in drops.items() if k != "foreign") == drop_records
    assert stats["forwarded"] == degree * routed - drop_records


def test_sigterm_flushes_the_tlog_with_a_closing_record(restart_fleet: RestartStory) -> None:
    d = restart_fleet.run2
    cap = read_tlog(d / "run.tlog", dialect=DIALECT)
    last = cap.records[-1]
    assert last.ok and last.msg.get_type() == "STATUSTEXT"
    assert last.msg.id == RUN_END_STATUSTEXT_ID
    end = json.loads(last.msg.text)
    stats = json.loads((d / "sim-stats.json").read_text())
    assert end == {"end": "stopped", "steps": stats["steps_run"]}
    truth_t = [r.msg.time_usec / 1e6 for r in cap.records if r.msg.get_type() == "FLEET_TRUTH"]
    assert truth_t[-1] >= restart_fleet.sim2_stopped_at_s  # nothing before the stop lost


def test_sigkill_leaves_a_readable_tlog_cut_at_most_one_record(
        restart_fleet: RestartStory) -> None:
    d = restart_fleet.run1
    assert not (d / "sim-stats.json").exists()  # killed: no stats, no closing record
    cap = read_tlog(d / "run.tlog", dialect=DIALECT)
    c = cap.counters
    assert c.records == c.decoded and c.skipped_bytes == 0 and c.bad_crc == 0
    assert c.tail_bytes <= TIMESTAMP_LEN + MAX_PACKET  # at most the last record cut
    assert not any(r.msg.get_type() == "STATUSTEXT" and r.msg.id == RUN_END_STATUSTEXT_ID
                   for r in cap.records)
    truth_t = [r.msg.time_usec / 1e6 for r in cap.records if r.msg.get_type() == "FLEET_TRUTH"]
    # the writer flushes every 0.5 s wall: at 10x at most ~5 s of simulation is unflushed
    assert truth_t[-1] >= restart_fleet.sim_killed_at_s - 6.0
    assert truth_t == sorted(truth_t) and len(truth_t) == len(set(truth_t))
