"""A real capture's position stream as the target's truth.

`truth_from_tlog(path, scenario)` reads the GLOBAL_POSITION_INT stream of one
system from a `.tlog` and puts it on the simulation clock, t_k = (k+1) dt, in
the scenario's local ENU frame: the capture's first valid fix is the start of
the path and sits at the scenario's `target.position_m`.

Real autopilots send positions at 1-10 Hz with metre-level noise and the odd
bad fix, while the simulation runs at 10 Hz and its CV model wants a velocity.
So the fixes are cleaned (zero fixes and implausible jumps skipped, each
counted in a warning) and a smoothing cubic spline (scipy's
`make_smoothing_spline`) is fitted per axis; the velocity is the spline's
derivative. The smoothing is set by a time scale `smooth_s`: wiggles much
faster than it (fix noise, degE7 steps, small EKF resets) are flattened, motion
slower than it is kept. Generalized cross-validation (`smooth_s=None`) tends to
interpolate the noise of a 3 Hz stream and give metres-per-second jitter, so it
is not the default. Where
the run is longer than the capture, the target holds its last position (speed
0) and a warning says so.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fleettrack.mavlink import framing
from fleettrack.mavlink.geo import Home
from fleettrack.scenario import Scenario
from fleettrack.tlog.reader import is_zero_fix, iter_tlog

if TYPE_CHECKING:
    from fleettrack.tlog.reader import TlogRecord

log = logging.getLogger(__name__)

DEFAULT_MAX_SPEED_MPS = 50.0
"""A fix implying a faster move from the last accepted one is a jump, skipped."""

MIN_SPLINE_FIXES = 5
"""Below this many fixes the path is interpolated linearly (a spline needs more)."""

DEFAULT_SMOOTH_S = 2.0
"""Default smoothing time scale: the period at which the spline's response falls to one half."""

_BOOT_CLOCK_RESET_S = 1.0
"""time_boot_ms going back by more than this means the autopilot rebooted."""


@dataclass(frozen=True, slots=True)
class Fixes:
    """The cleaned position stream of one system: seconds from its first fix, ENU metres."""

    sysid: int
    t_s: np.ndarray  # (M,) strictly increasing, t_s[0] == 0
    east_m: np.ndarray  # (M,) relative to the first fix
    north_m: np.ndarray
    zero_fixes: int
    jumps: int
    origin_lat_deg: float
    origin_lon_deg: float


Rows = list[tuple[float, float, int, int, int]]
"""One system's fixes as read: (record time s, boot time s, lat_e7, lon_e7, alt_mm)."""


def position_streams(records: Iterable[TlogRecord], sysid: int | None = None,
                     times_s: Iterable[float] | None = None
                     ) -> tuple[dict[tuple[int, int], Rows], Counter[tuple[int, int]]]:
    """The GLOBAL_POSITION_INT fixes of each (sysid, compid) in `records` (only `sysid`'s
    when given), zero fixes counted apart. `times_s` replaces the records' own stamps (the
    plausible times `tlog info` uses). Pure."""
    streams: dict[tuple[int, int], Rows] = {}
    zeros: Counter[tuple[int, int]] = Counter()
    stamps = iter(times_s) if times_s is not None else None
    for rec in records:
        t_s = next(stamps) if stamps is not None else rec.t_s
        m = rec.msg
        if m is None or rec.msgid != framing.MSG_GLOBAL_POSITION_INT:
            continue
        key = (rec.sysid, rec.compid)
        if sysid is not None and key[0] != sysid:
            continue
        if is_zero_fix(m):
            zeros[key] += 1
            continue
        streams.setdefault(key, []).append(
            (t_s, m.time_boot_ms / 1000.0, int(m.lat), int(m.lon), int(m.alt)))
    return streams, zeros


def busiest(streams: dict[tuple[int, int], Rows]) -> tuple[int, int]:
    """The stream a capture's target is taken from: the most fixes, then the lowest ids."""
    return max(streams, key=lambda k: (len(streams[k]), -k[0], -k[1]))


def clean_fixes(key: tuple[int, int], rows: Rows, zero_fixes: int = 0,
                max_speed_mps: float = DEFAULT_MAX_SPEED_MPS) -> Fixes:
    """One stream's fixes on its own clock, repeated timestamps and jumps faster than
    `max_speed_mps` skipped (counted in `Fixes.jumps`). Pure; `rows` must not be empty."""
    t = _stream_clock(rows)
    lat0, lon0, alt0 = rows[0][2] / 1e7, rows[0][3] / 1e7, rows[0][4] / 1000.0
    home = Home(lat0, lon0, alt0)
    ts: list[float] = []
    es: list[float] = []
    ns: list[float] = []
    jumps = 0
    for ti, (_, _, lat, lon, alt) in zip(t, rows, strict=True):
        e, n, _ = home.to_enu(lat / 1e7, lon / 1e7, alt / 1000.0)
        if ts:
            gap = ti - ts[-1]
            if gap <= 1e-6:  # the same fix sent twice (or a clock step back): keep the first
                continue
            if math.hypot(e - es[-1], n - ns[-1]) / gap > max_speed_mps:
                jumps += 1
                continue
        ts.append(ti)
        es.append(e)
        ns.append(n)
    t0 = ts[0]
    return Fixes(key[0], np.array(ts) - t0, np.array(es), np.array(ns), zero_fixes, jumps,
                 lat0, lon0)


def read_fixes(path: str | Path, sysid: int | None = None,
               max_speed_mps: float = DEFAULT_MAX_SPEED_MPS) -> Fixes:
    """The GLOBAL_POSITION_INT fixes of one system (`sysid`, else the one with the most valid
    fixes), cleaned: zero fixes, repeated timestamps and jumps faster than `max_speed_mps`
    skipped. ValueError, naming the file, when there is no usable stream."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such capture file (target path from a tlog)")
    if not max_speed_mps > 0:
        raise ValueError(f"max_speed_mps must be > 0, got {max_speed_mps!r}")
    streams, zeros = position_streams(iter_tlog(p), sysid)
    if not streams:
        who = f"system {sysid}" if sysid is not None else "any system"
        if zeros:
            raise ValueError(
                f"{p}: GLOBAL_POSITION_INT from {who} has only zero fixes (lat = lon = 0, "
                f"{sum(zeros.values())} of them): no position to use as a target path")
        raise ValueError(f"{p}: no GLOBAL_POSITION_INT from {who}: no position stream to use "
                         "as a target path")
    key = busiest(streams)
    fx = clean_fixes(key, streams[key], zeros[key], max_speed_mps)
    if fx.zero_fixes:
        log.warning("%s: skipped %d zero fixes (lat = lon = 0) of system %d", p, fx.zero_fixes,
                    key[0])
    if fx.jumps:
        log.warning("%s: skipped %d fixes of system %d that jump faster than %g m/s", p,
                    fx.jumps, key[0], max_speed_mps)
    return fx


def _stream_clock(rows: list[tuple[float, float, int, int, int]]) -> list[float]:
    """Per-fix time: the autopilot's boot clock (no recorder jitter) unless it resets, else
    the recorder's timestamps."""
    boot = [r[1] for r in rows]
    if all(b1 > b0 - _BOOT_CLOCK_RESET_S for b0, b1 in zip(boot, boot[1:], strict=False)) and (
            len(boot) < 2 or boot[-1] > boot[0]):
        return boot
    return [r[0] for r in rows]


def _penalty(t: np.ndarray, smooth_s: float) -> float:
    """The spline penalty lam for a time scale: sum (y - f)^2 + lam int f''^2 over fixes
    spaced h apart acts like a filter with |H(w)| = 1 / (1 + lam h w^4), one half at
    w = 2 pi / smooth_s."""
    h = float(np.median(np.diff(t)))
    w = 2.0 * math.pi / smooth_s
    return 1.0 / (h * w**4)


def _fit(t: np.ndarray, y: np.ndarray, smooth_s: float | None):
    """A smoothing cubic spline y(t) (callable, with .derivative()); linear for few fixes."""
    if t.size >= MIN_SPLINE_FIXES:
        from scipy.interpolate import make_smoothing_spline

        lam = None if smooth_s is None else _penalty(t, smooth_s)
        return make_smoothing_spline(t, y, lam=lam)
    from scipy.interpolate import make_interp_spline

    return make_interp_spline(t, y, k=1)


def truth_from_tlog(path: str | Path, scenario: Scenario, sysid: int | None = None, *,
                    max_speed_mps: float = DEFAULT_MAX_SPEED_MPS,
                    smooth_s: float | None = DEFAULT_SMOOTH_S) -> np.ndarray:
    """Target truth (scenario.steps, 2 * order) from a capture's position stream.

    CV: [x, y, vx, vy]; paper LTI: [x, y]. `smooth_s` is the smoothing time scale
    (None: the spline's penalty chosen by generalized cross-validation). A relative
    `path` is relative to the current directory.
    """
    if smooth_s is not None and not smooth_s > 0:
        raise ValueError(f"smooth_s must be > 0 (or None), got {smooth_s!r}")
    return _truth_of(read_fixes(path, sysid, max_speed_mps), path, scenario, smooth_s)


def _truth_of(fx: Fixes, path: str | Path, scenario: Scenario, smooth_s: float | None
              ) -> np.ndarray:
    if fx.t_s.size < 2:
        raise ValueError(f"{path}: system {fx.sysid} has a single usable fix: a target path "
                         "needs at least two")
    K, dt = scenario.steps, scenario.dt_s
    tk = dt * np.arange(1, K + 1)
    end = float(fx.t_s[-1])
    held = tk > end
    if held.any():
        log.warning("%s: the capture covers %.1f s of the %.1f s run: the target holds its last "
                    "position for the remaining %.1f s", path, end, K * dt, K * dt - end)
    tq = np.minimum(tk, end)
    x0, y0 = scenario.target.position_m
    order = scenario.model().order
    out = np.empty((K, 2 * order))
    for axis, (y, origin) in enumerate(((fx.east_m, x0), (fx.north_m, y0))):
        spline = _fit(fx.t_s, y, smooth_s)
        # the path starts where the first fix is (the smoothed curve may not pass through it)
        shift = origin - float(spline(0.0))
        out[:, axis] = spline(tq) + shift
        if order == 2:
            v = spline.derivative()(tq)
            v[held] = 0.0
            out[:, 2 + axis] = v
    return out


DEFAULT_MAX_GAP_S = 5.0
"""Fixes further apart than this are a fix gap: the path in it is invented by the smoothing."""


def fix_gaps(fx: Fixes, max_gap_s: float = DEFAULT_MAX_GAP_S) -> tuple[tuple[float, float], ...]:
    """[start, end) of every stretch longer than `max_gap_s` without a fix, in seconds from
    the first fix (the simulation clock of `truth_from_tlog`)."""
    if not max_gap_s > 0:
        raise ValueError(f"max_gap_s must be > 0, got {max_gap_s!r}")
    d = np.diff(fx.t_s)
    idx = np.flatnonzero(d > max_gap_s)
    return tuple((float(fx.t_s[i]), float(fx.t_s[i + 1])) for i in idx)


@dataclass(frozen=True)
class CaptureTruth:
    """A capture as the target: its truth on the simulation clock, and what is not known."""

    truth: np.ndarray  # (steps, 2 * order)
    capture_s: float  # seconds from the first fix to the last
    gaps_s: tuple[tuple[float, float], ...]  # fix gaps: truth there interpolated, not scored

    def describe(self, path: str | Path) -> str:
        if not self.gaps_s:
            return f"{path}: {self.capture_s:.1f} s of fixes, no fix gap"
        total = sum(b - a for a, b in self.gaps_s)
        spans = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in self.gaps_s)
        return (f"{path}: {self.capture_s:.1f} s of fixes, {len(self.gaps_s)} fix gap(s) of "
                f"{total:.1f} s in all ({spans}): the path there is interpolated and not scored")


def capture_truth(path: str | Path, scenario: Scenario, sysid: int | None = None, *,
                  max_gap_s: float | None = None, smooth_s: float | None = DEFAULT_SMOOTH_S
                  ) -> CaptureTruth:
    """`truth_from_tlog` with the capture's length and its fix gaps (longer than `max_gap_s`,
    default the scenario's `target.max_gap_s`), each gap logged as a warning. The one way
    every command that flies a capture (montecarlo, the simulator under `up`) reads it."""
    if smooth_s is not None and not smooth_s > 0:
        raise ValueError(f"smooth_s must be > 0 (or None), got {smooth_s!r}")
    fx = read_fixes(path, sysid)
    gap = scenario.target.max_gap_s if max_gap_s is None else max_gap_s
    gaps = fix_gaps(fx, gap)
    for a, b in gaps:
        log.warning("%s: no fix from %.1f s to %.1f s (%.1f s > %g s): the target path there "
                    "is interpolated and left out of the score", path, a, b, b - a, gap)
    truth = _truth_of(fx, path, scenario, smooth_s)
    return CaptureTruth(truth, float(fx.t_s[-1]), gaps)


__all__ = ["DEFAULT_MAX_GAP_S", "DEFAULT_MAX_SPEED_MPS", "DEFAULT_SMOOTH_S", "CaptureTruth",
           "Fixes", "busiest", "capture_truth", "clean_fixes", "fix_gaps", "position_streams",
           "read_fixes", "truth_from_tlog"]
