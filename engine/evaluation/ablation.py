"""Grid-interpolation ablation (paper §4.3 "Feature grid interpolation", its figure
`fig:grid_interpolation`): completion ratio at 1 cm on seen parts, in a window of frames before
and after every bounding-box growth, when the grids are interpolated into the grown box versus
re-initialised (`objects.reinitialise_on_growth`).

Protocol:

1. the mapper runs twice on one sequence, identical but for `reinitialise_on_growth`, writing
   intermediate meshes every `mesh_every` frames (`meshing.every_n_frames`; the runs are made by
   `engine.benchmarks.growth_ablation`, this module only evaluates them;
   `<run>/meshes_frame_<n>/obj_<id>.ply` is the model after frames 0..n-1, `<run>/meshes/` after
   the last frame);
2. every intermediate mesh of every object is evaluated on the parts *seen so far*: the GT and the
   mesh are culled with frames 0..n-1 only (the same rule and tau as `engine.evaluation.metrics`;
   one pass over the video gives each point's first seeing frame, so all n cost one pass);
3. growth events come from the run's losses.jsonl ("grew" ids at frame g; the background, id 0,
   is left out); a mesh at n lies at offset k = n - 1 - g from the event (k = 0: right after the
   growth frame and its optimisation steps); offsets in [-window_before, window_after] are kept;
4. per offset, the values over all (object, event) pairs are summarised: mean, median and the 20th
   / 80th percentiles (the paper plots the median with the 20-80 % band). An object that exists
   (created before n) but holds no surface counts 0 %; one not yet created is left out.

Evaluation is kept cheap with coarse sample densities (`GrowthAblationConfig`); it is a relative
comparison of the two variants, not the paper's headline numbers.
"""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Callable

import numpy as np
from matplotlib.figure import Figure

from engine.datasets import open_sequence
from engine.evaluation.config import completion_ratio_key, threshold_label
from engine.evaluation.metrics import EvaluationError, PreparedMesh, surface_metrics
from engine.evaluation.report import save_figure, write_result
from engine.evaluation.run import load_mesh, read_run_config, resolve_sequence_dir
from engine.evaluation.visibility import SeenOracle

SNAPSHOT_DIR = re.compile(r"^meshes_frame_(\d+)$")
OBJECT_MESH = re.compile(r"^obj_(\d+)\.ply$")


@dataclasses.dataclass(frozen=True)
class GrowthAblationConfig:
    """Settings of the grid-interpolation ablation."""

    window_before: int = 6
    """Frames before each growth kept in the curves (offsets -window_before..-1)."""
    window_after: int = 10
    """Frames after each growth kept in the curves (offsets 0..window_after)."""
    mesh_every: int = 2
    """Intermediate meshes every n frames (the curves' frame spacing per event)."""
    threshold_m: float = 0.01
    """Completion-ratio threshold, metres (paper: 1 cm)."""
    density_per_m2: float = 2.0e4
    """Surface samples per m^2 on GT and intermediate meshes (2 per cm^2: coarse, for speed)."""
    max_edge_m: float = 0.02
    """Meshes are subdivided to edges <= this before culling, metres."""
    tau_m: float = 0.02
    """Seen-part culling tolerance, metres (paper: 2 cm for objects)."""
    frame_stride: int = 1
    """Cull with every n-th frame (1 = all)."""
    max_points: int = 2_000_000
    """Upper bound on samples per mesh."""
    seed: int = 0
    """Surface-sampling seed."""
    backend: str = "cpu"
    """Where the culling kernel runs: 'cpu' or 'gpu'."""

    def __post_init__(self) -> None:
        for name in ("window_before", "window_after"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a non-negative number of frames, got {getattr(self, name)}")
        if int(self.mesh_every) != self.mesh_every or self.mesh_every < 1:
            raise ValueError(f"mesh_every must be a positive number of frames, got {self.mesh_every}")
        for name in ("threshold_m", "density_per_m2", "max_edge_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.tau_m >= 0:
            raise ValueError(f"tau_m must be >= 0 metres, got {self.tau_m}")

    @property
    def offsets(self) -> list[int]:
        return list(range(-self.window_before, self.window_after + 1))


@dataclasses.dataclass(frozen=True)
class RunHistory:
    """What one run tells about its objects over time."""

    frames: int
    created: dict[int, int]
    """instance id -> frame at which the object was created."""
    growths: list[tuple[int, int]]
    """(frame, instance id) of every box growth of an object (not the background)."""
    snapshots: dict[int, dict[int, Path]]
    """n (frames processed) -> instance id -> mesh file after frames 0..n-1."""


def read_history(run_dir: str | Path) -> RunHistory:
    """Growth events (losses.jsonl), object creation frames and intermediate meshes of a run."""
    run_dir = Path(run_dir)
    config = read_run_config(run_dir)
    frames = int(config["dataset"].get("frames") or 0)
    losses_path = run_dir / "losses.jsonl"
    if not losses_path.is_file():
        raise EvaluationError(f"{run_dir}: losses.jsonl not found (not a run of method 'ours'?)")
    created: dict[int, int] = {}
    growths: list[tuple[int, int]] = []
    for line_number, line in enumerate(losses_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            frame = int(row["frame"])
            row_created, row_grew = row["created"], row["grew"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
            raise EvaluationError(f"{losses_path}:{line_number}: expected a JSON row with frame, created, grew "
                                  f"({type(error).__name__}: {error})") from error
        for instance_id in row_created:
            if int(instance_id) != 0:
                created.setdefault(int(instance_id), frame)
        growths += [(frame, int(i)) for i in row_grew if int(i) != 0]
    if not frames:
        raise EvaluationError(f"{run_dir / 'config.json'}: dataset.frames is missing")
    # The run writes a snapshot folder only when some object holds a surface; an expected but
    # absent folder therefore means "no object has a surface yet" (every existing object 0 %).
    every = int(config.get("mapper", {}).get("meshing", {}).get("every_n_frames") or 0)
    snapshots: dict[int, dict[int, Path]] = {n: {} for n in range(every, frames, every)} if every else {}
    for folder in sorted(run_dir.iterdir()):
        match = SNAPSHOT_DIR.match(folder.name)
        if match and folder.is_dir() and int(match.group(1)) < frames:
            snapshots[int(match.group(1))] = _object_meshes(folder)
    snapshots[frames] = _object_meshes(run_dir / "meshes")
    return RunHistory(frames=frames, created=created, growths=growths, snapshots=dict(sorted(snapshots.items())))


def _object_meshes(folder: Path) -> dict[int, Path]:
    if not folder.is_dir():
        return {}
    return {int(m.group(1)): path for path in sorted(folder.iterdir()) if (m := OBJECT_MESH.match(path.name))}


def seen_completion_curves(run_dirs: dict[str, str | Path], gt_dir: str | Path,
                           config: GrowthAblationConfig = GrowthAblationConfig(), *,
                           progress: Callable[[str], None] | None = None) -> dict[str, dict]:
    """Per run: {"history": RunHistory, "curves": {id: {n: CR % or None}}} with CR at
    `threshold_m` on the parts seen in frames 0..n-1 of every intermediate mesh.

    All runs must come from the same sequence: one culling pass serves them all. None: the
    object has no GT point seen by frame n, or does not exist yet.
    """
    say = progress or (lambda message: None)
    histories = {name: read_history(path) for name, path in run_dirs.items()}
    configs = {name: read_run_config(Path(path)) for name, path in run_dirs.items()}
    sequence_dirs = {name: resolve_sequence_dir(Path(gt_dir), c).resolve() for name, c in configs.items()}
    if len(set(sequence_dirs.values())) != 1:
        raise EvaluationError(f"the runs were made from different sequences: {sequence_dirs}")
    sequence = open_sequence(next(iter(sequence_dirs.values())))
    gt_info = {info.instance_id: info for info in sequence.objects}
    settings = dict(density_per_m2=config.density_per_m2, max_edge_m=config.max_edge_m,
                    max_points=config.max_points)
    gt = {k: PreparedMesh.from_mesh(load_mesh(Path(info.mesh), f"GT object {k}"), seed=config.seed + k,
                                    what=f"GT object {k} ({info.name})", **settings)
          for k, info in sorted(gt_info.items())}
    say(f"preparing {sum(len(m) for h in histories.values() for m in h.snapshots.values())} intermediate meshes")
    rec: dict[tuple[str, int, int], PreparedMesh | None] = {}
    for name, history in histories.items():
        for n, meshes in history.snapshots.items():
            for k, path in meshes.items():
                if k not in gt:
                    raise EvaluationError(f"{path}: object {k} is not a ground-truth object of {sequence.path}")
                rec[(name, n, k)] = PreparedMesh.optional(load_mesh(path, f"{name} object {k} after {n} frames"),
                                                          seed=config.seed + k, what=str(path), **settings)
    present = [key for key, mesh in rec.items() if mesh is not None]
    last_frame = max(h.frames for h in histories.values())
    oracle = SeenOracle(sequence, frame_stride=config.frame_stride, backend=config.backend, max_frames=last_frame)
    say(f"first-seen frames of GT and meshes over {min(len(sequence), last_frame)} frames")
    first = oracle.first_seen_groups([([gt[k].visibility_queries() for k in gt]
                                       + [rec[key].visibility_queries() for key in present], config.tau_m)])[0]
    gt_first = dict(zip(gt, first[:len(gt)]))
    rec_first = dict(zip(present, first[len(gt):]))
    key = completion_ratio_key(config.threshold_m)
    result = {}
    for name, history in histories.items():
        curves: dict[int, dict[int, float | None]] = {k: {} for k in gt}
        for n, meshes in history.snapshots.items():
            for k in gt:
                created = history.created.get(k)
                gt_seen = gt_first[k] < n
                if created is None or created >= n or not gt_seen.any():
                    curves[k][n] = None
                    continue
                mesh = rec.get((name, n, k))
                visibility = None if mesh is None else mesh.split_visibility(rec_first[(name, n, k)] < n)
                metrics = surface_metrics(mesh, gt[k], gt_visibility=gt[k].split_visibility(gt_seen),
                                          rec_visibility=visibility, thresholds_m=(config.threshold_m,),
                                          parts=("seen",))
                curves[k][n] = metrics["seen"][key]
        result[name] = {"history": history, "curves": curves}
    return result


def aligned_values(history: RunHistory, curves: dict[int, dict[int, float | None]],
                   config: GrowthAblationConfig) -> dict[int, list[float]]:
    """offset -> the CR values of all (object, growth event) pairs with a mesh at that offset."""
    values: dict[int, list[float]] = {offset: [] for offset in config.offsets}
    for frame, instance_id in history.growths:
        curve = curves.get(instance_id, {})
        for n, value in curve.items():
            offset = n - 1 - frame
            if value is not None and offset in values:
                values[offset].append(float(value))
    return values


def summarise(values: dict[int, list[float]]) -> dict[str, dict]:
    """offset (as a string key) -> {n, mean, median, p20, p80} (None where no value)."""
    summary = {}
    for offset, entries in values.items():
        if entries:
            array = np.asarray(entries)
            summary[str(offset)] = {"n": len(entries), "mean": float(array.mean()), "median": float(np.median(array)),
                                    "p20": float(np.percentile(array, 20)), "p80": float(np.percentile(array, 80))}
        else:
            summary[str(offset)] = {"n": 0, "mean": None, "median": None, "p20": None, "p80": None}
    return summary


def evaluate_ablation(run_dirs: dict[str, str | Path], gt_dir: str | Path,
                      config: GrowthAblationConfig = GrowthAblationConfig(), *, progress=None) -> dict:
    """The ablation.json dict for runs {"interpolate": dir, "reinitialise": dir} of one sequence."""
    curves = seen_completion_curves(run_dirs, gt_dir, config, progress=progress)
    variants = {}
    for name, entry in curves.items():
        history = entry["history"]
        variants[name] = {
            "run": str(Path(run_dirs[name]).resolve()),
            "growth_events": [[frame, instance_id] for frame, instance_id in history.growths],
            "curves": {str(k): {str(n): v for n, v in curve.items()} for k, curve in entry["curves"].items()},
            "window": summarise(aligned_values(history, entry["curves"], config)),
        }
    return {"metric": f"completion ratio at {threshold_label(config.threshold_m)} on parts seen so far, %",
            "offset": "frames after the growth frame (0 = mesh right after the growth frame's optimisation)",
            "config": dataclasses.asdict(config), "offsets": config.offsets, "variants": variants}


def markdown_table(result: dict) -> str:
    """Offsets as rows; mean and median CR of each variant as columns."""
    names = list(result["variants"])
    header = ["offset (frames)"] + [f"{name} {stat}" for name in names for stat in ("mean", "median", "n")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for offset in result["offsets"]:
        cells = [str(offset)]
        for name in names:
            row = result["variants"][name]["window"][str(offset)]
            cells += ["—" if row["mean"] is None else f"{row['mean']:.1f}",
                      "—" if row["median"] is None else f"{row['median']:.1f}", str(row["n"])]
        if any(result["variants"][name]["window"][str(offset)]["n"] for name in names):
            lines.append("| " + " | ".join(cells) + " |")
    events = ", ".join(f"{name}: {len(result['variants'][name]['growth_events'])}" for name in names)
    return "\n".join(lines) + f"\n\n{result['metric']}; growth events {events}.\n"


def plot(result: dict, path: str | Path) -> None:
    """The paper's figure: median CR per offset with the 20-80 % band, a vertical line at the growth."""
    figure = Figure(figsize=(6.0, 3.6))
    axis = figure.subplots()
    for name, colour in zip(result["variants"], ("tab:blue", "tab:orange", "tab:green")):
        window = result["variants"][name]["window"]
        offsets = [o for o in result["offsets"] if window[str(o)]["n"]]
        if not offsets:
            continue
        median = [window[str(o)]["median"] for o in offsets]
        axis.plot(offsets, median, marker="o", markersize=3, color=colour, label=f"{name} (median)")
        axis.fill_between(offsets, [window[str(o)]["p20"] for o in offsets], [window[str(o)]["p80"] for o in offsets],
                          color=colour, alpha=0.2, linewidth=0)
        axis.plot(offsets, [window[str(o)]["mean"] for o in offsets], linestyle="--", color=colour, linewidth=1,
                  label=f"{name} (mean)")
    axis.axvline(0, color="black", linewidth=1)
    axis.set_xlabel("frames after box extension")
    axis.set_ylabel("CR 1cm on seen parts (%)" if result["config"]["threshold_m"] == 0.01 else "CR on seen parts (%)")
    axis.set_ylim(0, 100)
    axis.legend(fontsize=8)
    axis.set_title("grid interpolation vs re-initialisation at box growth")
    save_figure(figure, path)


def write_outputs(result: dict, out_dir: str | Path) -> dict[str, Path]:
    """ablation.json, ablation.md, ablation.png in `out_dir` (atomic writes)."""
    return write_result(out_dir, {"json": "ablation.json", "markdown": "ablation.md", "figure": "ablation.png"},
                        result, markdown_table(result), plot)
