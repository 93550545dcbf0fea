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
object. The rules themselves live one folder each in `fleettrack.rules` (its core, its
batch twin, its wire form): a new rule is its folder plus its line in
`fleettrack.rules.RULES`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from fleettrack.core.encoding import ESTIMATE_RULES, check
from fleettrack.core.encoding import Encoding as Encoding  # FusionConfig's field's type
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
have a wire form: FLEET_ESTIMATE, or its own (`fleettrack.mavlink.round_wire`)."""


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
    # update); a rule that does not say fuses positions (`check_observation`). It may
    # refuse the settings beside its own with `check_pairing(Pairing)` (`check_pairing`),
    # and take `fusion.lags` with `takes_lags = True`.

    def rounds(self, iterations: int) -> int:
        """Message rounds per step before the final estimate."""
        ...

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        """ValueError when the rule cannot run with these settings (a clear message). With
        `sensor_test_needs_rounds` (the sensor test reads the first round's messages), a
        refusal's message follows the test's name: `"neighbours" <message>`."""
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
        able = " or ".join(repr(r.name) for r in registry().values()
                           if kind in observation_kinds(r))
        raise ValueError(f"fusion rule {rule.name!r} fuses {' and '.join(kinds)} "
                         f"observations only, not {kind} detections: use fusion.rule = {able}")


def observation_kinds(rule: FusionRule) -> tuple[ObservationKind, ...]:
    kinds: tuple[ObservationKind, ...] = getattr(rule, "observation_kinds", ("position",))
    return kinds


def check_encoding(rule: FusionRule, encoding: str) -> None:
    """ValueError (one line) for an encoding that is not one (`core.encoding`), or one
    other than float64 for a rule whose messages are not estimates (relay, lagsum)."""
    check(encoding)
    if encoding != "float64" and rule.name not in ESTIMATE_RULES:
        raise ValueError(f"fusion.encoding: {encoding!r} is for the rules whose messages "
                         f"are estimates ({', '.join(ESTIMATE_RULES)}); {rule.name!r} sends "
                         "its own messages: use \"float64\"")


def check_model(rule: FusionRule, model: Any) -> None:
    """ValueError (one line) when `rule` cannot run `model`: a rule that supports only some
    models says so with a `check_model(model)` of its own; every other rule runs any."""
    own = getattr(rule, "check_model", None)
    if own is not None:
        own(model)


def takes_round_test(rule: FusionRule, iterations: int) -> bool:
    """Whether `rule` goes with a sensor test that reads the first round's messages (its
    `check`): the scenario's default sensor test is then the neighbour test."""
    try:
        rule.check(iterations, True)
    except ValueError:
        return False
    return True


@dataclass(frozen=True, slots=True)
class Pairing:
    """The settings beside a rule's own that a rule may not go with, as a scenario sets
    them (each field after its key), for a rule's optional `check_pairing`."""

    topology: str = "ring"
    """`fleet.topology`: a name of `core.topology.TOPOLOGIES`."""
    neighbour_gate: bool = False
    """`fdi.neighbour_gate_alpha` is set: the consistency gate tests round messages."""


def check_pairing(rule: FusionRule, pairing: Pairing) -> None:
    """ValueError (one line, naming the key to change) when `rule` does not go with
    `pairing`: a rule with constraints says so with a `check_pairing(pairing)` of its own;
    every other rule goes with any."""
    own = getattr(rule, "check_pairing", None)
    if own is not None:
        own(pairing)


def takes_lags(rule: FusionRule) -> bool:
    """Whether `rule` takes `fusion.lags` (its `takes_lags`; False when it does not say)."""
    return bool(getattr(rule, "takes_lags", False))


def check_lags(rule: FusionRule, lags: int) -> None:
    """ValueError (one line) when `lags` is set and `rule` does not take it."""
    if lags and not takes_lags(rule):
        takers = " or ".join(f"\"{r.name}\"" for r in registry().values() if takes_lags(r))
        raise ValueError(f"fusion.lags: only fusion.rule {takers} takes lags "
                         f"(rule is {rule.name!r})")


def _registry() -> dict[str, FusionRule]:
    """Each rule of `fleettrack.rules.RULES`, from its folder's `core.RULE`."""
    from importlib import import_module

    from fleettrack.rules import RULES

    rules: list[FusionRule] = [import_module(f"fleettrack.rules.{name}.core").RULE
                               for name in RULES]
    for name, rule in zip(RULES, rules, strict=True):
        if rule.name != name:
            raise ValueError(f"fleettrack/rules/{name}/core.py: RULE.name is {rule.name!r}, "
                             f"not its folder's name {name!r}")
    return {r.name: r for r in rules}


FUSION_RULES: dict[str, FusionRule]
"""Every fusion rule by its scenario name (`[fusion] rule`): `fleettrack.rules.RULES`.
Made on its first use (`__getattr__`), as a rule's core imports this module first."""


def registry() -> dict[str, FusionRule]:
    """`FUSION_RULES`, made the first time it is asked for."""
    made: dict[str, FusionRule] | None = globals().get("FUSION_RULES")
    if made is None:
        made = globals()["FUSION_RULES"] = _registry()
    return made


def __getattr__(name: str) -> Any:
    if name == "FUSION_RULES":
        return registry()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
