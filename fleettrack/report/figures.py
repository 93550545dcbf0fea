"""The paper's figures from a recorded run (`RunRecord`), as PNG files. Agg only.

- top view at a few instants around the fault onsets (the paper's Figs 1, 3, 5):
  target, followers, their slots, faults marked;
- trajectories: truth and every follower's estimate (Figs 2, 4, 6);
- measurement error against estimation error per follower (Figs 7-9);
- FDI timeline: labelled faults against each follower's detections;
- the score table.

Everything drawn is decimated to at most `MAX_POINTS` points per line, so a
120 s run renders in a couple of seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

MAX_POINTS = 1500
"""Largest number of points drawn per line."""

DPI = 110

FAULT_COLOUR = "#d62728"
TRUTH_COLOUR = "black"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int) -> list[Any]:
    plt = _plt()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _every(K: int) -> int:
    return max(1, math.ceil(K / MAX_POINTS))


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    _plt().close(fig)
    return path


def _finite_window(run: Any) -> tuple[float, float]:
    return float(run.t_s[0]), float(run.t_s[-1])


def instants(run: Any) -> list[float]:
    """When to draw the top view: before and after the fault onsets (or spread over the run)."""
    t0, t1 = _finite_window(run)
    onsets = sorted({lb.onset_s for lb in run.labels if t0 <= lb.onset_s <= t1})
    if not onsets:
        return [t0 + f * (t1 - t0) for f in (0.25, 0.5, 0.75, 1.0)]
    first = onsets[0]
    picks = [max(t0, first - 2.0), min(t1, first + 1.0), min(t1, first + 10.0), t1]
    for o in onsets[1:3]:
        picks.append(min(t1, o + 1.0))
    out: list[float] = []
    for t in sorted(picks):
        if not out or t - out[-1] > 0.5:
            out.append(t)
    return out[:6]


def _active(labels: Sequence[Any], t: float) -> list[Any]:
    return [lb for lb in labels if lb.onset_s - 1e-9 <= t < lb.end_s - 1e-9]


def _step(run: Any, t: float) -> int:
    return int(np.clip(np.searchsorted(run.t_s, t - 1e-9), 0, len(run.t_s) - 1))


def top_view(run: Any, path: Path) -> Path:
    """Followers around the target at a few instants, faults marked (Figs 1, 3, 5)."""
    plt = _plt()
    from matplotlib.lines import Line2D

    sc = run.scenario
    N = sc.n_uavs
    cols = _colours(N)
    times = instants(run)
    ncol = min(3, len(times))
    nrow = math.ceil(len(times) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 4.2 * nrow), squeeze=False)
    trail = max(1, int(round(5.0 / sc.dt_s)))
    span = sc.radius_m * 1.6 + 5.0
    for ax, t in zip(axes.flat, times, strict=False):
        k = _step(run, t)
        target = run.truth[k, :2]
        lo = max(0, k - trail)
        ax.plot(run.truth[lo:k + 1, 0], run.truth[lo:k + 1, 1], color=TRUTH_COLOUR, lw=1)
        ax.add_patch(plt.Circle(target, sc.radius_m, fill=False, ls=":", color="grey", lw=0.8))
        ax.plot(*target, marker="*", ms=14, color=TRUTH_COLOUR, zorder=5)
        active = _active(run.labels, t)
        hit = {u for lb in active if lb.type != "cn" for u in lb.uavs}
        for i in range(N):
            pos = run.uav_pos[k, i]
            if np.isnan(pos[0]):
                continue
            ax.plot(run.uav_pos[lo:k + 1, i, 0], run.uav_pos[lo:k + 1, i, 1], color=cols[i],
                    lw=0.8, alpha=0.6)
            sp = run.setpoints[k, i]
            if not np.isnan(sp[0]):
                ax.plot(*sp, marker="x", ms=6, color=cols[i])
            ax.plot(*pos, marker="o", ms=8, color=cols[i], mec=FAULT_COLOUR if i + 1 in hit
                    else "white", mew=2.5 if i + 1 in hit else 0.8, zorder=6)
            ax.annotate(str(i + 1), pos, xytext=(5, 5), textcoords="offset points", fontsize=8)
        notes = []
        for lb in active:
            if lb.type == "cn":
                a, b = lb.uavs
                pa, pb = run.uav_pos[k, a - 1], run.uav_pos[k, b - 1]
                if not (np.isnan(pa[0]) or np.isnan(pb[0])):
                    ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color=FAULT_COLOUR, ls="--", lw=1.5)
                    mid = (pa + pb) / 2
                    ax.plot(*mid, marker="X", ms=10, color=FAULT_COLOUR, zorder=7)
                notes.append(f"CN {a}-{b}")
            else:
                notes.append(f"{lb.type.upper()} {','.join(str(u) for u in lb.uavs)}")
        ax.set_xlim(target[0] - span, target[0] + span)
        ax.set_ylim(target[1] - span, target[1] + span)
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:.1f} s" + (f"  ({'; '.join(notes)})" if notes else
                                          "  (no fault)"), fontsize=9)
        ax.set_xlabel("east m", fontsize=8)
        ax.set_ylabel("north m", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(times):]:
        ax.set_visible(False)
    handles = [
        Line2D([], [], marker="*", color=TRUTH_COLOUR, ls="", ms=10, label="target"),
        Line2D([], [], marker="o", color="grey", ls="", label="follower (autopilot)"),
        Line2D([], [], marker="x", color="grey", ls="", label="its setpoint (slot)"),
        Line2D([], [], marker="o", color="grey", mec=FAULT_COLOUR, mew=2.5, ls="",
               label="follower under fault"),
        Line2D([], [], color=FAULT_COLOUR, ls="--", label="cut link (CN)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.suptitle(f"{sc.name}: formation around the target (last 5 s trails)", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    return _save(fig, path)


def trajectories(run: Any, path: Path) -> Path:
    """Truth and every follower's published estimate (Figs 2, 4, 6)."""
    plt = _plt()
    sc = run.scenario
    N = sc.n_uavs
    cols = _colours(N)
    e = _every(len(run.t_s))
    fig, (ax, axz) = plt.subplots(1, 2, figsize=(12, 5.2),
                                  gridspec_kw={"width_ratios": [1.3, 1]})
    for i in range(N):
        x = run.est_x[::e, i]
        ax.plot(x[:, 0], x[:, 1], color=cols[i], lw=0.9, label=f"UAV-{i + 1}")
    ax.plot(run.truth[::e, 0], run.truth[::e, 1], color=TRUTH_COLOUR, lw=1.6, ls="--",
            label="truth")
    by_onset: dict[float, list[str]] = {}
    for lb in run.labels:
        by_onset.setdefault(lb.onset_s, []).append(
            f"{lb.type.upper()} {'-'.join(str(u) for u in lb.uavs)}")
    for onset, names in by_onset.items():
        k = _step(run, onset)
        ax.plot(*run.truth[k, :2], marker="v", color=FAULT_COLOUR, ms=9)
        ax.annotate(f"{onset:g} s: " + ", ".join(names), run.truth[k, :2], xytext=(8, -4),
                    textcoords="offset points", fontsize=8, color=FAULT_COLOUR)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east m")
    ax.set_ylabel("north m")
    ax.set_title("target truth and each follower's estimate")
    ax.legend(fontsize=7, ncol=2)
    # the estimates differ from the truth by decimetres: show estimate - truth itself
    sel = (run.t_s >= sc.score_from_s - 1e-9)[::e]
    d = run.est_x[::e, :, :2] - run.truth[::e, None, :2]
    for i in range(N):
        axz.plot(d[sel, i, 0], d[sel, i, 1], color=cols[i], lw=0.6, alpha=0.8)
    axz.plot(0, 0, marker="+", ms=14, color=TRUTH_COLOUR)
    axz.set_aspect("equal", adjustable="datalim")
    axz.set_title(f"estimate - truth from {sc.score_from_s:g} s (scored window)")
    axz.set_xlabel("east error m")
    axz.set_ylabel("north error m")
    axz.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _vlines(ax: Any, labels: Sequence[Any], uav: int | None = None) -> None:
    for lb in labels:
        if uav is None or uav in lb.uavs:
            ax.axvline(lb.onset_s, color=FAULT_COLOUR, lw=0.8, ls="--")


def errors(run: Any, path: Path) -> Path:
    """Per follower, |z - x| where observed against |x_hat - x| (Figs 7-9)."""
    plt = _plt()
    sc = run.scenario
    N = sc.n_uavs
    ncol = 4 if N > 4 else N
    nrow = math.ceil(N / ncol)
    e = _every(len(run.t_s))
    t = run.t_s[::e]
    truth = run.truth[::e, :2]
    meas = np.linalg.norm(run.z[::e] - truth[:, None, :], axis=-1)
    est = np.linalg.norm(run.est_x[::e, :, :2] - truth[:, None, :], axis=-1)
    top = np.nanpercentile(meas, 99.5) if np.any(~np.isnan(meas)) else 10.0
    top = float(max(top, np.nanmax(est) if np.any(~np.isnan(est)) else 0.0, 1.0))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.3 * ncol, 2.5 * nrow), sharex=True,
                             sharey=True, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= N:
            ax.set_visible(False)
            continue
        ax.plot(t, meas[:, i], ".", ms=1.5, color="0.6", label="measurement")
        ax.plot(t, est[:, i], color="C0", lw=1.0, label="estimate")
        _vlines(ax, run.labels, i + 1)
        ax.set_title(f"UAV-{i + 1}", fontsize=9)
        ax.set_ylim(0, top * 1.05)
        ax.tick_params(labelsize=7)
        if i % ncol == 0:
            ax.set_ylabel("error m", fontsize=8)
        if i >= N - ncol:
            ax.set_xlabel("t s", fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="upper right", markerscale=5)
    fig.suptitle("error in measurement (grey) and in estimation (blue); dashed: a fault "
                 "on this follower begins", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _save(fig, path)


def fdi_timeline(run: Any, path: Path) -> Path:
    """Labelled fault intervals against each follower's detections."""
    plt = _plt()
    from matplotlib.patches import Patch

    from fleettrack.core.types import VerdictState

    sc = run.scenario
    N = sc.n_uavs
    t1 = float(run.t_s[-1])
    fig, ax = plt.subplots(figsize=(11, 0.45 * N + 1.6))
    kind_colour = {1: "C1", 2: "C4", 3: "C2", 4: "C5", 5: "C7"}
    for lb in run.labels:
        end = min(lb.end_s, t1)
        for reporter, _peer in lb.reporters(N):
            ax.barh(reporter, end - lb.onset_s, left=lb.onset_s, height=0.7,
                    color=FAULT_COLOUR, alpha=0.18, lw=0)
    open_: dict[tuple[int, int, int], float] = {}
    spans: list[tuple[int, int, float, float]] = []
    for t, reporter, kind, state, _subject, peer in sorted(run.verdicts, key=lambda v: v[0]):
        key = (reporter, int(kind), peer)
        if state is VerdictState.DETECTED:
            open_.setdefault(key, t)
        elif key in open_:
            spans.append((reporter, int(kind), open_.pop(key), t))
    spans += [(r, kd, t0, t1) for (r, kd, _p), t0 in open_.items()]
    for reporter, kind, t0, tend in spans:
        c = kind_colour.get(kind, "C0")
        ax.plot([t0, max(tend, t0 + sc.dt_s)], [reporter, reporter], color=c, lw=4,
                solid_capstyle="butt")
        ax.plot(t0, reporter, marker="|", ms=12, color=c)
    ax.set_yticks(range(1, N + 1))
    ax.set_yticklabels([f"UAV-{i}" for i in range(1, N + 1)])
    ax.set_ylim(N + 0.7, 0.3)
    ax.set_xlim(0, t1)
    ax.set_xlabel("t s")
    from fleettrack.core.types import FaultKind

    handles = [Patch(color=FAULT_COLOUR, alpha=0.18, label="labelled fault (should flag)")]
    seen = {kind for _r, kind, _a, _b in spans}
    handles += [Patch(color=kind_colour[k.value], label=f"flagged {k.name}")
                for k in FaultKind if k.value in kind_colour and k.value in seen]
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18),
              ncol=len(handles), frameon=False)
    ax.set_title("fault detection and isolation: labels against detections per follower",
                 fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def summary_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """The per-follower score table as text cells (shared by the PNG and the HTML)."""

    def f(v: Any, d: int = 3) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    def interval(u: dict) -> str:  # the NEES's 99 % interval; "!" marks a NEES outside it
        iv = u.get("nees_interval")
        if not iv:
            return "-"
        return f"{iv[0]:.2f}-{iv[1]:.2f}" + (" !" if u.get("nees_consistent") is False else "")

    head = ["UAV", "meas RMSE m", "est RMSE m", "x centralized", "NEES", "NEES 99 %",
            "slot err m (median)", "estimates"]
    rows = []
    for u in summary["uavs"]:
        rows.append([str(u["id"]), f(u["rmse_measurement_m"]), f(u["rmse_estimate_m"]),
                     f(u.get("ratio_to_centralized"), 2), f(u["nees"], 2), interval(u),
                     f(u.get("formation_median_m"), 2), str(u.get("estimates_published", "-"))])
    m = summary["mean"]
    rows.append(["mean", f(m["rmse_measurement_m"]), f(m["rmse_estimate_m"]),
                 f(m.get("ratio_to_centralized"), 2), f(m["nees"], 2), "", "", ""])
    return head, rows


def summary_table(summary: dict, path: Path) -> Path:
    fig, _ = summary_figure(summary)
    return _save(fig, path)


def summary_figure(summary: dict) -> tuple[Any, Any]:
    """The score table as a figure: (figure, its matplotlib table)."""
    plt = _plt()
    head, rows = summary_rows(summary)
    fig, ax = plt.subplots(figsize=(9, 0.32 * (len(rows) + 3) + 0.6))
    ax.axis("off")
    table = ax.table(cellText=rows, colLabels=head, loc="center", cellLoc="right")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    for j in range(len(head)):
        table[0, j].set_text_props(weight="bold")
        table[len(rows), j].set_text_props(weight="bold")
    # each column as wide as its widest cell (bold header included), so no header is cut
    table.auto_set_column_width(list(range(len(head))))
    table.scale(1, 1.3)
    cent = summary.get("centralized", {}).get("rmse_m")
    lo, hi = summary["score_window_s"]
    ax.set_title(f"{summary.get('scenario', '?')}: scored {lo:g}-{hi:g} s; centralized KF "
                 f"{'-' if cent is None else f'{cent:.3f}'} m", fontsize=10)
    fig.tight_layout()
    return fig, table


FIGURES = {
    "topview.png": top_view,
    "trajectories.png": trajectories,
    "errors.png": errors,
    "fdi.png": fdi_timeline,
}


def render_all(run: Any, summary: dict, out_dir: Path) -> dict[str, Path]:
    """Every figure into `out_dir`; returns name -> path."""
    import warnings

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        # all-NaN columns (a follower that never observed) are expected, not an error
        warnings.filterwarnings("ignore", "All-NaN slice encountered", RuntimeWarning)
        for name, draw in FIGURES.items():
            paths[name] = draw(run, out_dir / name)
        paths["summary.png"] = summary_table(summary, out_dir / "summary.png")
    return paths
