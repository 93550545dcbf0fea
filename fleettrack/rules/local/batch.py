"""The local rule's batch twin: each follower's own posterior (`evaluation.batch_rules`)."""

from __future__ import annotations

import numpy as np

from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.batch_rules import BatchRule, own_posterior


class LocalBatch(BatchRule):
    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        return own_posterior(self.ctx.ops, x, P, z, use, self.ctx.var)


BATCH = LocalBatch
"""The batch twin `evaluation.batch_rules.BATCH_RULES` registers under the rule's name."""
