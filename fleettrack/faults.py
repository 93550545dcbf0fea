"""The one fault registry: every fault type the project knows, in one table.

A scenario's `[[faults]] type`, a live fault command's `kind` (MQTT
`cmd/fault`, `fleettrack inject`), the simulator's live fault book and the
scorer's fault labels all read this table. A new fault type is one `FaultType`
entry here plus its behaviour: scheduled behaviour in the world generator
(`fleettrack.scenario.world`), live behaviour as a `LiveEffect` registered
with the simulator's fault book (`fleettrack.sim.faultbook`).

Columns:

- `kind`: the verdict family the fault should raise (`FaultKind`, the wire
  value of fault labels), which is also what the scorer matches verdicts on.
- `scheduled`: may appear in a scenario's `[[faults]]`.
- `command`: may be sent as a live fault command.
- `needs_peer`: the command names a second follower (a link's other end).
- `vector`: the command needs a non-zero (x, y) (metres, or metres per second).
- `magnitude`: the row of `core.limits.LIMITS` its size (x and y, or factor) must lie
  in, in a scenario and in a live command ("" if it has none).
- `summary`: one line for help texts.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleettrack.core.types import FaultKind


@dataclass(frozen=True, slots=True)
class FaultType:
    name: str
    kind: FaultKind
    summary: str
    scheduled: bool = True
    command: bool = True
    needs_peer: bool = False
    vector: bool = False
    magnitude: str = ""


REGISTRY: tuple[FaultType, ...] = (
    FaultType("loc", FaultKind.LOC, "the follower stops receiving target observations"),
    FaultType("cn", FaultKind.CN, "the link between two ring neighbours is cut",
              needs_peer=True),
    FaultType("intermittent", FaultKind.INTERMITTENT,
              "observations lost at random (Bernoulli or Gilbert bursts)", command=False),
    FaultType("link_loss", FaultKind.CN, "neighbour messages lost at random", command=False),
    FaultType("bias", FaultKind.SENSOR, "constant offset (x, y) m on the observations",
              vector=True, magnitude="bias_m"),
    FaultType("drift", FaultKind.SENSOR, "offset growing at (x, y) m/s", vector=True,
              magnitude="drift_mps"),
    FaultType("stuck", FaultKind.SENSOR, "observations frozen at the last value"),
    FaultType("noise", FaultKind.SENSOR, "observation noise variance times `factor`",
              magnitude="noise_factor"),
    FaultType("spike", FaultKind.SENSOR, "offset (x, y) m on a fraction p of observations",
              command=False, magnitude="bias_m"),
    FaultType("loss", FaultKind.INTERMITTENT, "each observation lost with probability p",
              scheduled=False),
)

BY_NAME: dict[str, FaultType] = {f.name: f for f in REGISTRY}

SCHEDULED_TYPES: dict[str, FaultKind] = {f.name: f.kind for f in REGISTRY if f.scheduled}
"""Scenario fault type -> the verdict family it raises."""

COMMAND_KINDS: tuple[str, ...] = tuple(f.name for f in REGISTRY if f.command)
"""Kinds a live fault command may inject (`clear` also accepts ``"all"``)."""

VERDICT_KINDS: tuple[str, ...] = tuple(k.name.lower() for k in FaultKind)
"""Names of the verdict families, as MQTT events carry them."""

SENSOR_TYPES: frozenset[str] = frozenset(
    f.name for f in REGISTRY if f.kind is FaultKind.SENSOR)


def fault_type(name: str) -> FaultType:
    """The registry entry called `name`; KeyError names the known ones."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown fault type {name!r} (known: {', '.join(BY_NAME)})") from None
