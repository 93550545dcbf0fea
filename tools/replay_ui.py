"""The one place `fleettrack replay` talks to the user (rich): progress on stderr while it
sends, the summary table on stdout when it is done; nothing with `--quiet`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fleettrack.tlog.schedule import Schedule

    from .replay import Destination, ReplayResult


class ReplayUi:
    """The one place replay talks to the user: progress on stderr, the summary on stdout."""

    def __init__(self, quiet: bool, total: int, loop: bool) -> None:
        from rich.console import Console

        self.quiet = quiet
        self.err = Console(stderr=True)
        self.out = Console()
        self._total = total
        self._loop = loop
        self._progress: Any = None
        self._task: Any = None
        self._last = time.monotonic()
        self._interval_s = 0.1 if self.err.is_terminal else 5.0

    def __enter__(self) -> ReplayUi:
        if not self.quiet and self.err.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            self._progress = Progress(
                "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                TimeRemainingColumn(), console=self.err, transient=True,
            )
            self._progress.start()
            self._task = self._progress.add_task("replay", total=self._total)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def on_sent(self, index: int, pass_number: int) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if now - self._last < self._interval_s and index + 1 != self._total:
            return
        self._last = now
        done = index + 1
        if self._progress is not None:
            desc = f"replay (pass {pass_number + 1})" if self._loop else "replay"
            self._progress.update(self._task, completed=done, description=desc)
        else:
            self.err.print(f"replay: pass {pass_number + 1}, {done}/{self._total} packets",
                           highlight=False)

    def summary(self, result: ReplayResult, destinations: Sequence[Destination],
                plan: Schedule | None = None) -> None:
        if self.quiet:
            return
        from rich.table import Table

        t = result.timing
        table = Table(title="replay " + ("stopped" if result.stopped else "done"),
                      show_header=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        table.add_row("sent", f"{result.sent:,} packets to {', '.join(map(str, destinations))}")
        table.add_row("passes", f"{result.passes}")
        table.add_row("elapsed", f"{result.elapsed_s:.2f} s")
        if plan is not None:
            table.add_row("schedule kept", f"{plan.duration_s:.2f} s, forward; backward steps "
                          f"{plan.steps_back} ({plan.backward}: {plan.reordered} reordered, "
                          f"{plan.clamped} clamped by {plan.clamped_s:.3f} s); "
                          f"{plan.gaps_shortened} gaps cut by {plan.gaps_removed_s:.1f} s")
        if t is not None and t.count:
            table.add_row("lateness vs that schedule, median / p99 / max",
                          f"{t.median_ms:.3f} / {t.p99_ms:.3f} / {t.max_ms:.3f} ms")
        table.add_row("send errors", f"{result.send_errors}")
        top = sorted(result.sent_by_type.items(), key=lambda kv: -kv[1])
        table.add_row("by type", ", ".join(f"{k} {v}" for k, v in top[:12])
                      + (" ..." if len(top) > 12 else ""))
        self.out.print(table)
