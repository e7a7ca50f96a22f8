"""Build an object library: `priormap-build-library meshes|run ... --out LIB` (`tools/build_library.py`).

meshes SCENE_OR_MESH...  every GT object of a generated scene (scene.json objects with a
                         canonical mesh and a category; give the scene or a sequence folder) or
                         mesh files (with --category): render RGB-D + mask views around the
                         mesh with MuJoCo (EGL; open surfaces one-sided, seen from the side their
                         normals face), fit an object model to them (engine/library/fit.py), store
                         it with its cloud, FPFH features, descriptor and keyframe poses
run RUN_DIR              every object model of a reconstruct run folder becomes an entry
                         (engine/library/from_run.py)

Entries go to LIB/<name>/ (engine/library/store.py); inspect with `python -m engine.library.cli list LIB`.
`meshes --workers N` fits N meshes at once on a local Ray instance, `--ray-address auto|HOST:PORT|
ray://HOST:PORT` on a Ray cluster (one task per mesh; this process adds every entry: README
"Running at scale").
"""
from __future__ import annotations

import argparse
import functools
import sys

from engine.backend import select
from engine.benchmarks.scene_data import mujoco_renderer_factory
from engine.cluster import ClusterError, Resources, add_arguments, uses_ray
from engine.config import ConfigError, load_config
from engine.datasets import DatasetError
from engine.library.descriptor import DescriptorUnavailable, make_descriptor
from engine.library.fit import FitConfig, MeshFitConfig, mesh_sources
from engine.library.from_run import RunEntryConfig, RunLibraryError
from engine.library.parallel_build import build_mesh_entries
from engine.library.populate import add_mesh_entries, add_run_entries
from engine.library.store import Library, LibraryError
from kernels.common.errors import BackendUnavailable


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="library folder to add entries to (created if missing)")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: Taichi x64; gpu: Taichi CUDA (error without CUDA)")
    parser.add_argument("--descriptor", choices=("handcrafted", "clip"), default="handcrafted",
                        help="retrieval descriptor of the entries (clip needs --clip-weights)")
    parser.add_argument("--clip-weights", default=None, help="local open_clip weights file (for --descriptor clip)")
    parser.add_argument("--overwrite", action="store_true", help="replace entries that already exist")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    meshes = commands.add_parser("meshes", help="entries fitted to renders of meshes")
    meshes.add_argument("sources", nargs="+", help="generated scene / sequence folders and/or mesh files "
                                                   "(metres, object frame)")
    meshes.add_argument("--category", default=None, help="category of the mesh files given (e.g. mug)")
    meshes.add_argument("--views", type=int, default=40, help="rendered views per object (count; paper: 40)")
    meshes.add_argument("--size", type=int, default=256, help="side of the square renders (pixels; paper: 1024)")
    meshes.add_argument("--steps", type=int, default=500, help="fitting steps per object (count; paper: 500)")
    meshes.add_argument("--rays", type=int, default=None,
                        help="training rays per step (count; default: the mapper's rays_per_object, 9600)")
    meshes.add_argument("--seed", type=int, default=0, help="seed of view placement, initial model and rays (integer)")
    meshes.add_argument("--config", default=None,
                        help="JSON file with MapperConfig fields (model sizes, learning rates, loss weights); "
                             "must match the mapper that will use the library")
    add_arguments(meshes, "meshes fitted")
    meshes.add_argument("--cpus-per-task", type=float, default=1.0, help="CPU slots each fit holds (count)")
    meshes.add_argument("--gpus-per-task", type=float, default=None,
                        help="GPU share of each fit (0.5 = two fits per card; default 0 with --backend cpu, "
                             "0.5 with gpu)")
    meshes.add_argument("--memory-per-task", type=float, default=None,
                        help="memory each fit reserves on its node for scheduling (MiB; default: none)")
    meshes.add_argument("--max-retries", type=int, default=3,
                        help="re-runs of a fit whose worker process died (count)")
    _common(meshes)
    run = commands.add_parser("run", help="entries from the object models of a reconstruct run")
    run.add_argument("run_dir", help="run folder (config.json + checkpoint.npz)")
    run.add_argument("--views", type=int, default=4, help="keyframe poses rendered per object (count)")
    run.add_argument("--render-scale", type=float, default=1.0,
                     help="render size as a fraction of the run's image size (unitless, e.g. 0.5)")
    run.add_argument("--observed-depth-tolerance", type=float, default=None,
                     help="keep rendered pixels only inside the keyframe's object mask and within this of its "
                          "measured depth (metres; default RunEntryConfig's 0.02; 0 = keep every rendered pixel)")
    run.add_argument("--prefix", default=None, help="entry name prefix (default: the run folder's name)")
    _common(run)
    return parser


def _mesh_fit_config(args: argparse.Namespace) -> MeshFitConfig:
    if args.views < 1 or args.size < 8 or args.steps < 1:
        raise ValueError("--views and --steps must be >= 1 and --size >= 8 pixels")
    if args.workers < 1:
        raise ValueError("--workers must be >= 1")
    mapper = load_config(args.config, backend=args.backend, seed=args.seed)
    return MeshFitConfig(views=args.views, image_size=args.size,
                         fit=FitConfig(steps=args.steps, rays_per_step=args.rays, seed=args.seed, mapper=mapper))


def _run_entry_config(args: argparse.Namespace) -> RunEntryConfig:
    tolerance = {} if args.observed_depth_tolerance is None else {
        "observed_depth_tolerance": args.observed_depth_tolerance}
    return RunEntryConfig(views=args.views, render_scale=args.render_scale, backend=args.backend, **tolerance)


def _build_meshes_on_ray(args: argparse.Namespace, library: Library, config: MeshFitConfig) -> int:
    """One Ray task per mesh; this process is the library's one writer."""
    gpus = args.gpus_per_task if args.gpus_per_task is not None else (0.5 if args.backend == "gpu" else 0.0)
    resources = Resources(num_cpus=args.cpus_per_task, num_gpus=gpus, memory_mb=args.memory_per_task,
                          max_retries=args.max_retries)
    descriptor_factory = functools.partial(make_descriptor, args.descriptor, weights_path=args.clip_weights)
    outcomes = build_mesh_entries(mesh_sources(args.sources, args.category), config, library,
                                  descriptor_factory=descriptor_factory, renderer_factory=mujoco_renderer_factory,
                                  overwrite=args.overwrite, workers=args.workers, address=args.ray_address,
                                  resources=resources, progress=not args.no_progress)
    added = [outcome for outcome in outcomes.values() if outcome.ok]
    print(f"added {len(added)} entries to {library.root}")
    for outcome in added:
        entry = outcome.value.entry
        print(f"  {library.path(entry.name)}  ({entry.category}, {len(entry.points)} points) final loss "
              f"{outcome.value.final_loss:.4f}  [{outcome.worker}, {outcome.seconds:.0f} s"
              f"{f', {outcome.attempts} attempts' if outcome.attempts > 1 else ''}]")
    failed = [outcome for outcome in outcomes.values() if not outcome.ok]
    for outcome in failed:
        print(f"error: {outcome.key}: {outcome.error}", file=sys.stderr)
    return 2 if failed else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = _mesh_fit_config(args) if args.command == "meshes" else _run_entry_config(args)
        descriptor = make_descriptor(args.descriptor, weights_path=args.clip_weights)
        on_ray = args.command == "meshes" and uses_ray(args.workers, args.ray_address)
        if not on_ray:  # here, before the library folder is made: no GPU leaves no empty library behind
            select(args.backend, warp=False)
        library = Library(args.out)
        if on_ray:
            return _build_meshes_on_ray(args, library, config)
        if args.command == "meshes":
            added = add_mesh_entries(library, args.sources, config, descriptor, mujoco_renderer_factory,
                                     category=args.category, overwrite=args.overwrite, progress=not args.no_progress)
        else:
            added = add_run_entries(library, args.run_dir, config, descriptor, prefix=args.prefix,
                                    overwrite=args.overwrite, progress=not args.no_progress)
    except (BackendUnavailable, ClusterError, ConfigError, DatasetError, DescriptorUnavailable, LibraryError,
            RunLibraryError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"added {len(added)} entries to {library.root}")
    print("\n".join(entry.describe() for entry in added))
    return 0
