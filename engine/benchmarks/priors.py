"""`tools/benchmark.py priors`: object priors from a mesh library and from an earlier video.

The paper's Tables 1-3 on generated scenes. Per scene preset: two trajectories of one arrangement
(seq0, seq1) and a rearranged variant (seq2_rearranged) are generated (or reused); then

* a mesh library is built from the scene's canonical meshes (`engine.library.populate`, as
  `priormap-build-library meshes`);
* seq0 is mapped from scratch and turned into a prior-video library (as `priormap-build-library run`);
* seq1 (the second trajectory) is mapped once per row: from scratch; with the mesh library (auto
  retrieval & registration, GT retrieval & registration, without keyframe synthesis, fixed
  models); with the video library (the same variants); the rearranged sequence with each library;
* every run is evaluated on its own sequence (seen parts and whole objects, surface protocol), and
  every automatic R&R attempt is scored against the ground truth: retrieval is correct when the
  initialising entry is the object's own, registration when in addition ADD-S < `--add-s-cm`.

Writes <out>/priors.json and <out>/priors.md (also printed). CPU defaults keep the smoke scene
within ~15 minutes; library fitting is the slow part (`--library-steps`).
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

from engine.benchmarks.batch import Pair, folder_name, run_pairs
from engine.benchmarks.scene_data import ensure_scene, mujoco_renderer_factory
from engine.benchmarks.summary import columns, format_cell, mapper_config
from engine.cluster import Resources, add_arguments, uses_ray
from engine.config import load_config
from engine.datasets import open_sequence
from engine.evaluation.config import EvaluationConfig
from engine.library.descriptor import make_descriptor
from engine.library.fit import FitConfig, MeshFitConfig, mesh_sources
from engine.library.from_run import RunEntryConfig
from engine.library.matching import GroundTruthMatcher, judge_match
from engine.library.parallel_build import build_mesh_entries
from engine.library.populate import add_mesh_entries, add_run_entries
from engine.library.store import Library
from kernels.common.atomic_io import write_json, write_text

ROWS = {
    # name: (library, overrides of config.priors, sequence)
    "from scratch": (None, {}, "seq1"),
    "mesh library, auto R&R": ("mesh", {}, "seq1"),
    "mesh library, GT R&R": ("mesh", {"mode": "gt"}, "seq1"),
    "mesh library, no keyframe synthesis": ("mesh", {"keyframe_synthesis": False}, "seq1"),
    "mesh library, fixed models": ("mesh", {"freeze_grids": True, "keyframe_synthesis": False}, "seq1"),
    "video library, auto R&R": ("video", {}, "seq1"),
    "video library, GT R&R": ("video", {"mode": "gt"}, "seq1"),
    "video library, no keyframe synthesis": ("video", {"keyframe_synthesis": False}, "seq1"),
    "video library, fixed models": ("video", {"freeze_grids": True, "keyframe_synthesis": False}, "seq1"),
    "rearranged: from scratch": (None, {}, "rearranged"),
    "rearranged: mesh library, auto R&R": ("mesh", {}, "rearranged"),
    "rearranged: video library, auto R&R": ("video", {}, "rearranged"),
}


def build_mesh_library(scene_dir: Path, library_dir: Path, args, fit_config_path: Path, log) -> None:
    """The mesh library of a generated scene: its canonical meshes, rendered with MuJoCo and fitted (one
    Ray task per mesh with --workers > 1 or --ray-address)."""
    log(f"building the mesh library {library_dir} from {scene_dir / 'seq0'}")
    mapper = load_config(fit_config_path, backend=args.backend, seed=args.seed)
    config = MeshFitConfig(views=args.library_views, image_size=args.library_size,
                           fit=FitConfig(steps=args.library_steps, rays_per_step=args.library_rays, seed=args.seed,
                                         mapper=mapper))
    library, sources = Library(library_dir), [str(scene_dir / "seq0")]
    if not uses_ray(args.workers, args.ray_address):
        add_mesh_entries(library, sources, config, make_descriptor("handcrafted"), mujoco_renderer_factory)
        return
    outcomes = build_mesh_entries(mesh_sources(sources, None), config, library,
                                  descriptor_factory=functools.partial(make_descriptor, "handcrafted"),
                                  renderer_factory=mujoco_renderer_factory, workers=args.workers,
                                  address=args.ray_address, resources=Resources(num_gpus=0.5 if args.backend == "gpu"
                                                                                else 0.0),
                                  progress=False, log=log)
    failed = [f"{outcome.key}: {outcome.error}" for outcome in outcomes.values() if not outcome.ok]
    if failed:
        raise RuntimeError("mesh library fits failed: " + "; ".join(failed))


def build_video_library(run_dir: Path, library_dir: Path, backend: str, log) -> None:
    """The prior-video library of a finished run: every object model it holds."""
    log(f"building the video library {library_dir} from {run_dir}")
    add_run_entries(Library(library_dir), run_dir, RunEntryConfig(backend=backend), make_descriptor("handcrafted"))


def row_scores(run_dir: Path, sequence_dir: Path, *, library_dir: Path, add_s_m: float) -> dict:
    """The batch runner's extra row values of a run with a library (engine.benchmarks.batch.Pair.extra_scores)."""
    return rr_scores(run_dir, library_dir, sequence_dir, add_s_m)


def rr_scores(run_dir: Path, library_dir: Path, sequence_dir: Path, add_s_m: float) -> dict:
    """Retrieval / registration correctness of every object of a run with priors (priors.json)."""
    report = json.loads((run_dir / "priors.json").read_text())
    entries = Library(library_dir, create=False).load_all()
    by_name = {entry.name: entry for entry in entries}
    truth = GroundTruthMatcher(entries, open_sequence(sequence_dir).objects)
    objects, initialised, retrieved, registered, errors = 0, 0, 0, 0, {}
    for key, item in report.items():
        expected = truth.expected(int(key))
        if expected is None:
            continue  # no entry of this object in the library: nothing to retrieve
        objects += 1
        if not item["registered"]:
            continue
        initialised += 1
        match = next(a for a in item["attempts"] if a["success"])
        right, error = judge_match(match["entry_name"], match["T_world_entry"], expected, by_name)
        if not right:
            continue
        retrieved += 1
        errors[key] = error
        registered += error["add_s_m"] < add_s_m
    percent = (lambda n: 100.0 * n / objects if objects else float("nan"))
    return {"objects_with_entry": objects, "initialised_pct": percent(initialised),
            "retrieval_correct_pct": percent(retrieved), "rr_correct_pct": percent(registered),
            "pose_errors": errors}


def markdown_table(result: dict) -> str:
    cols = columns(result["evaluation"]["thresholds_m"])
    extra = [("initialised_pct", "initialised %"), ("retrieval_correct_pct", "right entry %"),
             ("rr_correct_pct", "right entry + pose %")]
    lines = ["| scene | row | " + " | ".join(h for _, h in cols + extra) + " |",
             "|---|---|" + "---|" * (len(cols) + len(extra))]
    for scene, rows in result["scenes"].items():
        for name, row in rows.items():
            cells = [format_cell(key, row) for key, _ in cols + extra]
            lines.append(f"| {scene} | {name} | " + " | ".join(cells) + " |")
    failed = [(scene, name, error) for scene, rows in result.get("failed", {}).items() for name, error in rows.items()]
    lines += [""] * bool(failed) + [f"Failed: {scene} / {name}: {error}" for scene, name, error in failed]
    s = result["settings"]
    lines += ["", f"Object means, surface protocol; seen = GT and reconstruction culled with the run's frames. "
                  f"{s['frames']} frames at {s['width']}x{s['height']}, mapper preset {s['preset']}, backend "
                  f"{s['backend']}, seed {s['seed']}; mesh library: {s['library_views']} views of "
                  f"{s['library_size']} px, {s['library_steps']} fitting steps x {s['library_rays']} rays. "
                  f"R&R columns: of the objects with an entry in the library, initialised from any entry / from "
                  f"their own / from their own with ADD-S < {s['add_s_cm']:g} cm."]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tools/benchmark.py priors", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", default="smoke", help="comma-separated scene presets (default %(default)s)")
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence, count (default %(default)d)")
    parser.add_argument("--width", type=int, default=320, help="image width, pixels (default %(default)d)")
    parser.add_argument("--height", type=int, default=240, help="image height, pixels (default %(default)d)")
    parser.add_argument("--data", type=Path, default=Path("data/benchmarks"), help="scene folder (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("runs/priors"), help="output folder (default %(default)s)")
    parser.add_argument("--preset", choices=("fast", "paper"), default="fast",
                        help="mapper settings of every run (default %(default)s)")
    parser.add_argument("--rows", default=";".join(ROWS),
                        help="semicolon-separated rows to run (names as in the table; default: all)")
    parser.add_argument("--library-views", type=int, default=40, help="renders per mesh, count (default %(default)d)")
    parser.add_argument("--library-size", type=int, default=128, help="render side, pixels (default %(default)d)")
    parser.add_argument("--library-steps", type=int, default=200,
                        help="fitting steps per mesh entry, count (paper 500; default %(default)d)")
    parser.add_argument("--library-rays", type=int, default=2048,
                        help="fitting rays per step, count (default %(default)d)")
    parser.add_argument("--add-s-cm", type=float, default=1.0,
                        help="registration counts as right below this ADD-S, centimetres (default %(default)g)")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu", help="Taichi/Warp backend (default cpu)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scenes, libraries and runs (default 0)")
    parser.add_argument("--density", type=float, default=10.0, help="evaluation samples per cm^2 (default 10)")
    add_arguments(parser, "runs (and mesh-library fits)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rows = [name.strip() for name in args.rows.split(";") if name.strip()]
    unknown = [name for name in rows if name not in ROWS]
    if unknown:
        print(f"error: unknown rows {unknown} (valid: {list(ROWS)})", file=sys.stderr)
        return 2
    if args.workers < 1:
        print("error: --workers must be >= 1", file=sys.stderr)
        return 2
    log = lambda message: print(message, file=sys.stderr)
    base = mapper_config(args.preset, None, args.backend, args.seed)
    evaluation = EvaluationConfig(object_density_per_m2=args.density * 1e4, backend=args.backend,
                                  evaluate_scene=False, seed=args.seed)
    lr_config = args.out / "library_fit_config.json"
    args.out.mkdir(parents=True, exist_ok=True)
    # The fitting uses the run preset's learning rates: with --preset fast's, a few hundred steps converge.
    write_json(lr_config, {"optim": {"grid_lr": base.optim.grid_lr, "mlp_lr": base.optim.mlp_lr}})
    result = {"settings": {**{k: v for k, v in vars(args).items() if k not in ("data", "out")},
                           "rows": rows, "data": str(args.data), "out": str(args.out)},
              "evaluation": {"thresholds_m": list(evaluation.thresholds_m), "tau_object_m": evaluation.tau_object_m},
              "scenes": {}, "runs": {}}
    for scene in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        folder = ensure_scene(scene, args.data, frames=args.frames, width=args.width, height=args.height,
                              seed=args.seed, sequences=2, rearranged=True, log=log).parent
        sequences = {"seq0": folder / "seq0", "seq1": folder / "seq1", "rearranged": folder / "seq2_rearranged"}
        libraries = {"mesh": args.out / scene / "library_mesh", "video": args.out / scene / "library_video"}
        needed = {ROWS[name][0] for name in rows} - {None}
        started = time.perf_counter()
        if "mesh" in needed and not libraries["mesh"].is_dir():
            build_mesh_library(folder, libraries["mesh"], args, lr_config, log)
        mesh_library_s = time.perf_counter() - started
        started = time.perf_counter()
        if "video" in needed and not libraries["video"].is_dir():
            source_run = args.out / scene / "seq0_from_scratch"
            reconstruct(sequences["seq0"], source_run, config=base, progress=False, log=log, overwrite=True)
            build_video_library(source_run, libraries["video"], args.backend, log)
        video_library_s = time.perf_counter() - started
        result["scenes"][scene], result["runs"][scene] = {}, {"mesh_library_s": mesh_library_s,
                                                              "video_library_s": video_library_s}
        pairs = []
        for name in rows:
            library, overrides, sequence_key = ROWS[name]
            priors = {} if library is None else {"library": str(libraries[library].resolve()), **overrides}
            config = mapper_config(args.preset, None, args.backend, args.seed, priors=priors)
            extra = None
            if library is not None:
                extra = functools.partial(row_scores, library_dir=libraries[library], add_s_m=args.add_s_cm / 100.0)
            pairs.append(Pair(scene, name, "ours", config, args.out / scene / folder_name(name), evaluation,
                              dataset=sequences[sequence_key], extra_scores=extra))

        def finished(pair, outcome, scene=scene):
            if outcome.ok:
                row = dict(outcome.value["row"])
                pose_errors = row.pop("pose_errors", None)
                result["scenes"][scene][pair.method] = row
                if pose_errors is not None:
                    result["runs"][scene][pair.method] = {
                        "run": outcome.value["run"], "pose_errors": pose_errors,
                        "priors_ms_per_frame": outcome.value["timings_mean_ms"].get("priors_ms")}
            else:
                result.setdefault("failed", {}).setdefault(scene, {})[pair.method] = outcome.error
                log(f"error: {pair.key}: {outcome.error} (log: {pair.log_file})")
            write_json(args.out / "priors.json", result)

        run_pairs(pairs, {}, workers=args.workers, address=args.ray_address, progress=sys.stderr.isatty(),
                  on_row=finished, log=log)
        result["scenes"][scene] = {name: result["scenes"][scene][name] for name in rows
                                   if name in result["scenes"][scene]}  # the table in the rows' order
    table = markdown_table(result)
    write_json(args.out / "priors.json", result)
    write_text(args.out / "priors.md", table)
    print(table)
    log(f"wrote {args.out / 'priors.json'} and {args.out / 'priors.md'}")
    return 2 if any(result.get("failed", {}).values()) else 0
