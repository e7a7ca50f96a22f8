"""Reconstruct a sequence object by object: `priormap-reconstruct DATASET --out RUN_DIR` (`tools/reconstruct.py`).

Writes RUN_DIR/config.json (resolved), meshes/obj_<id>.ply, scene.ply, timings.json, losses.jsonl,
objects.json (ours: objects without a mesh and why, also printed)
and checkpoint.npz; see engine/run.py.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from engine.config import ConfigError, MapperConfig, load_config
from engine.datasets import LAYOUTS, DatasetError
from engine.datasets.checks import CHECK_MODES
from engine.methods.base import METHODS
from engine.object_report import OBJECTS_REPORT, summary_lines
from engine.run import RunError, reconstruct
from engine.output_folder import check_target
from engine.viewer import ViewerError, open_run_recorder
from kernels.common.errors import BackendUnavailable


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="sequence folder (priormap / vMAP Replica / ScanNet export / TUM RGB-D / "
                                        "folder layout; README 'Your own data')")
    parser.add_argument("--out", required=True, help="run folder to write")
    parser.add_argument("--method", choices=METHODS, default="ours",
                        help="ours: neural object models; tsdf: one Open3D TSDF volume per object (5 mm voxels)")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: Taichi x64 + Warp cpu; gpu: Taichi CUDA + Warp cuda:0 (error without CUDA)")
    parser.add_argument("--frames", type=int, default=None, help="use only the first N frames (count)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw (integer)")
    parser.add_argument("--config", default=None,
                        help="JSON file with MapperConfig fields to override (partial; see engine/config.py)")
    parser.add_argument("--preset", default="paper",
                        help="paper: the paper's settings (with this project's extensions beyond it); fast: reduced "
                             "rays/steps for a 2-core CPU demo; paper-faithful: the paper's behaviour where this "
                             "project goes beyond it; several join with '+' (fast+paper-faithful)")
    parser.add_argument("--layout", choices=("auto", *LAYOUTS), default="auto",
                        help="dataset layout (auto-detected by default)")
    parser.add_argument("--intrinsics", default=None,
                        help="intrinsics JSON (fx, fy, cx, cy in pixels; width, height) for Replica folders "
                             "without scene.json, or to override TUM's Freiburg defaults / a folder's intrinsics.json")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.npz")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the earlier run in RUN_DIR (without it, a run folder that holds a run is refused; "
                             "a folder that is not a run folder is refused either way)")
    parser.add_argument("--check-frames", choices=CHECK_MODES, default="headers",
                        help="up-front check of every frame before the run: headers (size, pixel type, truncation; "
                             "fast), full (decode every frame, instance/class consistency too), none")
    parser.add_argument("--checkpoint-every", type=int, default=None,
                        help="frames between checkpoints (count of frames; 0 = never)")
    parser.add_argument("--mesh-every", type=int, default=None,
                        help="also extract meshes every N frames (count of frames; 0 = end only)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--library", default=None,
                        help="object library folder (priormap-build-library): reuse its objects as priors")
    parser.add_argument("--prior-mode", choices=("auto", "gt"), default=None,
                        help="auto: descriptor retrieval + registration (default); gt: entry and pose from "
                             "the dataset's ground truth (ablations)")
    parser.add_argument("--no-keyframe-synthesis", action="store_true",
                        help="do not add views rendered from retrieved models to their keyframes")
    parser.add_argument("--freeze-prior-grids", action="store_true",
                        help="also freeze the grids of initialised objects (fixed library models)")
    parser.add_argument("--viewer", choices=("rerun",), default=None,
                        help="watch the run live in a rerun viewer (spawned, or --viewer-url); without a display "
                             "the recording goes to RUN_DIR/recording.rrd instead")
    parser.add_argument("--viewer-url", default=None,
                        help="stream to a rerun viewer already running there (rerun+http://HOST:9876/proxy)")
    parser.add_argument("--record", default=None,
                        help="write a rerun recording (.rrd file path) of the run, no display needed; open it with "
                             "`rerun FILE`")
    return parser


def os_error_text(error: OSError) -> str:
    """'<file>: <reason>' of an OSError (a disk-full error included)."""
    where = error.filename if error.filename is not None else "output"
    return f"{where}: {error.strerror or error}"


def config_overrides(args: argparse.Namespace) -> dict:
    """The `load_config` overrides the flags ask for (nested like MapperConfig), validated with the rest."""
    overrides: dict = {"seed": args.seed, "backend": args.backend}
    if args.checkpoint_every is not None:
        overrides["checkpoint"] = {"every_n_frames": args.checkpoint_every}
    if args.mesh_every is not None:
        overrides["meshing"] = {"every_n_frames": args.mesh_every}
    priors = {}
    if args.library is not None:
        priors["library"] = str(Path(args.library).resolve())
    if args.prior_mode is not None:
        priors["mode"] = args.prior_mode
    if args.no_keyframe_synthesis:
        priors["keyframe_synthesis"] = False
    if args.freeze_prior_grids:
        priors["freeze_grids"] = True
    if priors:
        overrides["priors"] = priors
    return overrides


def mapper_config(args: argparse.Namespace) -> MapperConfig:
    """Defaults, `--preset`, `--config`, then the flags; validated once, after all of them."""
    return load_config(args.config, preset=None if args.preset == "paper" else args.preset, **config_overrides(args))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    recorder = None
    try:
        config = mapper_config(args)
        check_target(args.out, resume=args.resume, overwrite=args.overwrite)  # before the viewer writes there
        recorder = open_run_recorder(args.viewer, args.record, out_dir=args.out, viewer_url=args.viewer_url)
        result = reconstruct(args.dataset, args.out, config=config, method=args.method,
                             frames=args.frames, resume=args.resume, overwrite=args.overwrite, layout=args.layout,
                             intrinsics=args.intrinsics, progress=not args.no_progress, recorder=recorder,
                             check_frames=args.check_frames)
    except (BackendUnavailable, ConfigError, DatasetError, RunError, ViewerError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a full disk, a folder that turned read-only: say which file
        print(f"error: {os_error_text(error)}", file=sys.stderr)
        return 2
    finally:
        if recorder is not None:
            recorder.close()
    mean = result.timings["mean"]
    print(f"reconstructed {result.frames} frames, {sum(m is not None for m in result.meshes.values())} object meshes, "
          f"{mean.get('total_ms', 0):.1f} ms/frame")
    for line in summary_lines(result.reports.get(OBJECTS_REPORT, {})):
        print(f"  {line}")
    for name in ("config.json", "meshes", "scene.ply", "scene.glb", "timings.json", "losses.jsonl", "checkpoint.npz",
                 OBJECTS_REPORT, "priors.json"):
        path = result.out_dir / name
        if path.exists():
            print(f"  {path}")
    for path in sorted((result.out_dir / "plots").glob("*.png")):
        print(f"  {path}")
    if recorder is not None and recorder.record_path is not None:
        print(f"  {recorder.record_path}")
    return 0
