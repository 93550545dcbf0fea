"""The neighbour consistency gate (`core.admission`) in the batch engine.

It computes what a follower's `receive` does with `fdi.neighbour_gate_alpha` set, on the
engine's arrays: a neighbour's message whose estimate cannot be of the target the own
estimate tracks (`admission.inconsistent`: the position difference's chi-square statistic
against the sum of the two covariances, over the gate's threshold) is doubted; unless the
vote of a round of the step went against the follower (`admission.outvoted`: it doubted
more of the neighbours it heard than not), a doubted message is refused as a lost
link is (not fused, not heard for the CN timeout, not kept as the neighbour's final) and
its sender is flagged at the follower's next step; refused by a tie (`admission.tied`), a
round's message is still the sensor test's evidence (`evidence`: the first round's links
as the test reads them), cleared once `CLEAR_AFTER_S` passed
without a refusal (`NeighbourAdmission.verdicts`). The follower asks only while its own
estimate is trusted: its sensor not isolated, its track not lost.

The engine steps in lockstep, as the per-follower reference does: every message a
follower takes is of its own step's time, so no estimate is predicted. The axes are
independent (per-axis covariances), so the statistic is the sum of the two axes'.

What each rule's round messages claim (`admission.claimed_state`): under ICF, stage 0
the local posterior (an update with var / N) with N times its covariance, a later stage
the consensus state (x, C) so far (`LaterRoundsGated`: ICF's mirror gathers each later
stage's messages through it, which hands them to the gate before the rule reads the
stage's links), the own filter the local posterior meanwhile; under
CI, the local posterior; lagsum's (and relay's) carry no estimate; every rule's final is
the published estimate.
"""

from __future__ import annotations

import numpy as np

from fleettrack.core.admission import CLEAR_AFTER_S
from fleettrack.evaluation import algebra as al

ROUND_CLAIMS: dict[str, str] = {"icf": "var_n", "ci": "var"}
"""Rules whose round messages are estimates: the sensor variance of the local posterior
the own filter holds during the rounds (`BatchContext.var_n` or `var`)."""


class BatchGate:
    """Every follower's consistency gate for each neighbour slot, and the flags it raised.

    Per step: `begin` (the flags, as the step's verdicts leave them), `trust` (who asks),
    then for each stage whose messages are estimates `own` (the receivers' estimate) and
    `check` (the senders' claims), which takes the refused messages off the step's links
    in place."""

    def __init__(self, threshold: float, sides: tuple[np.ndarray, ...], R: int, N: int):
        D = len(sides)
        self.threshold = threshold
        self.sides = sides
        self.flagged = np.zeros((D, R, N), dtype=bool)
        self.new = np.zeros((D, R, N), dtype=bool)  # refused since the last step's begin
        self.last = np.full((D, R, N), -np.inf)  # the step time of the last refusal
        self.refused = np.zeros((R, N), dtype=np.int64)  # messages refused per receiver
        self.trusted = np.ones((R, N), dtype=bool)
        self.outvoted = np.zeros((R, N), dtype=bool)  # this step's vote (`admission.outvoted`)
        self.tied = np.zeros((R, N), dtype=bool)  # the last round's tie (`admission.tied`)
        # refused by a tie, the sensor test's evidence still: (D, R, N) of the last check
        self.evidence = np.zeros((D, R, N), dtype=bool)
        self.kept = np.zeros((R, N), dtype=np.int64)  # messages refused by a tie per receiver
        self._own: tuple[np.ndarray, np.ndarray] | None = None
        self._link = np.empty(0, dtype=bool)
        self._linkf = np.empty(0)
        self._t = 0.0

    def begin(self, t: float, link: np.ndarray, linkf: np.ndarray) -> np.ndarray:
        """Step t's flags (D, R, N): the neighbours refused in the last step flagged, those
        without a refusal for `CLEAR_AFTER_S` cleared; `link` (S, D, R, N) and its floats
        are the step's link decisions, which `check` gates in place."""
        self.flagged |= self.new
        self.new[...] = False
        self.flagged &= t - self.last < CLEAR_AFTER_S
        self._t, self._link, self._linkf = t, link, linkf
        return self.flagged

    def trust(self, isolated: np.ndarray, lost: np.ndarray) -> None:
        """Who asks from now on in this step: a follower whose own estimate is trusted."""
        self.trusted = ~isolated & ~lost

    def own(self, x: al.Vec, P: al.Sym) -> None:
        """The receivers' own estimate (their filter's state while the messages arrive)."""
        self._own = (x[0], P[0])

    def check(self, stage: int, cx: np.ndarray, cP: np.ndarray, vote: bool = False) -> None:
        """Stage `stage`'s messages claim position `cx` with variance `cP` (A, R, N, by
        sender): refuse, on each link that delivered, those beyond the threshold, unless
        a vote of the step went against the receiver; `vote` for a round's messages (not
        the finals), whose doubts are a vote."""
        assert self._own is not None
        ox, oP = self._own
        link = self._link[stage]
        doubts = []
        for side, src in enumerate(self.sides):
            d = np.take(cx, src, axis=-1) - ox
            stat = d * d / (oP + np.take(cP, src, axis=-1))
            doubts.append(link[side] & self.trusted & (stat[0] + stat[1] > self.threshold))
        if vote:  # more doubted than not, among those heard: for the rest of the step
            against = np.sum(doubts, axis=0)
            agree = np.sum([link[side] & ~doubt for side, doubt in enumerate(doubts)], axis=0)
            self.outvoted = (against > agree) | (self.outvoted & (stage > 0))
            self.tied = ~self.outvoted & (against > 0) & (against == agree)
        else:
            self.tied[...] = False
        self.evidence[...] = False
        for side, doubt in enumerate(doubts):
            bad = doubt & ~self.outvoted
            if not bad.any():
                continue
            self.evidence[side] = bad & self.tied
            self.kept += self.evidence[side]
            link[side] &= ~bad
            self._linkf[stage, side] = link[side]
            self.new[side] |= bad
            self.last[side] = np.where(bad, self._t, self.last[side])
            self.refused += bad


class LaterRoundsGated(al.Gather):
    """The neighbour gather ICF's mirror (`batch_rules.ICFBatch`) is given when the gate is
    on: it gathers a step's stages in order, each slot in turn (`calls`, reset at each
    step's begin, counts them), and the first gather of a stage after the first hands that
    stage's messages (in information form: v, then V) to the gate, which takes the refused
    ones off the stage's links before the rule reads them. (The engine gates stage 0
    itself, before the sensor test reads its links.)"""

    def __init__(self, sides: tuple[np.ndarray, ...], gate: BatchGate, ops: al.AxisOps,
                 o: int) -> None:
        super().__init__(sides)
        self.gate, self.ops, self.o = gate, ops, o
        self.calls = 0

    def gather(self, a: np.ndarray, side: int, out: np.ndarray | None = None) -> np.ndarray:
        stage = self.calls // len(self.sides)
        self.calls += 1
        if side == 0 and stage > 0:
            C = self.ops.inv(tuple(a[self.o:]))
            self.gate.check(stage, self.ops.matvec(C, tuple(a[:self.o]))[0], C[0], vote=True)
        return super().gather(a, side, out)
