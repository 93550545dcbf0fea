"""`fusion.budget`: a scenario's rounds per step fitted to its `[radio]` when it loads.

The pure rule is `core.budget.fit_rounds`; this module gives it the scenario's fleet,
graph and message sizes (from the wire layout, `mavlink.wiresize`), so the simulator,
every companion and the Monte Carlo engine, which each load the scenario file, fly the
same number of rounds.
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from fleettrack.core.budget import BudgetChoice, fit_encoding
from fleettrack.core.encoding import ESTIMATE_RULES, Encoding, candidates
from fleettrack.core.rules import FUSION_RULES
from fleettrack.mavlink import round_wire
from fleettrack.mavlink.wiresize import estimate_bytes

if TYPE_CHECKING:
    from fleettrack.scenario.spec import Scenario


def round_bytes(sc: Scenario, rounds: int, encoding: Encoding = "float64") -> int:
    """The largest round message of the scenario's rule at `rounds` rounds per step, none
    of them zero: its wire form's (`round_wire.of_rule`, its `largest_round_bytes`:
    relay, lagsum), else one FLEET_ESTIMATE (the information-form flag set for a rule
    whose rounds carry Contributions, `information_form`: icf)."""
    rule = sc.fusion.rule
    wire = round_wire.of_rule(rule)
    if wire is not None:
        return int(wire.largest_round_bytes(sc.n_uavs, sc.graph.hops(), rounds,
                                            sc.fusion.lags))
    return estimate_bytes(encoding, 2 * sc.model().order,
                          flagged=getattr(FUSION_RULES[rule], "information_form", False))


def fit(sc: Scenario) -> BudgetChoice:
    """The most rounds, up to the scenario's `fusion.iterations`, that fit its radio (a
    rule of fixed rounds: those, and whether they fit), with the finest encoding, no
    coarser than `fusion.encoding`, at which they do (`core.budget.fit_encoding`,
    `core.encoding.candidates`; a rule whose messages are not estimates: float64)."""
    if sc.radio is None:
        raise ValueError("fusion.budget: \"radio\" fits the rounds to the [radio] section, "
                         "and the scenario has none; add [radio] or set budget = \"none\"")
    g = sc.graph
    degrees = np.array([len(g.neighbours(i)) for i in range(1, sc.n_uavs + 1)])
    most = sc.fusion.rounds
    least = 1 if adapts(sc) else most
    encodings = (candidates(sc.fusion.encoding) if sc.fusion.rule in ESTIMATE_RULES
                 else ("float64",))
    dim = 2 * sc.model().order
    sizes = {e: (partial(round_bytes, sc, encoding=e), estimate_bytes(e, dim))
             for e in encodings}
    return fit_encoding(sc.radio, degrees, sc.dt_s, most, sizes, least=least)


def adapts(sc: Scenario) -> bool:
    """The rule's rounds are its fusion.iterations (icf, relay), which the budget sets;
    else they are fixed (ci: one, local: none) and the budget only says if they fit."""
    return sc.fusion.rounds == sc.fusion.iterations
