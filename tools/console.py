"""All user-facing terminal output goes through here (rich): tables, progress, errors."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

out = Console()
err = Console(stderr=True, soft_wrap=True)  # an error is one line, however long


def error(message: str) -> None:
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False)


def warn(message: str) -> None:
    err.print(f"[yellow]warning:[/] {escape(message)}", highlight=False)


def note(message: str) -> None:
    err.print(escape(message), highlight=False)


class _Bar:
    def __init__(self, progress: Progress | None, label: str):
        self._progress = progress
        self._label = label
        self._task: Any = None

    def update(self, phase: str, done: int, total: int) -> None:
        if self._progress is None:
            return
        if self._task is None:
            self._task = self._progress.add_task(self._label, total=total)
        self._progress.update(self._task, completed=done, total=total,
                              description=f"{self._label}: {phase}")


@contextlib.contextmanager
def progress(label: str, quiet: bool = False) -> Iterator[_Bar]:
    """A progress bar on stderr when it is a terminal; silent otherwise or when quiet."""
    if quiet or not sys.stderr.isatty():
        yield _Bar(None, label)
        return
    columns = (TextColumn("{task.description}"), BarColumn(),
               TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=err, transient=True) as p:
        yield _Bar(p, label)


def _f(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def print_summary(summary: dict) -> None:
    """The table every scoring command prints: per follower, then the FDI figures."""
    title = (f"{summary.get('scenario', '?')}: {summary.get('runs', 1)} run(s), "
             f"seed {summary.get('seed', '-')}, scored {summary['score_window_s'][0]:g}-"
             f"{summary['score_window_s'][1]:g} s")
    table = Table(title=title)
    for col in ("UAV", "meas RMSE m", "est RMSE m", "x centralized", "NEES", "NEES 99 %"):
        table.add_column(col, justify="right")
    extra = "formation_median_m" in (summary["uavs"][0] if summary["uavs"] else {})
    if extra:
        table.add_column("slot err m (median)", justify="right")
    for u in summary["uavs"]:
        row = [str(u["id"]), _f(u["rmse_measurement_m"]), _f(u["rmse_estimate_m"]),
               _f(u.get("ratio_to_centralized"), 2), _nees_cell(u), _interval_cell(u)]
        if extra:
            row.append(_f(u.get("formation_median_m"), 2))
        table.add_row(*row)
    m = summary["mean"]
    table.add_row("mean", _f(m["rmse_measurement_m"]), _f(m["rmse_estimate_m"]),
                  _f(m.get("ratio_to_centralized"), 2), _f(m["nees"], 2), "", style="bold")
    central = _f(summary["centralized"]["rmse_m"])
    table.caption = f"centralized KF (all delivered observations): {central} m"
    out.print(table)
    _warn_nees(summary["uavs"])
    radio = summary.get("radio")
    if radio:  # montecarlo with a [radio]
        per = radio["bytes_per_s_per_follower"]
        out.print(f"radio: {radio['bytes_per_follower_per_step']:.0f} bytes per follower per "
                  f"step ({8 * per['mean'] / 1e3:.1f} kbit/s), {radio['queue_drops']} of "
                  f"{radio['messages']} messages dropped by a queue, {radio['late']} late, "
                  f"{radio['link_lost']} lost on a link")
    elif "bytes" in summary:  # score: what the tlog says was sent
        b = summary["bytes"]
        out.print(f"sent: {b['bytes_per_follower_per_step']:.0f} bytes per follower per step "
                  f"({8 * b['bytes_per_s_mean'] / 1e3:.1f} kbit/s)")
    fdi = summary.get("fdi")
    if fdi:
        ft = Table(title="fault detection and isolation")
        for col in ("fault", "UAV", "onset s", "detected", "<= 1 s", "median delay s", "isolated"):
            ft.add_column(col, justify="right")
        for f in fdi["faults"]:
            ft.add_row(f["type"], str(f["uav"]), _f(f["onset_s"], 1),
                       f"{100 * f['detected_fraction']:.1f} %",
                       f"{100 * f['detected_within_1s_fraction']:.1f} %",
                       _f(f["median_delay_s"], 2), f"{100 * f['isolated_fraction']:.1f} %")
        ft.caption = (f"false alarms: {fdi['false_alarms_per_10k_steps']:.2f} per 10,000 "
                      f"node-steps")
        out.print(ft)
        for f in fdi["faults"]:
            if "rmse_after_isolation_m" in f:
                out.print(f"{f['type']} on UAV-{f['uav']}: RMSE after isolation "
                          f"{f['rmse_after_isolation_m']:.3f} m vs fault-free "
                          f"{f['fault_free_rmse_m']:.3f} m "
                          f"(x{f['after_isolation_ratio_to_fault_free']:.3f})")
    _print_target(summary.get("tracking"))
    if "seconds" in summary:
        out.print(f"[dim]{summary['seconds']:.2f} s[/]")


def _nees_cell(u: dict) -> str:
    """A follower's NEES, red when outside its 99 % interval."""
    text = _f(u["nees"], 2)
    return f"[bold red]{text}[/]" if u.get("nees_consistent") is False else text


def _interval_cell(u: dict) -> str:
    iv = u.get("nees_interval")
    return "-" if not iv else f"{iv[0]:.2f}-{iv[1]:.2f}"


def _warn_nees(uavs: list[dict]) -> None:
    """One warning line per follower whose NEES lies outside its 99 % interval."""
    from fleettrack.evaluation.consistency import warning_text

    for u in uavs:
        if u.get("nees_consistent") is False and u.get("nees") is not None:
            lo, hi = u["nees_interval"]
            warn(warning_text(u["id"], u["nees"], (lo, hi)))


def _print_target(tr: dict | None) -> None:
    """Error against the target itself; red when a follower lost it."""
    if not tr:
        return
    style = "" if tr["good"] else "[bold red]"
    end = "" if tr["good"] else "[/]"
    rec = "-" if tr["recovery_s"] is None else f"{tr['recovery_s']:.1f} s"
    out.print(f"{style}target: max error {_f(tr['max_error_m'], 2)} m (limit "
              f"{tr['threshold_m']:g} m), lost-track runs {tr['lost_track_runs']}, "
              f"lost-track node-steps {100 * tr['lost_track_fraction']:.3f} %, recovery "
              f"{rec}{end}")
    if tr["unscored_s"]:
        out.print(f"[yellow]not scored: {tr['unscored_s']:.1f} s "
                  f"({100 * tr['unscored_fraction']:.1f} %) in observation or fix gaps[/]")


def budget_line(scenario: Any) -> None:
    """What `fusion.budget` picked (a warning when not even one round fits the radio)."""
    choice = scenario.budget
    if choice is None:
        return
    (note if choice.fits else warn)(choice.describe())


def print_targets_run(summary: dict) -> None:
    """A flown `[targets]` run's table (`evaluation.mtrun`): per follower, its published
    tracks against the recorded truth."""
    table = Table(title=f"{summary['scenario']}: {summary['steps']} steps, "
                        f"{summary['targets']} targets, GOSPA c {summary['gospa_c']:g} "
                        f"p {summary['gospa_p']:g} alpha 2")
    for col in ("follower", "RMS GOSPA", "localisation", "missed", "false", "id switches",
                "steps published", "bytes sent"):
        table.add_column(col, justify="right")
    for f in summary["per_follower"]:
        table.add_row(f"UAV-{f['uav']}", _f(f["rms_gospa"]), _f(f["localisation"], 2),
                      _f(f["missed"], 2), _f(f["false"], 2), str(f["id_switches"]),
                      str(f["steps_published"]), str(f["bytes_sent"]))
    table.caption = (f"fleet RMS GOSPA {summary['rms_gospa']:.3f}, worst "
                     f"{summary['worst_rms_gospa']:.3f}; ids agreed on "
                     f"{100 * summary['id_agreement']:.1f} % of the tracked (step, target)")
    out.print(table)


def print_mtt_summary(summary: dict) -> None:
    """A `[targets]` scenario's table: RMS GOSPA and its parts, per follower (local, and
    fleet when a fusion ran) and centralized."""
    g = summary["gospa"]
    table = Table(title=f"{summary['scenario']}: {summary['runs']} run(s), seed "
                        f"{summary['seed']}, {summary['targets']} targets, "
                        f"{summary['tracker']}, GOSPA c {g['c']:g} p {g['p']:g} alpha 2")
    for col in ("tracker", "RMS GOSPA", "localisation", "missed", "false"):
        table.add_column(col, justify="right")
    rows = [("centralized", summary["central"])]
    for name in ("local", "fleet"):
        if name in summary:
            per = summary[name]["rms_gospa_per_follower"]
            rows += [(f"{name} UAV-{i}", {"rms_gospa": v}) for i, v in enumerate(per, 1)]
            rows.append((f"{name} all", summary[name]))
    for name, s in rows:
        table.add_row(name, _f(s["rms_gospa"]), _f(s.get("mean_localisation"), 2),
                      _f(s.get("mean_missed"), 2), _f(s.get("mean_false"), 2))
    table.caption = ("parts: mean per step, in distance^p; local / centralized "
                     f"{summary['local_over_central']:.2f}; id switches per run: "
                     f"centralized {summary['central']['id_switches_per_run']:.2f}, "
                     f"local {summary['local']['id_switches_per_run']:.2f} per follower"
                     + (f", fleet {summary['fleet']['id_switches_per_run']:.2f} per follower; "
                        f"worst fleet / centralized {summary['fleet_worst_over_central']:.3f}"
                        if "fleet" in summary else ""))
    out.print(table)
    out.print(f"[dim]{summary['seconds']:.2f} s[/]")
