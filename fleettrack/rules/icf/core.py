"""Information-weighted consensus (ICF, Kamal, Farrell & Roy-Chowdhury 2013).

Each follower forms its information contribution from its prior (weighted 1/N) and its
own observation, runs a few consensus iterations with its neighbours, then scales by N.
A follower without observations (LOC) still receives its neighbours' information and
keeps tracking. The round messages are `Contribution`s, packed as the wire carries them,
and a round averages them entry by entry.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleettrack.core import fusion
from fleettrack.core.rules import RoundMessage, RuleHost, update
from fleettrack.core.types import Contribution, FloatArray

MAX_ITERATIONS = 20


class InformationConsensus:
    flies_live = True  # its messages are FLEET_ESTIMATEs
    name = "icf"
    observation_kinds: tuple[str, ...] = ("position", "relative")
    information_form = True  # its FLEET_ESTIMATEs carry Contributions (the flag set)

    def filter_stages(self, hops: np.ndarray, rounds: int, lags: int) -> int:
        """Filter-sized stages per follower and step: its rounds and the local update."""
        return rounds + 1

    def rounds(self, iterations: int) -> int:
        return iterations

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        if not 1 <= iterations <= MAX_ITERATIONS:
            raise ValueError(f"icf iterations must be 1..{MAX_ITERATIONS}, got {iterations}")

    def prior_weight(self, n: int) -> float:
        return float(n)

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: object) -> tuple[RoundMessage, tuple[float, ...]]:
        # Local contribution: v = J_prior/N x_prior + H'R^-1 z, V = J_prior/N + H'R^-1 H,
        # i.e. 1/N times the information of an update with R/N: use filterpy's update.
        # A relative detection: the EKF update, whose information is the linearized
        # H'R^-1 (z - h(x) + H x) at the prediction x.
        f = host.filter
        if use:
            update(host, z, R, host.n)
        packed = fusion.pack_information(*fusion.to_information(f.x, host.n * f.P))
        return Contribution(host.uav, t_s, 0, f.x.shape[0], packed), packed

    def combine(self, host: RuleHost, state: tuple[float, ...], stage: int,
                neighbours: Sequence[RoundMessage]) -> tuple[float, ...]:
        values = [fusion.contribution_values(m) for m in neighbours]
        return host.consensus(state, neighbours, values)

    def message(self, host: RuleHost, state: tuple[float, ...], t_s: float, stage: int
                ) -> RoundMessage:
        return Contribution(host.uav, t_s, stage, host.filter.x.shape[0], state)

    def final(self, host: RuleHost, state: tuple[float, ...]) -> tuple[FloatArray, FloatArray]:
        # J = N V: the consensus average times the fleet size.
        x, C = fusion.from_information(*fusion.unpack_information(state, host.filter.x.shape[0]))
        return x, C / host.n


RULE = InformationConsensus()
"""The rule object `fleettrack.rules` registers under its name."""
