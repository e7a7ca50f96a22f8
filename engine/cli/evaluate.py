"""`priormap-evaluate RUN --gt SCENE_OR_SEQUENCE_DIR` (`tools/evaluate.py`): evaluate a reconstruction run
against the ground truth, print the tables, write RUN/eval/."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from engine.evaluation.config import EvaluationConfig
from engine.evaluation.error_meshes import DEFAULT_SCALE_M, error_mesh_summary, object_errors, write_error_meshes
from engine.evaluation.metrics import EvaluationError
from engine.evaluation.report import markdown_tables, write_outputs
from engine.evaluation.run import evaluate_run
from engine.viewer.evaluation_recording import record_evaluation
from engine.viewer.recorder import ViewerError
from kernels.common.errors import BackendUnavailable


def build_parser() -> argparse.ArgumentParser:
    defaults = EvaluationConfig()
    parser = argparse.ArgumentParser(
        description="Accuracy / completion / completion ratio of a run's meshes against the GT, on seen parts "
                    "and whole objects; writes RUN/eval/metrics.json, metrics.md, per_object.png and "
                    "error_obj_<id>.ply (each reconstructed object coloured by its distance to the GT).")
    parser.add_argument("run", type=Path, help="run folder written by tools/reconstruct.py (holds config.json)")
    parser.add_argument("--gt", type=Path, required=True,
                        help="ground truth: a sequence folder (holds scene.json) or a scene folder, in which case the "
                             "sequence named like the run's dataset.path folder is used")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN/eval)")
    parser.add_argument("--density", type=float, default=defaults.object_density_per_m2 / 1e4,
                        help="surface samples per cm^2 on object meshes (default %(default)g)")
    parser.add_argument("--scene-density", type=float, default=defaults.scene_density_per_m2 / 1e4,
                        help="surface samples per cm^2 on the scene mesh (default %(default)g)")
    parser.add_argument("--tau-object", type=float, default=defaults.tau_object_m,
                        help="seen-part culling tolerance for objects, metres (default %(default)g)")
    parser.add_argument("--tau-scene", type=float, default=defaults.tau_scene_m,
                        help="seen-part culling tolerance for the scene, metres (default %(default)g)")
    parser.add_argument("--frame-stride", type=int, default=defaults.frame_stride,
                        help="cull with every n-th frame, frames (default %(default)d = all)")
    parser.add_argument("--thresholds", type=float, nargs="+", default=list(defaults.thresholds_m),
                        help="completion-ratio thresholds, metres (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed,
                        help="surface-sampling seed, integer (default %(default)d)")
    parser.add_argument("--no-scene", action="store_true", help="skip the scene-level metrics")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default=defaults.backend,
                        help="where the culling kernel runs (default %(default)s)")
    parser.add_argument("--error-scale", type=float, default=100 * DEFAULT_SCALE_M,
                        help="top of the error colour scale of eval/error_obj_<id>.ply, cm (default %(default)g)")
    parser.add_argument("--force-gt", action="store_true",
                        help="evaluate against --gt even if its scene.json is not the one the run was made from")
    parser.add_argument("--allow-unfinished", action="store_true",
                        help="evaluate a run that was killed or is still running (scores whatever meshes it holds)")
    parser.add_argument("--record", type=Path, default=None,
                        help="also write a rerun recording (.rrd) of GT and reconstruction side by side, coloured "
                             "by error; open it with `rerun FILE`")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = EvaluationConfig(thresholds_m=tuple(args.thresholds), object_density_per_m2=args.density * 1e4,
                                  scene_density_per_m2=args.scene_density * 1e4, tau_object_m=args.tau_object,
                                  tau_scene_m=args.tau_scene, frame_stride=args.frame_stride, seed=args.seed,
                                  backend=args.backend, evaluate_scene=not args.no_scene)
        metrics = evaluate_run(args.run, args.gt, config, progress=lambda message: print(message, file=sys.stderr),
                               force_gt=args.force_gt, allow_unfinished=args.allow_unfinished)
        out_dir = args.out or args.run / "eval"
        errors = object_errors(args.run, args.gt, scale_m=args.error_scale / 100)
        error_paths = write_error_meshes(errors, out_dir)
        metrics["error_meshes"] = error_mesh_summary(errors, error_paths, args.error_scale / 100)
        if args.record is not None:
            record_evaluation(args.record, errors, metrics["error_meshes"])
    except (EvaluationError, ValueError, BackendUnavailable, ViewerError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    paths = write_outputs(metrics, out_dir)
    print(markdown_tables(metrics))
    print(f"wrote {paths['json']}, {paths['markdown']}, {paths['figure']}, "
          f"{len(metrics['error_meshes']['objects'])} error meshes" +
          (f", {args.record}" if args.record is not None else ""), file=sys.stderr)
    return 0
