"""Which neighbour messages may reach fusion: physical plausibility, and the flag. Sans-IO.

A signature says who sent a message, not that its numbers are true: a neighbour with
a bug, or anyone in an unsigned fleet, can send a state of 1e30, a negative variance
or a time a million seconds ahead. One such message fused poisons every follower, and
one final estimate from the far future would keep the CN detector hearing its sender
for ever. `NeighbourAdmission` refuses such a message before the follower takes it
(`reason`, against the rows of `core.limits`), and flags the neighbour whose messages
it refused, as a faulty sensor is flagged: a SENSOR verdict whose subject (and peer) is
that neighbour, raised at the follower's next step and cleared once its messages have
been plausible for `CLEAR_AFTER_S`. The neighbour's plausible messages are still fused:
a forger who speaks in a neighbour's name does not silence it.

Numbers that can be may still be false: an estimate forged a few metres off with a small
covariance passes every physical limit. With the FDI's `neighbour_gate_alpha` set, the
follower also asks whether a neighbour's estimate can be the same target as its own
(`inconsistent`): the position difference against the sum of the two covariances (an
upper bound of the difference's covariance whatever the two estimates share), tested at
chi-square level 1 - alpha. The follower asks only while its own estimate is trusted:
its sensor not isolated, its track not lost. Its doubts are put to a vote (`outvoted`):
when it disagrees with more of the neighbours it heard in a round than agree with it,
the suspect is its own estimate (a bias not yet isolated) and it refuses no one for the
rest of the step, its neighbours' finals included; otherwise the messages it doubts are
refused and their senders flagged as above. On a tie (`tied`: as many doubted as agree)
they are refused from fusion only: the sensor test still reads them, so a bias of the
follower's own is not hidden from the test that would isolate it. A doubted message
does not complete a round (a forger in every neighbour's name would outvote the follower
before their own came).

A sensor's own observations are held to one rule (`OneObservationPerInstant`, which the
companion applies): one instant, one observation. An instant with two different ones
from one source is contested: the copy consistent with the follower's prediction is kept
when it alone is and every other is far from it (`settle`, `innovation2`); otherwise the
instant is refused whole.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping
from typing import Literal, Protocol

import numpy as np

from fleettrack.core.fdi import TIME_EPS_S
from fleettrack.core.kalman import predict_state
from fleettrack.core.limits import (
    ahead_max_s,
    implausible_observations,
    implausible_state,
    implausible_sums,
)
from fleettrack.core.models import MotionModel, position_H
from fleettrack.core.types import (
    Contribution,
    Estimate,
    FaultKind,
    FloatArray,
    Verdict,
    VerdictState,
    upper_triangle,
)
from fleettrack.rules.lagsum.core import LagSumMessage
from fleettrack.rules.relay.core import RelayMessage


class RoundLike(Protocol):
    """The round in progress, as the gate's vote sees it: its step time and stage."""

    @property
    def t_s(self) -> float: ...

    @property
    def stage(self) -> int: ...


CLEAR_AFTER_S = 2.0
"""A flagged neighbour is cleared after this long without an implausible message."""

Message = Estimate | Contribution | RelayMessage | LagSumMessage


def untimely(msg: Message, t_step_s: float, dt_s: float) -> str | None:
    """Why `msg`'s time cannot be a neighbour's at a follower whose step is `t_step_s`:
    before the run, or further ahead than `limits.ahead_max_s`; else None."""
    if msg.t_s < 0.0:
        return f"time {msg.t_s:g} s before the run"
    if msg.t_s > t_step_s + ahead_max_s(dt_s):
        return f"time {msg.t_s:g} s ahead of the step at {t_step_s:g} s"
    return None


def implausible(msg: Message) -> str | None:
    """Why `msg`'s numbers cannot be a real neighbour's (its state or covariance beyond
    `core.limits`, a covariance not positive definite), or None."""
    if isinstance(msg, RelayMessage):
        return implausible_observations([v for _, v in msg.obs])
    if isinstance(msg, LagSumMessage):
        return implausible_sums(msg.numbers())
    if isinstance(msg, Contribution):
        n = msg.dim
        return implausible_state(msg.values[:n], msg.values[n:], True)
    n = msg.x.shape[0]
    return implausible_state(msg.x.tolist(), msg.P[upper_triangle(n)].tolist(),
                             msg.information)


def claimed_state(msg: Message) -> tuple[FloatArray, FloatArray] | None:
    """The state and covariance a neighbour's message claims, in covariance form; None for
    a relay or lagsum message (it carries observations, not an estimate) or a singular
    information."""
    if isinstance(msg, RelayMessage | LagSumMessage):
        return None
    if not msg.information:
        return msg.x, msg.P
    try:  # in information form `P` holds Y, `x` holds Y x
        P: FloatArray = np.linalg.inv(msg.P).astype(np.float64)
    except np.linalg.LinAlgError:
        return None
    x: FloatArray = P @ msg.x
    return x, P


def inconsistent(msg: Message, own_t_s: float, own_x: FloatArray, own_P: FloatArray,
                 model: MotionModel, threshold: float) -> str | None:
    """Why `msg`'s estimate cannot be of the target the own estimate (at `own_t_s`) tracks:
    the position difference's chi-square statistic over `threshold`; else None. The older
    of the two estimates is predicted to the other's time first, however far apart they
    are: every estimate the time check lets in is tested (one stamped steps ahead, left
    untested, would become the neighbour's last final, which no real one replaces)."""
    claimed = claimed_state(msg)
    if claimed is None:
        return None
    tau = msg.t_s - own_t_s
    x_j, P_j = claimed
    if tau > 0.0:
        own_x, own_P = predict_state(model, own_x, own_P, tau)
    elif tau < 0.0:
        x_j, P_j = predict_state(model, x_j, P_j, -tau)
    H = position_H(model.order)
    d = H @ (x_j - own_x)
    S = H @ (own_P + P_j) @ H.T
    try:
        stat = float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        return "a covariance with no inverse"
    if stat > threshold:
        return f"an estimate {float(np.hypot(d[0], d[1])):.1f} m from ours (chi2 {stat:.0f})"
    return None


def tied(against: int, agree: int) -> bool:
    """Whether a round's vote (`outvoted`) is a tie: as many neighbours doubted as agree,
    at least one of each. The follower cannot tell whose estimate is wrong: it refuses the
    doubted messages' contribution to its estimate, but its sensor test still reads them
    (a first-round message's observation), so a bias of its own not yet isolated is not
    hidden from the test that would isolate it. (A final stays refused: the forger's
    finals, aimed at the next step, would otherwise become the neighbour's last.)"""
    return against > 0 and against == agree


def outvoted(against: int, agree: int) -> bool:
    """Whether a follower whose estimate is inconsistent with `against` of the neighbours
    heard in a round, and consistent with `agree`, is the suspect itself: it disagrees
    with more of them than agree with it. Then it refuses no one for the rest of the step
    (the neighbours it doubts are more likely right than its own, biased, estimate); else
    it refuses those it doubts. On a ring, one neighbour doubted while the other agrees is
    refused; both doubted, neither is."""
    return against > agree


class NeighbourAdmission:
    """One follower's gate for its neighbours' messages, and the flags it raised."""

    def __init__(self, reporter: int, neighbours: Iterable[int], dt_s: float) -> None:
        self.reporter = reporter
        self.dt_s = dt_s
        self.rejected: dict[int, int] = dict.fromkeys(neighbours, 0)
        self.flagged: set[int] = set()
        self._last_rejected_s: dict[int, float] = {}
        self._new: dict[int, str] = {}  # rejected since the last step: neighbour -> reason
        self.last_reason: str | None = None
        # the consistency gate's doubts on this step's rounds: stage -> sender -> (message,
        # why), and whether a vote of the step went against the follower (`outvoted`)
        self._doubted: dict[int, dict[int, tuple[Message, str]]] = {}
        self._doubt_t_s = -1.0
        self.outvoted = False
        self._voted_t_s = -1.0  # the step of the last vote (`judge`)
        self.tied = False  # the last round's vote was a tie (`tied`), the follower not outvoted

    def admit(self, msg: Message, t_step_s: float, started: bool = True) -> bool:
        """True if `msg` may be fused; else it is counted against its sender. Before the
        follower's first step (`started` False) its step time says nothing yet (a follower
        that joins a run late hears its neighbours ahead of it): a message from ahead is
        refused but not held against its sender."""
        reason = untimely(msg, t_step_s, self.dt_s)
        if reason is not None and not started:
            return False
        if reason is None:
            reason = implausible(msg)
        if reason is None:
            return True
        self.refuse(msg.uav, t_step_s, reason)
        return False

    def doubt(self, msg: Message, reason: str, rnd: RoundLike | None) -> bool:
        """Hold `msg`, which the consistency gate doubts (`reason`), for its round's vote
        (`judge`): True if it is a message of the round `rnd` in progress, or of a later
        stage of it; a final, or a message of another step, is judged on its own."""
        if rnd is None or (isinstance(msg, Estimate) and msg.is_final) or (
                abs(msg.t_s - rnd.t_s) > TIME_EPS_S or msg.stage < rnd.stage):
            return False
        if rnd.t_s != self._doubt_t_s:  # a new step: its rounds vote afresh
            self._doubted.clear()
            self._doubt_t_s = rnd.t_s
        self._doubted.setdefault(msg.stage, {})[msg.uav] = (msg, reason)
        return True

    def judge(self, rnd: RoundLike, got: Mapping[int, Message],
              in_force: Collection[int]) -> tuple[list[Message], list[Message], int]:
        """The vote of the round `rnd` on its doubted messages, against those it took
        (`got`): the messages let through (the follower outvoted, `outvoted`, now or
        earlier in the step), those refused but still the sensor test's evidence (this
        round's vote a tie, `tied`) and how many were refused (each counted against its
        sender)."""
        stage = rnd.stage
        doubted = self._doubted.pop(stage, {}) if rnd.t_s == self._doubt_t_s else {}
        against = sum(1 for j in doubted if j in in_force and j not in got)
        agree = sum(1 for j in got if j in in_force)
        self.outvoted = outvoted(against, agree) or (self.outvoted and stage > 0)
        self._voted_t_s = rnd.t_s
        self.tied = not self.outvoted and tied(against, agree)
        if self.outvoted:
            return [m for m, _ in doubted.values()], [], 0
        for j, (_, reason) in doubted.items():
            self.refuse(j, self._doubt_t_s, reason)
        kept = [m for m, _ in doubted.values()] if self.tied else []
        return [], kept, len(doubted)

    def excused(self, msg: Message) -> bool:
        """Whether a message the gate doubts, judged on its own (`doubt` False), is let
        through: the follower was outvoted in a round of its step (`judge`) and `msg` is of
        that step or before (its neighbours' finals of it come after the step ended). One
        stamped after that step is no part of what the vote was about: it is refused."""
        return self.outvoted and msg.t_s <= self._voted_t_s + TIME_EPS_S

    def refuse(self, j: int, t_step_s: float, reason: str) -> None:
        """Count a refused message against its sender `j`, who is flagged at the next step."""
        self.rejected[j] = self.rejected.get(j, 0) + 1
        self._last_rejected_s[j] = t_step_s
        self._new.setdefault(j, reason)
        self.last_reason = reason

    def verdicts(self, t_s: float) -> list[Verdict]:
        """At a step's begin: DETECTED for each neighbour newly caught sending what cannot
        be, CLEARED for each flagged one quiet for `CLEAR_AFTER_S`."""
        out: list[Verdict] = []
        for j in sorted(self._new):
            if j not in self.flagged:
                self.flagged.add(j)
                out.append(Verdict(t_s, self.reporter, FaultKind.SENSOR,
                                   VerdictState.DETECTED, j, j, float(self.rejected[j])))
        self._new.clear()
        for j in sorted(self.flagged):
            if t_s - self._last_rejected_s[j] >= CLEAR_AFTER_S:
                self.flagged.discard(j)
                out.append(Verdict(t_s, self.reporter, FaultKind.SENSOR,
                                   VerdictState.CLEARED, j, j))
        return out


CONTEST_KEEP_ALPHA = 0.01
"""A contested instant's copy is kept only if its innovation against the follower's
prediction is within the chi-square 1 - CONTEST_KEEP_ALPHA quantile (2 degrees of
freedom: the real copy fails it once in 100 contests)..."""

CONTEST_REFUTE_ALPHA = 1e-6
"""... and every other copy's is beyond the 1 - CONTEST_REFUTE_ALPHA quantile. Between the
two the prediction cannot tell the copies apart: a forgery a few sigma off would be kept
whenever the estimate had drifted a little towards it, and each forgery kept drifts it
further (a forger who also sends estimates then carries the fleet off)."""


def chi2_2dof(alpha: float) -> float:
    """The chi-square 1 - alpha quantile for 2 degrees of freedom: -2 ln alpha."""
    return -2.0 * float(np.log(alpha))

Copy = tuple[tuple[float, float], tuple[float, float]]
"""An observation's (position, variance per axis)."""

Settlement = Literal["kept", "none", "several"]
"""How a contest was settled: one copy consistent with the prediction and kept, or none or
several (the instant refused whole)."""


def innovation2(model: MotionModel, x: FloatArray, P: FloatArray, t_x_s: float,
                t_s: float, copy: Copy) -> float:
    """The chi-square statistic of the observation `copy` of instant `t_s` against the
    position the estimate (x, P) at `t_x_s` predicts (the predicted position's covariance
    plus the observation's variance); inf if that has no inverse."""
    if t_s > t_x_s:
        x, P = predict_state(model, x, P, t_s - t_x_s)
    (z0, z1), (v0, v1) = copy
    H = position_H(model.order)
    d = np.array([z0, z1]) - H @ x
    S = H @ P @ H.T + np.diag([v0, v1])
    try:
        return float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        return float("inf")


class OneObservationPerInstant:
    """A sensor says one thing about one instant: two different observations stamped with
    the same time cannot both be true, and the one that came first need not be the real
    one (a forger on the sensor's ids, in an unsigned fleet, sends many per step). Such an
    instant is contested: no copy of it is used as it comes (`take` is False), and at the
    step the follower settles it (`settle`) against its prediction: a copy is kept when it
    alone is consistent with it and every other is far from it (`CONTEST_KEEP_ALPHA`,
    `CONTEST_REFUTE_ALPHA`); otherwise the instant is refused whole and the follower goes
    without (its LOC detector flags a sensor that keeps being contested). A repeat of the
    same observation is no conflict. Instants are kept per `source` (the sensor, a
    target's own position stream) and by the wire's millisecond, at most `MAX_COPIES`
    distinct copies each (an instant with more is refused whole: the real copy may be
    among those not kept); `forget` drops those long past."""

    MAX_COPIES = 8

    def __init__(self) -> None:
        self._seen: dict[tuple[str, int], Copy] = {}
        self._contested: dict[tuple[str, int], list[Copy]] = {}
        self._settled: dict[tuple[str, int], Copy | None] = {}

    @staticmethod
    def _key(t_s: float, source: str) -> tuple[str, int]:
        return source, round(t_s * 1000.0)

    def take(self, t_s: float, z_m: tuple[float, float], var_m2: tuple[float, float],
             source: str = "sensor") -> bool:
        """True if this observation may be used: the first of its instant, or a repeat."""
        key = self._key(t_s, source)
        copy = (z_m, var_m2)
        copies = self._contested.get(key)
        if copies is not None:
            if key not in self._settled and copy not in copies:
                copies.append(copy)
                del copies[self.MAX_COPIES + 1:]  # one more than kept: too many
            return False
        seen = self._seen.get(key)
        if seen is None:
            self._seen[key] = copy
            return True
        if seen == copy:
            return True
        self._contested[key] = [seen, copy]
        return False

    def settle(self, t_s: float, statistic: Callable[[Copy], float],
               source: str = "sensor") -> tuple[Copy | None, Settlement]:
        """Settle the contested instant `t_s` of `source` (`unsettled`) by each copy's
        `statistic` against the follower's prediction (`innovation2`): the copy to use, if
        one is within the keep quantile and every other beyond the refute quantile, else
        None (the instant refused); and which case it was ("none": no copy within the keep
        quantile; "several": another within the refute one). Once settled, an instant stays
        so: a copy that comes later is refused (`take`)."""
        key = self._key(t_s, source)
        copies = self._contested.get(key, [])
        if len(copies) > self.MAX_COPIES:
            self._settled[key] = None
            return None, "several"
        stats = [(statistic(c), c) for c in copies]
        fit = [c for s, c in stats if s <= chi2_2dof(CONTEST_KEEP_ALPHA)]
        near = [c for s, c in stats if s <= chi2_2dof(CONTEST_REFUTE_ALPHA)]
        case: Settlement = ("kept" if len(fit) == 1 and len(near) == 1
                            else "none" if not fit else "several")
        chosen = fit[0] if case == "kept" else None
        self._settled[key] = chosen
        return chosen, case

    def unsettled(self, t_s: float) -> list[tuple[str, float]]:
        """The contested instants up to `t_s` not yet settled: (source, time), by time."""
        edge = round(t_s * 1000.0)
        return sorted(((src, ms / 1000.0) for src, ms in self._contested
                       if ms <= edge and (src, ms) not in self._settled), key=lambda s: s[1])

    def contested(self, t_s: float, source: str = "sensor") -> bool:
        """Whether the instant `t_s` of `source` has had two different observations."""
        return self._key(t_s, source) in self._contested

    def forget(self, before_s: float) -> None:
        """Drop the instants before `before_s` (their steps are over)."""
        edge = round(before_s * 1000.0)
        self._seen = {k: v for k, v in self._seen.items() if k[1] >= edge}
        self._contested = {k: v for k, v in self._contested.items() if k[1] >= edge}
        self._settled = {k: v for k, v in self._settled.items() if k[1] >= edge}
