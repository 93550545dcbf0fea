"""The fusion rules' mirrors in the batch engine: one class per rule, one registry.

Each mirrors `fleettrack.core.rules.<rule>` on arrays of shape (axis, run, follower)
(the per-axis closed forms of `algebra`), and `tests/test_batch.py` holds it to the
per-follower core. `fuse` takes a step's prediction (x, P), the observations z, which
followers may use theirs (`use`, (R, N)), and the step's link decisions (`linkf`,
(S, D, R, N) as floats), and returns the published estimates. A rule that keeps state
across steps keeps it on its object (one object per `run_batch`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleettrack.core.rules.relay import max_delay
from fleettrack.evaluation import algebra as al
from fleettrack.mavlink.wiresize import estimate_frame_bytes, relay_frames_bytes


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
        """Bytes on the wire of each follower's round message: one FLEET_ESTIMATE (its
        flags clear: a round message carries no fault flag)."""
        return estimate_frame_bytes(flagged=False)

    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        raise NotImplementedError


class ICFBatch(BatchRule):
    alone_is_local = True

    def round_bytes(self, stage: int) -> np.ndarray | int:
        """One FLEET_ESTIMATE in information form (its flag set)."""
        return estimate_frame_bytes()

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


class LocalBatch(BatchRule):
    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        return own_posterior(self.ctx.ops, x, P, z, use, self.ctx.var)


class CIBatch(BatchRule):
    def fuse(self, k: int, x: al.Vec, P: al.Sym, z: np.ndarray, use: np.ndarray,
             linkf: np.ndarray) -> tuple[al.Vec, al.Sym]:
        # own local posterior with the neighbours' stage-0 messages
        c = self.ctx
        ops, o, D, sides = c.ops, c.o, c.D, c.sides
        lx, lP = own_posterior(c.ops, x, P, z, use, c.var)
        inv_tr = 1.0 / al.trace_pos(lP)
        w_own = inv_tr
        w_nb = [linkf[0, side] * np.take(inv_tr, sides[side], axis=-1) for side in range(D)]
        total = w_own
        for w in w_nb:
            total = total + w
        w_own = w_own / total
        w_nb = [w / total for w in w_nb]
        Vo = ops.inv(lP)
        own = np.stack(ops.matvec(Vo, lx) + Vo)
        fused = w_own * own
        for side in range(D):
            fused = fused + w_nb[side] * np.take(own, sides[side], axis=-1)
        Pf = ops.inv(tuple(fused[o:]))
        return ops.matvec(Pf, tuple(fused[:o])), Pf


class RelayBatch(BatchRule):
    """`core.rules.relay`: per run, follower i and source j, the step through which i knows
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


class LagSumBatch(RelayBatch):
    """`core.rules.lagsum`: relay's refilter (`RelayBatch`: the anchor, the rows of a step's
    information, the sums of a run of followers from prefix sums) over what lagsum knows.
    Per window step: which run lengths each follower holds on each side (`levels`,
    (R or 1, N, 2, N) booleans, level 0 always held) and whose own observations it has heard
    (`heard`, (R or 1, N, 2, k + 1), offset 0 unused), both for the whole window at once (a
    leading axis of steps). A step's known sum is the circular run [i - b, i + a] of the
    best pair (`core.rules.lagsum.best_pair`). While every run's links are alike, one copy
    serves them all."""

    # the knowledge's rounds cost the same for any number of runs while the runs know alike
    # (no link loss), so fewer, larger chunks
    chunk_scale = 4

    def __init__(self, ctx: BatchContext) -> None:
        super().__init__(ctx)
        from fleettrack.core.rules.lagsum import LEFT, RIGHT, window

        self.D = window(ctx.hops, ctx.rounds, ctx.lags)
        N = ctx.N
        self.slots: list[tuple[int, int]] = []  # each slot as (side, offset) round the ring
        for idx in ctx.sides:
            a = int(idx[0]) % N  # (a ring-k graph is circulant: follower 0's tells all)
            self.slots.append((RIGHT, a) if a <= N - a else (LEFT, N - a))
        self.k = max([off for _, off in self.slots], default=0)
        self.idx = np.arange(N)
        # the window's steps first_step.. along the leading axis of each
        self.first_step = 0
        self.levels = np.zeros((0, 1, N, 2, N), dtype=bool)
        self.heard = np.zeros((0, 1, N, 2, self.k + 1), dtype=bool)
        self.pair_a = np.zeros((0, 1, N), dtype=np.int64)
        self.pair_b = np.zeros((0, 1, N), dtype=np.int64)

    def round_bytes(self, stage: int, k: int = 0) -> np.ndarray:
        """(r, N) bytes of each follower's FLEET_LAGSUM frames in a round of step k, as it
        sends them from what it knows before the round: one entry per window step, four
        to a frame, newest first, each frame's zero tail trimmed (`lagsum_wire`). A sum is
        zero where no follower it covers used an observation, so an entry's tail is zero
        from its left run's on where no one in that run did, and so on back."""
        from fleettrack.mavlink import lagsum_wire as lw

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
        own_zero = ~used
        # zero bytes at the end of each entry (50 of them: the whole entry is zero)
        s4 = 4 * 4
        tail = np.where(left > 0, 0, s4 + np.where(right > 0, 0, s4 + np.where(
            ~own_zero, 0, s4 + np.where(l_len > 0, 0, 1 + np.where(r_len > 0, 0, 1)))))
        total = np.zeros(used.shape[1:], dtype=np.int64)
        # newest first: entry e is step k - e, window index W - 1 - e
        for p in range(-(-W // lw.PER_PART)):
            es = range(p * lw.PER_PART, min((p + 1) * lw.PER_PART, W))
            trim = np.zeros_like(total)
            going = np.ones(total.shape, dtype=bool)
            for e in reversed(es):
                t = tail[W - 1 - e]
                trim += np.where(going, t, 0)
                going &= t == lw.ENTRY.size
            total += lw.FRAME_OVERHEAD + lw.HEADER.size + len(es) * lw.ENTRY.size - trim
        return total

    def _forget(self, s: int) -> None:
        super()._forget(s)
        assert s == self.first_step
        self.first_step += 1
        self.levels, self.heard = self.levels[1:], self.heard[1:]
        self.pair_a, self.pair_b = self.pair_a[1:], self.pair_b[1:]

    def _pairs(self, lv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The best pair (a, b) of run lengths (`core.rules.lagsum.best_pair`) of levels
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


BATCH_RULES: dict[str, type[BatchRule]] = {
    "icf": ICFBatch,
    "ci": CIBatch,
    "local": LocalBatch,
    "relay": RelayBatch,
    "lagsum": LagSumBatch,
}
"""Each fusion rule's batch mirror, by the rule's name (`core.rules.FUSION_RULES`)."""
