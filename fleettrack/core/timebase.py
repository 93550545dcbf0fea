"""GPS time on a companion's own monotonic clock, from its autopilot. Pure: times are arguments.

A companion has two clocks it can read or ask about: its own monotonic clock m
(seconds) and its autopilot's. The autopilot tells two times of its own:

- its boot clock b: `time_boot_ms` of SYSTEM_TIME, and `tc1` (ns) of its TIMESYNC
  answers;
- GPS time g: `time_unix_usec` of SYSTEM_TIME (0 while it has no GPS time), which it
  keeps on its boot clock between GPS fixes, so one SYSTEM_TIME is one (b, g) pair
  taken at the same instant.

`GpsTimeBase` fits two lines over a sliding window and composes them:

- b(m) from TIMESYNC round trips: a request sent at m1, answered with the autopilot's
  b, back at m2 gives b at the midpoint (m1 + m2) / 2 (symmetric link delays). A
  round trip much longer than the recent shortest (`RTT_FACTOR` x + `RTT_SLACK_S`)
  was queued somewhere on one leg: rejected (and one taken before shorter ones came
  is dropped from the fit). A boot clock that did not move between two answers is
  not running (an autopilot still booting, a simulator before its run): the line is
  emptied until it moves. Without any answered round trip the
  SYSTEM_TIME arrivals stand in (b at arrival time: biased by the one-way delay);
- g(b) from SYSTEM_TIME pairs: exact up to the milliseconds of `time_boot_ms`.

Each line is b = m + a + c (m - m_mean): an offset and a drift c (ppm-sized), fitted
by least squares once the window spans `DRIFT_SPAN_S` (before that, c = 0). A sample
further than `OUTLIER_S` from its line is rejected; `RESET_AFTER` in a row mean the
clock jumped (the autopilot rebooted, its GPS time was set): the line starts again. Of
a line's first two samples, if they disagree, the newer one is kept (the first may be
of a clock that just started to run).
`gps_s(m)` is g(b(m)); the drift of GPS time against the monotonic clock is the two
drifts composed.

The run's time (the step grid t_k = k dt, the sensors' timestamps, the estimates') is
GPS time minus `RUN_EPOCH_UNIX_S`: a simulated run starts at that GPS time.
"""

from __future__ import annotations

import collections
import statistics
from dataclasses import dataclass, field

RUN_EPOCH_UNIX_S = 1_767_225_600
"""The GPS time (UNIX seconds, 2026-01-01T00:00:00Z) of the run's time 0."""
WINDOW_S = 60.0
"""Samples of this many seconds (on the line's own x clock) make each fit."""
DRIFT_SPAN_S = 5.0
"""A drift is fitted once the window's samples span this long; before, it is taken as 0."""
MAX_DRIFT = 500e-6
"""A fitted drift is held within this (a crystal beyond it is broken, not drifting)."""
RTT_FACTOR, RTT_SLACK_S = 3.0, 0.001
"""A round trip longer than RTT_FACTOR x the recent shortest + RTT_SLACK_S is rejected."""
RTT_MAX_S = 0.05
"""... and so is one longer than this: on a companion's own autopilot link (a UART at
57600 baud carries a TIMESYNC each way in 5 ms) it was queued, whatever came before."""
RTT_HISTORY = 16
"""The recent round trips (accepted or not) whose shortest sets the limit."""
OUTLIER_S = 0.005
"""A sample this far off its line is rejected ..."""
RESET_AFTER = 5
"""... and this many in a row start the line again (the clock jumped)."""


@dataclass
class _Line:
    """y as a function of x: y = x + a + c (x - x_mean), least squares over a window."""

    window_s: float = WINDOW_S
    points: collections.deque[tuple[float, float, float]] = field(
        default_factory=collections.deque)  # (x, y, the sample's uncertainty)
    outliers_in_row: int = 0
    last_outlier_s: float = 0.0  # how far off its line the last rejected sample was
    a: float = 0.0
    c: float = 0.0
    x_mean: float = 0.0

    @property
    def ready(self) -> bool:
        return bool(self.points)

    def at(self, x: float) -> float:
        return x + self.a + self.c * (x - self.x_mean)

    def add(self, x: float, y: float, spread: float = 0.0) -> bool:
        """Take a sample; False if it is an outlier (a run of them starts the line over)."""
        off = bool(self.points) and abs(y - self.at(x)) > OUTLIER_S
        if off and len(self.points) == 1:
            self.points.clear()  # two samples that disagree, no line yet: the newer one
        elif off:
            self.last_outlier_s = y - self.at(x)
            self.outliers_in_row += 1
            if self.outliers_in_row < RESET_AFTER:
                return False
            self.points.clear()
        self.outliers_in_row = 0
        if self.points and x < self.points[-1][0]:
            self.points.clear()  # its x clock went back: a new run of it
        self.points.append((x, y, spread))
        while self.points[0][0] < x - self.window_s:
            self.points.popleft()
        self._fit()
        return True

    def prune(self, spread: float) -> None:
        """Drop the samples more uncertain than `spread` (once better ones are known)."""
        keep = [p for p in self.points if p[2] <= spread]
        if len(keep) < len(self.points):
            self.points = collections.deque(keep)
            if keep:
                self._fit()

    def _fit(self) -> None:
        xs = [p[0] for p in self.points]
        ds = [p[1] - p[0] for p in self.points]
        n = len(xs)
        self.x_mean = sum(xs) / n
        d_mean = sum(ds) / n
        c = 0.0
        if xs[-1] - xs[0] >= DRIFT_SPAN_S:
            sxx = sum((x - self.x_mean) ** 2 for x in xs)
            sxd = sum((x - self.x_mean) * (d - d_mean) for x, d in zip(xs, ds, strict=True))
            c = max(-MAX_DRIFT, min(MAX_DRIFT, sxd / sxx))
        self.c, self.a = c, d_mean


@dataclass
class TimebaseCounters:
    timesync_used: int = 0
    timesync_rejected: int = 0  # round trip too long, or off the line
    system_time_used: int = 0
    system_time_rejected: int = 0  # off the line
    no_gps_time: int = 0  # SYSTEM_TIME with time_unix_usec 0: the autopilot has no GPS time
    boot_resets: int = 0  # the boot clock's line started again: it jumped
    gps_resets: int = 0  # GPS time's line started again: it jumped


class GpsTimeBase:
    """GPS time (and the run's time) as a function of the companion's monotonic clock."""

    def __init__(self, epoch_unix_s: float = RUN_EPOCH_UNIX_S, window_s: float = WINDOW_S):
        self.epoch_unix_s = epoch_unix_s
        self.boot = _Line(window_s)  # b(m): the autopilot's boot clock on the monotonic one
        self.arrivals = _Line(window_s)  # b(m) from SYSTEM_TIME arrivals: no round trip yet
        self.gps = _Line(window_s)  # g(b): GPS time on the boot clock, g - epoch stored
        self.rtts: collections.deque[float] = collections.deque(maxlen=RTT_HISTORY)
        self._last_boot_s: float | None = None
        self.counters = TimebaseCounters()

    # -- inputs ---------------------------------------------------------------------

    def timesync(self, sent_m: float, tc1_ns: int, received_m: float) -> bool:
        """The autopilot's answer (tc1, its boot clock in ns) to our request sent at
        `sent_m`, received at `received_m`; False if rejected."""
        rtt = received_m - sent_m
        if rtt < 0:
            self.counters.timesync_rejected += 1
            return False
        self.rtts.append(rtt)
        b = tc1_ns / 1e9
        stopped = self._last_boot_s is not None and b <= self._last_boot_s
        self._last_boot_s = b
        if stopped:  # the boot clock did not move between two answers: not running (yet)
            self.boot.points.clear()
            self.counters.timesync_rejected += 1
            return False
        limit = min(RTT_MAX_S, RTT_FACTOR * min(self.rtts) + RTT_SLACK_S)
        self.boot.prune(limit)  # a first round trip held up, before shorter ones were seen
        if rtt > limit:
            self.counters.timesync_rejected += 1
            return False
        return self._take(self.boot, 0.5 * (sent_m + received_m), b, "timesync", rtt)

    def system_time(self, unix_us: int, boot_ms: int, received_m: float) -> bool:
        """The autopilot's SYSTEM_TIME, received at `received_m`; False if not taken."""
        b = boot_ms / 1e3
        self._take(self.arrivals, received_m, b, None)
        if unix_us <= 0:
            self.counters.no_gps_time += 1
            return False
        return self._take(self.gps, b, unix_us / 1e6 - self.epoch_unix_s, "system_time")

    def _take(self, line: _Line, x: float, y: float, what: str | None,
              spread: float = 0.0) -> bool:
        before = len(line.points)
        ok = line.add(x, y, spread)
        if what is not None:
            if ok and before >= 2 and len(line.points) == 1:
                name = "boot_resets" if line is self.boot else "gps_resets"
                setattr(self.counters, name, getattr(self.counters, name) + 1)
            name = f"{what}_{'used' if ok else 'rejected'}"
            setattr(self.counters, name, getattr(self.counters, name) + 1)
        return ok

    # -- the time base ----------------------------------------------------------------

    @property
    def synced(self) -> bool:
        return self.gps.ready and (self.boot.ready or self.arrivals.ready)

    @property
    def round_trips(self) -> bool:
        """Whether the boot clock comes from round trips (else from one-way arrivals)."""
        return self.boot.ready

    def _boot_line(self) -> _Line:
        return self.boot if self.boot.ready else self.arrivals

    def run_s(self, m: float) -> float:
        """The run's time (GPS time - the epoch) at monotonic time m; only once `synced`."""
        return self.gps.at(self._boot_line().at(m))

    def gps_unix_s(self, m: float) -> float:
        return self.epoch_unix_s + self.run_s(m)

    def drift_ppm(self) -> float:
        """How fast GPS time runs against the monotonic clock, parts per million."""
        return ((1.0 + self._boot_line().c) * (1.0 + self.gps.c) - 1.0) * 1e6

    def boot_drift_ppm(self) -> float:
        """How fast the autopilot's boot clock runs against the monotonic clock, ppm."""
        return self._boot_line().c * 1e6

    def boot_offset_s(self, m: float) -> float:
        """The autopilot's boot clock minus the monotonic clock at m."""
        return self._boot_line().at(m) - m

    def median_rtt_ms(self) -> float | None:
        return statistics.median(self.rtts) * 1e3 if self.rtts else None
