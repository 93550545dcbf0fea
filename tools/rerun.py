"""`fleettrack rerun RUN.tlog`: feed a recorded run back through fresh cores and diff.

The run's tlog holds every observation delivered to each follower, every
FLEET_ESTIMATE (or relay or lagsum message, FLEET_RELAY or FLEET_LAGSUM parts) each
follower sent (all fusion stages) and, for each, the
destinations the link emulator dropped it for. A fresh `Follower` per UAV,
configured from the recorded scenario, is driven exactly as the live companion
drove its core: on each autopilot tick `begin_step` with that tick's
observation, then per fusion stage the neighbours' messages that were delivered
to it and `advance`, then the neighbours' finals. Each message the new core
produces is compared with the one the live core sent.

A live round may have been cut short: the companion's grace timer (a fraction
of a tick period of wall-clock time) or the next tick advances without a
neighbour message that was delivered a little later and then arrived stale. The
tlog does not say which rounds were cut, but the next message the live core
sent does: when the new core's output differs from it, the rerun tries the same
round without each late-arriving candidate and keeps the variant that
reproduces the recorded message exactly. Such rounds are counted ("rounds cut
live"), to compare with the companions' own `rounds_timed_out`/`rounds_cut`
counters. A round that no variant reproduces is a real difference and is
reported as one, with its first step.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleettrack.evaluation.runlog import RunLogError, run_header, scenario_from_header
from fleettrack.rules.lagsum.core import LagSumMessage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", metavar="RUN.tlog", help="the run's tlog (or its run directory)")
    parser.add_argument("--json", metavar="PATH", help="write the per-follower figures as JSON")
    parser.add_argument("--tolerance", type=float, default=1e-9,
                        help="largest |new - recorded| counted as identical (default 1e-9)")
    parser.add_argument("--scenario", metavar="FILE",
                        help="configure the cores from this scenario instead of the recorded one")
    parser.add_argument("--strict", action="store_true",
                        help="use every delivered message; do not reconstruct cut rounds")


# -- what the tlog says -------------------------------------------------------------


class RerunError(ValueError):
    """The tlog is not a fleettrack run, or lacks what a rerun needs."""


@dataclass
class Recording:
    """The inputs and outputs of every follower's core, keyed by integer microseconds."""

    info: dict
    scenario: Any
    ticks: dict[int, list[int]]  # uav -> tick times (ms), ascending
    observations: dict[tuple[int, int], Any]  # (uav, t_ms) -> FOLLOW_TARGET message
    estimates: dict[tuple[int, int, int], Any]  # (uav, t_us, stage) -> Estimate
    dropped: set[tuple[int, int, int, int]]  # (src, dst, t_us, stage)


def read_recording(path: str | Path, scenario: Any = None) -> Recording:
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import framing, ids, round_wire
    from fleettrack.tlog.reader import iter_tlog

    chunks: dict[int, bytes] = {}
    ticks: dict[int, list[int]] = {}
    observations: dict[tuple[int, int], Any] = {}
    estimates: dict[tuple[int, int, int], Any] = {}
    dropped: set[tuple[int, int, int, int]] = set()
    # FLEET_RELAY and FLEET_LAGSUM messages, whole (read once the scenario is)
    relays: list[tuple[Callable[[Any, int, float], Any], list[Any]]] = []
    parts: dict[int, tuple[Any, Callable[[Any, int, float], Any]]] = {
        w.msgid: (mc.RelayAssembler(prefix=w.rule), w.from_parts) for w in round_wire.forms()}
    for rec in iter_tlog(path, dialect=framing.DIALECT_MODULE):
        m = rec.msg
        if m is None:
            continue
        mid, src, comp = rec.msgid, rec.sysid, rec.compid
        if mid == framing.MSG_FLEET_ESTIMATE:
            if comp == ids.COMPANION_COMPONENT and m.uav_id == src:
                try:
                    est = mc.estimate_from_msg(m)
                except ValueError:
                    continue
                estimates[(src, int(m.time_usec), int(m.stage))] = est
        elif mid in parts:
            if comp == ids.COMPANION_COMPONENT and m.uav_id == src:
                assembler, of_parts = parts[mid]
                whole = assembler.add(src, m.time_usec, m.stage, m.part, m.parts, m)
                if whole is not None:
                    relays.append((of_parts, whole))
        elif mid == framing.MSG_FLEET_DROP:
            dropped.add((int(m.src), int(m.dst), int(m.time_usec), int(getattr(m, "stage", 0))))
        elif mid == framing.MSG_LOCAL_POSITION_NED:
            if comp == ids.AUTOPILOT_COMPONENT and 1 <= src <= ids.MAX_UAV:
                ticks.setdefault(src, []).append(int(m.time_boot_ms))
        elif mid == framing.MSG_FOLLOW_TARGET:
            if comp == ids.SENSOR_COMPONENT and 1 <= src <= ids.MAX_UAV:
                observations[(src, int(m.timestamp))] = m
        elif (mid == framing.MSG_STATUSTEXT and src == ids.GROUND_SYSTEM
              and getattr(m, "id", 0) == ids.RUN_INFO_STATUSTEXT_ID):
            text = m.text if isinstance(m.text, bytes) else str(m.text).encode()
            chunks[m.chunk_seq] = text.rstrip(b"\0")
    if not chunks:
        raise RerunError(f"{path}: no fleettrack run header (STATUSTEXT id "
                         f"{ids.RUN_INFO_STATUSTEXT_ID}): not a fleettrack run tlog")
    try:
        info = run_header(chunks)
        if scenario is None:
            scenario = scenario_from_header(info)
    except RunLogError as exc:
        raise RerunError(f"{path}: {exc}") from None
    for whole_of, whole in relays:
        try:
            relay = whole_of(whole, scenario.n_uavs, scenario.dt_s)
        except ValueError:
            continue
        estimates[(relay.uav, whole[0].time_usec, relay.stage)] = relay
    if not estimates:
        raise RerunError(f"{path}: the run recorded no FLEET_ESTIMATE: nothing to compare")
    for t in ticks.values():
        t.sort()
    return Recording(info, scenario, ticks, observations, estimates, dropped)


# -- the rerun ----------------------------------------------------------------------


@dataclass
class FollowerDiff:
    uav: int
    steps: int = 0
    finals_compared: int = 0
    finals_missing: int = 0  # steps the live core published nothing for (recorded)
    messages_compared: int = 0
    max_abs_x: float = 0.0
    max_abs_P: float = 0.0
    max_abs_stage: float = 0.0  # over the intermediate (consensus) messages
    first_diff_step: int | None = None
    first_diff_t_s: float | None = None
    steps_differing: int = 0
    rounds_cut_live: int = 0
    rounds_unverified: int = 0
    live_rounds_timed_out: int | None = None
    live_rounds_cut: int | None = None
    verdict: str = ""
    why: str = ""


@dataclass
class RerunResult:
    path: str
    tolerance: float
    steps: int
    followers: list[FollowerDiff] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def identical(self) -> bool:
        return all(f.verdict.startswith("identical") for f in self.followers)

    def as_dict(self) -> dict:
        return {"tlog": self.path, "tolerance": self.tolerance, "steps": self.steps,
                "identical": self.identical, "seconds": self.seconds,
                "followers": [asdict(f) for f in self.followers]}


def _max_diff(a: Any, b: Any) -> tuple[float, float]:
    """Largest differences of x and P; a consensus message recorded in the other form
    (a tlog of an older release sent covariances) is compared after conversion. A relay
    message: its observations' largest difference once `a` is rounded as the wire
    rounds it (`codec.relay_payloads`), infinite if they are not the same observations. A
    lagsum message: its sums' largest difference once `a` is rounded to float32 as the
    wire has them, infinite if its window or run lengths differ."""
    if isinstance(a, LagSumMessage):
        return _lagsum_diff(a, b)
    if not hasattr(a, "x"):
        return _relay_diff(a, b)
    if a.x.shape != b.x.shape:
        return math.inf, math.inf
    bx, bP = b.x, b.P
    if getattr(a, "information", False) != getattr(b, "information", False):
        from fleettrack.core import fusion

        convert = fusion.to_information if a.information else fusion.from_information
        try:
            bx, bP = convert(bx, bP)
        except np.linalg.LinAlgError:
            return math.inf, math.inf
    return float(np.max(np.abs(a.x - bx))), float(np.max(np.abs(a.P - bP)))


def _relay_diff(a: Any, b: Any) -> tuple[float, float]:
    if hasattr(b, "x") or [key for key, _ in a.obs] != [key for key, _ in b.obs]:
        return math.inf, math.inf
    if not a.obs:
        return 0.0, 0.0
    wire = np.array([v for _, v in a.obs], dtype=np.float32).astype(np.float64)
    return float(np.max(np.abs(wire - np.array([v for _, v in b.obs])))), 0.0


def _lagsum_diff(a: LagSumMessage, b: Any) -> tuple[float, float]:
    if (not isinstance(b, LagSumMessage) or a.first != b.first
            or [(r[0], left[0]) for r, left in a.runs] != [(r[0], left[0]) for r, left in b.runs]):
        return math.inf, math.inf
    if not a.own:
        return 0.0, 0.0
    wire = np.array(a.numbers(), dtype=np.float32).astype(np.float64)
    return float(np.max(np.abs(wire - np.array(b.numbers())))), 0.0


def _variants(senders: tuple[int, ...]) -> list[tuple[int, ...]]:
    """Proper subsets of the delivered senders, largest first: who the live round may have used."""
    return [c for r in range(len(senders) - 1, -1, -1) for c in itertools.combinations(senders, r)]


def rerun_follower(rec: Recording, uav: int, tolerance: float, strict: bool = False
                   ) -> FollowerDiff:
    from fleettrack.core.follower import Follower
    from fleettrack.core.types import FINAL_STAGE
    from fleettrack.mavlink import codec as mc

    sc = rec.scenario
    home = sc.home
    x0, P0 = sc.prior()
    f = Follower(sc.follower_config(uav), x0, P0, 0.0)
    neighbours = sc.graph.neighbours(uav)
    d = FollowerDiff(uav)
    mine = sorted({t_us for (u, t_us, _s) in rec.estimates if u == uav})
    if not mine:
        d.verdict, d.why = "differs", "the live core published nothing"
        return d
    first_ms = mine[0] // 1000
    ticks = [t for t in rec.ticks.get(uav, []) if t >= first_ms]

    def recorded(t_us: int, stage: int) -> Any:
        return rec.estimates.get((uav, t_us, stage))

    def delivered(t_us: int, stage: int) -> list[Any]:
        out = []
        for j in neighbours:
            e = rec.estimates.get((j, t_us, stage))
            if e is not None and (j, uav, t_us, stage) not in rec.dropped:
                out.append(e)
        return out

    def note_diff(k: int, t_s: float) -> None:
        if d.first_diff_step is None:
            d.first_diff_step, d.first_diff_t_s = k, t_s

    for t_ms in ticks:
        t_s = t_ms / 1000.0
        if f.counters.steps > 0 and t_s <= f.t_s:
            continue
        t_us = t_ms * 1000
        k = round(t_s / sc.dt_s) - 1
        msg = rec.observations.get((uav, t_ms))
        obs = None
        if msg is not None:
            try:
                obs = mc.observation_from_follow_target(msg, home)
            except ValueError:
                obs = None
        start = f.begin_step(t_s, obs)
        d.steps += 1
        step_bad = False
        out = start.message
        ref = recorded(t_us, out.stage)
        if ref is not None and out.stage != FINAL_STAGE:
            dx, dP = _max_diff(out, ref)
            d.messages_compared += 1
            d.max_abs_stage = max(d.max_abs_stage, dx, dP)
            step_bad |= max(dx, dP) > tolerance
        while f.in_step:
            stage = f.stage
            got = delivered(t_us, stage)
            for e in got:
                f.receive(e)
            ckpt = f.checkpoint()
            out = f.advance()
            ref = recorded(t_us, out.stage)
            if ref is None:
                d.rounds_unverified += 1
                continue
            dx, dP = _max_diff(out, ref)
            if max(dx, dP) > tolerance and got and not strict:
                cut = _cut_live(f, ckpt, tuple(e.uav for e in got), ref, tolerance)
                if cut is not None:
                    out, dx, dP = cut
                    d.rounds_cut_live += 1
                else:  # no variant reproduces it: keep the one with every delivered message
                    f.restore(ckpt, tuple(e.uav for e in got))
                    out = f.advance()
            if out.stage != FINAL_STAGE:
                d.messages_compared += 1
                d.max_abs_stage = max(d.max_abs_stage, dx, dP)
                step_bad |= max(dx, dP) > tolerance
        final = f.final
        ref = recorded(t_us, FINAL_STAGE)
        if ref is None:
            d.finals_missing += 1
        elif final is not None:
            dx, dP = _max_diff(final, ref)
            d.finals_compared += 1
            d.max_abs_x = max(d.max_abs_x, dx)
            d.max_abs_P = max(d.max_abs_P, dP)
            step_bad |= max(dx, dP) > tolerance
        if step_bad:
            d.steps_differing += 1
            note_diff(k, t_s)
        for e in delivered(t_us, FINAL_STAGE):
            f.receive(e)
    _settle(d, tolerance)
    return d


def _cut_live(f: Any, ckpt: Any, senders: tuple[int, ...], ref: Any, tolerance: float
              ) -> tuple[Any, float, float] | None:
    """The round redone from `ckpt` with each choice of the delivered messages (as if some
    arrived after the round closed) until one reproduces `ref`: (its message, its largest
    differences in x and P), or None when none does (`f` is then left at the last one)."""
    for keep in _variants(senders):
        f.restore(ckpt, keep)
        trial = f.advance()
        tx, tP = _max_diff(trial, ref)
        if max(tx, tP) <= tolerance:
            return trial, tx, tP
    return None


def _settle(d: FollowerDiff, tolerance: float) -> None:
    """`d`'s verdict and why, from its counts."""
    if d.finals_compared == 0:
        d.verdict, d.why = "differs", "no recorded final estimate to compare"
    elif d.steps_differing:
        d.verdict = "differs"
        d.why = (f"{d.steps_differing} step(s) differ from step {d.first_diff_step} "
                 f"(t = {d.first_diff_t_s:g} s): no choice of the delivered neighbour "
                 "messages reproduces the recorded estimates")
    else:
        d.verdict = f"identical to {tolerance:g}"
        if d.rounds_cut_live:
            d.why = (f"{d.rounds_cut_live} round(s) reproduced as cut live (a delivered "
                     "neighbour message arrived after the round closed)")


def _live_counters(tlog: Path, diff: FollowerDiff) -> None:
    stats = tlog.parent / f"uav{diff.uav}-stats.json"
    try:
        counters = json.loads(stats.read_text()).get("counters", {})
    except (OSError, ValueError):
        return
    diff.live_rounds_timed_out = int(counters.get("rounds_timed_out", 0))
    diff.live_rounds_cut = int(counters.get("rounds_cut", 0))


def rerun(path: str | Path, scenario: Any = None, tolerance: float = 1e-9,
          strict: bool = False, uavs: tuple[int, ...] | None = None,
          recording: Recording | None = None) -> RerunResult:
    """Rerun the followers (`uavs`, default all) of a recorded run; per follower, how far the
    new core is off. Pass `recording` (from `read_recording`) to skip reading the tlog."""
    import time

    started = time.perf_counter()
    p = Path(path)
    rec = recording if recording is not None else read_recording(p, scenario)
    if recording is not None and scenario is not None:
        rec = dataclasses.replace(rec, scenario=scenario)
    result = RerunResult(str(p), tolerance, max((len(t) for t in rec.ticks.values()), default=0))
    for uav in uavs or range(1, rec.scenario.n_uavs + 1):
        diff = rerun_follower(rec, uav, tolerance, strict)
        _live_counters(p, diff)
        result.followers.append(diff)
    result.seconds = time.perf_counter() - started
    return result


# -- the command --------------------------------------------------------------------


def _g(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def print_result(result: RerunResult) -> None:
    from rich.table import Table

    from . import console

    table = Table(title=f"rerun of {result.path}: {result.steps} steps, tolerance "
                  f"{result.tolerance:g}")
    for col in ("UAV", "finals", "max|dx|", "max|dP|", "max|dmsg|", "1st diff", "cut",
                "verdict"):
        table.add_column(col, justify="right")
    for f in result.followers:
        live = ("" if f.live_rounds_timed_out is None
                else f" ({f.live_rounds_timed_out}+{f.live_rounds_cut})")
        table.add_row(str(f.uav), str(f.finals_compared), _g(f.max_abs_x), _g(f.max_abs_P),
                      _g(f.max_abs_stage),
                      "-" if f.first_diff_step is None else str(f.first_diff_step),
                      f"{f.rounds_cut_live}{live}",
                      "identical" if f.verdict.startswith("identical") else f.verdict,
                      style=None if f.verdict.startswith("identical") else "bold red")
    table.caption = ("dx, dP: final estimates; dmsg: consensus messages; 1st diff: first step "
                     "off; cut: rounds the live core closed before a delivered neighbour "
                     "message arrived (the companion's rounds_timed_out+rounds_cut)")
    console.out.print(table)
    for f in result.followers:
        if f.verdict == "differs":
            console.warn(f"UAV-{f.uav}: {f.why}")
    console.note(f"rerun took {result.seconds:.2f} s")


def run(args: argparse.Namespace) -> int:
    from fleettrack.scenario import ScenarioError, load_scenario

    from . import console

    p = Path(args.tlog)
    path = p / "run.tlog" if p.is_dir() else p
    if not path.exists():
        console.error(f"{path}: no such file")
        return 2
    if not args.tolerance >= 0:
        console.error(f"--tolerance must be >= 0, got {args.tolerance}")
        return 2
    from fleettrack.tlog.runs import check_one_run

    try:
        check_one_run(path, command="rerun")  # not a tlog, or several runs: say so
        scenario = load_scenario(args.scenario) if args.scenario else None
        result = rerun(path, scenario, args.tolerance, args.strict)
    except (ValueError, ScenarioError) as exc:
        console.error(str(exc))
        return 2
    print_result(result)
    if args.json:
        Path(args.json).write_text(json.dumps(result.as_dict(), indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0 if result.identical else 1
