"""A radio between the followers: capacity, MTU, a queue, latency and bursty loss. Pure.

The scenario's `[radio]` (`RadioSpec`) sets it; the live hub and the Monte Carlo engine
use the same `RadioQueues`, with time an argument (model time, never a clock), so a
message is delivered, dropped or late alike in both.

Time: a step of dt holds S = rounds + 1 stages (the rounds, then the final). Stage s of
step k is offered at `offer_s` = t_k + s dt / S and must arrive by the end of its slot,
t_k + (s + 1) dt / S, or it is late: the receiver has fused that round without it (a
late final: the next step began without it). A late message still took its air time.

Capacity: each follower has one transmit queue, drained at its share of the air rate:
  - `channel = "link"`: every link has `capacity_bps` of its own. A follower sends each
    message to each neighbour; the copies go out on their own links at the same rate, so
    one queue per follower stands for all of its links.
  - `channel = "shared"`: the followers in range of each other share one channel of
    `capacity_bps` by time division (as SiK and RFD900 radios do: each node its slot), a
    message is broadcast once and every neighbour hears it. `share = "fleet"`: the whole
    fleet is in range of each other (a formation a few tens of metres across), each
    follower has capacity / N; `share = "neighbours"`: a follower shares the channel
    with its graph neighbours (spatial reuse beyond them), capacity / (degree + 1).
A message of B bytes is cut into ceil(B / mtu) air packets, each with `overhead_bytes`
(preamble, radio header, its CRC) on top; its air time is those bytes at the queue's
rate.

The queue: a message that finds more than `queue_bytes` waiting (counting itself) or a
wait above `queue_ms` is dropped on arrival ("queue"), and takes no air time.

Loss: a Gilbert-Elliott chain per directed link, one transition per stage: in the good
state a message is lost with `loss_good`, in the bad one with `loss_bad`; good -> bad with
`p_good_to_bad`, bad -> good with `p_bad_to_good`. Drawn with the run's seed in the world
(`gilbert_elliott`), so the live hub and the Monte Carlo engine lose the same messages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHANNELS = ("shared", "link")
SHARES = ("fleet", "neighbours")

OK, QUEUE, LATE = 0, 1, 2
"""What `RadioQueues.offer` decides per message."""

REASONS = {QUEUE: "queue", LATE: "late"}

TIME_EPS_S = 1e-9


@dataclass(frozen=True, slots=True)
class RadioSpec:
    """The scenario's `[radio]`."""

    capacity_bps: float = 250_000.0
    channel: str = "shared"
    share: str = "fleet"
    mtu_bytes: int = 252
    overhead_bytes: int = 0
    queue_bytes: int = 0  # 0: no bound on the bytes waiting
    queue_ms: float = 100.0  # 0: no bound on the wait (the scenario's default: a step)
    latency_ms: float = 0.0
    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 0.0

    @property
    def bursty(self) -> bool:
        """Any Gilbert-Elliott loss at all."""
        return self.loss_good > 0 or (self.loss_bad > 0 and self.p_good_to_bad > 0)

    def shares(self, degrees: np.ndarray) -> np.ndarray:
        """(N,) how many followers share each follower's channel (1: its own link)."""
        n = len(degrees)
        if self.channel == "link":
            return np.ones(n)
        if self.share == "fleet":
            return np.full(n, float(n))
        return np.asarray(degrees, dtype=np.float64) + 1.0

    def air_bytes(self, nbytes: np.ndarray | int) -> np.ndarray:
        """Bytes on the air for messages of `nbytes`: the packets' overheads on top."""
        b = np.asarray(nbytes, dtype=np.float64)
        packets = np.ceil(b / self.mtu_bytes)
        out: np.ndarray = b + packets * self.overhead_bytes
        return out


class RadioQueues:
    """Every follower's transmit queue (`RadioSpec`), over R runs at once: state (R, N)."""

    def __init__(self, spec: RadioSpec, degrees: np.ndarray, dt_s: float, rounds: int,
                 runs: int = 1):
        self.spec = spec
        self.dt_s = dt_s
        self.stages = rounds + 1
        self.rate = spec.capacity_bps / 8.0 / spec.shares(degrees)  # (N,) bytes/s
        n = len(degrees)
        self.busy_until = np.zeros((runs, n))  # when each queue is empty, s
        self.latency_s = spec.latency_ms / 1e3
        self.queue_s = spec.queue_ms / 1e3
        # counts over every run (messages offered, bytes offered, drops by reason)
        self.sent = np.zeros((runs, n), dtype=np.int64)
        self.bytes = np.zeros((runs, n))
        self.dropped = {QUEUE: np.zeros((runs, n), dtype=np.int64),
                        LATE: np.zeros((runs, n), dtype=np.int64)}

    def slot(self, step: int, stage_index: int) -> tuple[float, float]:
        """(offered at, due by) of stage `stage_index` (0..rounds; rounds: the final) of
        step `step` (0-based: at t = (step + 1) dt)."""
        slot = self.dt_s / self.stages
        t = (step + 1) * self.dt_s + stage_index * slot
        return t, t + slot

    def offer(self, step: int, stage_index: int, nbytes: np.ndarray | int,
              sending: np.ndarray | None = None, cols: slice | np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """The messages of one stage, one per follower (`nbytes` (R, N), or broadcast;
        `sending`: which followers send one, default all; `cols`: only these followers'
        queues). Returns (decision per message: OK, QUEUE or LATE; the arrival delay after
        the offer, s), each (R, N) (or (R, cols))."""
        t, due = self.slot(step, stage_index)
        sel = slice(None) if cols is None else cols
        busy = self.busy_until[:, sel]
        rate = self.rate[sel]
        b = np.broadcast_to(np.asarray(nbytes, dtype=np.float64), busy.shape)
        send = (np.ones(busy.shape, dtype=bool) if sending is None
                else np.broadcast_to(sending, busy.shape))
        air = self.spec.air_bytes(b) / rate
        wait = np.maximum(busy - t, 0.0)
        full = np.zeros(busy.shape, dtype=bool)
        if self.spec.queue_bytes > 0:
            full |= wait * rate + self.spec.air_bytes(b) > self.spec.queue_bytes
        if self.queue_s > 0:
            full |= wait > self.queue_s + TIME_EPS_S
        go = send & ~full
        done = t + wait + air
        self.busy_until[:, sel] = np.where(go, done, busy)
        delay = done + self.latency_s - t
        late = go & (t + delay > due + TIME_EPS_S)
        out = np.where(send & full, QUEUE, np.where(late, LATE, OK))
        self.sent[:, sel] += send
        self.bytes[:, sel] += np.where(send, b, 0.0)
        self.dropped[QUEUE][:, sel] += send & full
        self.dropped[LATE][:, sel] += late
        return out, delay


def gilbert_elliott(spec: RadioSpec, rng: np.random.Generator, transmissions: int,
                    links: tuple[int, ...]) -> np.ndarray:
    """(transmissions, *links) lost flags: one Gilbert-Elliott chain per link, every link
    starting in the good state, one transition after each transmission."""
    u = rng.random((transmissions, 2, *links))
    bad = np.zeros(links, dtype=bool)
    out = np.empty((transmissions, *links), dtype=bool)
    for n in range(transmissions):
        out[n] = u[n, 0] < np.where(bad, spec.loss_bad, spec.loss_good)
        bad = np.where(bad, u[n, 1] >= spec.p_bad_to_good, u[n, 1] < spec.p_good_to_bad)
    return out


class RadioLink:
    """The radio as the live hub asks it, one message at a time (the same `RadioQueues`
    as the Monte Carlo engine's, one run): what becomes of a sender's message, and the
    bytes each follower and each link carried."""

    def __init__(self, spec: RadioSpec, degrees: np.ndarray, dt_s: float, rounds: int):
        self.queues = RadioQueues(spec, degrees, dt_s, rounds, runs=1)
        self.rounds = rounds
        self.link_bytes: dict[tuple[int, int], int] = {}  # (src, dst): bytes sent on it

    def offer(self, src: int, step: int, stage: int, nbytes: int) -> str | None:
        """Follower `src`'s message of `stage` (FINAL_STAGE for the final) of step `step`:
        None if its radio delivers it in time, else why not ("queue", "late")."""
        if step < 0:
            return None
        index = self.rounds if stage >= self.rounds else stage  # the final: the last slot
        decided, _ = self.queues.offer(step, index, nbytes, cols=np.array([src - 1]))
        return REASONS.get(int(decided[0, 0]))

    def carried(self, src: int, dst: int, nbytes: int) -> None:
        """A message of `src` went on the air to `dst` (received or not)."""
        key = (src, dst)
        self.link_bytes[key] = self.link_bytes.get(key, 0) + nbytes

    def stats(self, duration_s: float) -> dict[str, object]:
        """What sim-stats.json says of the radio (bytes/s over `duration_s`)."""
        q = self.queues
        span = max(duration_s, 1e-9)
        per = {str(i + 1): float(q.bytes[0, i]) / span for i in range(q.bytes.shape[1])}
        links = {f"{s}-{d}": b / span for (s, d), b in sorted(self.link_bytes.items())}
        return {"messages": int(q.sent.sum()), "bytes": int(q.bytes.sum()),
                "bytes_per_s_per_follower": per, "bytes_per_s_per_link": links,
                "queue_drops": int(q.dropped[QUEUE].sum()),
                "late": int(q.dropped[LATE].sum())}
