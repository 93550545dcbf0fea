"""GPS time on a companion's monotonic clock (fleettrack.core.timebase), without sockets.

A seeded world of three clocks: true time t (the run's, GPS time minus the epoch), the
companion's monotonic clock m = M0 + (1 + eps) t and the autopilot's boot clock
b = B0 + (1 + delta) t. The autopilot answers TIMESYNC with b (ns) and sends SYSTEM_TIME
(GPS time, b in whole ms); each leg of the link has its own random delay, and some
round trips are held up on one leg (queued behind other traffic).
"""

from __future__ import annotations

import random

import pytest

from companion import clock as clk
from fleettrack.core.timebase import RUN_EPOCH_UNIX_S, GpsTimeBase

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
    assert c.timesync_used >= 60 and c.system_time_used == 80 and c.resets == 0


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


def test_a_jump_of_gps_time_restarts_the_fit() -> None:
    """GPS time set again (or a restarted simulator): a few samples off the line are
    rejected, then the line starts over on the new time."""
    w = World(9, 0.0, 0.0, held_fraction=0.0)
    base = GpsTimeBase()
    w.fly(base, 10.0)
    for k in range(4):  # GPS time 100 s back from here on
        ts = 10.0 + 0.5 * k
        base.system_time(round((RUN_EPOCH_UNIX_S + ts - 100.0) * 1e6), round(w.b(ts) * 1e3),
                         w.m(ts))
    c = base.counters
    assert c.system_time_rejected == 2 and c.resets == 1
    assert abs(base.run_s(w.m(12.0)) - (12.0 - 100.0)) < 1e-3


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
