"""Rounds per step against a radio's budget: the largest number of rounds whose every
message fits its slot. Pure: sizes and the radio are arguments.

A step of dt holds S = rounds + 1 stages (`core.radio`); each stage's message is offered
at the start of its slot of dt / S and is late if it has not arrived by the slot's end.
A follower's message of B bytes takes air_bytes(B) / rate of air time, its share of the
channel's rate (`RadioSpec.shares`), and the radio's latency on top. Every message fits
when the largest, plus the latency, is no longer than a slot: then a queue empties
within each slot and no message of a fault-free step is late. More rounds bring the
consensus closer to the centralized estimate, so the rule takes the most that fit, up
to the scenario's `fusion.iterations`. When none fits it takes the count whose longest
message overruns its slot least (one, for messages of a fixed size; relay's and lagsum's
shrink with more rounds, their window being shorter) and says so (`BudgetChoice.fits`).
A rule whose rounds are fixed (ci: one; local: none) keeps them, and the choice says
whether they fit.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np

from fleettrack.core.encoding import Encoding
from fleettrack.core.radio import RadioSpec

BUDGETS = ("none", "radio")
"""`fusion.budget`: "none" keeps `fusion.iterations`; "radio" takes the most rounds, up to
it, whose messages fit the `[radio]`'s slots (`fit_rounds`)."""


@dataclass(frozen=True, slots=True)
class BudgetChoice:
    rounds: int  # rounds per step chosen
    asked: int  # the scenario's fusion.iterations: the most rounds it allows
    fits: bool  # every message of `rounds` fits its slot
    slot_s: float  # one stage's slot at `rounds`
    air_s: float  # the longest message's air time plus the latency, at `rounds`
    rate_bps: float  # the slowest follower's share of the air rate, bit/s
    encoding: Encoding = "float64"  # the estimates' numbers chosen (`core.encoding`)

    def describe(self) -> str:
        """One line for `up` and `montecarlo`."""
        head = (f"fusion.budget \"radio\": {self.rounds} round{'s' * (self.rounds != 1)} per "
                f"step (asked: up to {self.asked}), encoding {self.encoding}; the longest "
                f"message takes "
                f"{self.air_s * 1e3:.1f} ms of a {self.slot_s * 1e3:.1f} ms slot at "
                f"{self.rate_bps / 1e3:.1f} kbit/s a follower")
        if self.fits:
            return head
        return (head + "; no count of rounds fits: messages will be late "
                "(fewer followers on the channel, a longer run.dt_s or more capacity)")


def stage_air_s(spec: RadioSpec, rate_Bps: float, nbytes: int) -> float:
    """A message's air time at `rate_Bps` (bytes/s) plus the radio's latency, s."""
    return float(spec.air_bytes(nbytes)) / rate_Bps + spec.latency_ms / 1e3


def fit_rounds(spec: RadioSpec, degrees: np.ndarray, dt_s: float, most: int,
               round_bytes: Callable[[int], int], final_bytes: int, least: int = 1
               ) -> BudgetChoice:
    """The most rounds (`least`..`most`) whose messages fit their slots on `spec` for
    followers of `degrees`: `round_bytes(rounds)` is the largest round message at that
    many rounds, `final_bytes` the largest final. None fits: the count whose longest
    message overruns its slot least, `fits` False. (A rule of a fixed number of rounds:
    `least` = `most`, whether it fits.)"""
    if not 0 <= least <= most:
        raise ValueError(f"fusion.iterations: rounds {least}..{most} is not a range")
    rate_Bps = float(np.min(spec.capacity_bps / 8.0 / spec.shares(degrees)))
    tried = []
    for rounds in range(most, least - 1, -1):
        slot = dt_s / (rounds + 1)
        air = stage_air_s(spec, rate_Bps, final_bytes)
        if rounds:
            air = max(air, stage_air_s(spec, rate_Bps, round_bytes(rounds)))
        choice = BudgetChoice(rounds, most, air <= slot + 1e-12, slot, air, rate_Bps * 8.0)
        if choice.fits:
            return choice
        tried.append(choice)
    # none fits: the one whose longest message overruns its slot least (the fewest rounds
    # of a rule of fixed-size messages; a rule whose window shrinks with more rounds may
    # take more)
    return min(tried, key=lambda c: (c.air_s / c.slot_s, c.rounds))


def fit_encoding(spec: RadioSpec, degrees: np.ndarray, dt_s: float, most: int,
                 sizes: Mapping[Encoding, tuple[Callable[[int], int], int]], least: int = 1
                 ) -> BudgetChoice:
    """Rounds and encoding together: `sizes` maps each encoding the rule may take, finest
    first, to its (round_bytes, final_bytes) (`fit_rounds`). The most rounds that fit,
    the finest encoding at equal rounds; none fits: the least overrun, the finest
    encoding at equal overrun."""
    choices = [replace(fit_rounds(spec, degrees, dt_s, most, round_bytes, final_bytes, least),
                       encoding=encoding)
               for encoding, (round_bytes, final_bytes) in sizes.items()]
    fitting = [c for c in choices if c.fits]
    if fitting:
        return max(fitting, key=lambda c: c.rounds)  # max keeps the first (finest) of a tie
    return min(choices, key=lambda c: c.air_s / c.slot_s)
