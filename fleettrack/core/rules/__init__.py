"""Fusion rules: one interface (`FusionRule`), one registry (`FUSION_RULES`). Pure.

A rule says three things about a step, and the follower (`core.follower`) does the rest
(prediction, FDI, timeouts, the message plumbing):
  - `begin`: the follower's first message of the step, from its prediction and the
    observation it may use (the rule may update the filter with it), and the rule's
    round state;
  - `combine`: that state after a round, from the neighbours' messages of the round
    (only those that arrived); `message`: what the follower sends next;
  - `final`: the step's estimate (x, P) from the state after the last round.
A rule's round state is an immutable value (a tuple, an Estimate, a frozen dataclass):
`Follower.checkpoint` keeps it as it is, to try a round again.

The scenario names the rule (`[fusion] rule`); `FUSION_RULES` maps the name to the rule
object. A new rule is one module here plus its line in `FUSION_RULES` (and, for the
Monte Carlo engine, its batch mirror in `fleettrack.evaluation.batch_rules`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from fleettrack.core.kalman import TrackFilter
from fleettrack.core.types import (
    Contribution,
    Detection,
    Estimate,
    FloatArray,
    ObservationKind,
)

RoundMessage = Estimate | Contribution
"""The round messages the wire (FLEET_ESTIMATE) carries: ICF's Contribution, CI's Estimate.
A rule may send its own message type (relay's `RelayMessage`, which FLEET_RELAY carries);
the rule methods take and give `Any` for that reason. A rule flies live when its messages
have a wire form in `fleettrack.mavlink.codec`."""


class RuleHost(Protocol):
    """The follower as a rule sees it."""

    @property
    def uav(self) -> int: ...

    @property
    def n(self) -> int: ...

    @property
    def config(self) -> Any:
        """The follower's `FollowerConfig` (model, dt_s, graph, fusion)."""
        ...

    @property
    def initial(self) -> tuple[FloatArray, FloatArray]:
        """The (x0, P0) the follower started from."""
        ...

    @property
    def filter(self) -> TrackFilter: ...

    @property
    def detection(self) -> Detection | None:
        """The step's relative detection (`types.Detection`), when its observation is one:
        then `begin`'s z and R are None and `use` says whether to fuse the detection."""
        ...

    def consensus(self, own: Sequence[float], neighbours: Sequence[Any],
                  values: Sequence[Sequence[float]]) -> tuple[float, ...]:
        """One consensus step over the graph's weights (Metropolis-Hastings)."""
        ...


class FusionRule(Protocol):
    name: str
    flies_live: bool
    """Its round messages have a wire form, which companions put on the wire."""
    # A rule may say which observations it fuses with `observation_kinds`: "position"
    # (`types.Observation`), "relative" (`types.Detection`, through the filter's EKF
    # update); a rule that does not say fuses positions (`check_observation`).

    def rounds(self, iterations: int) -> int:
        """Message rounds per step before the final estimate."""
        ...

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        """ValueError when the rule cannot run with these settings (a clear message)."""
        ...

    def prior_weight(self, n: int) -> float:
        """A first-round message carries the prior's information divided by this."""
        ...

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: Any) -> tuple[Any, Any]:
        """(first message, round state); `carry` is the last step's final round state
        (None on the first step), for a rule that remembers across steps."""
        ...

    def combine(self, host: RuleHost, state: Any, stage: int,
                neighbours: Sequence[Any]) -> Any: ...

    def message(self, host: RuleHost, state: Any, t_s: float, stage: int) -> Any: ...

    def final(self, host: RuleHost, state: Any) -> tuple[FloatArray, FloatArray]: ...


def own_estimate(host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
                 R: FloatArray | None) -> Estimate:
    """The follower's filter updated with its own observation (when it uses it), as the
    estimate a rule that fuses estimates starts from (CI, local)."""
    f = host.filter
    if use:
        update(host, z, R, 1.0)
    return Estimate(host.uav, t_s, 0, f.x.copy(), f.P.copy())


def update(host: RuleHost, z: FloatArray | None, R: FloatArray | None, scale: float) -> None:
    """The host's filter updated with the step's observation, its noise divided by
    `scale`: a position (z, R) or the host's relative detection."""
    det = host.detection
    if det is not None:
        host.filter.update_detection(det, scale)
    else:
        assert z is not None and R is not None  # `use`: there is an observation
        host.filter.update(z, R if scale == 1.0 else R / scale)


def check_observation(rule: FusionRule, kind: ObservationKind) -> None:
    """ValueError (one line) when `rule` does not fuse observations of `kind` (its
    `observation_kinds`; a rule without one fuses positions only)."""
    kinds = observation_kinds(rule)
    if kind not in kinds:
        able = " or ".join(repr(r.name) for r in FUSION_RULES.values()
                           if kind in observation_kinds(r))
        raise ValueError(f"fusion rule {rule.name!r} fuses {' and '.join(kinds)} "
                         f"observations only, not {kind} detections: use fusion.rule = {able}")


def observation_kinds(rule: FusionRule) -> tuple[ObservationKind, ...]:
    kinds: tuple[ObservationKind, ...] = getattr(rule, "observation_kinds", ("position",))
    return kinds


def check_model(rule: FusionRule, model: Any) -> None:
    """ValueError (one line) when `rule` cannot run `model`: a rule that supports only some
    models says so with a `check_model(model)` of its own; every other rule runs any."""
    own = getattr(rule, "check_model", None)
    if own is not None:
        own(model)


def _registry() -> dict[str, FusionRule]:
    from fleettrack.core.rules.ci import CovarianceIntersection
    from fleettrack.core.rules.icf import InformationConsensus
    from fleettrack.core.rules.lagsum import LagSum
    from fleettrack.core.rules.local import LocalOnly
    from fleettrack.core.rules.relay import ObservationRelay

    rules: list[FusionRule] = [InformationConsensus(), CovarianceIntersection(), LocalOnly(),
                               ObservationRelay(), LagSum()]
    return {r.name: r for r in rules}


FUSION_RULES: dict[str, FusionRule] = _registry()
"""Every fusion rule by its scenario name (`[fusion] rule`)."""
