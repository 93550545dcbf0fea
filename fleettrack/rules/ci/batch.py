"""The ci rule's batch twin: `core.CovarianceIntersection` on arrays (`evaluation.batch_rules`)."""

from __future__ import annotations

import numpy as np

from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.batch_encoding import through_covariance
from fleettrack.evaluation.batch_rules import BatchRule, own_posterior


class CIBatch(BatchRule):
    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        # own local posterior with the neighbours' stage-0 messages
        c = self.ctx
        ops, o, D, sides = c.ops, c.o, c.D, c.sides
        lx, lP = own_posterior(c.ops, x, P, z, use, c.var)
        inv_tr = 1.0 / al.trace_pos(lP)
        w_own = inv_tr
        # the neighbours' messages as read off the wire (`core.encoding`)
        nx, nP = through_covariance(ops, lx, lP, c.encoding)
        sent_tr = inv_tr if nP is lP else 1.0 / al.trace_pos(nP)
        w_nb = [linkf[0, side] * np.take(sent_tr, sides[side], axis=-1) for side in range(D)]
        total = w_own
        for w in w_nb:
            total = total + w
        w_own = w_own / total
        w_nb = [w / total for w in w_nb]
        Vo = ops.inv(lP)
        own = np.stack(ops.matvec(Vo, lx) + Vo)
        if nP is not lP:
            Vn = ops.inv(nP)
            heard = np.stack(ops.matvec(Vn, nx) + Vn)
        else:
            heard = own
        fused = w_own * own
        for side in range(D):
            fused = fused + w_nb[side] * np.take(heard, sides[side], axis=-1)
        Pf = ops.inv(tuple(fused[o:]))
        return ops.matvec(Pf, tuple(fused[:o])), Pf


BATCH = CIBatch
"""The batch twin `evaluation.batch_rules.BATCH_RULES` registers under the rule's name."""
