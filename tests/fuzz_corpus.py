"""A seeded corpus of damaged captures, and every command that reads a capture run on each.

    PYTHONPATH=. .venv/bin/python -m tests.fuzz_corpus --captures 1000 [--run-tlog RUN.tlog]

`make_corpus(bases, n, seed)` mutates real captures (a slice of the ArduSub capture
and, where given, the start of a fleet run's tlog): bit flips in record timestamps
and in packets, truncations, concatenations, garbage insertions, reordered records,
and mixes of those, plus a few files that are no capture at all. A timestamp flip
of bit 23 or higher (>= 8.4 s) is implausible by the reader's bound (5 s from the
neighbours); the corpus notes each such flip so that the check can ask whether it
was reported.

`check_capture(path, ...)` runs each command on one capture: `tlog info` (text and
JSON), `replay` at high speed, `score`, `report`, `rerun`, `montecarlo
--target-from` in this process (each bounded by an interval timer), and `up
--target-from` as a real command for a sample. Each must end with exit 0 or a
one-line error; a traceback or a timeout is a failure.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import random
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
ARDUSUB = DATA / "ardusub_small.tlog"
RUN_DIALECT = "fleettrack.mavlink.generated.fleettrack"

IMPLAUSIBLE_BIT = 23
"""A timestamp flip of this bit or a higher one moves a record >= 8.4 s: beyond the
reader's 5 s bound from its neighbours by more than any gap in the base captures."""


@dataclass(frozen=True)
class Capture:
    name: str
    kind: str
    data: bytes
    implausible: tuple[int, ...] = ()  # record indices given an implausible stamp


def records_of(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of each record of a clean capture, by its framing."""
    from fleettrack.tlog.reader import iter_tlog

    out = []
    pos = 0
    for rec in iter_tlog(data, dialect=RUN_DIALECT):
        size = 8 + len(rec.raw)
        out.append((pos, size))
        pos += size
    return out


def ardusub_base(limit: int = 60_000) -> bytes:
    """The first whole records of the ArduSub capture, up to `limit` bytes."""
    data = ARDUSUB.read_bytes()[: limit + 400]
    recs = records_of(data)
    end = max(o + s for o, s in recs if o + s <= limit)
    return data[:end]


def run_base(run_tlog: Path, limit: int = 120_000) -> bytes:
    """The start of a fleet run's tlog (header and the first steps), whole records."""
    data = run_tlog.read_bytes()[: limit + 400]
    recs = records_of(data)
    end = max(o + s for o, s in recs if o + s <= limit)
    return data[:end]


def _good_records(data: bytes) -> list[int]:
    from fleettrack.tlog.reader import iter_tlog

    return [i for i, rec in enumerate(iter_tlog(data, dialect=RUN_DIALECT)) if rec.ok]


def _flip_stamps(rng: random.Random, data: bytes, recs: list[tuple[int, int]], good: list[int]
                 ) -> tuple[bytes, tuple[int, ...]]:
    buf = bytearray(data)
    hit: set[int] = set()
    for _ in range(rng.randint(1, 10)):
        i = rng.choice(good)
        off, _ = recs[i]
        bit = rng.randrange(64)
        # byte 0 of the big-endian stamp holds bits 56..63
        buf[off + 7 - bit // 8] ^= 1 << (bit % 8)
        hit.add(i)
    # a record flipped twice may be back where it was, or near: judge by the final value
    final = tuple(sorted(i for i in hit
                         if abs(_stamp(buf, recs[i][0]) - _stamp(data, recs[i][0]))
                         >= 1 << IMPLAUSIBLE_BIT))
    return bytes(buf), final


def _stamp(buf: bytes | bytearray, off: int) -> int:
    return int.from_bytes(buf[off:off + 8], "big")


def _mutate(rng: random.Random, kind: str, data: bytes, recs: list[tuple[int, int]],
            others: list[bytes]) -> bytes:
    if kind == "payload_flip":
        buf = bytearray(data)
        for _ in range(rng.randint(1, 20)):
            off, size = rng.choice(recs)
            pos = off + 8 + rng.randrange(size - 8)
            buf[pos] ^= 1 << rng.randrange(8)
        return bytes(buf)
    if kind == "truncate":
        return data[: rng.randrange(len(data))]
    if kind == "concat":
        other = rng.choice(others)
        parts = [data, other] if rng.random() < 0.5 else [other, data]
        if rng.random() < 0.3:
            parts.append(rng.choice(others))
        return b"".join(parts)
    if kind == "garbage":
        buf = bytearray(data)
        for _ in range(rng.randint(1, 5)):
            at = rng.choice(recs)[0] if rng.random() < 0.5 else rng.randrange(len(buf))
            junk = rng.choice([
                bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 600))),
                b"\xfe" * rng.randint(1, 600), b"\xfd" * rng.randint(1, 300),
                b"\x00" * rng.randint(1, 600)])
            buf[at:at] = junk
        return bytes(buf)
    if kind == "reorder":
        blocks = [data[o:o + s] for o, s in recs]
        for _ in range(rng.randint(1, 6)):
            a = rng.randrange(len(blocks))
            b = rng.randrange(len(blocks))
            n = rng.randint(1, 50)
            chunk = blocks[a:a + n]
            del blocks[a:a + n]
            blocks[b:b] = chunk
        if rng.random() < 0.2:
            rng.shuffle(blocks)
        return b"".join(blocks)
    raise ValueError(kind)


KINDS = ("stamp_flip", "payload_flip", "truncate", "concat", "garbage", "reorder", "mixed")


def make_corpus(bases: dict[str, bytes], n: int, seed: int = 1) -> list[Capture]:
    """`n` seeded captures: each base mutated by each kind in turn, plus files that are none."""
    rng = random.Random(seed)
    info = {name: (data, records_of(data), _good_records(data)) for name, data in bases.items()}
    names = sorted(bases)
    out = [
        Capture("empty", "none", b""),
        Capture("fe-bytes", "none", b"\xfe" * 200_000),
        Capture("fd-bytes", "none", b"\xfd" * 50_000),
        Capture("random", "none", bytes(rng.getrandbits(8) for _ in range(50_000))),
        Capture("text", "none", (REPO / "README.md").read_bytes()),
    ]
    k = 0
    while len(out) < n:
        base = names[k % len(names)]
        kind = KINDS[(k // len(names)) % len(KINDS)]
        data, recs, good = info[base]
        others = [bases[x] for x in names]
        if kind == "stamp_flip":
            mutated, bad = _flip_stamps(rng, data, recs, good)
            out.append(Capture(f"{k:04d}-{base}-{kind}", kind, mutated, bad))
        elif kind == "mixed":
            mutated = data
            for sub in rng.sample(KINDS[1:-1], rng.randint(2, 3)):
                cur = records_of_safe(mutated) or recs
                mutated = _mutate(rng, sub, mutated, cur, others)
            if rng.random() < 0.5:
                cur = records_of_safe(mutated)
                if cur:
                    mutated, _ = _flip_stamps(rng, mutated, cur, list(range(len(cur))))
            out.append(Capture(f"{k:04d}-{base}-{kind}", kind, mutated))
        else:
            out.append(Capture(f"{k:04d}-{base}-{kind}", kind,
                               _mutate(rng, kind, data, recs, others)))
        k += 1
    return out[:n]


def records_of_safe(data: bytes) -> list[tuple[int, int]]:
    """Record spans where the framing is whole from the start (else the longest clean prefix)."""
    from fleettrack.mavlink.framing import packet_length

    out = []
    pos = 0
    while pos + 11 <= len(data):
        plen = packet_length(data, pos + 8)
        if plen is None or pos + 8 + plen > len(data):
            break
        out.append((pos, 8 + plen))
        pos += 8 + plen
    return out


# -- running the commands --------------------------------------------------------------


class Hang(Exception):
    """A command ran past its time bound."""


@dataclass
class Outcome:
    command: str
    code: int | None
    seconds: float
    error_lines: list[str] = field(default_factory=list)
    traceback: str | None = None
    hang: bool = False
    stdout: str = ""

    @property
    def ok(self) -> bool:
        if self.hang or self.traceback is not None:
            return False
        return self.code in (0, 1) or len(self.error_lines) == 1


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@contextlib.contextmanager
def _bounded(seconds: float) -> Iterator[None]:
    def alarm(signum: int, frame: object) -> None:
        raise Hang

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_in_process(name: str, argv: list[str], bound_s: float) -> Outcome:
    """`fleettrack ARGV` in this process, its output captured, bounded by `bound_s`."""
    import traceback

    from fleettrack.cli import build_parser

    out, err = io.StringIO(), io.StringIO()
    started = time.perf_counter()
    code: int | None = None
    tb = None
    hang = False
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy's "mean of empty slice" on a short run
        try:
            with _bounded(bound_s):
                args = build_parser(argv).parse_args(argv)
                code = int(args.handler(args) or 0)
        except Hang:
            hang = True
        except SystemExit as exc:  # argparse
            code = int(exc.code or 0)
        except BaseException:  # noqa: BLE001 - the very thing this looks for
            tb = traceback.format_exc()
    text = _ANSI.sub("", err.getvalue())
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    return Outcome(name, code, time.perf_counter() - started, errors, tb, hang, out.getvalue())


def run_subprocess(name: str, argv: list[str], bound_s: float, cwd: Path) -> Outcome:
    started = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "fleettrack", *argv], cwd=cwd,
                              capture_output=True, timeout=bound_s)
    except subprocess.TimeoutExpired:
        return Outcome(name, None, time.perf_counter() - started, hang=True)
    text = _ANSI.sub("", proc.stderr.decode("utf-8", "replace"))
    tb = text if "Traceback (most recent call last)" in text else None
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    return Outcome(name, proc.returncode, time.perf_counter() - started, errors, tb)


@dataclass
class Settings:
    workdir: Path
    scenario: Path  # a short scenario for montecarlo / up
    sink_port: int
    bound_s: float = 60.0
    report: bool = True
    up: bool = False


def check_capture(cap: Capture, path: Path, s: Settings) -> tuple[list[Outcome], dict]:
    """Every command on one capture; returns the outcomes and tlog info's JSON (or {})."""
    outcomes = []
    outcomes.append(run_in_process("tlog info", ["tlog", "info", str(path)], s.bound_s))
    oj = run_in_process("tlog info --json", ["tlog", "info", "--json", str(path)], s.bound_s)
    outcomes.append(oj)
    try:
        info = json.loads(oj.stdout) if oj.stdout.strip() else {}
    except json.JSONDecodeError:
        info = {}
    outcomes.append(run_in_process(
        "replay", ["replay", str(path), "--to", f"udp:127.0.0.1:{s.sink_port}", "--speed",
                   "1000", "--max-gap", "0.05", "--quiet"], s.bound_s))
    outcomes.append(run_in_process("score", ["score", str(path)], s.bound_s))
    if s.report:
        outcomes.append(run_in_process(
            "report", ["report", str(path), "--out", str(s.workdir / "report")], s.bound_s))
    outcomes.append(run_in_process("rerun", ["rerun", str(path)], s.bound_s))
    outcomes.append(run_in_process(
        "montecarlo", ["montecarlo", "--scenario", str(s.scenario), "--runs", "2",
                       "--target-from", str(path), "--quiet"], s.bound_s))
    if s.up:
        outcomes.append(run_subprocess(
            "up", ["up", "--scenario", str(s.scenario), "--target-from", str(path),
                   "--duration", "3", "--speed", "10", "--gcs", "none", "--mqtt", "none",
                   "--realtime", "off", "--quiet", "--out", str(s.workdir / "up")],
            s.bound_s, REPO))
    return outcomes, info


def short_scenario(workdir: Path, duration_s: float = 20.0) -> Path:
    """nominal.toml cut to `duration_s` (scored from half of it)."""
    text = (REPO / "scenarios" / "nominal.toml").read_text()
    text = re.sub(r"(?m)^duration_s\s*=.*$", f"duration_s = {duration_s}", text)
    text = re.sub(r"(?m)^score_from_s\s*=.*$", f"score_from_s = {duration_s / 2}", text)
    path = workdir / "short.toml"
    path.write_text(text)
    return path


@dataclass
class Totals:
    captures: int = 0
    runs: int = 0
    tracebacks: int = 0
    hangs: int = 0
    bad_exits: int = 0
    injected_implausible: int = 0
    reported_implausible: int = 0
    seconds_by_command: dict[str, float] = field(default_factory=dict)
    max_s_by_command: dict[str, float] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    def add(self, cap: Capture, outcomes: list[Outcome], info: dict) -> None:
        self.captures += 1
        for o in outcomes:
            self.runs += 1
            self.seconds_by_command[o.command] = self.seconds_by_command.get(o.command, 0) + \
                o.seconds
            self.max_s_by_command[o.command] = max(self.max_s_by_command.get(o.command, 0),
                                                   o.seconds)
            if o.traceback is not None:
                self.tracebacks += 1
                self.failures.append(f"{cap.name} {o.command}: traceback\n{o.traceback}")
            elif o.hang:
                self.hangs += 1
                self.failures.append(f"{cap.name} {o.command}: no end within the bound")
            elif not o.ok:
                self.bad_exits += 1
                self.failures.append(f"{cap.name} {o.command}: exit {o.code} with "
                                     f"{len(o.error_lines)} error lines {o.error_lines[:3]}")
        if cap.implausible:
            self.injected_implausible += len(cap.implausible)
            got = set(info.get("time", {}).get("implausible_records", []))
            found = [i for i in cap.implausible if i in got]
            self.reported_implausible += len(found)
            if len(found) < len(cap.implausible):
                self.failures.append(f"{cap.name}: implausible stamps {cap.implausible} "
                                     f"injected, reported {sorted(got)}")


def check_corpus(corpus: list[Capture], workdir: Path, *, up_every: int = 0,
                 report_every: int = 1, bound_s: float = 60.0,
                 progress: Callable[[int, int], None] | None = None,
                 totals: Totals | None = None) -> Totals:
    """Every command on every capture of `corpus` (files written under `workdir`), counted
    into `totals` (a new one by default; pass one to watch it grow)."""
    workdir.mkdir(parents=True, exist_ok=True)
    scenario = short_scenario(workdir)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    totals = totals if totals is not None else Totals()
    try:
        for k, cap in enumerate(corpus):
            path = workdir / f"{cap.name}.tlog"
            path.write_bytes(cap.data)
            s = Settings(workdir, scenario, sink.getsockname()[1], bound_s,
                         report=report_every > 0 and k % report_every == 0,
                         up=up_every > 0 and k % up_every == 0)
            outcomes, info = check_capture(cap, path, s)
            totals.add(cap, outcomes, info)
            path.unlink()
            if progress is not None:
                progress(k + 1, len(corpus))
    finally:
        sink.close()
    return totals


def main(argv: list[str] | None = None) -> int:
    import tempfile

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--captures", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--run-tlog", type=Path, default=None,
                   help="a fleet run's tlog to mutate besides the ArduSub capture")
    p.add_argument("--up-every", type=int, default=50,
                   help="run `up --target-from` on every N-th capture (0: never)")
    p.add_argument("--report-every", type=int, default=1,
                   help="run `report` on every N-th capture (0: never; it renders PNGs)")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    bases = {"ardusub": ardusub_base()}
    if a.run_tlog is not None:
        bases["run"] = run_base(a.run_tlog)
    corpus = make_corpus(bases, a.captures, a.seed)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fuzz-corpus-") as tmp:
        totals = check_corpus(corpus, Path(tmp), up_every=a.up_every,
                              report_every=a.report_every,
                              progress=lambda i, n: print(f"\r{i}/{n}", end="",
                                                          file=sys.stderr, flush=True))
    wall = time.perf_counter() - started
    print(file=sys.stderr)
    figures = {
        "captures": totals.captures, "command_runs": totals.runs,
        "tracebacks": totals.tracebacks, "hangs": totals.hangs, "bad_exits": totals.bad_exits,
        "injected_implausible_stamps": totals.injected_implausible,
        "reported_implausible_stamps": totals.reported_implausible,
        "wall_s": round(wall, 1),
        "seconds_by_command": {k: round(v, 1) for k, v in totals.seconds_by_command.items()},
        "max_s_by_command": {k: round(v, 2) for k, v in totals.max_s_by_command.items()},
        "kinds": {kind: sum(1 for c in corpus if c.kind == kind) for kind in
                  ("none", *KINDS)},
    }
    print(json.dumps(figures, indent=2))
    for line in totals.failures[:20]:
        print(line, file=sys.stderr)
    if a.json is not None:
        a.json.write_text(json.dumps({**figures, "failures": totals.failures}, indent=2) + "\n")
    return 0 if not totals.failures else 1


if __name__ == "__main__":
    sys.exit(main())
