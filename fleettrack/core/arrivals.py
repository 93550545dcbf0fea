"""Links in force told by what arrives: direct links on a range topology. Pure.

Without a hub that decides the graph in force from the positions, a follower takes as
in force the slot neighbours it has heard within `timeout_s` (of the messages' own
times, so lockstep and free clocks read it alike). `in_force(t_s)` gives them with the
degree the Metropolis-Hastings weights use for each: its slot degree, an upper bound
of its degree in force that it does not tell. Every slot degree of a range formation
is the same (the followers sit evenly on one circle), so each weight is the same at
both ends of a link: w_ij = 1 / (1 + max(d_i, D)) with D that slot degree, at most
the weight of the graph in force, so w_ii stays > 0 and consensus stays stable.
"""

from __future__ import annotations

from collections.abc import Mapping

from fleettrack.core.topology import Graph


class ArrivalLinks:
    def __init__(self, slots: Graph, uav: int, timeout_s: float):
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.uav = uav
        self.timeout_s = timeout_s
        self.neighbours = slots.neighbours(uav)
        self._degree = {j: len(slots.neighbours(j)) for j in self.neighbours}
        self._last_s: dict[int, float] = {}

    def heard(self, j: int, t_s: float) -> None:
        """A message from neighbour `j` stamped `t_s` arrived (others are ignored)."""
        if j in self._degree and t_s > self._last_s.get(j, -1e300):
            self._last_s[j] = t_s

    def in_force(self, t_s: float) -> Mapping[int, int]:
        """The neighbours heard within the timeout before step `t_s`, in slot order, each
        with the degree its weight uses."""
        return {j: self._degree[j] for j in self.neighbours
                if j in self._last_s and t_s - self._last_s[j] <= self.timeout_s}
