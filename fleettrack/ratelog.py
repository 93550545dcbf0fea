"""One rate-limited logger for input the network hands us: the first occurrence is logged,
then at most one line per interval, carrying how many similar lines it swallowed."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable


class RateLimitedLog:
    """``warning(msg, *args)`` on `logger`, at most once per `interval_s` of `clock`.

    The clock is an argument (monotonic seconds by default) so that tests can drive it.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._last = -math.inf
        self.suppressed = 0

    def warning(self, msg: str, *args: object) -> bool:
        """Log now or count it as suppressed; return whether it was logged."""
        now = self._clock()
        if now - self._last < self.interval_s:
            self.suppressed += 1
            return False
        extra = f" ({self.suppressed} similar suppressed)" if self.suppressed else ""
        self.logger.warning(msg + extra, *args)
        self._last = now
        self.suppressed = 0
        return True
