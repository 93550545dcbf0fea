"""The lagsum rule's batch twin: `core.LagSum` on arrays (`evaluation.batch_rules`)."""

from __future__ import annotations

import numpy as np

from fleettrack.evaluation.batch_rules import BatchContext
from fleettrack.rules.relay.batch import RelayBatch


class LagSumBatch(RelayBatch):
    """`rules.lagsum.core`: relay's refilter (`RelayBatch`: the anchor, the rows of a step's
    information, the sums of a run of followers from prefix sums) over what lagsum knows.
    Per window step: which run lengths each follower holds on each side (`levels`,
    (R or 1, N, 2, N) booleans, level 0 always held) and whose own observations it has heard
    (`heard`, (R or 1, N, 2, k + 1), offset 0 unused), both for the whole window at once (a
    leading axis of steps). A step's known sum is the circular run [i - b, i + a] of the
    best pair (`rules.lagsum.core.best_pair`). While every run's links are alike, one copy
    serves them all."""

    # the knowledge's rounds cost the same for any number of runs while the runs know alike
    # (no link loss), so fewer, larger chunks
    chunk_scale = 4

    def __init__(self, ctx: BatchContext) -> None:
        super().__init__(ctx)
        from fleettrack.rules.lagsum.core import LEFT, RIGHT, window

        self.D = window(ctx.hops, ctx.rounds, ctx.lags)
        N = ctx.N
        self.slots: list[tuple[int, int]] = []  # each slot as (side, offset) round the ring
        for idx in ctx.sides:
            a = int(idx[0]) % N  # (a ring-k graph is circulant: follower 0's tells all)
            self.slots.append((RIGHT, a) if a <= N - a else (LEFT, N - a))
        self.k = max([off for _, off in self.slots], default=0)
        from fleettrack.rules.lagsum import wire as lw

        # the wire's data layout: the ring folds the own observation into the runs, and a
        # World's sensors have one variance for both axes
        self.layout = (lw.FOLDED if self.k == 1 else 0) | (
            lw.SHARED if bool(np.array_equal(ctx.var[0], ctx.var[1])) else 0)
        self.idx = np.arange(N)
        # the window's steps first_step.. along the leading axis of each
        self.first_step = 0
        self.levels = np.zeros((0, 1, N, 2, N), dtype=bool)
        self.heard = np.zeros((0, 1, N, 2, self.k + 1), dtype=bool)
        self.pair_a = np.zeros((0, 1, N), dtype=np.int64)
        self.pair_b = np.zeros((0, 1, N), dtype=np.int64)

    def round_bytes(self, stage: int, k: int = 0) -> np.ndarray:
        """(r, N) bytes of each follower's FLEET_LAGSUM frames in a round of step k, as it
        sends them from what it knows before the round: one entry per window step, as many
        to a frame as its data layout holds (`lagsum_wire.PER_PART`), newest first, each
        frame's zero tail trimmed (`lagsum_wire`). A sum is zero where no follower it covers
        used an observation (on the ring, folded: nor the sender), so an entry's tail is
        zero from its left sum's on where no one in it did, and so on back."""
        from fleettrack.rules.lagsum import wire as lw

        c = self.ctx
        N = c.N
        lv = self.levels  # (W, r, N, 2, N): W = k - first_step + 1
        W = lv.shape[0]
        longest = N - 1 - np.argmax(lv[..., ::-1], axis=-1)  # (W, r, N, 2)
        steps = [self.rows[s][0][: self.rows[s][1]] > 0 for s in range(self.first_step, k + 1)]
        r = max([lv.shape[1], *(u.shape[0] for u in steps)])  # (the source used one)
        used = np.stack([np.broadcast_to(u, (r, N)) for u in steps])  # (W, r, N)
        # how many used followers each run covers, from integer prefix sums round the ring
        C = np.zeros((*used.shape[:2], 3 * N + 1), dtype=np.int64)
        np.cumsum(np.concatenate([used, used, used], axis=-1), axis=-1, out=C[..., 1:])
        i = N + self.idx
        r_len, l_len = longest[..., 0], longest[..., 1]
        r_len, l_len = np.broadcast_to(r_len, used.shape), np.broadcast_to(l_len, used.shape)
        right = np.take_along_axis(C, i + 1 + r_len, -1) - np.take_along_axis(
            C, np.broadcast_to(i + 1, used.shape), -1)
        left = np.take_along_axis(C, np.broadcast_to(i, used.shape), -1) - \
            np.take_along_axis(C, i - l_len, -1)
        own = used
        # zero bytes at the end of each entry (all of them: the whole entry is zero)
        layout = self.layout
        ss = 4 * (3 if layout & lw.SHARED else 4)  # one sum's bytes
        size = lw.ENTRIES[layout].size
        lengths = np.where(l_len > 0, 0, 1 + np.where(r_len > 0, 0, 1))
        if layout & lw.FOLDED:  # the runs' sums, each with the own observation
            s_r, s_l = own | (right > 0), own | (left > 0)
            tail = np.where(s_l, 0, ss + np.where(s_r, 0, ss + lengths))
        else:
            tail = np.where(left > 0, 0, ss + np.where(right > 0, 0, ss + np.where(
                own, 0, ss + lengths)))
        total = np.zeros(used.shape[1:], dtype=np.int64)
        per = lw.PER_PART[layout]
        # newest first: entry e is step k - e, window index W - 1 - e
        for p in range(-(-W // per)):
            es = range(p * per, min((p + 1) * per, W))
            trim = np.zeros_like(total)
            going = np.ones(total.shape, dtype=bool)
            for e in reversed(es):
                t = tail[W - 1 - e]
                trim += np.where(going, t, 0)
                going &= t == size
            if p == 0 and not layout:  # layout byte 0: trimmed too behind zero entries
                trim += going
            total += lw.FRAME_OVERHEAD + lw.HEADER.size + (p == 0) + len(es) * size - trim
        return total

    def _forget(self, s: int) -> None:
        super()._forget(s)
        assert s == self.first_step
        self.first_step += 1
        self.levels, self.heard = self.levels[1:], self.heard[1:]
        self.pair_a, self.pair_b = self.pair_a[1:], self.pair_b[1:]

    def _pairs(self, lv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The best pair (a, b) of run lengths (`rules.lagsum.core.best_pair`) of levels
        (..., N, 2, N): each (..., N)."""
        N = self.ctx.N
        lbest = np.maximum.accumulate(np.where(lv[..., 1, :], self.idx, 0), axis=-1)
        b = lbest[..., N - 1 - self.idx]  # (..., N, N): the left level that fits with a
        total = np.where(lv[..., 0, :], self.idx + b, -1)
        a = N - 1 - np.argmax(total[..., ::-1], axis=-1)  # the most, then the longest a
        bb = np.take_along_axis(b, a[..., None], axis=-1)[..., 0]
        return a, bb

    def _known(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        N = self.ctx.N
        w = s - self.first_step
        a, b = self.pair_a[w], self.pair_b[w]
        n = a + b + 1  # the circular run [i - b, i + a]
        if a.shape[0] == 1:
            a0, b0, n0 = a[0], b[0], n[0]
            if bool((a0 == a0[0]).all() and (b0 == b0[0]).all()):
                d = 0 if n0[0] >= N else int(-b0[0]) % N
                return self._span_sums(s, (d, min(int(n0[0]), N)))
            lo = np.where(n0 >= N, 0, (self.idx - b0) % N)
            return self._span_sums(s, np.stack([lo, lo + np.minimum(n0, N)]))
        off = (self.idx[None, None, :] - self.idx[None, :, None] + b[:, :, None]) % N
        return self._mask_sums(s, (off < n[:, :, None]).astype(np.float64))

    def _rounds(self, k: int, linkf: np.ndarray) -> None:
        c = self.ctx
        N = c.N
        if not len(self.levels):
            self.first_step = k
        assert k == self.first_step + len(self.levels)
        r = self.levels.shape[1]
        lv0 = np.zeros((1, r, N, 2, N), dtype=bool)
        lv0[..., 0] = True
        lv = np.concatenate([self.levels, lv0])  # (W, r, N, 2, N)
        hd = np.concatenate([self.heard, np.zeros((1, r, N, 2, self.k + 1), dtype=bool)])
        for stage in range(c.rounds):
            if self.gate is not None:  # a radio: the messages as the followers send them
                self.levels, self.heard = lv, hd
                self.gate(stage, self.round_bytes(stage, k))
            ok = linkf[stage] > 0  # (D, R, N)
            if lv.shape[1] == 1 and not bool((ok == ok[:, :1]).all()):
                # the runs' links differ: each run knows apart from now
                lv = np.repeat(lv, c.R, axis=1)
                hd = np.repeat(hd, c.R, axis=1)
            if lv.shape[1] == 1:
                ok = ok[:, :1]
            # what each follower sent: its longest run on each side, (W, r, N, 2)
            longest = N - 1 - np.argmax(lv[..., ::-1], axis=-1)
            for slot, (side, off) in enumerate(self.slots):
                hd[..., side, off] |= ok[slot]
            new = lv.copy()
            for slot, (side, off) in enumerate(self.slots):
                theirs = c.nbr.gather(longest[..., side], slot)  # (W, r, N)
                level = np.where(theirs >= N - 1, N - 1, off + theirs)
                can = ok[slot] & (level <= N - 1)
                if off > 1:
                    can &= hd[..., side, 1:off].all(axis=-1)
                ww, rr, ii = np.nonzero(can)
                new[ww, rr, ii, side, level[ww, rr, ii]] = True
            lv = new
        self.levels, self.heard = lv, hd
        self.pair_a, self.pair_b = self._pairs(lv)


BATCH = LagSumBatch
"""The batch twin `evaluation.batch_rules.BATCH_RULES` registers under the rule's name."""
