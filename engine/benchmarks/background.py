"""`tools/benchmark.py background`: the grid background model against vMAP's MLP background.

Issue #5 asks which model of instance 0 reconstructs walls and floor better. For each
`background.model` (grid, mlp): reconstruct a generated room sequence with the mapper (objects and
background, `--preset fast` by default), evaluate the background model's mesh alone against the GT
scene minus the GT objects (`engine.evaluation.run`, "background" block, surface protocol, scene
sampling density and 3 cm culling), and time the background model alone: the mapper stepped over
the first frames with every instance mask cleared, so no object exists and the optimisation phase
is only the background's sampler + training step + AdamW (its ray budget is fixed, so the work per
step is the one of the full run). Writes

    <out>/background.json, <out>/background.md
    <out>/<model>/            the full run (meshes, background.ply, timings.json, eval/)

The sequence is generated (room preset, 60 frames at 320x240, seed 0; MuJoCo) unless `--scene`
names an existing sequence folder.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from kernels.common.atomic_io import write_json, write_text
from engine.backend import select
from engine.benchmarks.scene_data import ensure_scene
from engine.benchmarks.summary import format_cell, metric_columns
from engine.config import BACKGROUND_MODELS, ConfigError, load_config
from engine.datasets import DatasetError, open_sequence
from engine.evaluation.config import EvaluationConfig, completion_ratio_key, threshold_label
from engine.evaluation.metrics import EvaluationError
from engine.evaluation.report import write_outputs
from engine.evaluation.run import evaluate_run
from engine.mapper import Mapper
from engine.run import RunError, reconstruct
from kernels.common.errors import BackendUnavailable

PARTS = ("seen", "whole")


def background_row(metrics: dict, thresholds_m) -> dict:
    """Accuracy, completion and completion ratios (surface protocol) of the background block."""
    row = {}
    block = metrics.get("background")
    for part in PARTS:
        values = block["surface"][part] if block is not None else {}
        row[f"{part}_acc_cm"] = values.get("acc_cm")
        row[f"{part}_comp_cm"] = values.get("comp_cm")
        for threshold in thresholds_m:
            row[f"{part}_cr_{threshold_label(threshold)}_pct"] = values.get(completion_ratio_key(threshold))
    return row


def background_ms_per_frame(sequence_dir, config, frames: int, warmup_frames: int, warp_device: str) -> float:
    """Mean optimisation ms per frame of the background model alone over frames
    [warmup_frames, frames) (the first ones compile kernels), instance masks cleared."""
    sequence = open_sequence(sequence_dir)
    intrinsics = sequence.intrinsics
    mapper = Mapper(config, intrinsics, intrinsics.height, intrinsics.width, warp_device=warp_device)
    timings = []
    for index in range(min(frames, len(sequence))):
        frame = sequence[index]
        report = mapper.step(dataclasses.replace(frame, instance=np.zeros_like(frame.instance)))
        if mapper.object_ids():
            raise RuntimeError("background timing: an object was created from cleared masks")
        timings.append(report.timings_ms["optimisation"])
    measured = timings[warmup_frames:]
    return float(np.mean(measured)) if measured else float("nan")


def columns(thresholds_m) -> list[tuple[str, str]]:
    return metric_columns(thresholds_m) + [("background_ms_per_frame", "bg ms/frame"), ("parameters", "parameters")]


def markdown_table(result: dict) -> str:
    cols = columns(result["evaluation"]["thresholds_m"])
    lines = ["| background.model | " + " | ".join(header for _, header in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for model, row in result["models"].items():
        cells = []
        for key, _ in cols:
            cells.append(format_cell(key, row, integer_keys=("background_ms_per_frame", "parameters")))
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    settings = result["settings"]
    lines += ["", f"Background mesh alone vs GT scene minus GT objects (walls, floor), surface protocol, "
                  f"seen = culled with the input frames (tau {100 * result['evaluation']['tau_scene_m']:g} cm). "
                  f"Sequence {settings['scene']} ({settings['frames']} frames), mapper preset {settings['preset']}, "
                  f"backend {settings['backend']}, seed {settings['seed']}. bg ms/frame: mean optimisation time "
                  f"per frame of the background model alone (frames {settings['warmup_frames']}.."
                  f"{settings['timing_frames'] - 1}, instance masks cleared; sampler + training step + AdamW, {settings['steps_per_frame']} steps/frame). "
                  f"parameters: trained scalars of the model."]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tools/benchmark.py background", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=None,
                        help="existing sequence folder to use (default: generate the room preset into --data)")
    parser.add_argument("--frames", type=int, default=60, help="frames of the sequence, count (default %(default)d)")
    parser.add_argument("--width", type=int, default=320, help="image width when generating, pixels (default %(default)d)")
    parser.add_argument("--height", type=int, default=240, help="image height when generating, pixels (default %(default)d)")
    parser.add_argument("--data", type=Path, default=Path("data/benchmarks"),
                        help="folder receiving the generated scene (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("runs/background"),
                        help="output folder for runs, evaluations and the table (default %(default)s)")
    parser.add_argument("--models", default=",".join(BACKGROUND_MODELS), help="comma-separated background.model values "
                                                                   "(default %(default)s)")
    parser.add_argument("--preset", choices=("fast", "paper"), default="fast",
                        help="mapper settings (default %(default)s: the 2-core CPU settings)")
    parser.add_argument("--timing-frames", type=int, default=15,
                        help="frames of the background-only timing run, count (default %(default)d)")
    parser.add_argument("--warmup-frames", type=int, default=3,
                        help="first frames of the timing run left out of the mean (default %(default)d)")
    parser.add_argument("--reuse-runs", action="store_true",
                        help="evaluate and time finished runs in --out instead of reconstructing them again")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: Taichi x64 + Warp cpu; gpu: CUDA (error without it) (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scene generation and mapping (default %(default)d)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    models = [name.strip() for name in args.models.split(",") if name.strip()]
    if not models or set(models) - set(BACKGROUND_MODELS):
        print(f"error: --models must be a subset of {BACKGROUND_MODELS}, got {args.models!r}", file=sys.stderr)
        return 2
    log = lambda message: print(message, file=sys.stderr)
    try:
        sequence = args.scene if args.scene is not None else ensure_scene(
            "room", args.data, frames=args.frames, width=args.width, height=args.height, seed=args.seed, log=log)
        # An MLP background can hold large spurious surfaces in unobserved space: allow their samples.
        evaluation = EvaluationConfig(backend=args.backend, seed=args.seed, max_points=10_000_000)
        preset = None if args.preset == "paper" else args.preset
        result = {"settings": {"scene": str(sequence), "frames": args.frames, "preset": args.preset,
                               "backend": args.backend, "seed": args.seed, "warmup_frames": args.warmup_frames,
                               "timing_frames": args.timing_frames},
                  "evaluation": {"thresholds_m": list(evaluation.thresholds_m), "protocol": "surface",
                                 "scene_density_per_m2": evaluation.scene_density_per_m2,
                                 "tau_scene_m": evaluation.tau_scene_m},
                  "models": {}, "runs": {}}
        for model in models:
            config = load_config(preset=preset, backend=args.backend, seed=args.seed, background={"model": model})
            result["settings"]["steps_per_frame"] = config.optim.steps_per_frame
            run_dir = args.out / model
            log(f"background {model}: reconstructing -> {run_dir}")
            started = time.perf_counter()
            if args.reuse_runs and (run_dir / "timings.json").is_file() and (run_dir / "background.ply").is_file():
                log(f"background {model}: reusing the finished run in {run_dir}")
                run_timings = json.loads((run_dir / "timings.json").read_text())
            else:
                run_timings = reconstruct(sequence, run_dir, config=config, frames=args.frames, progress=False,
                                          log=log, overwrite=True).timings
            run_s = time.perf_counter() - started
            log(f"background {model}: evaluating")
            metrics = evaluate_run(run_dir, sequence, evaluation)
            write_outputs(metrics, run_dir / "eval")
            log(f"background {model}: timing the background model alone ({args.timing_frames} frames)")
            backend = select(args.backend)
            ms_per_frame = background_ms_per_frame(sequence, config, args.timing_frames, args.warmup_frames,
                                                   backend.warp_device)
            spec = config.background.spec(config.model.spec(config.sampling.samples_per_ray))
            trained = spec.geometry_mlp_size + spec.color_mlp_size + (2 * spec.grid_size if spec.encoding == "grid" else 0)
            result["models"][model] = {**background_row(metrics, evaluation.thresholds_m),
                                       "background_ms_per_frame": ms_per_frame,
                                       "parameters": trained}
            result["runs"][model] = {"run": str(run_dir), "metrics": str(run_dir / "eval" / "metrics.json"),
                                     "run_s": run_s, "timings_mean_ms": run_timings["mean"],
                                     "background_block": metrics.get("background")}
    except (ConfigError, DatasetError, RunError, EvaluationError, BackendUnavailable, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    table = markdown_table(result)
    write_json(args.out / "background.json", result)
    write_text(args.out / "background.md", table)
    print(table)
    log(f"wrote {args.out / 'background.json'} and {args.out / 'background.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
