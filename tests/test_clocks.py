"""A fleet with no shared clock, without sockets: the GPS time base, rounds, the sim's clocks.

GPS time on a companion's monotonic clock (fleettrack.core.timebase):

A seeded world of three clocks: true time t (the run's, GPS time minus the epoch), the
companion's monotonic clock m = M0 + (1 + eps) t and the autopilot's boot clock
b = B0 + (1 + delta) t. The autopilot answers TIMESYNC with b (ns) and sends SYSTEM_TIME
(GPS time, b in whole ms); each leg of the link has its own random delay, and some
round trips are held up on one leg (queued behind other traffic).

Then: a neighbour's round message fused at its own step or counted late
(companion/tracking.py), and the simulated autopilot's GPS time and boot clock.
"""

from __future__ import annotations

import random
import re
from pathlib import Path

import pytest

from companion import clock as clk
from companion.tracking import Emit, Tracking
from fleettrack.core.timebase import RESET_AFTER, RUN_EPOCH_UNIX_S, GpsTimeBase
from fleettrack.mavlink import codec as mc
from fleettrack.scenario import load_scenario

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"

M0, B0 = 84_000.0, 1.0


class World:
    def __init__(self, seed: int, eps_ppm: float, delta_ppm: float, offset_s: float = 0.0,
                 held_fraction: float = 0.1) -> None:
        self.rng = random.Random(seed)
        self.eps, self.delta, self.offset = eps_ppm * 1e-6, delta_ppm * 1e-6, offset_s
        self.held_fraction = held_fraction
        self.held = 0

    def m(self, t: float) -> float:
        return M0 + (1.0 + self.eps) * t

    def b(self, t: float) -> float:
        return B0 + self.offset + (1.0 + self.delta) * t

    def leg(self) -> float:
        """One leg's delay: ~0.3 ms, sometimes 20-80 ms (a queue)."""
        if self.rng.random() < self.held_fraction:
            self.held += 1
            return self.rng.uniform(0.02, 0.08)
        return 0.0002 + self.rng.expovariate(1 / 0.0001)

    def fly(self, base: GpsTimeBase, seconds: float, t0: float = 0.0) -> None:
        """TIMESYNC and SYSTEM_TIME at 2 Hz each, interleaved."""
        for k in range(int(seconds * 2)):
            t = t0 + 0.5 * k
            out, back = self.leg(), self.leg()
            base.timesync(self.m(t), round(self.b(t + out) * 1e9), self.m(t + out + back))
            ts = t + 0.25
            base.system_time(round((RUN_EPOCH_UNIX_S + ts) * 1e6), round(self.b(ts) * 1e3),
                             self.m(ts + self.leg()))


@pytest.mark.parametrize("seed,eps_ppm,delta_ppm,offset_s", [
    (1, 100.0, 0.0, 0.2), (2, -100.0, 50.0, -0.2), (3, 0.0, -100.0, 0.15), (4, 60.0, 60.0, 0.0)])
def test_run_time_offset_and_drift_are_estimated(seed: int, eps_ppm: float, delta_ppm: float,
                                                 offset_s: float) -> None:
    w = World(seed, eps_ppm, delta_ppm, offset_s)
    base = GpsTimeBase()
    assert not base.synced
    w.fly(base, 40.0)
    assert base.synced and base.round_trips
    for t in (38.0, 40.0, 40.5):  # now and a little ahead (the next steps)
        assert abs(base.run_s(w.m(t)) - t) < 0.5e-3, t
    # GPS time against the monotonic clock runs at 1 / (1 + eps); time_boot_ms in whole ms
    # bounds the fit to a few ppm
    assert base.drift_ppm() == pytest.approx(-eps_ppm, abs=10.0)
    # the boot clock against the monotonic one: (1 + delta) / (1 + eps)
    assert base.boot_drift_ppm() == pytest.approx(delta_ppm - eps_ppm, abs=10.0)
    assert base.boot_offset_s(w.m(40.0)) == pytest.approx(w.b(40.0) - w.m(40.0), abs=0.5e-3)
    c = base.counters
    assert c.timesync_rejected >= 0.5 * w.held * 0.5  # most held-up round trips are refused
    assert c.timesync_used >= 60 and c.system_time_used == 80
    assert c.boot_resets == 0 and c.gps_resets == 0


def test_held_up_round_trips_are_rejected_not_fitted() -> None:
    """With every tenth leg queued 20-80 ms, a fit of all round trips would be biased by
    ms; the rejected ones are those whose round trip is far above the shortest."""
    w = World(7, 0.0, 0.0, held_fraction=0.2)
    base = GpsTimeBase()
    w.fly(base, 30.0)
    assert base.counters.timesync_rejected >= 10
    assert abs(base.run_s(w.m(30.0)) - 30.0) < 0.3e-3
    assert base.median_rtt_ms() is not None


def test_without_gps_time_there_is_no_time_base() -> None:
    base = GpsTimeBase()
    for k in range(10):
        base.timesync(M0 + k, round((B0 + k) * 1e9), M0 + k + 0.001)
        base.system_time(0, round((B0 + k) * 1e3), M0 + k + 0.001)  # no GPS fix yet
    assert not base.synced and base.counters.no_gps_time == 10


def test_one_way_arrivals_stand_in_when_timesync_is_not_answered() -> None:
    w = World(5, 50.0, 0.0, held_fraction=0.0)
    base = GpsTimeBase()
    for k in range(40):
        t = 0.5 * k
        base.system_time(round((RUN_EPOCH_UNIX_S + t) * 1e6), round(w.b(t) * 1e3),
                         w.m(t + 0.0003))
    assert base.synced and not base.round_trips
    assert abs(base.run_s(w.m(20.0)) - 20.0) < 2e-3  # biased by the one-way delay only


def test_a_boot_clock_that_does_not_move_is_no_time_base_until_it_does() -> None:
    """A simulator before its run answers TIMESYNC with a clock that stands still: those
    answers leave no sample behind to pull the line once the clock runs."""
    base = GpsTimeBase()
    for k in range(6):  # 3 s of a stopped clock
        m = M0 + 0.5 * k
        base.timesync(m, round(B0 * 1e9), m + 0.0004)
    assert base.counters.timesync_rejected == 5 and len(base.boot.points) == 0
    w = World(13, 0.0, 0.0, held_fraction=0.0)
    w.fly(base, 10.0, t0=3.0)  # then it runs (from B0 at t = 0: 3 s on)
    assert base.counters.boot_resets == 0
    assert abs(base.run_s(w.m(13.0)) - 13.0) < 0.5e-3


def test_a_clock_answered_just_before_it_started_to_run_is_not_fitted() -> None:
    """One answer of the stopped clock, 50 ms before it runs: the first samples disagree,
    the newer is kept; no line is pulled, none restarted."""
    base = GpsTimeBase()
    base.timesync(M0 - 0.0504, round(B0 * 1e9), M0 - 0.05)  # b(0), taken at t = -0.05
    w = World(17, 100.0, -100.0, held_fraction=0.0)
    w.fly(base, 10.0)
    c = base.counters
    assert c.boot_resets == 0 and c.timesync_rejected == 0
    assert abs(base.run_s(w.m(10.0)) - 10.0) < 0.5e-3


def test_a_jump_of_gps_time_restarts_the_fit() -> None:
    """GPS time set again (or a restarted simulator): a few samples off the line are
    rejected, then the line starts over on the new time."""
    w = World(9, 0.0, 0.0, held_fraction=0.0)
    base = GpsTimeBase()
    w.fly(base, 10.0)
    for k in range(6):  # GPS time 100 s back from here on
        ts = 10.0 + 0.5 * k
        base.system_time(round((RUN_EPOCH_UNIX_S + ts - 100.0) * 1e6), round(w.b(ts) * 1e3),
                         w.m(ts))
    c = base.counters
    assert c.system_time_rejected == RESET_AFTER - 1 and c.gps_resets == 1
    assert c.boot_resets == 0
    assert abs(base.run_s(w.m(13.0)) - (13.0 - 100.0)) < 1e-3


def test_the_free_clock_steps_on_gps_time() -> None:
    """On the GPS base, step k runs lag after k dt of GPS time, whatever the boot clock."""
    w = World(11, 100.0, -100.0, offset_s=-0.2, held_fraction=0.0)
    gps = clk.GpsClockBase()
    c = clk.FreeClock(0.1, 0.03, gps)
    assert c.due(w.m(0.0)) is None  # no GPS time yet
    sent = w.m(0.0)
    ts1 = gps.request(sent)
    assert ts1 is not None and gps.request(sent + 0.1) is None  # one every TIMESYNC period
    assert gps.timesync(round(w.b(0.0002) * 1e9), ts1, w.m(0.0004))
    assert not gps.timesync(123, 456, w.m(0.0005))  # not an answer to ours
    gps.system_time(round((RUN_EPOCH_UNIX_S + 0.1) * 1e6), round(w.b(0.1) * 1e3), w.m(0.1003))
    assert c.synced
    assert c.due(w.m(5.0 + 0.029)) == pytest.approx(4.9)
    assert c.due(w.m(5.0 + 0.031)) == pytest.approx(5.0)
    assert gps.stats(w.m(5.0))["foreign_answers"] == 1


# -- a neighbour's message at its own step, or none ---------------------------------------


def _round_messages(tr) -> list:  # noqa: ANN001 - a Tracking
    return [o.message for o in tr.drain() if isinstance(o, Emit) and not o.message.is_final]


def test_a_neighbour_ahead_is_fused_at_its_step_one_behind_is_counted_late() -> None:
    """Followers 1 and 2 (neighbours in paper.toml) on clocks that disagree: 2's step
    0.1 message reaches 1 before 1 began that step (held, fused in it); 2's step 0.0
    message reaches 1 once 1 is at 0.1 (too late: heard, not fused)."""
    sc = load_scenario(PAPER)
    one, two = Tracking(sc, 1, True), Tracking(sc, 2, True)
    one.step(0.0, 0.0)
    one.grace((0.0, 0))
    one.drain()
    two.step(0.0, 0.0)
    old = _round_messages(two)
    two.step(0.1, 0.1)
    ahead = _round_messages(two)
    assert [m.t_s for m in old + ahead] == [0.0, 0.1]
    one.estimate(ahead[0], 0.05)  # 1 has not begun step 0.1
    assert one.counters["held_early"] == 1
    assert one.follower.counters.messages_in == 0
    one.step(0.1, 0.1)
    f = one.follower
    assert f.counters.messages_in == 1 and f.counters.messages_stale == 0
    assert not f.round_complete()  # 8 still missing: the round waits, 2's is in it
    one.estimate(old[0], 0.12)  # step 0.0's, at step 0.1
    assert one.counters["late_neighbour"] == 1 and f.counters.messages_stale == 1
    one.grace((0.1, f.stage))
    assert f.counters.messages_wrong_step == 0


# -- the simulated autopilot's clocks -------------------------------------------------------


def test_the_simulated_autopilot_sends_gps_time_and_its_own_boot_clock() -> None:
    from fleettrack.mavlink.geo import Home
    from fleettrack.sim.autopilot import AutopilotClock, CopterService
    from fleettrack.sim.vehicle import Vehicle

    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), Home(47.0, 8.0, 400.0),
                        clock=AutopilotClock(-0.2, 100.0, booted_s=1.0))
    st = srv.build("SYSTEM_TIME", 10.0)
    assert st.time_unix_usec == (RUN_EPOCH_UNIX_S + 10) * 1_000_000  # GPS time is right
    assert st.time_boot_ms == round((1.0 - 0.2 + 10.0 * (1 + 100e-6)) * 1000)  # 10801
    assert srv.build("LOCAL_POSITION_NED", 10.0).time_boot_ms == st.time_boot_ms
    (ts,) = srv.handle(mc.dialect.MAVLink_timesync_message(0, 42), 10.0, "companion")
    assert ts.tc1 == 10_801_000_000 and ts.ts1 == 42
    # no fault: the boot clock is the run's time (a lockstep companion's tick)
    plain = CopterService(1, Vehicle((0.0, 0.0, 0.0)), Home(47.0, 8.0, 400.0))
    assert plain.build("SYSTEM_TIME", 10.0).time_boot_ms == 10_000


def test_clock_faults_are_drawn_or_listed_and_bad_ones_named() -> None:
    from sim.config import config_from_args, parse_clock_faults

    drawn = parse_clock_faults("seed=3", 8)
    assert drawn == parse_clock_faults("seed=3", 8) and len(drawn) == 8
    assert all(abs(o) <= 0.2 and abs(p) <= 100 for o, p in drawn)
    assert parse_clock_faults("200/100, -200/-100", 2) == ((0.2, 100.0), (-0.2, -100.0))
    for bad, says in (("1/2", "one OFFSET_MS/DRIFT_PPM per UAV (2)"), ("1/2,x/3", "'x/3'"),
                      ("seed=x", "integer")):
        with pytest.raises(ValueError, match=re.escape(says)):
            parse_clock_faults(bad, 2)
    with pytest.raises(SystemExit):
        config_from_args(["--scenario", str(PAPER), "--clock-faults", "seed=1"])  # no --plain
    cfg = config_from_args(["--scenario", str(PAPER), "--plain", "--clock-faults", "seed=1"])
    assert len(cfg.clock_faults) == 8


def test_a_free_companion_without_gps_time_says_so_once(caplog: pytest.LogCaptureFixture
                                                        ) -> None:
    """Against autopilots that stream no SYSTEM_TIME (the lockstep simulator's) a free
    clock never steps: the companion says why, once, after GPS_WAIT_S, and not before."""
    from companion import node as nd
    from companion.config import CompanionConfig
    from fleettrack.scenario import load_scenario

    path = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
    node = nd.CompanionNode(CompanionConfig(uav=1, scenario_path=str(path), clock="free"),
                            load_scenario(path))
    node._timesync()
    assert node.counters["no_gps_time"] == 0
    node.started_s -= nd.GPS_WAIT_S + 1.0
    with caplog.at_level("WARNING", logger="companion.node"):
        node._timesync()
        node._timesync()
    assert node.counters["no_gps_time"] == 1
    assert [r.getMessage() for r in caplog.records if "no GPS time" in r.getMessage()][0] \
        .startswith("--clock free: no GPS time (SYSTEM_TIME) from the autopilot at udpout:")
