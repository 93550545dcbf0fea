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
from fleettrack.evaluation.batch_encoding import finals_heard
from fleettrack.evaluation.batch_gate import ROUND_CLAIMS, BatchGate, LaterRoundsGated
from fleettrack.evaluation.batch_rules import BATCH_RULES, BatchContext, BatchRule, own_posterior
from fleettrack.evaluation.batch_tests import BATCH_SENSOR_TESTS, BatchSensorTest, SensorContext
from fleettrack.mavlink.wiresize import estimate_bytes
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
    if scenario.fusion.encoding != "float64" and scenario.fdi.neighbour_gate is not None:
        return (f"fusion.encoding {scenario.fusion.encoding!r} with fdi.neighbour_gate: the "
                "Monte Carlo engine does not round the messages its gate reads; fly it "
                "(fleettrack up) or use encoding \"float64\"")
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
    rounds = sc.fusion.rounds
    nbl, sides, slot_ok, w_slot = graph_slots(sc)
    D = len(sides)
    in_range = world.in_range  # (K, D, N) the graph in force per step (range), or None
    zs, dels, links, truths, var = step_major(world)
    x, P = prior_state(sc, o, (2, R, N))
    nbr = al.Gather(sides)
    modes = al.batch_modes(sc.model(), (x, P))
    # the scores, per step on the step's small arrays (no (K, A, R, N) temporaries)
    if out is None:
        out = empty_result(K, R, N, D, radio=sc.radio is not None)
    out_loc, out_sensor = out.loc, out.sensor
    out_cn = out.cn.transpose(0, 3, 1, 2)  # written per step as (D, R, N)
    gate, out = _Gate.of(sc, sides, ops, nbr, var, out)
    fuser, sensor = twins(world, ops, (x, P), var, sides, w_slot, slot_ok,
                          nbr if gate is None else gate.nbr, out)
    heard = _Heard(sc, o + len(P), D, R, N)
    isolated = np.zeros((R, N), dtype=bool)
    rec: list[tuple[al.Vec, al.Sym]] = []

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
            heard.last = np.where(force.mask[:, None, :], heard.last, t)
        z = np.ascontiguousarray(zs[k])
        link, linkf = step_links(links[k], slot_ok)
        if radio is not None:
            radio.begin(k, link, linkf, slot_ok if force is None else force.mask)
            radio.offer_rounds(fuser, rounds)
        if gate is not None:
            gate.begin(out, k, t, link, linkf)

        heard.timeouts(t, delivered, slot_ok, out_loc[k], out_cn[k])

        # -- predict --
        x, P = ops.predict(x, P, dt)

        # -- the sensor test (`batch_tests`): who is isolated, who fuses its observation --
        isolated, use = sensor.test(k, t, t_before, z, x, P, delivered, link, heard.nb_has,
                                    heard.nb_t, heard.nb, isolated,
                                    None if gate is None else gate.first_round)

        if modes is not None:  # the process-noise estimate's turn (`TrackFilter.adapt`)
            modes.step(z, var, use, dt)

        # -- local update, fusion: the rule's mirror (`batch_rules`) --
        fused = fuser.fuse(k, x, P, z, use, linkf)
        if force is not None and force.alone.any() and fuser.alone_is_local:
            fused = force.alone_local(ops, fused, x, P, z, use, var)
        x, P = fused

        x, P = sensor.after_fusion(x, P, z)

        if modes is not None:
            P = modes.inflate(P)
        if radio is not None:  # the finals: a byte more where a fault flag is up
            flagged = isolated | out_loc[k] | out_cn[k].any(axis=0)
            radio.gate(rounds, radio.finals_bytes(flagged))
        if gate is not None:  # the finals through the gate
            gate.finals(x, P)

        heard.receive(t, link, rounds, nbr, finals_heard(ops, x, P, sc.fusion.encoding))

        score_step(out, k, x, P, z, truths[k][:, :, None], delivered)
        out_sensor[k] = isolated
        isolated = sensor.carry(isolated)
        if record:
            rec.append((x, P))
        if progress is not None and (k + 1) % 100 == 0:
            progress(k + 1)

    if radio is not None:
        assert out.radio is not None
        radio.counts(out.radio)
    out.central_err2[...] = centralized_err2(sc, world.t_s, zs, dels, truths, var)
    return with_record(out, rec, o) if record else out


def twins(world: World, ops: al.AxisOps, prior: tuple[al.Vec, al.Sym], var: np.ndarray,
          sides: tuple[np.ndarray, ...], w_slot: np.ndarray, slot_ok: np.ndarray,
          nbr: al.Gather, out: BatchResult) -> tuple[BatchRule, BatchSensorTest]:
    """The scenario's fusion rule and sensor test, as their batch twins (`BATCH_RULES`,
    `BATCH_SENSOR_TESTS`)."""
    sc = world.scenario
    o, R, N, D = ops.order, world.runs, sc.n_uavs, len(sides)
    # (a gated gather reads each stage's links after the gate: none is skipped)
    uniform = (world.in_range is None and bool(slot_ok.all())
               and bool(np.all(w_slot == w_slot[0, 0])) and not isinstance(nbr, LaterRoundsGated))
    eps = float(w_slot[0, 0])  # the one weight of a regular graph (1/3 on the ring)
    fuser = BATCH_RULES[sc.fusion.rule](
        BatchContext(ops, o, N, R, D, sc.fusion.rounds, sides, w_slot, uniform, eps, var,
                     var / N, prior, sc.dt_s, sc.graph.hops(), nbr, sc.fusion.lags,
                     sc.fusion.encoding))
    assert out.lost is not None and out.reinit is not None
    cn_limit = sc.fdi.cn_timeout_s + TIME_EPS_S
    sensor = BATCH_SENSOR_TESTS[sc.fdi.sensor_test](
        sc, SensorContext(ops, o, D, R, N, sides, tuple(chain_pairs(D)), quorum(D), var,
                          cn_limit), out.lost, out.reinit)
    return fuser, sensor


def step_links(link_k: np.ndarray, slot_ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The step's link decisions (S, D, R, N), a C-order copy of the world's (so the masks
    after never reach it) with a follower's spare slots off, and as floats."""
    link = link_k.copy()
    if not slot_ok.all():
        link &= slot_ok[None, :, None, :]
    return link, link.astype(np.float64)


class _Gate:
    """The neighbour consistency gate in the engine (`batch_gate`): each step's flags, the
    first-round messages gated before the sensor test reads their links, and the finals
    (icf's later rounds are gated as its mirror gathers them, `LaterRoundsGated`)."""

    def __init__(self, sc: Scenario, sides: tuple[np.ndarray, ...], ops: al.AxisOps,
                 nbr: al.Gather, var: np.ndarray, R: int) -> None:
        threshold = sc.fdi.neighbour_gate
        assert threshold is not None
        self.gate = BatchGate(threshold, sides, R, sc.n_uavs)
        rule = sc.fusion.rule
        self.claim = ROUND_CLAIMS.get(rule) if sc.fusion.rounds > 0 else None
        self.nbr = LaterRoundsGated(sides, self.gate, ops, ops.order) if rule == "icf" else nbr
        self.ops, self.var, self.N, self.rounds = ops, var, sc.n_uavs, sc.fusion.rounds
        self.var_n = var / sc.n_uavs

    @classmethod
    def of(cls, sc: Scenario, sides: tuple[np.ndarray, ...], ops: al.AxisOps, nbr: al.Gather,
           var: np.ndarray, out: BatchResult) -> tuple[_Gate | None, BatchResult]:
        """The scenario's gate (None: it has none), and `out` with room for its flags."""
        if sc.fdi.neighbour_gate is None:
            return None, out
        K, R, N = out.err2.shape
        if out.gated is None:
            out = replace(out, gated=np.zeros((K, R, N, len(sides)), dtype=bool))
        return cls(sc, sides, ops, nbr, var, R), out

    def begin(self, out: BatchResult, k: int, t: float, link: np.ndarray,
              linkf: np.ndarray) -> None:
        assert out.gated is not None
        out.gated.transpose(0, 3, 1, 2)[k] = self.gate.begin(t, link, linkf)
        if isinstance(self.nbr, LaterRoundsGated):
            self.nbr.calls = 0

    def first_round(self, isolated: np.ndarray, lost: np.ndarray, use: np.ndarray,
                    x: al.Vec, P: al.Sym, z: np.ndarray) -> np.ndarray | None:
        """The step's first-round messages through the gate, before anyone reads them; the
        refused ones the sensor test still reads (`BatchGate.evidence`), if any."""
        self.gate.trust(isolated, lost)
        if self.claim is None:
            return None
        var_n = self.claim == "var_n"
        lx, lP = own_posterior(self.ops, x, P, z, use, self.var_n if var_n else self.var)
        self.gate.own(lx, lP)
        self.gate.check(0, lx[0], lP[0] * self.N if var_n else lP[0], vote=True)
        return self.gate.evidence

    def finals(self, x: al.Vec, P: al.Sym) -> None:
        """The step's finals (stage `rounds`) through the gate."""
        self.gate.own(x, P)
        self.gate.check(self.rounds, x[0], P[0])


class _Heard:
    """What each follower last heard: its own observation, anything from each neighbour
    slot, and each neighbour's last final estimate as received, with its time."""

    def __init__(self, sc: Scenario, rows: int, D: int, R: int, N: int) -> None:
        self.loc_limit = sc.fdi.loc_timeout_s + TIME_EPS_S
        self.cn_limit = sc.fdi.cn_timeout_s + TIME_EPS_S
        self.last_obs = np.zeros((R, N))
        self.last = np.zeros((D, R, N))
        self.nb_has = np.zeros((D, R, N), dtype=bool)
        self.nb_t = np.zeros((D, R, N))
        # neighbours' last final estimates as received, per slot: (o + len(P), A, R, N)
        self.nb = [np.zeros((rows, 2, R, N)) for _ in range(D)]

    def timeouts(self, t: float, delivered: np.ndarray, slot_ok: np.ndarray,
                 out_loc: np.ndarray, out_cn: np.ndarray) -> None:
        """The step's timeouts (LOC: own observations; CN: anything from a neighbour)."""
        self.last_obs = np.where(delivered, t, self.last_obs)
        out_loc[...] = t - self.last_obs > self.loc_limit
        out_cn[...] = t - self.last > self.cn_limit
        if not slot_ok.all():
            out_cn &= slot_ok[:, None, :]

    def receive(self, t: float, link: np.ndarray, rounds: int, nbr: al.Gather,
                final: np.ndarray) -> None:
        """Who heard whom this step (any stage), and the finals received."""
        self.last = np.where(link.any(axis=0), t, self.last)  # (D, R, N)
        fin = link[rounds]
        receive_finals(nbr, final, fin, self.nb)
        self.nb_t = np.where(fin, t, self.nb_t)
        self.nb_has |= fin


def graph_slots(sc: Scenario) -> tuple[list[tuple[int, ...]], tuple[np.ndarray, ...],
                                       np.ndarray, np.ndarray]:
    """The graph as neighbour slots: (each follower's neighbours, sides, slot_ok, w_slot).
    Neighbour slot s of follower i is sides[s][i] (0-based); a follower of a smaller
    degree than D has its spare slots masked off (`slot_ok`, (D, N)); `w_slot` (D, N) is
    the Metropolis-Hastings weight per link."""
    graph, N = sc.graph, sc.n_uavs
    D = graph.degree()
    nbl = [graph.neighbours(i + 1) for i in range(N)]
    sides = tuple(np.array([nb[s] - 1 if s < len(nb) else i for i, nb in enumerate(nbl)])
                  for s in range(D))
    slot_ok = np.array([[s < len(nb) for nb in nbl] for s in range(D)])  # (D, N)
    Wm = graph.weights()
    w_slot = np.array([[Wm[i, sides[s][i]] if slot_ok[s, i] else 0.0 for i in range(N)]
                       for s in range(D)])  # (D, N) Metropolis-Hastings weight per link
    return nbl, sides, slot_ok, w_slot


def step_major(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                      np.ndarray]:
    """Step-major views and contiguous copies of the world: (zs, dels, links, truths,
    var)."""
    A, R, N = 2, world.runs, world.scenario.n_uavs
    zs = world.z.transpose(1, 3, 0, 2)  # (K, A, R, N), a view: each step copied in turn
    dels = np.ascontiguousarray(world.delivered.transpose(1, 0, 2))  # (K, R, N)
    # the links step by step (a whole-world transposed copy costs more than the loop's use)
    links = world.link_ok.transpose(1, 2, 4, 0, 3)  # (K, S, D, R, N), a view
    truths = np.ascontiguousarray(world.truth[:, :, :2].transpose(1, 2, 0))  # (K, A, R)
    var = np.ascontiguousarray(np.broadcast_to(world.var_m2.T[:, None, :], (A, R, N)))
    return zs, dels, links, truths, var


def prior_state(sc: Scenario, o: int, shape: tuple[int, int, int]) -> tuple[al.Vec, al.Sym]:
    """Every follower's (x0, P0) at t = 0, per axis, as arrays of `shape` (A, R, N)."""
    A = shape[0]
    x0, P0 = sc.prior()
    x0_axes = x0.reshape(o, A)
    x: al.Vec = tuple(np.broadcast_to(x0_axes[i][:, None, None], shape).copy() for i in range(o))
    diag = [P0[2 * i, 2 * i] for i in range(o)]
    P: al.Sym = (
        (np.full(shape, diag[0]),)
        if o == 1
        else (np.full(shape, diag[0]), np.zeros(shape), np.full(shape, diag[1]))
    )
    return x, P


def receive_finals(nbr: al.Gather, final: np.ndarray, fin: np.ndarray,
                   nb: list[np.ndarray]) -> None:
    """Each slot's copy of its neighbour's final (`final`, what each follower publishes,
    one array for the gathers) where the final came in (`fin`, (D, R, N))."""
    for side in range(len(nb)):
        if fin[side].all():  # (no loss: straight into the slot's copy)
            nbr.gather(final, side, nb[side])
        else:
            np.copyto(nb[side], nbr.gather(final, side), where=fin[side])


def score_step(out: BatchResult, k: int, x: al.Vec, P: al.Sym, z: np.ndarray,
               tk: np.ndarray, delivered: np.ndarray) -> None:
    """Step k's squared errors, NEES and measurement errors into `out` (on the step's
    small arrays: no (K, A, R, N) temporaries); the scores over all steps come after."""
    A = 2
    e2 = x[0] - tk
    e2 *= e2
    np.add(e2[0], e2[1], out=out.err2[k])
    e2 /= P[0]
    np.add(e2[0], e2[1], out=out.nees[k])
    out.nees[k] /= A
    m2 = z - tk
    m2 *= m2
    np.add(m2[0], m2[1], out=out.meas_err2[k])
    out.meas_err2[k][~delivered] = np.nan


def with_record(out: BatchResult, rec: list[tuple[al.Vec, al.Sym]], o: int) -> BatchResult:
    """`out` with the recorded estimates of every step, as full vectors and matrices."""
    full = [al.to_full(xk, Pk, o) for xk, Pk in rec]
    return replace(out, x=np.stack([f[0] for f in full]), P=np.stack([f[1] for f in full]))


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
        # a final: a byte more where a fault flag is up (FLEET_ESTIMATE trims a zero one)
        self.final_bytes = estimate_bytes(sc.fusion.encoding, 2 * al.axis_ops(sc.model()).order)
        self.flag_byte = int(sc.fusion.encoding == "float64")
        self.lost = np.zeros((R, len(nbl)))
        self._k = 0
        self._link = np.empty(0, dtype=bool)
        self._linkf = np.empty(0)

    def finals_bytes(self, flagged: np.ndarray) -> np.ndarray:
        """Each follower's final's bytes, its fault flags up where `flagged`."""
        return np.where(flagged, self.final_bytes, self.final_bytes - self.flag_byte)

    def offer_rounds(self, fuser: BatchRule, rounds: int) -> None:
        """The step's round messages: offered by the rule inside its `fuse` (`gate`), or
        here, each `round_bytes(stage)`."""
        if fuser.gates_rounds:
            fuser.gate = self.gate
        else:
            for stage in range(rounds):
                self.gate(stage, fuser.round_bytes(stage))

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
