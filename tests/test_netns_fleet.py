"""Eight companions in eight network namespaces, direct links, each autopilot over a pty
serial line: they fly and score; a LOC (the scenario's) and a CN made by taking a veth
down are flagged by both ends; a companion killed and restarted rejoins; nothing is left.

One fleet at x1 (sim time is wall time, so "<= 1 s" and "<= 3 s after its restart" are
what a user would see) lives through the whole story in the module fixture `story`:

    t = 4 s   LOC on UAV-5 (the scenario's schedule; the simulator stops its sensor)
    t ~ 6 s   UAV-3's air veth down: 2 and 4 lose it, it loses them; up again at ~ 9 s
    t ~ 11 s  UAV-8 killed (SIGKILL), started again at ~ 12 s
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.runlog import RunRecord, load_run, score_run
from fleettrack.launcher import Fleet
from fleettrack.netns import NetnsPlacement, leftovers
from tests.fleet_helpers import ROOT, fleet_spec
from tests.netns_fixture import make_netns, needs_netns

pytestmark = [needs_netns, pytest.mark.fleet, pytest.mark.timeout(300)]

CUT, KILLED, LOC = 3, 8, 5
SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text().replace(
    "score_from_s = 20.0", "score_from_s = 2.0") + """
[[faults]]
type = "loc"
uav = 5
start_s = 4.0
"""


@dataclass
class Story:
    out: Path
    prefix: str = ""
    cut_at_s: float = 0.0
    restored_at_s: float = 0.0
    killed_at_s: float = 0.0
    restarted_at_s: float = 0.0
    rejoined_at_s: float = 0.0  # the restarted companion's first clock tick
    restart_wall_s: float = 0.0  # wall seconds from its start to its first tick
    during: dict[str, list[str]] = field(default_factory=dict)
    after: dict[str, list[str]] = field(default_factory=dict)
    codes: dict[str, int | None] = field(default_factory=dict)
    serial: dict[int, dict] = field(default_factory=dict)

    @property
    def run(self) -> RunRecord:
        return load_run(self.out / "run.tlog")


def _wait(fleet: Fleet, cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        fleet.poll_tap()
        time.sleep(0.01)


def _sim_time(fleet: Fleet, t_s: float) -> float:
    # bounds for a loaded machine: eight companions starting at once can take a minute
    _wait(fleet, lambda: fleet.sim_time_s >= t_s, 120.0, f"sim time {t_s} s")
    return fleet.sim_time_s


def _first_tick(log: Path) -> float | None:
    m = re.search(r"first clock tick at t=([0-9.]+) s", log.read_text(errors="replace"))
    return float(m.group(1)) if m else None


@pytest.fixture(scope="module")
def story(tmp_path_factory: pytest.TempPathFactory) -> Story:
    out = tmp_path_factory.mktemp("netns-fleet")
    scenario = out / "netns.toml"
    scenario.write_text(SCENARIO)
    s = Story(out / "run")
    with make_netns(8) as net:
        s.prefix = net.plan.prefix
        spec = replace(fleet_spec(s.out, scenario=scenario, duration_s=20.0, speed=1.0,
                                  extra_sim_args=("--wait-followers", "120")),
                       placement=NetnsPlacement(net.plan), links="direct")
        fleet = Fleet(spec)
        try:
            fleet.start()
            _sim_time(fleet, 6.0)
            net.cut(CUT)
            s.cut_at_s = fleet.sim_time_s  # read up to a ground period (0.25 s) late: an
            # upper bound of each delay measured from it
            _sim_time(fleet, s.cut_at_s + 3.0)
            net.restore(CUT)
            s.restored_at_s = fleet.sim_time_s
            s.killed_at_s = _sim_time(fleet, 11.0)
            fleet.kill_companion(KILLED)
            s.restarted_at_s = _sim_time(fleet, s.killed_at_s + 1.0)
            started = time.monotonic()
            fleet.start_companion(KILLED)
            log = s.out / f"uav{KILLED}.log"
            _wait(fleet, lambda: _first_tick(log) is not None, 60.0, "the restarted tick")
            s.restart_wall_s = time.monotonic() - started
            s.rejoined_at_s = _first_tick(log) or 0.0
            s.during = leftovers(s.prefix)
            assert fleet.wait(timeout_s=120.0) == 0, (s.out / "sim.log").read_text()[-2000:]
        finally:
            s.codes = fleet.stop()
    s.after = leftovers(s.prefix)
    for i in range(1, 9):
        path = s.out / f"uav{i}-serial-stats.json"
        if path.exists():
            s.serial[i] = json.loads(path.read_text())
    (out / "story.json").write_text(json.dumps({
        k: getattr(s, k) for k in ("prefix", "cut_at_s", "restored_at_s", "killed_at_s",
                                   "restarted_at_s", "rejoined_at_s", "restart_wall_s",
                                   "codes", "serial")}, indent=2))
    return s


def _flags(run: RunRecord, kind: FaultKind, state: VerdictState,
           peer: int) -> dict[int, float]:
    """Reporter -> the first time it said `state` of `kind` about `peer` (a CN's far end,
    a LOC's own follower)."""
    out: dict[int, float] = {}
    for t, reporter, k, st, subject, p in run.verdicts:
        if k is kind and st is state and (p if kind is FaultKind.CN else subject) == peer:
            out.setdefault(reporter, t)
    return out


def test_the_fleet_flies_in_namespaces_and_scores(story: Story) -> None:
    assert story.codes == {**{f"uav{i}": 0 for i in range(1, 9)}, "sim": 0}, story.codes
    sim = json.loads((story.out / "sim-stats.json").read_text())
    assert sim["links_kind"] == "direct" and sim["forwarded"] == 0
    score = score_run(story.run)
    assert score["mean"]["rmse_estimate_m"] < 1.0, score["mean"]
    # every autopilot link went over its pty, with no frame lost on the line
    assert sorted(story.serial) == list(range(1, 9))
    for i, st in story.serial.items():
        assert st["pty_to_udp_packets"] > 100, (i, st)
        if i != KILLED:  # the simulator's whole traffic to it: a clock tick every step and more
            assert st["udp_to_pty_datagrams"] >= 0.9 * 20.0 / 0.1, (i, st)
        if i != KILLED:  # one killed mid-write leaves half a packet; dead, it reads nothing
            assert st["skipped_bytes"] == st["dropped_full_line"] == st["cut_full_line"] == 0, (
                i, st)


def test_a_veth_down_is_flagged_by_both_ends_within_1s(story: Story) -> None:
    run = story.run
    cut = {r: t for r, t in _flags(run, FaultKind.CN, VerdictState.DETECTED, CUT).items()
           if t >= story.cut_at_s - 0.3}
    assert sorted(cut) == [CUT - 1, CUT + 1], run.verdicts
    own = {}
    for t, reporter, k, st, _s, p in run.verdicts:
        if reporter == CUT and k is FaultKind.CN and st is VerdictState.DETECTED \
                and story.cut_at_s - 0.3 <= t:
            own.setdefault(p, t)
    assert sorted(own) == [CUT - 1, CUT + 1], run.verdicts
    for t in [*cut.values(), *own.values()]:
        assert t - story.cut_at_s <= 1.0, (cut, own, story.cut_at_s)


def test_the_loc_is_flagged_within_1s(story: Story) -> None:
    loc = _flags(story.run, FaultKind.LOC, VerdictState.DETECTED, LOC)
    assert list(loc) == [LOC] and 4.0 <= loc[LOC] <= 5.0, loc


def test_a_killed_companion_rejoins_within_3s_of_its_restart(story: Story) -> None:
    run = story.run
    back = {r: t for r, t in _flags(run, FaultKind.CN, VerdictState.CLEARED, KILLED).items()
            if t >= story.restarted_at_s}
    assert sorted(back) == [1, KILLED - 1], run.verdicts
    for t in back.values():
        assert t - story.rejoined_at_s <= 3.0, (back, story.rejoined_at_s)


def test_nothing_is_left_behind(story: Story) -> None:
    assert len(story.during["namespaces"]) == 10 and story.during["processes"]
    assert story.after == {"namespaces": [], "processes": [], "root_links": [],
                           "root_rules": []}
