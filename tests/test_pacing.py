"""The simulator clock's schedule: the asked speed held on average, long stalls not made up."""

from __future__ import annotations

import pytest

from fleettrack.sim.clock import Pacer


def run(pacer: Pacer, costs: list[float], start: float = 0.0) -> list[float]:
    """Start times of steps taking `costs` wall seconds each, as the clock loop runs them."""
    now, starts = start, []
    for cost in costs:
        now += pacer.wait(now)
        starts.append(now)
        now += cost
    return starts


def test_on_time_steps_wait_out_the_period():
    starts = run(Pacer(0.1, 0.0), [0.02] * 5)
    assert starts == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])


def test_a_slow_step_is_made_up_by_the_next_ones():
    # step 2 takes 0.25 s: steps 3 and 4 go at once, from step 5 on the schedule holds
    starts = run(Pacer(0.1, 0.0), [0.02, 0.25, 0.02, 0.02, 0.02, 0.02])
    assert starts == pytest.approx([0.1, 0.2, 0.45, 0.47, 0.5, 0.6])
    assert starts[-1] == pytest.approx(0.6)  # the run ends when the schedule says


def test_a_stall_longer_than_the_catch_up_restarts_the_schedule():
    pacer = Pacer(0.1, 0.0, catch_up_s=0.5)
    starts = run(pacer, [0.02, 2.0, 0.02, 0.02])
    # no burst after the stall: the next step goes at once, then one a period again
    assert starts == pytest.approx([0.1, 0.2, 2.2, 2.3])
    assert pacer.resets == 1


def test_free_running_makes_up_any_lag():
    pacer = Pacer(0.1, 0.0, catch_up_s=None)
    starts = run(pacer, [0.02, 2.0] + [0.0] * 20)
    assert starts[-1] == pytest.approx(2.2)  # steps 3..22 ran back to back to t = 2.2 s
    assert pacer.resets == 0


def test_period_must_be_positive():
    with pytest.raises(ValueError, match="period"):
        Pacer(0.0, 0.0)
