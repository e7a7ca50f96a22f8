"""metrics.json -> Markdown tables and a per-object figure; atomic writes of the eval folder."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
from matplotlib.figure import Figure

from engine.evaluation.config import completion_ratio_key, threshold_label
from engine.evaluation.error_meshes import legend_markdown
from kernels.common.atomic_io import write_json, write_text, write_with


def _cell(value, digits: int = 2) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _cr_keys(metrics: dict) -> list[float]:
    return list(metrics["config"]["thresholds_m"])


def markdown_tables(metrics: dict) -> str:
    """The paper's Table 1 layout (seen: Acc, Comp; whole: Acc, Comp, CRs) for both protocols,
    then per-object rows (surface protocol) and the scene level."""
    thresholds = _cr_keys(metrics)
    cr_headers = [f"CR {threshold_label(t)} %" for t in thresholds]
    header = ["", "Seen Acc cm", "Seen Comp cm", "Whole Acc cm", "Whole Comp cm"] + cr_headers
    rule = ["---"] * len(header)

    def row(label: str, seen: dict, whole: dict) -> list[str]:
        return [label, _cell(seen["acc_cm"]), _cell(seen["comp_cm"]), _cell(whole["acc_cm"]),
                _cell(whole["comp_cm"])] + [_cell(whole[completion_ratio_key(t)], 1) for t in thresholds]

    def table(rows: list[list[str]]) -> str:
        return "\n".join("| " + " | ".join(r) + " |" for r in [header, rule] + rows)

    means = metrics["object_mean"]
    whole_surface = means["surface"]["whole"]
    lines = [f"**Object level** — mean over {whole_surface['n_objects']} GT objects "
             f"({whole_surface['n_reconstructed']} reconstructed; missing: {whole_surface['missing_ids'] or 'none'}; "
             "Acc/Comp over reconstructed objects, CR over all). Method: "
             f"{metrics.get('method')}, run `{metrics['run']}`.", "",
             table([row(f"mean ({protocol})", means[protocol]["seen"], means[protocol]["whole"])
                    for protocol in ("surface", "vertex")]), "",
             "**Per object** (surface protocol)", ""]
    object_rows = []
    for key, entry in sorted(metrics["objects"].items(), key=lambda item: int(item[0])):
        label = f"{key} {entry['name']}" + ("" if entry["reconstructed"] else " (missing)")
        object_rows.append(row(label, entry["surface"]["seen"], entry["surface"]["whole"])
                           + [_cell(entry.get("seen_gt_area_pct"), 1)])
    lines.append("\n".join("| " + " | ".join(r) + " |"
                           for r in [header + ["Seen GT area %"], rule + ["---"]] + object_rows))
    lines += ["", "Seen GT area: the share of the object's GT surface the evaluated frames show (within tau); "
              "a method without priors completes the rest only by inference, so whole CR far above it is "
              "completion of unseen parts."]
    scene = metrics.get("scene")
    if scene:
        lines += ["", f"**Scene level** ({scene['includes']})", "",
                  table([row(protocol, scene[protocol]["seen"], scene[protocol]["whole"])
                         for protocol in ("surface", "vertex")])]
    background = metrics.get("background")
    if background:
        lines += ["", f"**Background** ({background['includes']})", "",
                  table([row(protocol, background[protocol]["seen"], background[protocol]["whole"])
                         for protocol in ("surface", "vertex")])]
    lines += ["", "surface: " + metrics["protocols"]["surface"] + "; vertex: " + metrics["protocols"]["vertex"]
              + f"; seen parts culled with tau = {100 * metrics['config']['tau_object_m']:g} cm (objects), "
              f"{100 * metrics['config']['tau_scene_m']:g} cm (scene)."]
    if metrics.get("error_meshes"):
        lines += ["", legend_markdown(metrics["error_meshes"]).rstrip("\n")]
    return "\n".join(lines) + "\n"


def per_object_figure(metrics: dict, path: Path) -> None:
    """Bar charts per object: accuracy and completion (cm), completion ratios (%), surface protocol."""
    entries = sorted(metrics["objects"].items(), key=lambda item: int(item[0]))
    labels = [f"{k}\n{e['name']}" for k, e in entries]
    x = np.arange(len(entries))
    thresholds = _cr_keys(metrics)

    def values(part: str, key: str) -> np.ndarray:
        return np.array([np.nan if e["surface"][part][key] is None else e["surface"][part][key] for _, e in entries])

    figure = Figure(figsize=(max(6.0, 0.6 * len(entries) + 2), 7))
    axes = figure.subplots(2, 1, sharex=True)
    width = 0.2
    bars = [("seen", "acc_cm", "seen accuracy"), ("seen", "comp_cm", "seen completion"),
            ("whole", "acc_cm", "whole accuracy"), ("whole", "comp_cm", "whole completion")]
    for offset, (part, key, name) in enumerate(bars):
        axes[0].bar(x + (offset - 1.5) * width, values(part, key), width, label=name)
    axes[0].set_ylabel("distance (cm)")
    axes[0].legend(fontsize=8)
    cr_width = 0.8 / len(thresholds)
    for offset, threshold in enumerate(thresholds):
        axes[1].bar(x + (offset - (len(thresholds) - 1) / 2) * cr_width,
                    values("whole", completion_ratio_key(threshold)), cr_width,
                    label=f"whole CR {threshold_label(threshold)}")
    axes[1].set_ylabel("completion ratio (%)")
    axes[1].set_ylim(0, 100)
    axes[1].legend(fontsize=8)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    figure.suptitle(f"per-object metrics (surface protocol), method {metrics.get('method')}")
    save_figure(figure, path)


def save_figure(figure: Figure, path: str | Path) -> None:
    """The figure, laid out, as a 120 dpi PNG (atomic write)."""
    figure.tight_layout()
    write_with(Path(path), lambda tmp: figure.savefig(tmp, dpi=120, format="png"))


def write_result(out_dir: str | Path, names: dict[str, str], result: dict, markdown: str,
                 draw: Callable[[dict, Path], None]) -> dict[str, Path]:
    """`result` as JSON, `markdown` and the figure `draw(result, path)` saves, into `out_dir` under
    `names` {"json", "markdown", "figure"} (atomic writes); returns their paths by the same keys."""
    out_dir = Path(out_dir)
    paths = {kind: out_dir / names[kind] for kind in ("json", "markdown", "figure")}
    write_json(paths["json"], result)
    write_text(paths["markdown"], markdown)
    draw(result, paths["figure"])
    return paths


def write_outputs(metrics: dict, out_dir: str | Path) -> dict[str, Path]:
    """Write metrics.json, metrics.md and per_object.png into `out_dir` (atomically); return their paths."""
    return write_result(out_dir, {"json": "metrics.json", "markdown": "metrics.md", "figure": "per_object.png"},
                        metrics, markdown_tables(metrics), per_object_figure)
