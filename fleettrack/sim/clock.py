"""When the simulator's next step may start: the speed factor's schedule, as a pure class.

Steps are due every `period_s` wall seconds (dt / speed). A step that starts
late does not move the schedule: the steps after it start at once until the
clock is back on time, so a short slow stretch (a busy moment of the machine,
a garbage collection) costs nothing over the run and the asked speed is held
on average whenever the fleet can go faster than it. A lag of more than
`catch_up_s` is not made up: the schedule restarts from that moment (what a
lockstep clock wants after waiting out a silent follower: no burst of steps
afterwards). `catch_up_s=None` makes up any lag: a free-running clock keeps
the simulated world on wall time, whatever happens to the followers.
"""

from __future__ import annotations

CATCH_UP_S = 0.5
"""Wall seconds of lag a lockstep clock makes up by running steps back to back."""


class Pacer:
    def __init__(self, period_s: float, start_s: float, catch_up_s: float | None = CATCH_UP_S):
        if period_s <= 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self.period_s = period_s
        self.catch_up_s = catch_up_s
        self.due_s = start_s
        self.resets = 0
        """How many times the lag exceeded `catch_up_s` and the schedule restarted."""

    def wait(self, now_s: float) -> float:
        """Seconds to wait (0: go now) before the next step, whose slot this takes."""
        self.due_s += self.period_s
        lag = now_s - self.due_s
        if lag <= 0:
            return -lag
        if self.catch_up_s is not None and lag > self.catch_up_s:
            self.due_s = now_s
            self.resets += 1
        return 0.0
