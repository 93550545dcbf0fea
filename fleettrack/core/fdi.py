"""Fault detection and isolation: small detectors, each a pure state machine.

- `TimeoutDetector`: LOC (no observation) and CN (no message from a
  neighbour) show as silence longer than a timeout, on the data's clock.
- `WindowedChiSquare`: a windowed sum of normalised squared residuals; one
  per neighbour, testing the follower's own observation against that
  neighbour's prediction. A follower declares its own sensor faulty only when
  every neighbour it can test against disagrees (a test against the fused
  prediction would blame the healthy neighbours too), isolates the
  observation (stops fusing it) and takes it back when all agree again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fleettrack.core.chi2 import chi2

TIME_EPS_S = 1e-9
"""Timestamps are sums of float steps: compare with a tolerance far below any dt."""


@dataclass(frozen=True, slots=True)
class FdiConfig:
    loc_timeout_s: float = 0.35
    cn_timeout_s: float = 0.35
    alpha: float = 0.0001
    window: int = 10
    min_samples: int = 5
    dof_per_sample: int = 2

    def __post_init__(self) -> None:
        if not self.loc_timeout_s > 0 or not self.cn_timeout_s > 0:
            raise ValueError("timeouts must be > 0")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.window < 1 or not 1 <= self.min_samples <= self.window:
            raise ValueError("need window >= 1 and 1 <= min_samples <= window")

    def thresholds(self) -> np.ndarray:
        """Chi-square threshold for a window holding c samples, c = 0..window."""
        c = np.arange(self.window + 1)
        th = np.full(self.window + 1, np.inf)
        th[1:] = chi2.ppf(1.0 - self.alpha, self.dof_per_sample * c[1:])
        return th


@dataclass(slots=True)
class TimeoutDetector:
    """Silent for longer than `timeout_s` -> active; heard again -> cleared."""

    timeout_s: float
    last_heard_s: float
    active: bool = False

    def heard(self, t_s: float) -> None:
        self.last_heard_s = max(self.last_heard_s, t_s)

    def check(self, t_s: float) -> bool | None:
        """Returns True on onset, False on clearance, None when nothing changed."""
        silent = t_s - self.last_heard_s > self.timeout_s + TIME_EPS_S
        if silent != self.active:
            self.active = silent
            return silent
        return None


@dataclass(slots=True)
class WindowedChiSquare:
    """Sum of the last `window` steps' statistics; a step may hold no sample."""

    window: int
    thresholds: np.ndarray
    min_samples: int
    _values: list[float] = field(default_factory=list)
    _present: list[bool] = field(default_factory=list)

    def push(self, d2: float | None) -> None:
        self._values.append(0.0 if d2 is None else d2)
        self._present.append(d2 is not None)
        if len(self._values) > self.window:
            del self._values[0]
            del self._present[0]

    @property
    def samples(self) -> int:
        return sum(self._present)

    @property
    def statistic(self) -> float:
        # Summed oldest to newest, the order the batch engine uses too.
        total = 0.0
        for v in self._values:
            total += v
        return total

    @property
    def ready(self) -> bool:
        return self.samples >= self.min_samples

    @property
    def alarm(self) -> bool:
        return self.ready and self.statistic > self.thresholds[self.samples]
