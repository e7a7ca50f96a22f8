"""`priormap-evaluate RUN --gt SCENE_OR_SEQUENCE_DIR` (`tools/evaluate.py`): evaluate a reconstruction run
against the ground truth, print the tables, write RUN/eval/."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import EvaluationError
from engine.evaluation.report import markdown_tables, write_outputs
from engine.evaluation.run import evaluate_run
from kernels.common.errors import BackendUnavailable


def build_parser() -> argparse.ArgumentParser:
    defaults = EvaluationConfig()
    parser = argparse.ArgumentParser(
        description="Accuracy / completion / completion ratio of a run's meshes against the GT, on seen parts "
                    "and whole objects; writes RUN/eval/metrics.json, metrics.md, per_object.png.")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = EvaluationConfig(thresholds_m=tuple(args.thresholds), object_density_per_m2=args.density * 1e4,
                                  scene_density_per_m2=args.scene_density * 1e4, tau_object_m=args.tau_object,
                                  tau_scene_m=args.tau_scene, frame_stride=args.frame_stride, seed=args.seed,
                                  backend=args.backend, evaluate_scene=not args.no_scene)
        metrics = evaluate_run(args.run, args.gt, config, progress=lambda message: print(message, file=sys.stderr))
    except (EvaluationError, ValueError, BackendUnavailable) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    paths = write_outputs(metrics, args.out or args.run / "eval")
    print(markdown_tables(metrics))
    print(f"wrote {paths['json']}, {paths['markdown']}, {paths['figure']}", file=sys.stderr)
    return 0
