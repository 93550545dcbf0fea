"""The fusion rules' twins in the batch engine: their base, what they read, their registry.

Each rule's twin is `BATCH` in `fleettrack/rules/<rule>/batch.py`, a `BatchRule`. It
mirrors the rule's `core` on arrays of shape (axis, run, follower)
(the per-axis closed forms of `algebra`), and `tests/test_batch.py` holds it to the
per-follower core. `fuse` takes a step's prediction (x, P), the observations z, which
followers may use theirs (`use`, (R, N)), and the step's link decisions (`linkf`,
(S, D, R, N) as floats), and returns the published estimates. A rule that keeps state
across steps keeps it on its object (one object per `run_batch`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.encoding import Encoding
from fleettrack.evaluation import algebra as al
from fleettrack.mavlink.wiresize import estimate_bytes


@dataclass(frozen=True)
class BatchContext:
    """What every rule mirror may read: the fleet, its graph, the sensor's variances."""

    ops: al.AxisOps
    o: int  # state order per axis
    N: int
    R: int
    D: int  # neighbour slots per follower
    rounds: int
    sides: tuple[np.ndarray, ...]  # slot s of follower i: sides[s][i] (0-based)
    w_slot: np.ndarray  # (D, N) Metropolis-Hastings weight per link
    uniform: bool  # every link carries the weight eps
    eps: float
    var: np.ndarray  # (A, R, N)
    var_n: np.ndarray  # var / N
    prior: tuple[al.Vec, al.Sym]  # every follower's (x0, P0) at t = 0, per axis (A, R, N)
    dt_s: float
    hops: np.ndarray  # (N, N) the graph's hop counts
    nbr: al.Gather  # `take` along the follower axis by neighbour slot, fast on shifts
    lags: int = 0  # lagsum's window cap (`FusionConfig.lags`; 0: none)
    encoding: Encoding = "float64"  # the estimates' numbers on the wire (`core.encoding`)


def use_where(use: np.ndarray, ux: al.Vec, uP: al.Sym, x: al.Vec, P: al.Sym
              ) -> tuple[al.Vec, al.Sym]:
    """The update where `use`, the prediction elsewhere (no copies when every follower
    uses its observation)."""
    if use.all():
        return ux, uP
    return al.where_vec(use, ux, x), al.where_vec(use, uP, P)


def own_posterior(ops: al.AxisOps, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
                  var: np.ndarray) -> tuple[al.Vec, al.Sym]:
    """Each follower's prediction updated with its own observation (variance `var`)
    where it uses it: the start of the ICF, CI and local steps (`rules.own_estimate`)."""
    ux, uP = ops.update(x, P, z, var)
    return use_where(use, ux, uP, x, P)


class BatchRule:
    alone_is_local = False
    """Where a follower has no link in force (range), the engine replaces this rule's
    result by the local filter's: the per-follower core's rule, run as a fleet of one,
    gives exactly that (ICF: its N is 1)."""

    chunk_scale = 1
    """Monte Carlo chunks of this many times `montecarlo.CHUNK_NODE_STEPS` follower-steps
    for this rule: a rule whose step is many passes over small arrays runs faster on more
    runs at once (less per-operation overhead), at the memory of a larger chunk."""

    gates_rounds = False
    """With a radio: the rule's round messages are offered to it inside `fuse` (through
    `gate`), their sizes depending on what the rounds before brought; else the engine
    offers them before `fuse`, each `round_bytes(stage)`."""

    def __init__(self, ctx: BatchContext) -> None:
        self.ctx = ctx
        self.gate: Callable[[int, np.ndarray | int], None] | None = None

    def round_bytes(self, stage: int) -> np.ndarray | int:
        """Bytes on the wire of each follower's round message: one estimate message in
        the encoding (its flags clear: a round message carries no fault flag)."""
        return estimate_bytes(self.ctx.encoding, 2 * self.ctx.o, flagged=False)

    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        raise NotImplementedError


def _registry() -> dict[str, type[BatchRule]]:
    """Each rule of `fleettrack.rules.RULES`, from its folder's `batch.BATCH`."""
    from importlib import import_module

    from fleettrack.rules import RULES

    return {name: import_module(f"fleettrack.rules.{name}.batch").BATCH for name in RULES}


BATCH_RULES: dict[str, type[BatchRule]]
"""Each fusion rule's batch twin, by the rule's name (`core.rules.FUSION_RULES`). Made
on its first use (`__getattr__`), as a twin's module imports this one first."""


def __getattr__(name: str) -> Any:
    if name == "BATCH_RULES":
        made = globals()["BATCH_RULES"] = _registry()
        return made
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
