"""The icf rule's batch twin: `core.InformationConsensus` on arrays (`evaluation.batch_rules`)."""

from __future__ import annotations

import numpy as np

from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.batch_encoding import through_information
from fleettrack.evaluation.batch_rules import BatchRule, own_posterior
from fleettrack.mavlink.wiresize import estimate_bytes


class ICFBatch(BatchRule):
    alone_is_local = True

    def round_bytes(self, stage: int) -> np.ndarray | int:
        """One estimate message in information form (its flag set), in the encoding."""
        return estimate_bytes(self.ctx.encoding, 2 * self.ctx.o)

    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        c = self.ctx
        ops, o, N, D = c.ops, c.o, c.N, c.D
        lx, lP = own_posterior(c.ops, x, P, z, use, c.var_n)
        info = np.empty((o + len(P), *x[0].shape))  # own consensus state (v, V), in place
        V = ops.inv(al.scale(float(N), lP), out=tuple(info[o:]))
        v = ops.matvec(V, lx, out=tuple(info[:o]))
        msg = info  # stage 0 travels as (x, N P): inverting N P gives back the same V
        acc = np.empty_like(info)
        buf = np.empty_like(info)
        sent = np.empty_like(info)  # the later stages' messages
        gather = c.nbr.gather
        # links that all delivered need no mask (x * 1.0 is x, bit for bit)
        whole = np.asarray(linkf.all(axis=(2, 3))) if c.uniform else None
        for stage in range(c.rounds):
            msg = through_information(ops, msg, c.encoding)  # as the neighbours read it
            # a += sum_j w_ij (a_j - a) over the links that delivered (Metropolis-Hastings
            # weights; one eps on a regular graph, 1/3 on the ring); in place, in the order
            # of `a + eps * (ok_0 (a_0 - a) + ok_1 (a_1 - a) + ...)`
            ok = linkf[stage]
            for side in range(D):
                d = gather(msg, side, acc if side == 0 else buf)
                d -= info
                if whole is None:
                    d *= c.w_slot[side] * ok[side]
                elif not whole[stage, side]:
                    d *= ok[side]
                if side:
                    acc += d
            if c.uniform:
                acc *= c.eps
            info += acc  # msg may be info (stage 0): every gather of this stage is done
            v, V = tuple(info[:o]), tuple(info[o:])
            if stage == c.rounds - 1:
                break  # the last round's result is published, not sent on
            # what a neighbour reconstructs from the next (x, C) message
            mC = ops.inv(V)
            mV = ops.inv(mC, out=tuple(sent[o:]))
            ops.matvec(mV, ops.matvec(mC, v), out=tuple(sent[:o]))
            msg = sent  # read by the next stage's gathers before it is written again
        Cf = ops.inv(V)
        return ops.matvec(Cf, v), al.scale(1.0 / N, Cf)


BATCH = ICFBatch
"""The batch twin `evaluation.batch_rules.BATCH_RULES` registers under the rule's name."""
