"""The vectorized core: every run and every follower of a World in one pass.

It computes what `fleettrack.core.follower.Follower` computes, step for step
(prediction, timeouts, pairwise sensor tests, isolation, ICF / CI / local
fusion, message round trips), but on arrays of shape (runs, followers, axes)
with the per-axis closed forms of `algebra`. `tests/test_batch.py` holds it to
the per-follower core within 1e-9 on the same World.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleettrack.core.fdi import TIME_EPS_S
from fleettrack.core.follower import ring_neighbours
from fleettrack.core.fusion import CONSENSUS_RATE
from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.world import World


@dataclass(frozen=True)
class BatchResult:
    err2: np.ndarray  # (K, R, N) squared 2-D estimate error
    nees: np.ndarray  # (K, R, N) position NEES per dimension
    meas_err2: np.ndarray  # (K, R, N) squared measurement error, NaN where not delivered
    central_err2: np.ndarray  # (K, R) centralized KF squared error
    loc: np.ndarray  # (K, R, N) LOC flag state after each step's check
    cn: np.ndarray  # (K, R, N, 2) CN flag state (left, right neighbour)
    sensor: np.ndarray  # (K, R, N) own sensor isolated
    x: np.ndarray | None = None  # (K, R, N, n) published estimates, when recorded
    P: np.ndarray | None = None  # (K, R, N, n, n)


def run_batch(world: World, record: bool = False) -> BatchResult:
    sc = world.scenario
    model = sc.model()
    ops = al.axis_ops(model)
    o = ops.order
    R, K, N = world.runs, world.steps, sc.n_uavs
    A = 2
    rule = sc.fusion.rule
    rounds = sc.fusion.rounds
    fdi = sc.fdi
    thresholds = fdi.thresholds()
    W = fdi.window
    eps = CONSENSUS_RATE
    left = np.array([ring_neighbours(i + 1, N)[0] - 1 for i in range(N)])
    right = np.array([ring_neighbours(i + 1, N)[1] - 1 for i in range(N)])

    x0, P0 = sc.prior()
    x0_axes = x0.reshape(o, A)  # derivative-major -> (order, axis)
    shape = (R, N, A)
    x: al.Vec = tuple(np.broadcast_to(x0_axes[i], shape).copy() for i in range(o))
    diag = [P0[2 * i, 2 * i] for i in range(o)]
    P: al.Sym = (
        (np.full(shape, diag[0]),)
        if o == 1
        else (np.full(shape, diag[0]), np.zeros(shape), np.full(shape, diag[1]))
    )
    # centralized filter: one per run
    cx: al.Vec = tuple(np.broadcast_to(x0_axes[i], (R, A)).copy() for i in range(o))
    cP: al.Sym = tuple(p[:, 0, :].copy() for p in P)

    var = world.var_m2  # (N, A)
    last_obs = np.zeros((R, N))
    loc_active = np.zeros((R, N), dtype=bool)
    last_heard = np.zeros((R, N, 2))
    cn_active = np.zeros((R, N, 2), dtype=bool)
    isolated = np.zeros((R, N), dtype=bool)
    win_vals = np.zeros((W, R, N, 2))
    win_present = np.zeros((W, R, N, 2), dtype=np.int64)
    # neighbours' last final estimates as received: per side
    nb_has = np.zeros((R, N, 2), dtype=bool)
    nb_t = np.zeros((R, N, 2))
    nb_x: list[al.Vec] = [tuple(np.zeros(shape) for _ in range(o)) for _ in range(2)]
    nb_P: list[al.Sym] = [tuple(np.zeros(shape) for _ in P) for _ in range(2)]

    out_err2 = np.empty((K, R, N))
    out_nees = np.empty((K, R, N))
    out_meas = np.full((K, R, N), np.nan)
    out_cerr2 = np.empty((K, R))
    out_loc = np.empty((K, R, N), dtype=bool)
    out_cn = np.empty((K, R, N, 2), dtype=bool)
    out_sensor = np.empty((K, R, N), dtype=bool)
    n_state = 2 * o
    rec_x = np.empty((K, R, N, n_state)) if record else None
    rec_P = np.empty((K, R, N, n_state, n_state)) if record else None

    t_prev = 0.0
    for k in range(K):
        t = float(world.t_s[k])
        dt = t - t_prev
        t_prev = t
        delivered = world.delivered[:, k, :]  # (R, N)
        z = world.z[:, k, :, :]  # (R, N, A)
        truth = world.truth[:, k, :2]  # (R, A)

        # -- timeouts (LOC: own observations; CN: anything from a neighbour) --
        last_obs = np.where(delivered, t, last_obs)
        loc_active = t - last_obs > fdi.loc_timeout_s + TIME_EPS_S
        cn_active = t - last_heard > fdi.cn_timeout_s + TIME_EPS_S

        # -- predict --
        x, P = ops.predict(x, P, dt)

        # -- pairwise sensor tests against each neighbour's last final, predicted --
        slot = k % W
        for side in range(2):
            age = t - nb_t[:, :, side]
            ok = (
                delivered
                & nb_has[:, :, side]
                & (age > TIME_EPS_S)
                & (age <= fdi.cn_timeout_s + TIME_EPS_S)
            )
            px, pP = ops.predict_age(nb_x[side], nb_P[side], age[..., None])
            r = z - px[0]
            d2 = (r * r / (pP[0] + var)).sum(axis=-1)
            win_vals[slot, :, :, side] = np.where(ok, d2, 0.0)
            win_present[slot, :, :, side] = ok
        count = win_present.sum(axis=0)
        stat = win_vals.sum(axis=0)
        tested = count >= fdi.min_samples
        alarm = tested & (stat > thresholds[count])
        all_alarm = tested.any(axis=-1) & (alarm | ~tested).all(axis=-1)
        any_alarm = alarm.any(axis=-1)
        isolated = np.where(isolated, any_alarm, all_alarm)
        use = delivered & ~isolated

        # -- local update / contribution --
        use3 = use[..., None]
        if rule == "icf":
            ux, uP = ops.update(x, P, z, var / N)
            lx, lP = al.where_vec(use3, ux, x), al.where_vec(use3, uP, P)
            C = al.scale(float(N), lP)
            V = ops.inv(C)
            v = ops.matvec(V, lx)
            msg_V, msg_v = V, v  # stage 0 is sent as (x, C): the receiver inverts C
            for stage in range(rounds):
                okL = world.link_ok[:, k, stage, :, 0][..., None]
                okR = world.link_ok[:, k, stage, :, 1][..., None]
                vL = tuple(a[:, left] for a in msg_v)
                VL = tuple(a[:, left] for a in msg_V)
                vR = tuple(a[:, right] for a in msg_v)
                VR = tuple(a[:, right] for a in msg_V)
                v = tuple(
                    vi + eps * (np.where(okL, a - vi, 0.0) + np.where(okR, b - vi, 0.0))
                    for vi, a, b in zip(v, vL, vR, strict=True)
                )
                V = tuple(
                    Vi + eps * (np.where(okL, a - Vi, 0.0) + np.where(okR, b - Vi, 0.0))
                    for Vi, a, b in zip(V, VL, VR, strict=True)
                )
                # what a neighbour reconstructs from the next (x, C) message
                mC = ops.inv(V)
                mx = ops.matvec(mC, v)
                msg_V = ops.inv(mC)
                msg_v = ops.matvec(msg_V, mx)
            Cf = ops.inv(V)
            x = ops.matvec(Cf, v)
            P = al.scale(1.0 / N, Cf)
        else:
            ux, uP = ops.update(x, P, z, var)
            lx, lP = al.where_vec(use3, ux, x), al.where_vec(use3, uP, P)
            if rule == "local":
                x, P = lx, lP
            else:  # ci: own local posterior with the neighbours' stage-0 messages
                okL = world.link_ok[:, k, 0, :, 0]
                okR = world.link_ok[:, k, 0, :, 1]
                tr = al.trace_pos(lP)
                w_own, w_L, w_R = 1.0 / tr, 1.0 / tr[:, left], 1.0 / tr[:, right]
                w_L = np.where(okL, w_L, 0.0)
                w_R = np.where(okR, w_R, 0.0)
                total = w_own + w_L + w_R
                w_own, w_L, w_R = (w / total for w in (w_own, w_L, w_R))
                Vo = ops.inv(lP)
                vo = ops.matvec(Vo, lx)
                VL = tuple(a[:, left] for a in Vo)
                VR = tuple(a[:, right] for a in Vo)
                vL = tuple(a[:, left] for a in vo)
                vR = tuple(a[:, right] for a in vo)
                V = tuple(
                    w_own[..., None] * a + w_L[..., None] * b + w_R[..., None] * c
                    for a, b, c in zip(Vo, VL, VR, strict=True)
                )
                v = tuple(
                    w_own[..., None] * a + w_L[..., None] * b + w_R[..., None] * c
                    for a, b, c in zip(vo, vL, vR, strict=True)
                )
                P = ops.inv(V)
                x = ops.matvec(P, v)

        # -- who heard whom this step (any stage), and the finals received --
        heard = world.link_ok[:, k, :, :, :].any(axis=1)  # (R, N, 2)
        last_heard = np.where(heard, t, last_heard)
        fin = world.link_ok[:, k, rounds, :, :]  # (R, N, 2)
        for side, idx in ((0, left), (1, right)):
            m = fin[:, :, side]
            m3 = m[..., None]
            nb_x[side] = tuple(np.where(m3, a[:, idx], b) for a, b in zip(x, nb_x[side],
                                                                        strict=True))
            nb_P[side] = tuple(np.where(m3, a[:, idx], b) for a, b in zip(P, nb_P[side],
                                                                        strict=True))
            nb_t[:, :, side] = np.where(m, t, nb_t[:, :, side])
            nb_has[:, :, side] |= m

        # -- centralized KF over every delivered observation --
        cx, cP = ops.predict(cx, cP, dt)
        info = (delivered[..., None] / var).sum(axis=1)  # (R, A)
        zbar = (np.where(delivered[..., None], z, 0.0) / var).sum(axis=1)
        has = info > 0
        safe = np.where(has, info, 1.0)
        ux, uP = ops.update(cx, cP, zbar / safe, 1.0 / safe)
        cx, cP = al.where_vec(has, ux, cx), al.where_vec(has, uP, cP)

        # -- scores --
        e = x[0] - truth[:, None, :]
        out_err2[k] = (e * e).sum(axis=-1)
        out_nees[k] = (e * e / P[0]).sum(axis=-1) / A
        me = z - truth[:, None, :]
        out_meas[k] = np.where(delivered, (me * me).sum(axis=-1), np.nan)
        ce = cx[0] - truth
        out_cerr2[k] = (ce * ce).sum(axis=-1)
        out_loc[k] = loc_active
        out_cn[k] = cn_active
        out_sensor[k] = isolated
        if record:
            assert rec_x is not None and rec_P is not None
            rec_x[k], rec_P[k] = al.to_full(x, P, o)

    return BatchResult(out_err2, out_nees, out_meas, out_cerr2, out_loc, out_cn, out_sensor,
                       rec_x, rec_P)
