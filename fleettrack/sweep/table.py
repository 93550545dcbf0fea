"""The tidy table: one row per cell, axes as columns named by their dotted field.

Rows are flattened montecarlo summaries. The figures are copied as they are
(float64 in, float64 out: Parquet keeps them bit for bit, and the CSV writes
each as its shortest round-trip decimal). Non-scalar axis values (lists,
tables) are written as JSON text so that both formats can hold them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

TRACKING_COLUMNS = (
    "mean_rmse_estimate_m",
    "mean_rmse_measurement_m",
    "centralized_rmse_m",
    "ratio_to_centralized",
    "worst_ratio_to_centralized",
    "nees",
    "nees_inconsistent_followers",
    "false_alarms_per_10k_steps",
    "false_alarms_loc_per_10k_steps",
    "false_alarms_cn_per_10k_steps",
    "false_alarms_sensor_per_10k_steps",
)
FAULT_FIGURES = (
    "detected_fraction",
    "detected_within_1s_fraction",
    "median_delay_s",
    "p95_delay_s",
    "isolated_fraction",
)
SENSOR_FAULT_FIGURES = (  # only sensor faults have them (montecarlo's fault-free second pass)
    "rmse_after_isolation_m",
    "fault_free_rmse_m",
    "after_isolation_ratio_to_fault_free",
)


def flatten(summary: dict[str, Any]) -> dict[str, Any]:
    """montecarlo's summary -> the metric columns of one row (faults as fault{i}_...)."""
    m = summary["mean"]
    fdi = summary.get("fdi") or {"false_alarms_per_10k_steps": None,
                                 "false_alarms_by_kind_per_10k_steps": {}, "faults": []}
    by_kind = fdi["false_alarms_by_kind_per_10k_steps"]
    row: dict[str, Any] = {
        "mean_rmse_estimate_m": m["rmse_estimate_m"],
        "mean_rmse_measurement_m": m["rmse_measurement_m"],
        "centralized_rmse_m": summary["centralized"]["rmse_m"],
        "ratio_to_centralized": m["ratio_to_centralized"],
        "worst_ratio_to_centralized": m["worst_ratio_to_centralized"],
        "nees": m["nees"],
        # followers whose NEES lies outside its 99 % interval (docs/consistency.md)
        "nees_inconsistent_followers": (len(m["nees_inconsistent_uavs"])
                                        if "nees_inconsistent_uavs" in m else None),
        "false_alarms_per_10k_steps": fdi["false_alarms_per_10k_steps"],
        "false_alarms_loc_per_10k_steps": by_kind.get("LOC"),
        "false_alarms_cn_per_10k_steps": by_kind.get("CN"),
        "false_alarms_sensor_per_10k_steps": by_kind.get("SENSOR"),
    }
    fusion = summary.get("fusion")
    if fusion is not None:  # the rounds flown (fusion.budget may have chosen fewer)
        row["rounds"] = fusion.get("rounds", fusion["iterations"])
        row["rule"] = fusion["rule"]  # flown: an axis may set the whole [fusion]
        row["encoding"] = fusion.get("encoding", "float64")  # fusion.budget may choose it
    radio = summary.get("radio")
    if radio is not None:  # a scenario with a [radio]: what each follower sent, and drops
        row["bytes_per_s_per_follower"] = radio["bytes_per_s_per_follower"]["mean"]
        row["bytes_per_follower_per_step"] = radio["bytes_per_follower_per_step"]
        row["dropped_or_late_fraction"] = radio["dropped_or_late_fraction"]
    for i, f in enumerate(fdi["faults"]):
        p = f"fault{i}_"
        row[p + "type"] = f["type"]
        uav = f["uav"]
        row[p + "uav"] = ",".join(str(u) for u in uav) if isinstance(uav, list) else str(uav)
        row[p + "onset_s"] = f["onset_s"]
        for name in FAULT_FIGURES:
            row[p + name] = f.get(name)
        for name in SENSOR_FAULT_FIGURES:
            if name in f:
                row[p + name] = f[name]
    return row


def cell_row(index: int, values: Sequence[tuple[str, Any]], runs: int, seed: int,
             summary: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"cell": index}
    for field_name, v in values:
        row[field_name] = v
    row["runs"] = runs
    row["seed"] = seed
    row.update(flatten(summary))
    return row


def columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    """Every key of every row, in first-seen order (cells with more faults add columns)."""
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    return list(seen)


def column_values(rows: Sequence[dict[str, Any]], name: str) -> list[Any]:
    """One column, typed so Arrow can hold it: ints with floats become floats,
    anything non-scalar (or a mix of kinds) becomes JSON text."""
    vals = [r.get(name) for r in rows]
    present = [v for v in vals if v is not None]
    kinds = {type(v) for v in present}
    if kinds <= {bool} or kinds <= {str} or kinds <= {int} or kinds <= {float}:
        return vals
    if kinds <= {int, float}:
        return [None if v is None else float(v) for v in vals]
    return [None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in vals]


def to_arrow(rows: Sequence[dict[str, Any]]) -> Any:
    import pyarrow as pa

    names = columns(rows)
    return pa.table({n: pa.array(column_values(rows, n)) for n in names})


def write(rows: Sequence[dict[str, Any]], out_dir: Path, stem: str = "results"
          ) -> tuple[Path, Path]:
    """results.parquet and results.csv in `out_dir`, each written whole then renamed."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    table = to_arrow(sorted(rows, key=lambda r: r["cell"]))
    parquet = out_dir / f"{stem}.parquet"
    csv = out_dir / f"{stem}.csv"
    tmp = out_dir / f".{stem}.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, parquet)
    tmp = out_dir / f".{stem}.csv.tmp"
    pcsv.write_csv(table, tmp)
    os.replace(tmp, csv)
    return parquet, csv


def read(out_dir: Path, stem: str = "results") -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    path = out_dir / f"{stem}.parquet"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no sweep table here (run `fleettrack sweep` first)")
    return list(pq.read_table(path).to_pylist())
