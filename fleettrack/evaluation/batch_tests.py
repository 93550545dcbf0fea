"""The sensor tests' twins in the batch engine: one class per test, one registry.

Each mirrors its `fleettrack.core.fdi` test (`SENSOR_TESTS`, by the same name) on arrays
of shape (axis, run, follower), and `tests/test_batch.py` holds the engine to the
per-follower core. Per step, `test` takes the step's observations, the prediction and
what came in from the neighbours, and gives which followers are isolated for this
step's scores and which fuse their observation; `after_fusion` may change the fused
estimates (the neighbour test's re-initialisation); `carry` is the isolation the next
step starts from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleettrack.core.fdi import TIME_EPS_S
from fleettrack.evaluation import algebra as al
from fleettrack.scenario import Scenario

FirstRound = Callable[[np.ndarray, np.ndarray, np.ndarray, al.Vec, al.Sym, np.ndarray],
                      np.ndarray | None]


@dataclass(frozen=True)
class SensorContext:
    """What every sensor test's twin may read: the fleet's graph and the FDI settings."""

    ops: al.AxisOps
    o: int  # state order per axis
    D: int  # neighbour slots per follower
    R: int
    N: int
    sides: tuple[np.ndarray, ...]  # slot s of follower i: sides[s][i] (0-based)
    pairs: tuple[tuple[int, int], ...]  # the neighbour slots compared pairwise (`chain_pairs`)
    q: int  # the quorum of neighbours (`quorum`)
    var: np.ndarray  # (A, R, N) the sensors' variances
    cn_limit: float  # the CN timeout, with its epsilon


class BatchSensorTest:
    def __init__(self, sc: Scenario, ctx: SensorContext, out_lost: np.ndarray,
                 out_reinit: np.ndarray) -> None:
        self.ctx = ctx
        fdi = sc.fdi
        self.W = fdi.window
        self.min_samples = fdi.min_samples
        self.thresholds = fdi.thresholds()
        self.win_vals = np.zeros((self.W, ctx.D, ctx.R, ctx.N))
        self.win_present = np.zeros((self.W, ctx.D, ctx.R, ctx.N), dtype=np.int64)

    def test(self, k: int, t: float, t_before: float, z: np.ndarray, x: al.Vec, P: al.Sym,
             delivered: np.ndarray, link: np.ndarray, nb_has: np.ndarray, nb_t: np.ndarray,
             nb: list[np.ndarray], isolated: np.ndarray,
             first_round: FirstRound | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(isolated for this step's scores, which followers fuse their observation);
        `first_round(isolated, lost, use, x, P, z)`, when given, is called once who is
        isolated and lost is known and before the first-round links are read (the
        consistency gate takes its refusals off them, and returns those the sensor test
        reads still, or None)."""
        raise NotImplementedError

    def after_fusion(self, x: al.Vec, P: al.Sym, z: np.ndarray) -> tuple[al.Vec, al.Sym]:
        return x, P

    def carry(self, isolated: np.ndarray) -> np.ndarray:
        """The isolation the next step starts from."""
        return isolated


class PredictionTestBatch(BatchSensorTest):
    """`fdi.PredictionTest`: each neighbour's last final, predicted to now, against the
    own observation, windowed per neighbour."""

    def __init__(self, sc: Scenario, ctx: SensorContext, out_lost: np.ndarray,
                 out_reinit: np.ndarray) -> None:
        super().__init__(sc, ctx, out_lost, out_reinit)
        self.win_count = np.zeros((ctx.D, ctx.R, ctx.N), dtype=np.int64)  # win_present summed
        self.no_lost = np.zeros((ctx.R, ctx.N), dtype=bool)  # this test finds no lost track

    def test(self, k: int, t: float, t_before: float, z: np.ndarray, x: al.Vec, P: al.Sym,
             delivered: np.ndarray, link: np.ndarray, nb_has: np.ndarray, nb_t: np.ndarray,
             nb: list[np.ndarray], isolated: np.ndarray,
             first_round: FirstRound | None = None) -> tuple[np.ndarray, np.ndarray]:
        c = self.ctx
        ops, o, D, var, cn_limit = c.ops, c.o, c.D, c.var, c.cn_limit
        win_vals, win_present, win_count = self.win_vals, self.win_present, self.win_count
        min_samples, thresholds = self.min_samples, self.thresholds
        slot = k % self.W
        # -- pairwise sensor tests against each neighbour's last final, predicted --
        win_count -= win_present[slot]  # the window's sample count kept running (exact)
        for side in range(D):
            age = t - nb_t[side]
            ok = delivered & nb_has[side] & (age > TIME_EPS_S) & (age <= cn_limit)
            px, pP = ops.predict_pos(tuple(nb[side][:o]), tuple(nb[side][o:]), age)
            r = z - px
            d2 = r * r / (pP + var)
            win_vals[slot, side] = np.where(ok, d2[0] + d2[1], 0.0)
            win_present[slot, side] = ok
        win_count += win_present[slot]
        count = win_count
        stat = win_vals.sum(axis=0)
        tested = count >= min_samples
        alarm = tested & (stat > thresholds[count])
        all_alarm = tested.any(axis=0) & (alarm | ~tested).all(axis=0)
        any_alarm = alarm.any(axis=0)
        isolated = np.where(isolated, any_alarm, all_alarm)
        use = delivered & ~isolated
        if first_round is not None:
            first_round(isolated, self.no_lost, use, x, P, z)
        return isolated, use


class NeighbourTestBatch(BatchSensorTest):
    """`fdi.NeighbourObservationTest`: the own observation against the neighbours' of the
    same step and the neighbours' against each other, windowed; the lost-track test and
    its re-initialisation."""

    def __init__(self, sc: Scenario, ctx: SensorContext, out_lost: np.ndarray,
                 out_reinit: np.ndarray) -> None:
        super().__init__(sc, ctx, out_lost, out_reinit)
        fdi = sc.fdi
        W, D, R, N = self.W, ctx.D, ctx.R, ctx.N
        # own vs each neighbour slot, then the chain pairs (ring: left-right)
        self.win_vals = np.zeros((W, D + len(ctx.pairs), R, N))
        self.win_present = np.zeros((W, D + len(ctx.pairs), R, N), dtype=np.int64)
        self.clear_th = fdi.thresholds(fdi.clear_alpha)
        self.lost_th = fdi.thresholds(fdi.lost_alpha)
        self.lwin_vals = np.zeros((W, R, N))
        self.lwin_present = np.zeros((W, R, N), dtype=np.int64)
        self.lost = np.zeros((R, N), dtype=bool)
        self.own_suspect = np.ones((R, N), dtype=bool)
        x0, P0 = sc.prior()
        self.vel_var0 = P0[2, 2] if ctx.o == 2 else 0.0
        self.out_lost, self.out_reinit = out_lost, out_reinit
        self.next_isolated = np.zeros((R, N), dtype=bool)
        self.reinit = np.zeros((R, N), dtype=bool)
        self.avail: list[np.ndarray] = []
        self.zs_nb: list[np.ndarray] = []
        self.vs_nb: list[np.ndarray] = []

    def test(self, k: int, t: float, t_before: float, z: np.ndarray, x: al.Vec, P: al.Sym,
             delivered: np.ndarray, link: np.ndarray, nb_has: np.ndarray, nb_t: np.ndarray,
             nb: list[np.ndarray], isolated: np.ndarray,
             first_round: FirstRound | None = None) -> tuple[np.ndarray, np.ndarray]:
        c = self.ctx
        D, R, N, sides, pairs, q, var = c.D, c.R, c.N, c.sides, c.pairs, c.q, c.var
        win_vals, win_present = self.win_vals, self.win_present
        lwin_vals, lwin_present = self.lwin_vals, self.lwin_present
        min_samples, thresholds = self.min_samples, self.thresholds
        clear_th, lost_th = self.clear_th, self.lost_th
        lost, own_suspect = self.lost, self.own_suspect
        out_lost, out_reinit = self.out_lost, self.out_reinit
        slot = k % self.W
        use = delivered & ~isolated
        # -- lost track: the own observation against the own prediction, windowed;
        # the sensor vouched for by the last round's neighbour windows --
        lit = delivered & ~isolated
        rl = z - x[0]
        dl2 = rl * rl / (P[0] + var)
        lwin_vals[slot] = np.where(lit, dl2[0] + dl2[1], 0.0)
        lwin_present[slot] = lit
        lcount = lwin_present.sum(axis=0)
        lready = lcount >= min_samples
        lalarm = lready & (lwin_vals.sum(axis=0) > lost_th[lcount])
        reinit = lit & lalarm & ~own_suspect
        if reinit.any():
            lwin_vals[:, reinit] = 0.0
            lwin_present[:, reinit] = 0
        lost = np.where(reinit, True, np.where(lost & lready & ~lalarm, False, lost))
        seen = link[0]  # the first-round messages the test reads
        if first_round is not None:
            kept = first_round(isolated, lost, use, x, P, z)
            seen = link[0] if kept is None else link[0] | kept
        # -- own observation against the neighbours' of this step (NeighbourObservationTest):
        # a neighbour's is known when its first-round message came in, its last final was
        # of the previous step (its prior) and it fused an observation --
        avail = [
            seen[side] & nb_has[side] & (np.abs(nb_t[side] - t_before) <= TIME_EPS_S)
            & np.take(use, sides[side], axis=-1)
            for side in range(D)
        ]
        known = avail[0].astype(np.int64)
        for side in range(1, D):
            known = known + avail[side]
        counts = known >= q  # a majority of the neighbours' observations (ring: both)
        zs_nb = [np.take(z, sides[side], axis=-1) for side in range(D)]
        vs_nb = [np.take(var, sides[side], axis=-1) for side in range(D)]
        own_ok = counts & delivered
        for side in range(D):
            rl = z - zs_nb[side]
            dl = rl * rl / (var + vs_nb[side])
            fed = own_ok & avail[side]
            win_vals[slot, side] = np.where(fed, dl[0] + dl[1], 0.0)
            win_present[slot, side] = fed
        for p, (a, b) in enumerate(pairs):
            rp = zs_nb[a] - zs_nb[b]
            dp = rp * rp / (vs_nb[a] + vs_nb[b])
            fed = counts & avail[a] & avail[b]
            win_vals[slot, D + p] = np.where(fed, dp[0] + dp[1], 0.0)
            win_present[slot, D + p] = fed
        count = win_present.sum(axis=0)
        stat = win_vals.sum(axis=0)
        ready = count >= min_samples
        alarm = ready & (stat > thresholds[count])
        calm = ~ready | (stat <= clear_th[count])
        own_alarm = alarm[:D]
        n_alarm = own_alarm.sum(axis=0)
        inside_ok = np.ones((R, N), dtype=bool)  # no pair inside the alarmed set alarms
        inside_any = np.zeros((R, N), dtype=bool)  # and one of them is ready
        for p, (a, b) in enumerate(pairs):
            inside = own_alarm[a] & own_alarm[b]
            inside_ok &= ~(inside & alarm[D + p])
            inside_any |= inside & ready[D + p]
        any_pair_alarm = alarm[D:].any(axis=0)
        keep = ((ready[:D].sum(axis=0) >= q) & ~(calm[:D].sum(axis=0) >= q)
                & ~any_pair_alarm)
        next_isolated = np.where(isolated, keep,
                                 counts & (n_alarm >= q) & inside_ok & inside_any)
        # vouched for: a majority of own windows ready and calm (NeighbourObservationTest)
        vouch = (ready[:D] & (stat[:D] <= clear_th[count[:D]])).sum(axis=0)
        own_suspect = vouch < q
        out_lost[k] = lost
        out_reinit[k] = reinit
        self.lost, self.own_suspect = lost, own_suspect
        self.next_isolated, self.reinit = next_isolated, reinit
        self.avail, self.zs_nb, self.vs_nb = avail, zs_nb, vs_nb
        return isolated, use

    def after_fusion(self, x: al.Vec, P: al.Sym, z: np.ndarray) -> tuple[al.Vec, al.Sym]:
        reinit = self.reinit
        if not reinit.any():
            return x, P
        c = self.ctx
        D, o, var, vel_var0 = c.D, c.o, c.var, self.vel_var0
        avail, zs_nb, vs_nb = self.avail, self.zs_nb, self.vs_nb
        # re-initialised finals: the information-weighted mean of this step's
        # observations (own and the neighbours' known ones), the prior's velocity spread
        info = 1.0 / var
        zsum = z / var
        for side in range(D):
            info = info + avail[side] / vs_nb[side]
            zsum = zsum + avail[side] * zs_nb[side] / vs_nb[side]
        zmean = zsum / info
        x = (np.where(reinit, zmean, x[0]), *x[1:])
        if o == 2:
            P = (np.where(reinit, 1.0 / info, P[0]), np.where(reinit, 0.0, P[1]),
                 np.where(reinit, vel_var0, P[2]))
        else:
            P = (np.where(reinit, 1.0 / info, P[0]),)
        return x, P

    def carry(self, isolated: np.ndarray) -> np.ndarray:
        """Decided in this step's first round, used from the next."""
        return self.next_isolated


BATCH_SENSOR_TESTS: dict[str, type[BatchSensorTest]] = {
    "prediction": PredictionTestBatch,
    "neighbours": NeighbourTestBatch,
}
"""Each sensor test's twin, by the test's name (`core.fdi.SENSOR_TESTS`)."""
