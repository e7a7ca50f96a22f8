"""`plots/` of a run folder, made from the run's own files alone (any finished or killed run):

  plots/losses.png    per-model loss terms (depth, colour, mask, total) over the frames (losses.jsonl)
  plots/timings.png   ms per frame by phase, stacked (timings.json)
  plots/objects.png   objects over time: created, boxes grown, initialised from the library
                      (losses.jsonl; priors.json where the run used a library)
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kernels.common.atomic_io import write_with

LOSS_TERMS = ("depth", "colour", "mask", "total")
"""Order of the values of a losses.jsonl loss entry."""


def _model_label(key: str) -> str:
    return "background" if int(key) == 0 else f"obj_{key}"


def _save(figure, path: Path) -> Path:
    import matplotlib.pyplot as plt

    figure.tight_layout()
    write_with(path, lambda tmp: figure.savefig(tmp, format="png", dpi=100))
    plt.close(figure)
    return path


def _read_loss_rows(run_dir: Path) -> list[dict]:
    path = run_dir / "losses.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_losses(rows: list[dict], path: Path) -> Path | None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    series: dict[str, tuple[list, list]] = {}
    for row in rows:
        for key, values in row.get("losses", {}).items():
            frames, terms = series.setdefault(key, ([], []))
            frames.append(row["frame"])
            terms.append(values)
    if not series:
        return None
    figure, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for term_index, (axis, term) in enumerate(zip(axes.ravel(), LOSS_TERMS)):
        for key in sorted(series, key=int):
            frames, terms = series[key]
            axis.plot(frames, np.asarray(terms)[:, term_index], label=_model_label(key), linewidth=1)
        axis.set_yscale("log")
        axis.set_title(f"{term} loss (last step of each frame)")
        axis.set_xlabel("frame")
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0, 0].legend(fontsize=7, ncol=2)
    return _save(figure, path)


def plot_timings(timings: dict, path: Path) -> Path | None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    rows = timings.get("per_frame", [])
    if not rows:
        return None
    phases = sorted({phase for row in rows for phase in row if phase != "frame"})
    frames = [row.get("frame", i) for i, row in enumerate(rows)]
    stacks = [[row.get(phase, 0.0) for row in rows] for phase in phases]
    means = timings.get("mean", {})
    labels = [f"{phase} ({means.get(f'{phase}_ms', float(np.mean(stack))):.0f} ms mean)"
              for phase, stack in zip(phases, stacks)]
    figure, axis = plt.subplots(figsize=(10, 4.5))
    axis.stackplot(frames, stacks, labels=labels)
    totals = np.sum(stacks, axis=0)
    # A kernel compile or a registration can take 100x a usual frame: clip the axis to keep the
    # usual frames readable and write the clipped totals on the plot.
    top = 3.0 * float(np.median(totals))
    if totals.max() > top > 0:
        axis.set_ylim(0, top)
        for frame, total in zip(frames, totals):
            if total > top:
                axis.annotate(f"{total / 1e3:.1f} s", (frame, top), xytext=(0, -12), textcoords="offset points",
                              ha="center", fontsize=7)
    axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axis.set_xlabel("frame")
    axis.set_ylabel("ms")
    axis.set_title(f"ms per frame by phase ({timings.get('method', '?')}, {timings.get('backend', '?')}; "
                   f"{means.get('total_ms', 0.0):.0f} ms/frame mean)")
    axis.legend(fontsize=8, loc="upper right")
    return _save(figure, path)


def objects_over_time(rows: list[dict], priors: dict | None) -> tuple[list, np.ndarray, list, list]:
    """(frames, objects created so far, boxes grown in the frame, objects initialised from the library
    so far) per losses.jsonl row; the background model (id 0) is not counted. Library outcomes come
    from priors.json when given, else from the rows' `priors` attempts."""
    frames = [row["frame"] for row in rows]
    created = np.cumsum([len([i for i in row.get("created", []) if int(i) != 0]) for row in rows])
    grew = [len([i for i in row.get("grew", []) if int(i) != 0]) for row in rows]
    if priors is not None:
        attempts = [attempt for status in priors.values() for attempt in status["attempts"]]
    else:
        attempts = [attempt for row in rows for attempt in row.get("priors", [])]
    initialised_at = [attempt["frame_index"] for attempt in attempts if attempt["success"]]
    initialised = [sum(1 for f in initialised_at if f <= frame) for frame in frames]
    return frames, created, grew, initialised


def plot_objects(rows: list[dict], priors: dict | None, path: Path) -> Path | None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    if not rows:
        return None
    frames, created, grew, initialised = objects_over_time(rows, priors)
    figure, axis = plt.subplots(figsize=(10, 4))
    axis.step(frames, created, where="post", label="objects created (total)")
    axis.step(frames, initialised, where="post", label="initialised from the library (total)")
    axis.bar(frames, grew, width=0.8, alpha=0.4, color="tab:green", label="boxes grown this frame")
    axis.set_xlabel("frame")
    axis.set_ylabel("objects")
    axis.set_title("objects over time")
    axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axis.yaxis.set_major_locator(MaxNLocator(integer=True))
    axis.legend(fontsize=8, loc="upper left")
    return _save(figure, path)


def plot_run(run_dir: str | Path) -> list[Path]:
    """Write RUN/plots/*.png from RUN's timings.json, losses.jsonl and priors.json; returns the paths
    written (a plot without data, e.g. losses of a TSDF run, is left out)."""
    import matplotlib

    matplotlib.use("Agg")
    run_dir = Path(run_dir)
    folder = run_dir / "plots"
    rows = _read_loss_rows(run_dir)
    timings_file, priors_file = run_dir / "timings.json", run_dir / "priors.json"
    timings = json.loads(timings_file.read_text()) if timings_file.is_file() else {}
    priors = json.loads(priors_file.read_text()) if priors_file.is_file() else None
    written = [plot_losses(rows, folder / "losses.png"), plot_timings(timings, folder / "timings.png"),
               plot_objects(rows, priors, folder / "objects.png")]
    return [path for path in written if path is not None]
