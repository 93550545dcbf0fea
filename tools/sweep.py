"""`fleettrack sweep`: parameter studies on Dask, one seeded Monte Carlo per grid cell.

    fleettrack sweep SPEC.toml --out DIR [--scheduler tcp://HOST:PORT] [--workers N]
    fleettrack sweep plot DIR --x FIELD --y METRIC [--hue FIELD] [--where FIELD=VALUE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

USAGE = """fleettrack sweep SPEC.toml --out DIR [--scheduler tcp://HOST:PORT] [--workers N]
       fleettrack sweep plot DIR --x FIELD --y METRIC [--hue FIELD] [--where FIELD=VALUE] \
[--png FILE]"""

EPILOG = """The spec names a base scenario, runs per cell and a seed, and an [axes] table of
dotted scenario fields to lists of values, e.g. "fleet.uavs" = [8, 16]. Every cell
uses the same seed, so a cell's figures equal `fleettrack montecarlo --scenario
DIR/cells/cNNNNNN.toml --runs RUNS --seed SEED`. Results: DIR/results.parquet and
DIR/results.csv, one row per cell. Rerunning the same command resumes: cells
already in DIR are skipped."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.usage = USAGE
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("spec", metavar="SPEC.toml | plot", help="sweep spec, or `plot`")
    parser.add_argument("dir", nargs="?", metavar="DIR", help="(plot) the sweep's --out")
    run = parser.add_argument_group("running a sweep")
    run.add_argument("--out", metavar="DIR", help="output directory (resumed when it exists)")
    run.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                     help="join a running Dask scheduler (default: a local cluster)")
    run.add_argument("--workers", type=int, metavar="N",
                     help="local worker processes (default: one per core); with --scheduler, "
                          "wait until N workers joined")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    plot = parser.add_argument_group("plot")
    plot.add_argument("--x", metavar="FIELD", help="axis on the x axis, e.g. fleet.uavs")
    plot.add_argument("--y", metavar="METRIC", help="column to plot, e.g. ratio_to_centralized")
    plot.add_argument("--hue", metavar="FIELD", help="one line per value of this axis")
    plot.add_argument("--where", metavar="FIELD=VALUE", action="append", default=[],
                      help="keep rows with this axis value (repeatable)")
    plot.add_argument("--png", metavar="FILE", help="where to write (default DIR/Y_vs_X.png)")


SWEEP_PACKAGES = ("distributed", "pyarrow", "tomli_w")
"""What `fleettrack sweep` needs beyond the core install: the `sweep` extra."""


def _missing_packages() -> list[str]:
    import importlib.util

    return [name for name in SWEEP_PACKAGES if importlib.util.find_spec(name) is None]


def run(args: argparse.Namespace) -> int:
    from . import console

    if missing := _missing_packages():
        console.error(f"fleettrack sweep needs {', '.join(missing)}: install the sweep extra "
                      "(pip install 'fleettrack[sweep]', or make venv in the checkout)")
        return 2
    if args.spec == "plot":
        return _plot(args)
    from fleettrack.sweep import SweepError, expand, load_sweep

    if args.dir is not None:
        console.error(f"unexpected argument {args.dir!r} (usage: {USAGE.splitlines()[0]})")
        return 2
    if args.x or args.y or args.hue or args.where or args.png:
        console.error("--x/--y/--hue/--where/--png are for `fleettrack sweep plot DIR`")
        return 2
    if not args.out:
        console.error("--out DIR is required (where the table and the finished cells go)")
        return 2
    if args.workers is not None and args.workers < 1:
        console.error(f"--workers must be at least 1, got {args.workers}")
        return 2
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        console.error(f"--scheduler {args.scheduler!r}: give an address like tcp://HOST:PORT")
        return 2
    try:
        spec = load_sweep(args.spec)
        cells = expand(spec)
    except SweepError as exc:
        console.error(str(exc))
        return 2
    from fleettrack.sweep.cluster import Hooks, run_sweep
    from fleettrack.sweep.progress import format_s

    with _Display(args.quiet) as display:
        try:
            result = run_sweep(spec, cells, args.out, scheduler=args.scheduler,
                               workers=args.workers,
                               hooks=Hooks(connecting=display.connecting,
                                           started=display.started, cells=display.cells))
        except SweepError as exc:
            display.close()
            console.error(str(exc))
            return 2
    if result.computed:
        console.note(f"{result.computed} cell(s) in {format_s(result.wall_s)} on "
                     f"{result.workers} worker(s), {result.tasks} task(s); "
                     f"{result.skipped} already in {args.out}")
    else:
        console.note(f"all {result.total} cells already in {args.out}")
    if result.table:
        console.note(f"wrote {result.table[0]} and {result.table[1]}")
    return 0


class _Display:
    """Cells done, rate and time left: a live bar on a terminal, a line every 10 s otherwise."""

    EVERY_S = 10.0

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.meter: Any = None  # Throughput, once started
        self._bar: Any = None  # rich Progress on a terminal
        self._task: Any = None
        self._last = 0.0

    def __enter__(self) -> _Display:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def connecting(self, what: str) -> None:
        from . import console

        if not self.quiet:
            console.note(f"sweep: {what}")

    def started(self, total: int, skipped: int, tasks: int, workers: int) -> None:
        import sys

        from fleettrack.sweep.progress import Throughput

        from . import console

        self.meter = Throughput(total, skipped)
        now = time.monotonic()
        self.meter.start(now)
        self._last = now
        if self.quiet:
            return
        console.note(f"sweep: {total} cells ({skipped} already done), {tasks} tasks "
                     f"on {workers} worker(s)")
        if sys.stderr.isatty():
            from rich.progress import BarColumn, Progress, TextColumn

            self._bar = Progress(TextColumn("sweep"), BarColumn(),
                                 TextColumn("{task.fields[info]}"), console=console.err,
                                 transient=True)
            self._bar.start()
            self._task = self._bar.add_task("sweep", total=total, completed=skipped,
                                            info=self.meter.line(now))

    def cells(self, n: int) -> None:
        from . import console

        if self.meter is None:
            return
        now = time.monotonic()
        self.meter.record(n, now)
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.meter.done, info=self.meter.line(now))
        elif now - self._last >= self.EVERY_S or self.meter.done == self.meter.total:
            self._last = now
            console.note(f"sweep: {self.meter.line(now)}")


def _plot(args: argparse.Namespace) -> int:
    from fleettrack.sweep import SweepError, table
    from fleettrack.sweep import plot as sp

    from . import console

    if not args.dir:
        console.error("give the sweep's directory: fleettrack sweep plot DIR --x FIELD --y METRIC")
        return 2
    if not args.x or not args.y:
        console.error("--x FIELD and --y METRIC are required for plot")
        return 2
    out_dir = Path(args.dir)
    try:
        rows = table.read(out_dir)
        series = sp.lines(rows, args.x, args.y, args.hue, sp.parse_where(args.where))
    except (FileNotFoundError, SweepError) as exc:
        console.error(str(exc))
        return 2
    png = Path(args.png) if args.png else out_dir / f"{args.y}_vs_{args.x}.png"
    title = ", ".join(f"{f}={v}" for f, v in sp.parse_where(args.where))
    sp.draw(series, args.x, args.y, args.hue, png, title=title)
    console.note(f"wrote {png}")
    return 0
