"""The relay rule's batch twin: `core.ObservationRelay` on arrays (`evaluation.batch_rules`)."""

from __future__ import annotations

import numpy as np

from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.batch_rules import BatchContext, BatchRule
from fleettrack.mavlink.wiresize import relay_frames_bytes
from fleettrack.rules.relay.core import max_delay


class RelayBatch(BatchRule):
    """`rules.relay.core`: per run, follower i and source j, the step through which i knows
    j's reports (`kt`, (R, N, N)); the observations of the window kept per step; the
    anchor (the posterior at step k - D - 1, the same step for everyone) refiltered
    through the window with the observations each follower knows.

    Where runs agree, one copy serves them all (a leading run axis of 1, broadcast): the
    knowledge `kt` while every run's links are alike, and a step's information (1/var) while
    every run uses its observations alike. A step's known sums are then one matrix product
    for every run at once, (rows, N_j) @ (N_j, N_i). (The covariances are kept per run: a
    false alarm's isolation in one run sets its covariances apart for good.)"""

    # the default chunk (about 50 runs at N = 64): with the passes in place, the working set
    # of a larger one (200 runs: some 30 arrays of 200 kB per pass) left the caches and cost
    # more than its fewer operations saved (docs/performance.md, the Monte Carlo at scale)
    chunk_scale = 1

    def __init__(self, ctx: BatchContext) -> None:
        super().__init__(ctx)
        self.D = max_delay(ctx.hops, ctx.rounds)
        # (1, N, N) while every run knows alike (links alike in every run), else (R, N, N)
        self.kt = np.full((1, ctx.N, ctx.N), -1, dtype=np.int64)
        x0, P0 = ctx.prior
        # both axes alike (one variance, one prior covariance): the two axes' covariances
        # stay equal (the same operations on the same numbers), so one axis's is kept
        # (leading axis 1, broadcast against the states' 2) and every step's information
        # is summed once
        self.alike = bool(np.array_equal(ctx.var[0], ctx.var[1])) and all(
            np.array_equal(p[0], p[1]) for p in P0)
        self.anchor_step = -1
        # per window step: the information rows u/var ((a, 1, N) when alike in every run,
        # else (a, R, N); a = 1 when the axes are alike, else 2) over the weighted
        # observations u z/var (A, R, N), one contiguous (rows, N) array for the products
        self.rows: dict[int, tuple[np.ndarray, int]] = {}
        # the first refilter pass of the last step, (step, x, P): the next anchor (the anchor
        # moves with what was known at the end of the last step, which that pass used)
        self.first: tuple[int, al.Vec, al.Sym] | None = None
        self.diag = np.arange(ctx.N)
        self.shared: np.ndarray | None = self.kt[0]  # kt[0] when every run's kt is the same
        # rows per product: at most 2^18 multiply-adds each, which OpenBLAS runs on one thread
        # (a larger product is split over threads, which costs several times the CPU on
        # these sizes; the runs' rows are independent, so the blocks give the same sums)
        self.block = max(1, (1 << 18) // (ctx.N * ctx.N))
        # where every follower's known sources are one run of followers in the ring's order
        # (the ring and ring-k without faults), a step's sums are differences of its prefix
        # sums (O(N) per follower, not O(N^2)); the runs by mask, the prefix sums by step
        self._spans: dict[bytes, tuple[int, int] | np.ndarray | None] = {}
        self._prefixes: dict[int, np.ndarray] = {}
        self._layout()

    gates_rounds = True

    def round_bytes(self, stage: int, k: int = 0) -> np.ndarray:
        """(R or 1, N) bytes of each follower's FLEET_RELAY frames in round `stage` of
        step k: the N known lags and the observations it knows of the window k - D .. k
        (of each source, the steps through the one it knows, where the source used one)."""
        records: np.ndarray | int = 0
        for s in range(max(k - self.D, 0), k + 1):
            rows, r = self.rows[s]
            used = rows[:r] > 0  # (r, N_j): the source fused an observation of step s
            known = (self.kt >= s) & used[:, None, :]
            records = records + known.sum(axis=2)
        return relay_frames_bytes(self.ctx.N, records)

    def _layout(self) -> None:
        """What follows from `alike` (the axes' covariances kept once): the anchor, the
        information rows and the working arrays."""
        ctx = self.ctx
        x0, P0 = ctx.prior
        self.a = 1 if self.alike else 2  # the information rows per step and run
        # the variances as every run has them, when they are alike in every run (a sensor's
        # variance is the scenario's: always, in a World)
        var = ctx.var[: self.a]
        self.var1 = var[:, :1] if bool((var == var[:, :1]).all()) else None
        self.anchor = (x0, tuple(p[: self.a] for p in P0))
        self._out: dict[int, np.ndarray] = {}  # the products' results, by their row count
        # the refilter's working arrays: two sets of results (the passes between the first
        # and the last alternate between them) and the scratch of a pass
        xs, ps = (2, ctx.R, ctx.N), (self.a, ctx.R, ctx.N)
        self._sets = [tuple(np.empty(sh) for sh in (xs, xs, ps, ps, ps)) for _ in range(2)]
        self._tmp = tuple(np.empty(sh) for sh in (ps, ps, xs, xs))

    def _share(self) -> None:
        """Runs whose links never differ (no loss; faults alike in every run) know alike:
        then one (N, N) knowledge matrix and mask serve all runs (a plain matrix product,
        no per-run masks)."""
        kt = self.kt
        if kt.shape[0] > 1 and bool((kt == kt[0]).all()):
            self.kt = kt = kt[:1].copy()
        self.shared = kt[0] if kt.shape[0] == 1 else None

    def _known(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """The summed information (a, 1 or R, N) and information-weighted sums of the
        observations (A, R, N) of step s each follower knows."""
        if self.shared is not None:  # one (N_i, N_j) mask for every run
            m = self.shared >= s
            spans = self._spans_of(m)
            if spans is not None:  # every follower knows a run of followers
                return self._span_sums(s, spans)
            return self._matmul_sums(s, m)
        return self._mask_sums(s, (self.kt >= s).astype(np.float64))

    def _outs(self, rows: np.ndarray) -> np.ndarray:
        out = self._out.get(rows.shape[0])
        if out is None:
            out = self._out[rows.shape[0]] = np.empty_like(rows)
            self._out[-rows.shape[0]] = np.empty_like(rows)
        return out

    def _split(self, s: int, out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.ctx
        r = self.rows[s][1]
        n_info = self.a * r
        return out[:n_info].reshape(self.a, r, c.N), out[n_info:].reshape(2, c.R, c.N)

    def _span_sums(self, s: int, spans: tuple[int, int] | np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Step s's sums over each follower's run: (d, n), follower i's [i + d, i + d + n), or
        (2, N), the runs [lo, hi), by differences of the prefix sums."""
        c = self.ctx
        rows, _ = self.rows[s]
        out = self._outs(rows)
        S = self._prefix(s)
        if isinstance(spans, tuple):  # runs of one length, shifted with the follower
            d, n = spans
            np.subtract(S[:, d + n:d + n + c.N], S[:, d:d + c.N], out=out)
        else:  # (2, N): the runs [lo, hi)
            np.take(S, spans[1], axis=1, out=out, mode="clip")
            out -= np.take(S, spans[0], axis=1, out=self._out[-rows.shape[0]], mode="clip")
        return self._split(s, out)

    def _matmul_sums(self, s: int, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step s's sums over one (N_i, N_j) mask for every run."""
        rows, _ = self.rows[s]
        out = self._outs(rows)
        mt = m.astype(np.float64).T  # (N_j, N_i)
        b = self.block
        for i in range(0, rows.shape[0], b):
            np.matmul(rows[i:i + b], mt, out=out[i:i + b])
        return self._split(s, out)

    def _mask_sums(self, s: int, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step s's sums over a mask per run, (R, N_i, N_j) as floats."""
        c = self.ctx
        rows, r = self.rows[s]
        n_info = self.a * r
        info = np.broadcast_to(rows[:n_info].reshape(self.a, r, c.N), (self.a, c.R, c.N))
        per_run = np.concatenate([info, rows[n_info:].reshape(2, c.R, c.N)])
        known = np.matmul(mask, per_run.transpose(1, 2, 0))  # (R, N_i, a + 2)
        known = known.transpose(2, 0, 1)
        return known[: self.a], known[self.a:]

    def _spans_of(self, m: np.ndarray) -> tuple[int, int] | np.ndarray | None:
        """The runs of `circular_spans(m)` as (d, n) where follower i's is [i + d, i + d + n)
        (a circulant mask), else as (lo, hi) (2, N), or None; kept by mask (a fault-free
        graph's masks recur every step)."""
        key = m.tobytes()
        if key not in self._spans:
            if len(self._spans) >= 1024:
                self._spans.clear()
            runs = circular_spans(m)
            spans: tuple[int, int] | np.ndarray | None = None
            if runs is not None:
                lo, hi = runs
                n = hi - lo
                d = (lo - np.arange(len(lo))) % len(lo)  # (a run of all may start anywhere)
                if bool((n == n[0]).all()) and (n[0] == len(lo) or bool((d == d[0]).all())):
                    spans = (int(d[0]) if n[0] < len(lo) else 0, int(n[0]))
                else:
                    spans = np.stack(runs)
            self._spans[key] = spans
        return self._spans[key]

    def _prefix(self, s: int) -> np.ndarray:
        """The prefix sums of step s's rows over the followers, three times round the ring:
        (rows, 3 N), column m the sum of the first m (a run [lo, hi) sums to S[hi] - S[lo])."""
        rows, r = self.rows[s]
        if s not in self._prefixes:
            S = np.empty((rows.shape[0], 3 * rows.shape[1]))
            S[:, 0] = 0.0
            np.cumsum(np.concatenate([rows, rows, rows], axis=1)[:, :-1], axis=1, out=S[:, 1:])
            self._prefixes[s] = S
        return self._prefixes[s]

    def _step(self, x: al.Vec, P: al.Sym, s: int, out: tuple[np.ndarray, ...] | None = None
              ) -> tuple[al.Vec, al.Sym]:
        """x, P predicted to step s and updated with what is known of it (into `out`)."""
        info, b = self._known(s)
        return self.ctx.ops.predict_update_info(x, P, self.ctx.dt_s, info, b, out, self._tmp)

    def _forget(self, s: int) -> None:
        """Step s is the anchor now: what was kept of it goes."""
        del self.rows[s]
        self._prefixes.pop(s, None)

    def _rounds(self, k: int, linkf: np.ndarray) -> None:
        """The step's rounds: the own observation of step k known, then every follower
        merges its neighbours' `known` as they were sent."""
        c = self.ctx
        self.kt[:, self.diag, self.diag] = k
        for stage in range(c.rounds):
            if self.gate is not None:  # a radio: the messages as big as what they carry
                self.gate(stage, self.round_bytes(stage, k))
            ok = linkf[stage] > 0  # (D, R, N)
            alike = bool((ok == ok[:, :1]).all())  # every run's links the same this round
            if self.kt.shape[0] == 1 and not alike:
                self.kt = np.repeat(self.kt, c.R, axis=0)
            sent = self.kt
            if sent.shape[0] == 1:
                ok = ok[:, :1]
            merged = sent.copy()
            for side in range(c.D):
                theirs = np.take(sent, c.sides[side], axis=1)  # (R or 1, N_i, N_j)
                if not ok[side].all():
                    theirs = np.where(ok[side][:, :, None], theirs, -1)
                np.maximum(merged, theirs, out=merged)
            self.kt = merged
        self._share()

    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        c = self.ctx
        # the anchor moves up to step k - D - 1 with what was known at the end of k - 1
        ax, aP = self.anchor
        while self.anchor_step < k - self.D - 1:
            self.anchor_step += 1
            if self.first is not None and self.first[0] == self.anchor_step:
                _, ax, aP = self.first
            else:
                ax, aP = self._step(ax, aP, self.anchor_step)
            self._forget(self.anchor_step)
        self.anchor = (ax, aP)
        u = use.astype(np.float64)  # (R, N)
        if self.var1 is not None and bool((use == use[:1]).all()):
            info = u[None, :1] / self.var1  # (a, 1, N): every run alike
        else:
            info = u[None] / c.var[: self.a]  # (a, R, N)
        w = u[None] / c.var  # (A, R, N)
        wz = w * z
        r = info.shape[1]
        rows = np.empty((self.a * r + 2 * c.R, c.N))
        rows[: self.a * r] = info.reshape(-1, c.N)
        rows[self.a * r:] = wz.reshape(-1, c.N)
        self.rows[k] = (rows, r)
        self._rounds(k, linkf)
        # the final: the anchor refiltered through the window; the first pass (the next
        # anchor) and the last (published) into new arrays, the passes between them into the
        # working sets (none of which is the anchor or what a pass reads)
        first = self.anchor_step + 1
        for s in range(first, k + 1):
            out = None if s in (first, k) else self._sets[s % 2]
            ax, aP = self._step(ax, aP, s, out)
            if s == first:
                self.first = (s, ax, aP)
        return ax, tuple(np.broadcast_to(p, ax[0].shape) for p in aP)


def circular_spans(m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Each row's ones in `m` (N_i, N_j) as one circular run of columns [lo, hi) (hi up to
    2 N - 1: the run wraps round), as (lo, hi), each (N_i,); None if a row's ones are not one
    run. A row of none is [0, 0), a row of all [0, N)."""
    n = m.sum(axis=1)
    starts = m & ~np.roll(m, 1, axis=1)  # a one after a zero, circularly
    if bool((starts.sum(axis=1) > 1).any()):
        return None
    lo = np.where(n == m.shape[1], 0, starts.argmax(axis=1))
    return lo, lo + n


BATCH = RelayBatch
"""The batch twin `evaluation.batch_rules.BATCH_RULES` registers under the rule's name."""
