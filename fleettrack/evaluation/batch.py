"""The vectorized core: every run and every follower of a World in one pass.

It computes what `fleettrack.core.follower.Follower` computes, step for step
(prediction, timeouts, pairwise sensor tests, isolation, ICF / CI / local
fusion, message round trips), but on arrays of shape (axis, run, follower)
with the per-axis closed forms of `algebra`. `tests/test_batch.py` holds it to
the per-follower core within 1e-9 on the same World.

Layout: the axis first and the follower last, so that per-(run, follower)
masks broadcast along the long inner loop and neighbours are a `take` along
the last axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from fleettrack.core.fdi import TIME_EPS_S, chain_pairs, quorum
from fleettrack.core.radio import LATE, OK, QUEUE, RadioQueues
from fleettrack.evaluation import algebra as al
from fleettrack.evaluation.batch_gate import ROUND_CLAIMS, BatchGate, LaterRoundsGated
from fleettrack.evaluation.batch_rules import BATCH_RULES, BatchContext, own_posterior
from fleettrack.mavlink.wiresize import estimate_frame_bytes
from fleettrack.scenario import Scenario
from fleettrack.scenario.world import World


@dataclass(frozen=True)
class BatchResult:
    err2: np.ndarray  # (K, R, N) squared 2-D estimate error
    nees: np.ndarray  # (K, R, N) position NEES per dimension
    meas_err2: np.ndarray  # (K, R, N) squared measurement error, NaN where not delivered
    central_err2: np.ndarray  # (K, R) centralized KF squared error
    loc: np.ndarray  # (K, R, N) LOC flag state after each step's check
    cn: np.ndarray  # (K, R, N, D) CN flag state (from each neighbour slot; ring: left, right)
    sensor: np.ndarray  # (K, R, N) own sensor isolated
    lost: np.ndarray | None = None  # (K, R, N) lost-track state (TRACK verdicts)
    reinit: np.ndarray | None = None  # (K, R, N) final estimate re-initialised this step
    x: np.ndarray | None = None  # (K, R, N, n) published estimates, when recorded
    P: np.ndarray | None = None  # (K, R, N, n, n)
    # a scenario with a radio: per run and follower, `RADIO_COUNTS` (5, R, N)
    radio: np.ndarray | None = None
    # with the consistency gate (`fdi.neighbour_gate_alpha`): (K, R, N, D) the neighbour
    # slots each follower has flagged for estimates it refused (`batch_gate`)
    gated: np.ndarray | None = None


RADIO_COUNTS = ("messages", "bytes", "queue", "late", "lost")
"""What `BatchResult.radio` counts per follower: messages and bytes it offered its radio,
those of its messages dropped by its queue and late, and the messages sent to it that a
link lost (loss, bursts, CN faults)."""


def empty_result(K: int, R: int, N: int, D: int, radio: bool = False) -> BatchResult:
    """Uninitialised score arrays for K steps, R runs, N followers of degree D (lost and
    reinit zeroed: the prediction test never writes them; `radio`: its counts, zeroed)."""
    return BatchResult(np.empty((K, R, N)), np.empty((K, R, N)), np.empty((K, R, N)),
                       np.empty((K, R)), np.empty((K, R, N), dtype=bool),
                       np.empty((K, R, N, D), dtype=bool), np.empty((K, R, N), dtype=bool),
                       np.zeros((K, R, N), dtype=bool), np.zeros((K, R, N), dtype=bool),
                       radio=np.zeros((len(RADIO_COUNTS), R, N)) if radio else None)


def unsupported(scenario: Scenario) -> str | None:
    """Why the batch engine cannot run `scenario` (a setting it does not model), or None."""
    if scenario.sensor.relative:
        return ("sensor.kind \"bearing\": the Monte Carlo engine models position sensors "
                "only; run the per-follower reference (benchmarks/bench_bearing.py)")
    return None


def run_batch(world: World, record: bool = False,
              progress: Callable[[int], None] | None = None,
              out: BatchResult | None = None) -> BatchResult:
    """Run every run of `world`; `progress(steps_done)` is called every 100 steps. `out`
    (from `empty_result`, or views of a larger one along the run axis) receives the
    scores in place of new arrays."""
    sc = world.scenario
    why = unsupported(sc)
    if why is not None:
        raise ValueError(why)
    ops = al.axis_ops(sc.model())
    o = ops.order
    R, K, N = world.runs, world.steps, sc.n_uavs
    A = 2
    rule = sc.fusion.rule
    rounds = sc.fusion.rounds
    fdi = sc.fdi
    thresholds = fdi.thresholds()
    W = fdi.window
    loc_limit = fdi.loc_timeout_s + TIME_EPS_S
    cn_limit = fdi.cn_timeout_s + TIME_EPS_S
    # the graph: neighbour slot s of follower i is sides[s][i] (0-based); a follower of a
    # smaller degree than D has its spare slots masked off (`slot_ok`)
    graph = sc.graph
    D = graph.degree()
    nbl = [graph.neighbours(i + 1) for i in range(N)]
    sides = tuple(np.array([nb[s] - 1 if s < len(nb) else i for i, nb in enumerate(nbl)])
                  for s in range(D))
    slot_ok = np.array([[s < len(nb) for nb in nbl] for s in range(D)])  # (D, N)
    Wm = graph.weights()
    w_slot = np.array([[Wm[i, sides[s][i]] if slot_ok[s, i] else 0.0 for i in range(N)]
                       for s in range(D)])  # (D, N) Metropolis-Hastings weight per link
    in_range = world.in_range  # (K, D, N) the graph in force per step (range), or None
    uniform = (in_range is None and bool(slot_ok.all())
               and bool(np.all(w_slot == w_slot[0, 0])))
    eps = float(w_slot[0, 0])  # the one weight of a regular graph (1/3 on the ring)
    pairs = chain_pairs(D)
    q = quorum(D)

    # step-major, contiguous copies of the world
    zs = world.z.transpose(1, 3, 0, 2)  # (K, A, R, N), a view: each step copied in turn
    dels = np.ascontiguousarray(world.delivered.transpose(1, 0, 2))  # (K, R, N)
    # the links step by step (a whole-world transposed copy costs more than the loop's use)
    links = world.link_ok.transpose(1, 2, 4, 0, 3)  # (K, S, D, R, N), a view
    full_degree = bool(slot_ok.all())
    truths = np.ascontiguousarray(world.truth[:, :, :2].transpose(1, 2, 0))  # (K, A, R)
    shape = (A, R, N)
    var = np.ascontiguousarray(np.broadcast_to(world.var_m2.T[:, None, :], shape))
    var_n = var / N

    x0, P0 = sc.prior()
    x0_axes = x0.reshape(o, A)
    x: al.Vec = tuple(np.broadcast_to(x0_axes[i][:, None, None], shape).copy() for i in range(o))
    diag = [P0[2 * i, 2 * i] for i in range(o)]
    P: al.Sym = (
        (np.full(shape, diag[0]),)
        if o == 1
        else (np.full(shape, diag[0]), np.zeros(shape), np.full(shape, diag[1]))
    )
    nbr = al.Gather(sides)
    modes = al.batch_modes(sc.model(), (x, P))
    gate_th = fdi.neighbour_gate
    gate = BatchGate(gate_th, sides, R, N) if gate_th is not None else None
    claim = ROUND_CLAIMS.get(rule) if rounds > 0 else None
    rule_nbr = nbr
    if gate is not None and rule == "icf":  # its later rounds gated as it gathers them
        rule_nbr = LaterRoundsGated(sides, gate, ops, o)
        uniform = False  # (each stage's links read after the gate, never skipped)
    fuser = BATCH_RULES[rule](BatchContext(ops, o, N, R, D, rounds, sides, w_slot, uniform,
                                           eps, var, var_n, (x, P), sc.dt_s, graph.hops(),
                                           rule_nbr, sc.fusion.lags))

    last_obs = np.zeros((R, N))
    last_heard = np.zeros((D, R, N))
    isolated = np.zeros((R, N), dtype=bool)
    win_vals = np.zeros((W, D, R, N))
    win_present = np.zeros((W, D, R, N), dtype=np.int64)
    win_count = np.zeros((D, R, N), dtype=np.int64)  # win_present summed over the window
    neighbour_test = fdi.sensor_test == "neighbours"
    min_samples = fdi.min_samples
    if neighbour_test:  # own vs each neighbour slot, then the chain pairs (ring: left-right)
        win_vals = np.zeros((W, D + len(pairs), R, N))
        win_present = np.zeros((W, D + len(pairs), R, N), dtype=np.int64)
        clear_th = fdi.thresholds(fdi.clear_alpha)
    lost_th = fdi.thresholds(fdi.lost_alpha)
    lwin_vals = np.zeros((W, R, N))
    lwin_present = np.zeros((W, R, N), dtype=np.int64)
    lost = np.zeros((R, N), dtype=bool)
    own_suspect = np.ones((R, N), dtype=bool)
    vel_var0 = P0[2, 2] if o == 2 else 0.0
    nb_has = np.zeros((D, R, N), dtype=bool)
    nb_t = np.zeros((D, R, N))
    # neighbours' last final estimates as received, per slot: (o + len(P), A, R, N)
    nb = [np.zeros((o + len(P), *shape)) for _ in range(D)]

    # the scores, per step on the step's small arrays (no (K, A, R, N) temporaries)
    if out is None:
        out = empty_result(K, R, N, D, radio=sc.radio is not None)
    out_err2, out_nees, out_meas = out.err2, out.nees, out.meas_err2
    out_loc, out_sensor = out.loc, out.sensor
    out_cn = out.cn.transpose(0, 3, 1, 2)  # written per step as (D, R, N)
    assert out.lost is not None and out.reinit is not None
    out_lost, out_reinit = out.lost, out.reinit
    rec: list[tuple[al.Vec, al.Sym]] = []
    if gate is not None:
        if out.gated is None:
            out = replace(out, gated=np.zeros((K, R, N, D), dtype=bool))
        assert out.gated is not None
        out_gated = out.gated.transpose(0, 3, 1, 2)  # written per step as (D, R, N)

    def gate_first_round() -> None:
        # the step's first-round messages through the gate, before anyone reads them
        if gate is None:
            return
        gate.trust(isolated, lost)
        if claim is not None:
            lx, lP = own_posterior(ops, x, P, z, use, var_n if claim == "var_n" else var)
            gate.own(lx, lP)
            gate.check(0, lx[0], lP[0] * N if claim == "var_n" else lP[0], vote=True)

    force = _InForce(sides, slot_ok) if in_range is not None else None
    radio = _Radio(sc, nbl, sides, R) if sc.radio is not None else None
    t_prev = 0.0
    for k in range(K):
        t = float(world.t_s[k])
        dt = t - t_prev
        t_before = t_prev
        t_prev = t
        delivered = dels[k]
        if force is not None:
            assert in_range is not None
            # the step's graph: its Metropolis-Hastings weights (in place, read by the
            # rule), and a link out of range is not silent (its CN timeout held off)
            force.at(in_range[k], w_slot)
            last_heard = np.where(force.mask[:, None, :], last_heard, t)
        z = np.ascontiguousarray(zs[k])
        link = links[k].copy()  # C order; its own, so the mask below never reaches the world
        if not full_degree:
            link &= slot_ok[None, :, None, :]
        linkf = link.astype(np.float64)
        if radio is not None:
            radio.begin(k, link, linkf, slot_ok if force is None else force.mask)
            if fuser.gates_rounds:
                fuser.gate = radio.gate
            else:
                for stage in range(rounds):
                    radio.gate(stage, fuser.round_bytes(stage))
        if gate is not None:
            out_gated[k] = gate.begin(t, link, linkf)
            if isinstance(rule_nbr, LaterRoundsGated):
                rule_nbr.calls = 0

        # -- timeouts (LOC: own observations; CN: anything from a neighbour) --
        last_obs = np.where(delivered, t, last_obs)
        out_loc[k] = t - last_obs > loc_limit
        out_cn[k] = t - last_heard > cn_limit
        if not slot_ok.all():
            out_cn[k] &= slot_ok[:, None, :]

        # -- predict --
        x, P = ops.predict(x, P, dt)

        slot = k % W
        if neighbour_test:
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
            gate_first_round()
            # -- own observation against the neighbours' of this step (NeighbourObservationTest):
            # a neighbour's is known when its first-round message came in, its last final was
            # of the previous step (its prior) and it fused an observation --
            avail = [
                link[0, side] & nb_has[side] & (np.abs(nb_t[side] - t_before) <= TIME_EPS_S)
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
        else:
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
            gate_first_round()

        if modes is not None:  # the process-noise estimate's turn (`TrackFilter.adapt`)
            modes.step(z, var, use, dt)

        # -- local update, fusion: the rule's mirror (`batch_rules`) --
        if force is not None and force.alone.any() and fuser.alone_is_local:
            x, P = force.alone_local(ops, fuser.fuse(k, x, P, z, use, linkf), x, P, z, use,
                                     var)
        else:
            x, P = fuser.fuse(k, x, P, z, use, linkf)

        if neighbour_test and reinit.any():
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

        if modes is not None:
            P = modes.inflate(P)
        if radio is not None:  # the finals: a byte more where a fault flag is up
            flagged = isolated | out_loc[k] | out_cn[k].any(axis=0)
            radio.gate(rounds, np.where(flagged, radio.final_bytes, radio.final_bytes - 1))

        if gate is not None:  # the finals through the gate
            gate.own(x, P)
            gate.check(rounds, x[0], P[0])

        # -- who heard whom this step (any stage), and the finals received --
        heard = link.any(axis=0)  # (D, R, N)
        last_heard = np.where(heard, t, last_heard)
        fin = link[rounds]
        final = np.stack(x + P)  # what each follower publishes, one array for the gathers
        for side in range(D):
            if fin[side].all():  # (no loss: straight into the slot's copy)
                nbr.gather(final, side, nb[side])
            else:
                np.copyto(nb[side], nbr.gather(final, side), where=fin[side])
        nb_t = np.where(fin, t, nb_t)
        nb_has |= fin

        # -- kept for the scores, computed for all steps at once after the loop --
        tk = truths[k][:, :, None]
        e2 = x[0] - tk
        e2 *= e2
        np.add(e2[0], e2[1], out=out_err2[k])
        e2 /= P[0]
        np.add(e2[0], e2[1], out=out_nees[k])
        out_nees[k] /= A
        m2 = z - tk
        m2 *= m2
        np.add(m2[0], m2[1], out=out_meas[k])
        out_meas[k][~delivered] = np.nan
        out_sensor[k] = isolated
        if neighbour_test:
            isolated = next_isolated  # decided in this step's first round, used from the next
        if record:
            rec.append((x, P))
        if progress is not None and (k + 1) % 100 == 0:
            progress(k + 1)

    if radio is not None:
        assert out.radio is not None
        radio.counts(out.radio)
    out.central_err2[...] = centralized_err2(sc, world.t_s, zs, dels, truths, var)
    rec_x = rec_P = None
    if record:
        full = [al.to_full(xk, Pk, o) for xk, Pk in rec]
        rec_x = np.stack([f[0] for f in full])
        rec_P = np.stack([f[1] for f in full])
    return replace(out, x=rec_x, P=rec_P) if record else out


class _Radio:
    """The scenario's radio (`core.radio`) in the engine: each stage's messages offered
    to every follower's queue, and a message its queue drops or delivers late taken off
    every link it goes out on (as the live hub does)."""

    def __init__(self, sc: Scenario, nbl: list[tuple[int, ...]], sides: tuple[np.ndarray, ...],
                 R: int):
        assert sc.radio is not None
        degrees = np.array([len(nb) for nb in nbl])
        self.queues = RadioQueues(sc.radio, degrees, sc.dt_s, sc.fusion.rounds, R)
        self.sides = sides
        self.final_bytes = estimate_frame_bytes()
        self.lost = np.zeros((R, len(nbl)))
        self._k = 0
        self._link = np.empty(0, dtype=bool)
        self._linkf = np.empty(0)

    def begin(self, k: int, link: np.ndarray, linkf: np.ndarray, slots: np.ndarray) -> None:
        """Step k's link decisions (S, D, R, N), gated in place stage by stage; `slots`
        (D, N): the links in force, whose losses are counted."""
        self._k, self._link, self._linkf = k, link, linkf
        self.lost += (~link & slots[None, :, None, :]).sum(axis=(0, 1))

    def gate(self, stage: int, nbytes: np.ndarray | int) -> None:
        """Stage `stage` (0..rounds; rounds: the final) of every follower, `nbytes` each."""
        decided, _ = self.queues.offer(self._k, stage, nbytes)
        ok = decided == OK  # (R, N) per sender
        if ok.all():
            return
        for side, src in enumerate(self.sides):
            self._link[stage, side] &= ok[:, src]
        self._linkf[stage] = self._link[stage]

    def counts(self, out: np.ndarray) -> None:
        q = self.queues
        out[0], out[1] = q.sent, q.bytes
        out[2], out[3] = q.dropped[QUEUE], q.dropped[LATE]
        out[4] = self.lost


class _InForce:
    """A range topology's graph in force, step by step, in the engine's slot layout."""

    def __init__(self, sides: tuple[np.ndarray, ...], slot_ok: np.ndarray):
        self.sides = np.stack(sides)  # (D, N)
        self.slot_ok = slot_ok
        self.mask = np.zeros_like(slot_ok)
        self.alone = np.zeros(slot_ok.shape[1], dtype=bool)
        self._seen: np.ndarray | None = None

    def at(self, mask: np.ndarray, w_slot: np.ndarray) -> None:
        """Take the step's slot mask (D, N); on a change, rewrite `w_slot` in place with
        the Metropolis-Hastings weights of the graph it describes."""
        if self._seen is not None and np.array_equal(mask, self._seen):
            return
        self._seen = mask
        self.mask = mask & self.slot_ok
        deg = self.mask.sum(axis=0)  # (N,)
        w = 1.0 / (1.0 + np.maximum(deg[None, :], deg[self.sides]))
        np.copyto(w_slot, np.where(self.mask, w, 0.0))
        self.alone = deg == 0

    def alone_local(self, ops: al.AxisOps, fused: tuple[al.Vec, al.Sym], x: al.Vec,
                    P: al.Sym, z: np.ndarray, use: np.ndarray, var: np.ndarray
                    ) -> tuple[al.Vec, al.Sym]:
        """A follower with no link in force runs its local filter (a fleet of one)."""
        lx, lP = own_posterior(ops, x, P, z, use, var)
        fx, fP = fused
        return (al.where_vec(self.alone, lx, fx), al.where_vec(self.alone, lP, fP))


def centralized_err2(sc: Scenario, t_s: np.ndarray, zs: np.ndarray, dels: np.ndarray,
                     truths: np.ndarray, var: np.ndarray) -> np.ndarray:
    """The optimum: one KF per run over every delivered observation; squared errors (K, R).

    zs (K, A, R, N) (a view will do: each step is made contiguous in turn), dels (K, R, N),
    truths (K, A, R), var (A, R, N).
    """
    ops = al.axis_ops(sc.model())
    o = ops.order
    K, A, R = zs.shape[0], zs.shape[1], zs.shape[2]
    x0, P0 = sc.prior()
    x0_axes = x0.reshape(o, A)
    x: al.Vec = tuple(np.broadcast_to(x0_axes[i][:, None], (A, R)).copy() for i in range(o))
    diag = [P0[2 * i, 2 * i] for i in range(o)]
    P: al.Sym = ((np.full((A, R), diag[0]),) if o == 1 else
                 (np.full((A, R), diag[0]), np.zeros((A, R)), np.full((A, R), diag[1])))
    out = np.empty((K, R))
    modes = al.batch_modes(sc.model(), (x, P))
    t_prev = 0.0
    for k in range(K):
        t = float(t_s[k])
        x, P = ops.predict(x, P, t - t_prev)
        dt = t - t_prev
        t_prev = t
        # the N scalar updates of one step collapse into one with the summed information
        dinfo = dels[k] / var
        info = dinfo.sum(axis=-1)
        zbar = (dinfo * np.ascontiguousarray(zs[k])).sum(axis=-1)
        has = info > 0
        safe = np.where(has, info, 1.0)
        if modes is not None:
            modes.step(zbar / safe, 1.0 / safe, has.all(axis=0), dt)
        ux, uP = ops.update(x, P, zbar / safe, 1.0 / safe)
        x, P = al.where_vec(has, ux, x), al.where_vec(has, uP, P)
        if modes is not None:
            P = modes.inflate(P)
        e = x[0] - truths[k]
        out[k] = e[0] * e[0] + e[1] * e[1]
    return out
