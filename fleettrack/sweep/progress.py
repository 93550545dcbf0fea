"""Sweep progress as numbers: cells done, rate and time left. Time is an argument."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class Throughput:
    """Counts cells done against a total and estimates the rate over a recent window.

    `skipped` cells (already in the output directory) count as done but not into
    the rate, so a resumed sweep does not promise a time it cannot keep.
    """

    total: int
    skipped: int = 0
    window_s: float = 60.0
    _marks: deque[tuple[float, int]] = field(default_factory=deque)
    done: int = 0

    def __post_init__(self) -> None:
        self.done = self.skipped

    def start(self, t_s: float) -> None:
        self._marks.clear()
        self._marks.append((t_s, self.done))

    def record(self, cells: int, t_s: float) -> None:
        """`cells` more cells finished at time `t_s` (seconds, any monotonic origin)."""
        if not self._marks:
            self.start(t_s)
        self.done += cells
        self._marks.append((t_s, self.done))
        # keep the window, but always the oldest mark inside it plus one before
        while len(self._marks) > 2 and t_s - self._marks[1][0] >= self.window_s:
            self._marks.popleft()

    def rate_per_s(self, t_s: float) -> float | None:
        """Cells per second over the window up to `t_s`; None before any cell is done."""
        if not self._marks:
            return None
        t0, d0 = self._marks[0]
        if self.done == d0 or t_s <= t0:
            return None
        return (self.done - d0) / (t_s - t0)

    def eta_s(self, t_s: float) -> float | None:
        rate = self.rate_per_s(t_s)
        if rate is None or rate <= 0:
            return None
        return (self.total - self.done) / rate

    def line(self, t_s: float) -> str:
        rate = self.rate_per_s(t_s)
        eta = self.eta_s(t_s)
        r = "-" if rate is None else (f"{rate:.2f}" if rate < 10 else f"{rate:.0f}")
        return (f"{self.done}/{self.total} cells, {r} cells/s, "
                f"{'-' if eta is None else format_s(eta)} left")


def format_s(s: float) -> str:
    s = max(0, int(round(s)))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"
