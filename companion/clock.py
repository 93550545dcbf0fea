"""The companion's step clocks, pure: the shell passes wall time in.

Two clocks decide when the follower steps and at what time:

- `TickClock` (lockstep, the default with the simulated fleet): the
  autopilot's LOCAL_POSITION_NED `time_boot_ms` is the step time, as the
  lockstep simulator ticks every follower at once. A lone stale tick is counted;
  `CLOCK_RESET_TICKS` increasing ticks in a row more than `CLOCK_RESET_S` below the
  last one are a restarted simulator.
- `FreeClock` (against a real autopilot): the companion steps on its own
  monotonic clock at the scenario's dt. Steps stay on the run's grid
  (t_k = k dt, so neighbours' steps line up and rounds match) on a time base:
  `GpsClockBase` (what the companion uses): GPS time from its own autopilot,
  SYSTEM_TIME and TIMESYNC round trips fitted to the monotonic clock
  (`fleettrack.core.timebase`); or `DataTimeBase`: the largest (data time -
  arrival time) of the recent timestamps, i.e. the least-delayed one's. Step k
  runs `lag_s` after t_k on that clock, so the observation of its time has
  usually arrived; one that comes later is carried to the next step
  (`fleettrack.core.timestamps`).

Both report a lost clock: no data for `LOST_S` wall seconds.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
from typing import Protocol

from fleettrack.core.timebase import GpsTimeBase

log = logging.getLogger(__name__)

CLOCK_RESET_S = 1.0
"""A time this far (run seconds) below the last one may be a restarted simulator ..."""
CLOCK_RESET_TICKS = 3
"""... when this many such times arrive in a row, increasing: then the follower restarts."""
LOST_S = 1.5
"""Wall seconds without a clock tick (free clock: an observation) before the clock is lost."""
OFFSET_WINDOW_S = 5.0
"""The data time base's offset is the best of the samples of this many wall seconds."""
TIMESYNC_PERIOD_S = 0.5
"""The GPS time base asks its autopilot for a TIMESYNC round trip this often."""
TIMESYNC_PENDING = 8
"""Requests remembered for their answers (older ones are given up)."""
SYSTEM_TIME_HZ = 2.0
"""The rate the companion asks SYSTEM_TIME at (ArduPilot streams it in EXTRA3)."""


class Tick(enum.Enum):
    STEP = "step"
    STALE = "stale"
    RESET = "reset"


class _ResetDetector:
    """Times far below the current one, increasing, several in a row: a new run."""

    def __init__(self) -> None:
        self.run: list[float] = []

    def check(self, t_s: float, current_s: float) -> bool:
        if t_s > current_s - CLOCK_RESET_S:
            self.run.clear()
            return False
        if self.run and t_s <= self.run[-1] + 1e-9:
            self.run.clear()
        self.run.append(t_s)
        if len(self.run) >= CLOCK_RESET_TICKS:
            self.run.clear()
            return True
        return False


class _Liveness:
    """Lost after LOST_S wall seconds of silence (once heard); back at the next input."""

    def __init__(self) -> None:
        self.last_wall: float | None = None
        self.lost = False

    def heard(self, now: float) -> bool:
        """True if this ends a lost spell."""
        self.last_wall = now
        if self.lost:
            self.lost = False
            return True
        return False

    def check(self, now: float) -> bool:
        """True the first time the silence exceeds LOST_S."""
        if self.lost or self.last_wall is None or now - self.last_wall <= LOST_S:
            return False
        self.lost = True
        return True


class TickClock:
    """Lockstep: the step time comes from the autopilot's ticks."""

    def __init__(self) -> None:
        self.last_s = -1.0
        self.live = _Liveness()
        self._reset = _ResetDetector()
        self.period_wall_s = 0.05
        self._last_step_wall: float | None = None

    def tick(self, t_s: float, now: float) -> Tick:
        if t_s <= self.last_s + 1e-9:
            if not self._reset.check(t_s, self.last_s):
                return Tick.STALE
            self.restart()
            verdict = Tick.RESET
        else:
            self._reset.run.clear()
            verdict = Tick.STEP
        if self._last_step_wall is not None:
            period = now - self._last_step_wall
            self.period_wall_s += 0.2 * (min(period, 1.0) - self.period_wall_s)
        self._last_step_wall = now
        self.last_s = t_s
        return verdict

    def restart(self) -> None:
        self.last_s = -1.0
        self._last_step_wall = None


class TimeBase(Protocol):
    """What the free clock steps on: the run's time as a function of the monotonic clock."""

    @property
    def synced(self) -> bool: ...

    def run_s(self, now: float) -> float: ...

    def saw(self, t_data_s: float, now: float) -> None: ...

    def restart(self) -> None: ...


class DataTimeBase:
    """The run's time from the data's own timestamps (a sensor stream on the run's clock)."""

    def __init__(self) -> None:
        self._samples: collections.deque[tuple[float, float]] = collections.deque()

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    def run_s(self, now: float) -> float:
        return now + self._samples[0][1]

    def saw(self, t_data_s: float, now: float) -> None:
        value = t_data_s - now
        # monotonic deque of the window's maximum: drop smaller and expired samples
        samples = self._samples
        while samples and samples[-1][1] <= value:
            samples.pop()
        samples.append((now, value))
        while samples[0][0] < now - OFFSET_WINDOW_S and len(samples) > 1:
            samples.popleft()

    def restart(self) -> None:
        self._samples.clear()


class GpsClockBase:
    """The run's time from the own autopilot's GPS time: its SYSTEM_TIME, and TIMESYNC
    round trips this object asks for (`request`) and takes the answers of (`timesync`)."""

    def __init__(self, estimator: GpsTimeBase | None = None) -> None:
        self.estimator = estimator if estimator is not None else GpsTimeBase()
        self._pending: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._next_s = -math.inf
        self.foreign_answers = 0  # TIMESYNC answers to requests not ours (or given up)

    @property
    def synced(self) -> bool:
        return self.estimator.synced

    def run_s(self, now: float) -> float:
        return self.estimator.run_s(now)

    def saw(self, t_data_s: float, now: float) -> None:
        """The data's timestamps say nothing about GPS time."""

    def restart(self) -> None:
        """A restarted run: GPS time goes on (a jump of it restarts the fit by itself)."""

    def request(self, now: float) -> int | None:
        """The `ts1` (ns) of a TIMESYNC request to send now, if one is due."""
        if now < self._next_s:
            return None
        self._next_s = now + TIMESYNC_PERIOD_S
        ts1 = max(1, int(now * 1e9))
        self._pending[ts1] = now
        while len(self._pending) > TIMESYNC_PENDING:
            self._pending.popitem(last=False)
        return ts1

    def timesync(self, tc1_ns: int, ts1_ns: int, now: float) -> bool:
        """The autopilot's answer to one of our requests; True if the round trip was used."""
        sent = self._pending.pop(ts1_ns, None)
        if sent is None:
            self.foreign_answers += 1
            return False
        e = self.estimator
        resets = e.counters.boot_resets
        used = e.timesync(sent, tc1_ns, now)
        if e.counters.boot_resets != resets:
            log.warning("the autopilot's boot clock jumped by %.1f ms: its fit starts over"
                        " (round trip %.1f ms, shortest of late %.1f ms)",
                        e.boot.last_outlier_s * 1e3, (now - sent) * 1e3, min(e.rtts) * 1e3)
        return used

    def system_time(self, unix_us: int, boot_ms: int, now: float) -> bool:
        return self.estimator.system_time(unix_us, boot_ms, now)

    def stats(self, now: float) -> dict[str, object]:
        e = self.estimator
        c = e.counters
        out: dict[str, object] = {k: getattr(c, k) for k in c.__dataclass_fields__}
        out["foreign_answers"] = self.foreign_answers
        out["round_trips"] = e.round_trips
        out["median_rtt_ms"] = e.median_rtt_ms()
        if e.synced:
            out["drift_ppm"] = e.drift_ppm()
            out["boot_drift_ppm"] = e.boot_drift_ppm()
            out["boot_offset_s"] = e.boot_offset_s(now)
            out["monotonic_s"], out["run_s"] = now, e.run_s(now)
        return out


class FreeClock:
    """Free-running: steps of dt on the companion's own monotonic clock, on a time base."""

    def __init__(self, dt_s: float, lag_s: float, base: TimeBase | None = None):
        if not dt_s > 0 or not 0 <= lag_s < dt_s:
            raise ValueError(f"need dt > 0 and 0 <= lag < dt, got dt={dt_s}, lag={lag_s}")
        self.dt_us = round(dt_s * 1e6)
        self.lag_s = lag_s
        self.base: TimeBase = base if base is not None else DataTimeBase()
        self.live = _Liveness()
        self.period_wall_s = dt_s
        self.last_k: int | None = None
        self.newest_s = -math.inf
        self._reset = _ResetDetector()

    @property
    def synced(self) -> bool:
        return self.base.synced

    def offset_s(self, now: float = 0.0) -> float:
        """The run's time minus the monotonic time."""
        return self.base.run_s(now) - now

    def saw(self, t_data_s: float, now: float) -> bool:
        """A timestamp of fresh data (an observation, a neighbour's estimate) arrived at `now`.

        True if it shows that the run restarted (the data's time went back).
        """
        restarted = self.synced and self._reset.check(t_data_s, self.now_s(now))
        if restarted:
            self.restart()
        if t_data_s > self.newest_s:
            self.newest_s = t_data_s
        self.base.saw(t_data_s, now)
        return restarted

    def now_s(self, now: float) -> float:
        """The run's time now, as this clock sees it."""
        return self.base.run_s(now)

    def step_time(self, k: int) -> float:
        return k * self.dt_us / 1e6

    def due(self, now: float) -> float | None:
        """The time of the step to run now, if one is due (a stall skips to the latest)."""
        if not self.synced:
            return None
        k = math.floor((self.now_s(now) - self.lag_s) * 1e6 / self.dt_us + 1e-9)
        if self.last_k is not None and (self.last_k - k) * self.dt_us / 1e6 > CLOCK_RESET_S:
            self.last_k = None  # the time base itself went back (GPS time was set again)
        if k < 0 or (self.last_k is not None and k <= self.last_k):
            return None
        self.last_k = k
        return self.step_time(k)

    def wait_s(self, now: float) -> float:
        """Wall seconds until the next step is due (the dt period before the first sample)."""
        if not self.synced:
            return self.dt_us / 1e6
        k = 0 if self.last_k is None else self.last_k + 1
        return max(0.0, self.step_time(k) + self.lag_s - self.now_s(now))

    def restart(self) -> None:
        self.base.restart()
        self.last_k = None
        self.newest_s = -math.inf
