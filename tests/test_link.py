"""The link emulator's decisions: the world's precomputed links, live cuts, latency."""

from __future__ import annotations

import numpy as np

from fleettrack.core.link import Deliver, Drop, LinkEmulator, LiveFaults
from fleettrack.core.topology import ring_neighbours
from fleettrack.core.types import FINAL_STAGE


def test_decisions_follow_the_worlds_links_and_the_live_cuts():
    rng = np.random.default_rng(8)
    n, rounds, steps = 8, 3, 40
    link_ok = rng.random((steps, rounds + 1, n, 2)) < 0.7  # (K, S, N, side)
    live = LiveFaults()
    link = LinkEmulator(link_ok, n, rounds, latency_s=0.002, live=live)
    for step in range(-1, steps + 1):
        for dst in range(1, n + 1):
            for side, src in enumerate(ring_neighbours(dst, n)):
                for stage in (0, 1, 2, FINAL_STAGE):
                    d = link.decide(src, dst, stage, step)
                    s = rounds if stage == FINAL_STAGE else stage
                    if 0 <= step < steps and not link_ok[step, s, dst - 1, side]:
                        assert d == Drop("loss")
                    else:
                        assert d == Deliver(0.002)
    # not ring neighbours: no link at all; a live cut drops one direction only
    assert link.decide(1, 5, 0, 0) == Drop("cn")
    live.cut.add((3, 4))
    assert link.decide(3, 4, 0, 0) == Drop("cn")
    assert link.decide(4, 3, 0, 0) != Drop("cn")
