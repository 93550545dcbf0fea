"""Observation relay with a fixed-lag refilter ("relay"): the delayed-information optimum.

Every round, each follower broadcasts every observation it knows from the last D + 1
steps, stamped with its step and source, and the step through which it knows each
source's reports (`known`). A follower merges what it hears (per source: the larger
`known`, and the observations it lacked), and its estimate is the Kalman filter over
all observations it knows: a frozen anchor (the posterior at step k - D - 1) refiltered
through the window k - D .. k with every known observation. An observation that comes
later than D steps is too late (it would sit behind the anchor) and is not used.

With r rounds per step, follower j's observation of step t reaches follower i at the end
of step t + ceil(d_ij / r) - 1 (d_ij: hops), so with D = ceil(diameter / r) - 1 (the
graph's largest delay) nothing is ever too late on a fault-free graph and every
follower's estimate is exactly the optimal fusion of all observations with those delays
(the delayed-information bound). On a complete graph, D = 0 and every follower is the
centralized filter. Consistent by construction (a plain Kalman filter on exact
information: no double counting, nothing assumed about correlations).

The cost is in the messages: a round message holds the N `known` steps and up to
N (D + 1) observations (its size grows with the fleet, unlike consensus rules).
The sensor test must be the prediction test (the neighbour test reads a first-round
message as a consensus contribution).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.kalman import step_matrices
from fleettrack.core.models import AdaptiveCV
from fleettrack.core.rules import Pairing, RuleHost
from fleettrack.core.types import FloatArray

ObsKey = tuple[int, int]  # (source uav, step index)
ObsValue = tuple[float, float, float, float]  # z east, z north (m), var east, north (m^2)


@dataclass(frozen=True, slots=True)
class RelayMessage:
    """A round message: what the sender knows. `known[j - 1]`: the step through which it
    has all of follower j's reports (-1: none); `obs`: the observations of the window."""

    uav: int
    t_s: float
    stage: int
    known: tuple[int, ...]
    obs: tuple[tuple[ObsKey, ObsValue], ...]

    @property
    def is_final(self) -> bool:
        """Never: a round message (the step's final estimate is an `Estimate`)."""
        return False

    @property
    def floats(self) -> int:
        """Numbers on the wire: the N steps, and per observation step, source, z, var."""
        return len(self.known) + 6 * len(self.obs)


@dataclass(frozen=True, slots=True)
class RelayState:
    """A follower's knowledge: it outlives the step (the next step's `carry`)."""

    step: int
    anchor_step: int  # the anchor is the posterior of this step (-1: the prior, t = 0)
    anchor_x: FloatArray
    anchor_P: FloatArray
    known: tuple[int, ...]
    obs: dict[ObsKey, ObsValue]  # never changed in place: a new dict per change


def step_index(t_s: float, dt_s: float) -> int:
    """0-based index k of the step at t_s = (k + 1) dt (as `core.link.step_index`)."""
    return int(round(t_s / dt_s)) - 1


def max_delay(hops: np.ndarray, rounds: int) -> int:
    """D: the largest number of steps an observation takes to reach every follower."""
    d = int(hops.max())
    if (hops < 0).any():
        raise ValueError("relay needs a connected graph")
    return max(0, math.ceil(d / rounds) - 1) if d > 0 else 0


def update_with(model_x: FloatArray, P: FloatArray, obs: Sequence[ObsValue]
                ) -> tuple[FloatArray, FloatArray]:
    """One Kalman update with every observation of a step, as the one observation with
    their summed information (exact for independent position observations)."""
    if not obs:
        return model_x, P
    ie = sum(1.0 / o[2] for o in obs)
    inn = sum(1.0 / o[3] for o in obs)
    ze = sum(o[0] / o[2] for o in obs) / ie
    zn = sum(o[1] / o[3] for o in obs) / inn
    n = model_x.shape[0]
    H = np.zeros((2, n))
    H[0, 0] = H[1, 1] = 1.0
    R = np.diag([1.0 / ie, 1.0 / inn])
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = model_x + K @ (np.array([ze, zn]) - H @ model_x)
    IKH = np.eye(n) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form: symmetric and positive
    return x, 0.5 * (P + P.T)


class ObservationRelay:
    name = "relay"
    observation_kinds: tuple[str, ...] = ("position",)  # it relays (z, var) pairs: positions
    flies_live = True  # FLEET_RELAY carries a RelayMessage, in parts (`rules.relay.wire`)

    def __init__(self) -> None:
        self._delay: dict[tuple[int, int, int], int] = {}

    def rounds(self, iterations: int) -> int:
        return iterations

    def filter_stages(self, hops: np.ndarray, rounds: int, lags: int) -> int:
        """Filter-sized stages per follower and step: the D + 1 passes of its window
        refilter (D from the graph and the rounds, `max_delay`) and the merge of what its
        neighbours know."""
        return max_delay(hops, rounds) + 2

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        if not 1 <= iterations <= 20:
            raise ValueError(f"relay rounds (fusion.iterations) must be 1..20, got {iterations}")
        if sensor_test_needs_rounds:
            raise ValueError("reads the first-round messages as consensus contributions, and "
                             "fusion.rule \"relay\" sends observations; use sensor_test = "
                             "\"prediction\"")

    def check_pairing(self, pairing: Pairing) -> None:
        """The consistency gate tests estimates, and the round messages are observations."""
        if pairing.neighbour_gate:
            raise ValueError("fdi.neighbour_gate_alpha: fusion.rule \"relay\" sends "
                             "observations, not estimates, and the gate tests estimates; "
                             "use icf, ci or local, or leave the gate off")

    def check_model(self, model: Any) -> None:
        """The relay replays observations over fixed steps (`_predict`, and its batch
        mirror's closed forms): a model that adapts its process noise is not one."""
        if isinstance(model, AdaptiveCV):
            raise ValueError("fusion rule 'relay' replays observations over a fixed model: "
                             "set target.model = \"cv\" or \"lti\"")

    def prior_weight(self, n: int) -> float:
        return 1.0

    def delay(self, host: RuleHost) -> int:
        cfg = host.config
        key = (id(cfg.graph), cfg.n, cfg.fusion.iterations)
        if key not in self._delay:
            self._delay[key] = max_delay(cfg.graph.hops(), cfg.fusion.iterations)
        return self._delay[key]

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: RelayState | None
              ) -> tuple[RelayMessage, RelayState]:
        cfg = host.config
        k = step_index(t_s, cfg.dt_s)
        D = self.delay(host)
        if carry is None:
            x0, P0 = host.initial
            carry = RelayState(-1, -1, x0, P0, (-1,) * cfg.n, {})
        # the anchor moves up to step k - D - 1, with what is known of the steps it passes
        ax, aP, a = carry.anchor_x, carry.anchor_P, carry.anchor_step
        target = k - D - 1
        obs = carry.obs
        while a < target:
            a += 1
            ax, aP = self._predict(host, ax, aP)
            ax, aP = update_with(ax, aP, [v for (j, s), v in obs.items() if s == a])
        obs = {key: v for key, v in obs.items() if key[1] > a}
        known = list(carry.known)
        known[cfg.uav - 1] = k
        if use:
            assert z is not None and R is not None
            obs[(cfg.uav, k)] = (float(z[0]), float(z[1]), float(R[0, 0]), float(R[1, 1]))
        state = RelayState(k, a, ax, aP, tuple(known), obs)
        return self.message(host, state, t_s, 0), state

    def combine(self, host: RuleHost, state: RelayState, stage: int,
                neighbours: Sequence[RelayMessage]) -> RelayState:
        if not neighbours:
            return state
        known = list(state.known)
        obs = dict(state.obs)
        for m in neighbours:
            for j, kt in enumerate(m.known):
                if kt > known[j]:
                    known[j] = kt
            for key, v in m.obs:
                if key[1] > state.anchor_step:
                    obs.setdefault(key, v)
        return RelayState(state.step, state.anchor_step, state.anchor_x, state.anchor_P,
                          tuple(known), obs)

    def message(self, host: RuleHost, state: RelayState, t_s: float, stage: int
                ) -> RelayMessage:
        return RelayMessage(host.config.uav, t_s, stage, state.known,
                            tuple(sorted(state.obs.items())))

    def final(self, host: RuleHost, state: RelayState) -> tuple[FloatArray, FloatArray]:
        x, P = state.anchor_x, state.anchor_P
        by_step: dict[int, list[ObsValue]] = {}
        for (_j, s), v in state.obs.items():
            by_step.setdefault(s, []).append(v)
        for s in range(state.anchor_step + 1, state.step + 1):
            x, P = self._predict(host, x, P)
            x, P = update_with(x, P, by_step.get(s, []))
        return x, P

    @staticmethod
    def _predict(host: RuleHost, x: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
        F, Q, Bu = step_matrices(host.config.model, host.config.dt_s)
        return F @ x + Bu, F @ P @ F.T + Q


RULE = ObservationRelay()
"""The rule object `fleettrack.rules` registers under its name."""
