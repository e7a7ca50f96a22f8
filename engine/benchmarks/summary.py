"""What the benchmarks that map and evaluate share: the mapper config of their flags, the summary row
of an evaluated run and its Markdown cells (quality, priors and growth-ablation tables)."""
from __future__ import annotations

from engine.config import MapperConfig, load_config
from engine.evaluation.config import completion_ratio_key, threshold_label

PARTS = ("seen", "whole")


def mapper_config(preset: str, config_path: str | None, backend: str, seed: int, **overrides) -> MapperConfig:
    """The MapperConfig of `--preset paper|fast`, `--config FILE`, `--backend`, `--seed` and further
    `load_config` overrides (applied before validation)."""
    return load_config(config_path, preset=None if preset == "paper" else preset, backend=backend, seed=seed,
                       **overrides)


def summary_row(metrics: dict, timings: dict, thresholds_m) -> dict:
    """The table's numbers of one run: object means (surface protocol) on seen and whole parts."""
    row = {}
    for part in PARTS:
        mean = metrics["object_mean"]["surface"][part]
        row[f"{part}_acc_cm"] = mean["acc_cm"]
        row[f"{part}_comp_cm"] = mean["comp_cm"]
        for threshold in thresholds_m:
            row[f"{part}_cr_{threshold_label(threshold)}_pct"] = mean[completion_ratio_key(threshold)]
    whole = metrics["object_mean"]["surface"]["whole"]
    row["n_objects"], row["n_reconstructed"] = whole["n_objects"], whole["n_reconstructed"]
    row["ms_per_frame"] = timings["mean"].get("total_ms")
    return row


def metric_columns(thresholds_m) -> list[tuple[str, str]]:
    """(key, header) of the accuracy / completion / completion-ratio columns, seen then whole."""
    result = []
    for part in PARTS:
        result += [(f"{part}_acc_cm", f"{part} Acc cm"), (f"{part}_comp_cm", f"{part} Comp cm")]
        result += [(f"{part}_cr_{threshold_label(t)}_pct", f"{part} CR {threshold_label(t)} %") for t in thresholds_m]
    return result


def columns(thresholds_m) -> list[tuple[str, str]]:
    """(key, header) of the table's columns: metrics, time, objects reconstructed."""
    return metric_columns(thresholds_m) + [("ms_per_frame", "ms/frame"), ("n_reconstructed", "objects rec./GT")]


def format_cell(key: str, row: dict, integer_keys=("ms_per_frame",)) -> str:
    """One table cell of a benchmark row: counts as 'n/N', times and counts as integers,
    percentages with one decimal, distances with two; missing or NaN values as '—'."""
    value = row.get(key)
    if key == "n_reconstructed":
        return f"{row['n_reconstructed']}/{row['n_objects']}"
    if value is None or value != value:
        return "—"
    if key in integer_keys:
        return f"{value:.0f}"
    if "_cr_" in key or key.endswith("_pct"):
        return f"{value:.1f}"
    return f"{value:.2f}"
