"""`fleettrack replay FILE --to udp:HOST:PORT ...`: play a capture's packets over UDP.

Only packets that checked and decoded are sent, byte for byte as recorded, at the
recorded timing scaled by `--speed`, optionally filtered by source system and
message type, to one or several destinations, once or in a loop.

Split the way the project likes it: the schedule and the lateness statistics are the
library's, pure (`fleettrack.tlog.schedule`); `select_records` is pure too (records in,
records out); `send_schedule` is the thin loop that waits for each deadline (sleep most
of the wait, spin the last ~1 ms on `time.perf_counter`), sends, and measures how late
each send was. `run` is the shell: sockets, signals (Ctrl-C / SIGTERM stop within a poll
interval, 50 ms), progress and the summary (rich, one place: `replay_ui`), `--json` for machines.

Signed fleets. A fleet run with a signing key refuses unsigned packets, and captured
signed packets are replays to it. `--signing-key FILE` therefore re-frames every packet
as it is sent (`fleettrack.mavlink.signing.Resigner`), signed with the key at the wall
clock, also across `--loop` passes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from fleettrack.mavlink.signing import Resigner
from fleettrack.ratelog import RateLimitedLog
from fleettrack.tlog.schedule import (
    BACKWARD_POLICIES,
    CLAMP,
    DEFAULT_MAX_GAP_S,
    PER_SOURCE,
    LatenessSample,
    Schedule,
    TimingStats,
    build_schedule,
    loop_period_s,
    plan_schedule,
    repair_times,
)

from .replay_ui import ReplayUi

if TYPE_CHECKING:
    from fleettrack.tlog.reader import TlogCounters, TlogRecord
    from fleettrack.tlog.times import TimeCheck

logger = logging.getLogger(__name__)

__all__ = [  # this command's own, and the library's pure parts it plays with
    "Destination", "ReplayResult", "Selection", "add_arguments", "iter_selected",
    "parse_destination", "read_selection", "run", "select_records", "send_schedule",
    "BACKWARD_POLICIES", "CLAMP", "DEFAULT_MAX_GAP_S", "PER_SOURCE", "LatenessSample",
    "Resigner", "Schedule", "TimingStats", "build_schedule", "loop_period_s", "plan_schedule",
    "repair_times",
]

DEFAULT_SPIN_S = 0.001
"""Busy-wait this last part of each wait: sleep() overshoots by up to a scheduler tick."""
STOP_POLL_S = 0.05
"""Longest single sleep, so a stop request is seen within this (well under 1 s)."""


@dataclass(frozen=True, slots=True)
class Destination:
    """Where to send: parsed from `udp:HOST:PORT` (`udpout:` accepted, IPv6 as `[::1]`)."""

    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"udp:{host}:{self.port}"


def parse_destination(text: str) -> Destination:
    """`udp:HOST:PORT` -> Destination; errors say what the argument should look like."""
    hint = f"--to must look like udp:HOST:PORT (e.g. udp:127.0.0.1:14550), got {text!r}"
    scheme, sep, rest = text.partition(":")
    if not sep or scheme.lower() not in ("udp", "udpout"):
        raise ValueError(hint)
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        if not bracket or not tail.startswith(":"):
            raise ValueError(hint)
        port_text = tail[1:]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise ValueError(hint)
    if not host:
        raise ValueError(hint + " (HOST is empty)")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(hint + f" (PORT {port_text!r} is not a number)") from None
    if not 1 <= port <= 65535:
        raise ValueError(hint + f" (PORT {port} is not in 1..65535)")
    return Destination(host, port)


def select_records(
    records: Iterable[TlogRecord],
    *,
    sysids: frozenset[int] | None = None,
    types: frozenset[str] | None = None,
    start_s: float = 0.0,
    duration_s: float | None = None,
) -> list[TlogRecord]:
    """The records to replay: valid ones only (a bad-CRC packet is never sent), from the given
    source systems and message types, within [start_s, start_s + duration_s) of the capture's
    first record. Pure."""
    return list(iter_selected(records, sysids=sysids, types=types, start_s=start_s,
                              duration_s=duration_s))


def iter_selected(
    records: Iterable[TlogRecord],
    *,
    sysids: frozenset[int] | None = None,
    types: frozenset[str] | None = None,
    start_s: float = 0.0,
    duration_s: float | None = None,
) -> Iterator[TlogRecord]:
    """`select_records` one record at a time."""
    t0: int | None = None
    for rec in records:
        if t0 is None:
            t0 = rec.t_us
        rel_s = (rec.t_us - t0) / 1e6
        if rel_s < start_s or (duration_s is not None and rel_s >= start_s + duration_s):
            continue
        if not rec.ok:
            continue
        if sysids is not None and rec.sysid not in sysids:
            continue
        if types is not None and rec.msg_type not in types:
            continue
        yield rec


@dataclass(frozen=True, slots=True)
class Selection:
    """A capture read for a replay as two streams, none of its decoded messages kept: what
    the read counted, the time check, the selected records (stamps repaired, `msg=None`)
    and each one's message name."""

    counters: TlogCounters
    times: TimeCheck
    records: list[TlogRecord]
    names: list[str]


def read_selection(path: Path, dialect: Any, **filters: Any) -> Selection:
    """The records `select_records(**filters)` picks of the capture at `path`, each at its
    plausible time (`repair_times`), read in two passes (the time check needs every
    stamp first): per record, a few columns and, for a selected one, its bytes."""
    import dataclasses

    from fleettrack.tlog.reader import TlogCounters, iter_tlog
    from fleettrack.tlog.times import TimeColumns, check_time_columns

    counters = TlogCounters()
    cols = TimeColumns()
    for rec in iter_tlog(path, dialect=dialect, counters=counters):
        cols.add(rec)
    times = check_time_columns(cols)
    del cols
    plausible = times.plausible_t_us
    repaired = (rec if rec.t_us == t else dataclasses.replace(rec, t_us=t)
                for rec, t in zip(iter_tlog(path, dialect=dialect), plausible, strict=True))
    records: list[TlogRecord] = []
    names: list[str] = []
    for rec in iter_selected(repaired, **filters):
        names.append(rec.msg_type or "?")
        records.append(dataclasses.replace(rec, msg=None))
    return Selection(counters, times, records, names)


@dataclass(slots=True)
class ReplayResult:
    """What a replay did: counts, whether it was stopped, how well it kept time."""

    sent: int = 0
    passes: int = 0
    stopped: bool = False
    elapsed_s: float = 0.0
    timing: TimingStats | None = None
    send_errors: int = 0
    sent_by_type: dict[str, int] = field(default_factory=dict)


def send_schedule(
    schedule: Sequence[tuple[float, bytes]],
    send: Callable[[bytes], None],
    *,
    loop: bool = False,
    should_stop: Callable[[], bool] = lambda: False,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    spin_s: float = DEFAULT_SPIN_S,
    on_sent: Callable[[int, int], None] | None = None,
) -> ReplayResult:
    """Send each packet at its deadline (start + offset), once or forever with `loop`.

    Waits sleep until ~`spin_s` before the deadline (in slices of at most `STOP_POLL_S`,
    checking `should_stop`), then spin on `clock`. Lateness is measured just before each
    `send`. When behind schedule it does not skip: it sends at once and the lateness
    shows in the statistics. `on_sent(index_in_pass, pass_number)` is for progress."""
    result = ReplayResult()
    lateness = LatenessSample()
    period = loop_period_s(schedule)
    start = clock()
    try:
        while schedule:
            base = start + result.passes * period
            for i, (offset_s, raw) in enumerate(schedule):
                deadline = base + offset_s
                while True:
                    if should_stop():
                        result.stopped = True
                        return result
                    remaining = deadline - clock()
                    if remaining <= spin_s:
                        break
                    sleep(min(remaining - spin_s, STOP_POLL_S))
                now = clock()
                while now < deadline:
                    now = clock()
                lateness.add(now - deadline)
                send(raw)
                result.sent += 1
                if on_sent is not None:
                    on_sent(i, result.passes)
            result.passes += 1
            if not loop:
                break
    finally:
        result.elapsed_s = clock() - start
        result.timing = lateness.stats()
    return result


class _UdpFanout:
    """One datagram to every destination; send errors are counted and logged (rate-limited),
    never raised into the timing loop: a listener that is not up yet must not stop a replay."""

    def __init__(self, destinations: Sequence[Destination]) -> None:
        self._targets: list[tuple[socket.socket, Any]] = []
        self._sockets: dict[int, socket.socket] = {}
        for dest in destinations:
            try:
                infos = socket.getaddrinfo(dest.host, dest.port, type=socket.SOCK_DGRAM)
            except socket.gaierror as exc:
                self.close()
                raise ValueError(f"--to {dest}: cannot resolve {dest.host!r}: {exc}") from None
            family, _, _, _, addr = infos[0]
            sock = self._sockets.get(family)
            if sock is None:
                sock = socket.socket(family, socket.SOCK_DGRAM)
                self._sockets[family] = sock
            self._targets.append((sock, addr))
        self.errors = 0
        self._log = RateLimitedLog(logger, interval_s=5.0)

    def send(self, raw: bytes) -> None:
        for sock, addr in self._targets:
            try:
                sock.sendto(raw, addr)
            except OSError as exc:
                self.errors += 1
                self._log.warning("send to %s failed (%s); %d errors so far", addr, exc,
                                  self.errors)

    def close(self) -> None:
        for sock in self._sockets.values():
            sock.close()


class _StopFlag:
    """Set by SIGINT/SIGTERM; a second Ctrl-C aborts at once (KeyboardInterrupt)."""

    def __init__(self) -> None:
        self.requested = False
        self._saved: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            # not the main thread: the caller stops us another way (should_stop)
            with contextlib.suppress(ValueError):
                self._saved[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved.clear()


def _csv_types(text: str) -> frozenset[str]:
    names = frozenset(part.strip().upper() for part in text.split(",") if part.strip())
    if not names:
        raise argparse.ArgumentTypeError(
            f"--types must be comma-separated message names (e.g. HEARTBEAT,ATTITUDE), got {text!r}"
        )
    return names


def _max_gap(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"--max-gap must be >= 0 seconds or 'inf', got {text!r}")
    return None if math.isinf(value) else value


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"--speed must be a positive number, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fleettrack.runtime import argument_type

    parser.add_argument("file", metavar="FILE", type=Path, help="the .tlog capture to play")
    parser.add_argument("--to", dest="destinations", metavar="udp:HOST:PORT", action="append",
                        type=argument_type(parse_destination), required=True,
                        help="destination (repeat for several)")
    parser.add_argument("--speed", type=_speed, default=1.0,
                        help="time scale: 2 plays twice as fast (default 1)")
    parser.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    parser.add_argument("--sysid", dest="sysids", metavar="N", type=int, action="append",
                        help="only packets from this source system (repeatable)")
    parser.add_argument("--types", type=_csv_types, default=None, metavar="T,...",
                        help="only these message types, e.g. GLOBAL_POSITION_INT,HEARTBEAT")
    parser.add_argument("--start", dest="start_s", type=float, default=0.0, metavar="S",
                        help="skip the first S seconds of the capture")
    parser.add_argument("--duration", dest="duration_s", type=float, default=None, metavar="S",
                        help="play only S seconds of the capture (capture time)")
    parser.add_argument("--max-gap", dest="max_gap_s", type=_max_gap, default=DEFAULT_MAX_GAP_S,
                        metavar="S",
                        help="shorten silences longer than S capture seconds to S, with a "
                        f"warning (default {DEFAULT_MAX_GAP_S:g}; 'inf' keeps them all)")
    parser.add_argument("--backward", choices=BACKWARD_POLICIES, default=PER_SOURCE,
                        help="where the capture's time steps back: 'per-source' sends each "
                        "system/component at its own times (default), 'clamp' keeps file "
                        "order and sends a late-stamped record at once")
    from fleettrack.runtime import add_realtime_argument

    from .tlog_info import add_dialect_argument

    add_dialect_argument(parser)
    add_realtime_argument(parser)  # a loaded machine's scheduler is the lateness tail
    parser.add_argument("--json", dest="json_path", type=Path, default=None, metavar="PATH",
                        help="write the result (counts, timing statistics) as JSON to PATH")
    parser.add_argument("--quiet", action="store_true", help="no progress and no summary")
    parser.add_argument("--signing-key", dest="signing_key", default=None, metavar="FILE",
                        help="re-frame every packet as MAVLink 2 signed with this key (32 raw "
                             "bytes or 64 hex characters), to feed a signed fleet")


def _filters_error(args: argparse.Namespace, dialect: Any) -> str | None:
    """What is wrong with the filters (one line), None if nothing."""
    if args.types is not None:
        known = {cls.msgname for cls in dialect.mavlink_map.values()}
        unknown = sorted(args.types - known)
        if unknown:
            return (f"--types: unknown message type(s) {', '.join(unknown)} in dialect "
                    f"{dialect.__name__}; names look like GLOBAL_POSITION_INT")
    if args.duration_s is not None and not (args.duration_s > 0
                                            and math.isfinite(args.duration_s)):
        return f"--duration must be a positive number of seconds, got {args.duration_s}"
    if not math.isfinite(args.start_s) or args.start_s < 0:
        return f"--start must be >= 0 seconds, got {args.start_s}"
    return None


def _warnings(path: Path, times: TimeCheck, plan: Schedule) -> list[str]:
    """What the replay changed of the capture's timing, one line each."""
    out = []
    if times.implausible:
        out.append(f"{len(times.implausible)} record(s) of {path} carry an implausible "
                   f"timestamp (> {times.max_skew_s:g} s from their neighbours): sent at "
                   "their neighbours' time")
    if plan.steps_back:
        how = (f"each source sent at its own times ({plan.reordered} records ahead of file "
               "order)" if plan.backward == PER_SOURCE else
               f"clamped: {plan.clamped} records sent at once, {plan.clamped_s:.3f} s late")
        out.append(f"time steps back {plan.steps_back} times in the selected records: {how} "
                   f"(--backward {plan.backward})")
    if plan.gaps_shortened:
        out.append(f"{plan.gaps_shortened} silence(s) longer than {plan.max_gap_s:g} s "
                   f"shortened to it ({plan.gaps_removed_s:.1f} capture s cut; --max-gap S "
                   "to change, 'inf' to keep)")
    return out


def _report(args: argparse.Namespace, plan: Schedule, implausible: int, result: ReplayResult,
            resigned: int | None) -> dict[str, Any]:
    """The `--json` report."""
    timing = result.timing
    return {
        "file": str(args.file),
        "destinations": [str(d) for d in args.destinations],
        "speed": args.speed,
        "loop": args.loop,
        "filters": {"sysids": sorted(args.sysids or []),
                    "types": sorted(args.types or []),
                    "start_s": args.start_s, "duration_s": args.duration_s},
        "selected": len(plan.entries),
        "schedule_duration_s": plan.entries[-1][0],
        "schedule": plan.as_dict(),
        "implausible_timestamps": implausible,
        "keeps_up": bool(timing and timing.p99_ms is not None and timing.p99_ms <= 5.0),
        "resigned": resigned,
        **asdict(result),
    }


def _resigner(args: argparse.Namespace, dialect: Any) -> Resigner | None:
    """The `--signing-key` signer, None without one (ValueError: a bad key file)."""
    if not getattr(args, "signing_key", None):
        return None
    from fleettrack.runtime import load_signing_key

    key = load_signing_key(args.signing_key)
    assert key is not None
    return Resigner(key, dialect)


def _realtime(args: argparse.Namespace) -> str | None:
    """`--realtime` applied: why it could not be, None when it was (or was not asked)."""
    if not getattr(args, "realtime", 0):
        return None
    from fleettrack.runtime import apply_realtime

    return apply_realtime(args.realtime)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from fleettrack.tlog.runs import tlog_verdict

    from .tlog_info import capture_file_error, dialect_of

    err = Console(stderr=True, soft_wrap=True)
    path: Path = args.file
    if (problem := capture_file_error(path)) is not None:
        err.print(f"[red]error:[/] {problem}", highlight=False)
        return 2
    try:
        dialect = dialect_of(args)
    except ValueError as exc:
        err.print(f"[red]error:[/] {exc}", highlight=False)
        return 2
    if (problem := _filters_error(args, dialect)) is not None:
        err.print(f"[red]error:[/] {problem}", highlight=False)
        return 2

    selection = read_selection(
        path, dialect,
        sysids=frozenset(args.sysids) if args.sysids else None,
        types=args.types,
        start_s=args.start_s,
        duration_s=args.duration_s,
    )
    counters, times, selected = selection.counters, selection.times, selection.records
    verdict = tlog_verdict(counters, path.stat().st_size, dialect=dialect.__name__)
    if verdict is not None:
        err.print(f"[red]error:[/] {path}: {verdict}", highlight=False)
        return 2
    if not selected:
        err.print(f"[yellow]nothing to replay:[/] no valid record of {path} matches the filters "
                  f"({counters.records} records, {counters.decoded} valid)",
                  highlight=False)
        return 1
    plan = plan_schedule(selected, args.speed, max_gap_s=args.max_gap_s,
                         backward=args.backward)
    schedule = plan.entries
    for warning in _warnings(path, times, plan):
        err.print(f"[yellow]warning:[/] {warning}", highlight=False)
    try:
        resigner = _resigner(args, dialect)
    except ValueError as exc:
        err.print(f"[red]error:[/] {exc}")
        return 2
    logger.info("replaying %d of %d records over %.1f s", len(schedule),
                counters.records, schedule[-1][0])

    try:
        fanout = _UdpFanout(args.destinations)
    except ValueError as exc:
        err.print(f"[red]error:[/] {exc}")
        return 2
    send: Callable[[bytes], None] = fanout.send
    if resigner is not None:
        signer = resigner

        def send(raw: bytes) -> None:
            signed = signer.resign(raw, time.time())
            if signed is not None:
                fanout.send(signed)

    if (why := _realtime(args)) is not None:
        err.print(f"[yellow]warning:[/] --realtime: {why}", highlight=False)
    stop = _StopFlag()
    stop.install()
    by_type: dict[str, int] = {}
    names = [selection.names[i] for i in plan.order]
    try:
        with ReplayUi(args.quiet, len(schedule), args.loop) as ui:

            def on_sent(index: int, pass_number: int) -> None:
                by_type[names[index]] = by_type.get(names[index], 0) + 1
                ui.on_sent(index, pass_number)

            result = send_schedule(schedule, send, loop=args.loop, should_stop=stop,
                                   on_sent=on_sent)
        result.send_errors = fanout.errors
        result.sent_by_type = by_type
        ui.summary(result, args.destinations, plan)
    finally:
        stop.restore()
        fanout.close()

    if args.json_path is not None:
        report = _report(args, plan, len(times.implausible), result,
                         resigner.resigned if resigner is not None else None)
        args.json_path.write_text(json.dumps(report, indent=2) + "\n")
    if result.stopped:
        logger.info("replay stopped after %d packets", result.sent)
    sys.stdout.flush()
    return 0
