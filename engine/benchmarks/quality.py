"""`tools/benchmark.py quality`: reconstruction quality of ours and the object TSDF baseline.

For each scene preset (default tabletop and room): generate the sequence with the MuJoCo scene
generator, or reuse it when `<data>/<preset>_<W>x<H>_<N>f_seed<S>/seq0/scene.json` exists
(`engine.benchmarks.scene_data`); run ours and TSDF on it; evaluate both
(`engine.evaluation.run.evaluate_run`, surface protocol, object level); print one table with both
methods side by side and save it as JSON and Markdown:

    <out>/quality.json, <out>/quality.md
    <out>/<scene>/<method>/                the run folders (meshes, timings.json, ...)
    <out>/<scene>/<method>/eval/           metrics.json, metrics.md, per_object.png

Defaults (60 frames at 320x240, `--preset fast`) keep a 2-core CPU run of both scenes within tens
of minutes; `--preset paper --backend gpu` with more frames and 640x480 is the real benchmark.

`tools/benchmark.py quality --ablation-growth [...]` runs the grid-interpolation ablation instead
(`engine.benchmarks.growth_ablation`, its own flags).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from engine.benchmarks import growth_ablation
from engine.benchmarks.scene_data import ensure_scene
from engine.benchmarks.summary import columns, format_cell, mapper_config, summary_row
from engine.config import ConfigError
from engine.datasets import DatasetError
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import EvaluationError
from engine.evaluation.report import write_outputs
from engine.evaluation.run import evaluate_run
from engine.run import RunError, reconstruct
from kernels.common.atomic_io import write_json, write_text
from kernels.common.errors import BackendUnavailable

METHODS = ("ours", "tsdf")


def markdown_table(result: dict) -> str:
    thresholds = result["evaluation"]["thresholds_m"]
    cols = columns(thresholds)
    lines = ["| scene | method | " + " | ".join(header for _, header in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for scene, methods in result["scenes"].items():
        for method, row in methods.items():
            cells = [format_cell(key, row) for key, _ in cols]
            lines.append(f"| {scene} | {method} | " + " | ".join(cells) + " |")
    settings = result["settings"]
    lines += ["", f"Object-level means, surface protocol (seen: GT and reconstruction culled with the input "
                  f"frames, tau {100 * result['evaluation']['tau_object_m']:g} cm). {settings['frames']} frames at "
                  f"{settings['width']}x{settings['height']}, mapper preset {settings['preset']}"
                  f"{', config ' + settings['config'] if settings['config'] else ''}, backend {settings['backend']}, "
                  f"seed {settings['seed']}. ms/frame: mean wall time per frame of the run (ours: data + warp + "
                  f"optimisation; TSDF: data + fusion), final meshing excluded."]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tools/benchmark.py quality", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", default="tabletop,room",
                        help="comma-separated scene presets (smoke, tabletop, room; default %(default)s)")
    parser.add_argument("--frames", type=int, default=60, help="frames per sequence, count (default %(default)d)")
    parser.add_argument("--width", type=int, default=320, help="image width, pixels (default %(default)d)")
    parser.add_argument("--height", type=int, default=240, help="image height, pixels (default %(default)d)")
    parser.add_argument("--data", type=Path, default=Path("data/benchmarks"),
                        help="folder holding (or receiving) the generated scenes (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("runs/quality"),
                        help="output folder for runs, evaluations and the table (default %(default)s)")
    parser.add_argument("--preset", choices=("fast", "paper"), default="fast",
                        help="mapper settings: fast (reduced rays/steps, 10 mm meshes; CPU) or paper "
                             "(default %(default)s)")
    parser.add_argument("--config", default=None, help="JSON file of MapperConfig overrides (applied over --preset)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods (default %(default)s)")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: Taichi x64 + Warp cpu; gpu: CUDA (error without it) (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scene generation and mapping (default %(default)d)")
    parser.add_argument("--density", type=float, default=10.0,
                        help="evaluation samples per cm^2 on object meshes (default %(default)g)")
    parser.add_argument("--frame-stride", type=int, default=1,
                        help="seen-part culling with every n-th frame, frames (default %(default)d)")
    parser.add_argument("--ablation-growth", action="store_true",
                        help="run the grid-interpolation ablation instead (see its --help)")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--ablation-growth" in argv:
        # the ablation's own subcommand (`growth_ablation`), reachable under this name as the README says
        argv.remove("--ablation-growth")
        return growth_ablation.main(argv)
    args = build_parser().parse_args(argv)
    scenes = [name.strip() for name in args.scenes.split(",") if name.strip()]
    methods = [name.strip() for name in args.methods.split(",") if name.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if not scenes or unknown or not methods:
        print(f"error: --scenes must name presets and --methods a subset of {METHODS} (got {args.methods!r})",
              file=sys.stderr)
        return 2
    log = lambda message: print(message, file=sys.stderr)
    try:
        config = mapper_config(args.preset, args.config, args.backend, args.seed)
        evaluation = EvaluationConfig(object_density_per_m2=args.density * 1e4, frame_stride=args.frame_stride,
                                      backend=args.backend, evaluate_scene=False, seed=args.seed)
        result = {"settings": {"scenes": scenes, "methods": methods, "frames": args.frames, "width": args.width,
                               "height": args.height, "preset": args.preset, "config": args.config,
                               "backend": args.backend, "seed": args.seed},
                  "evaluation": {"thresholds_m": list(evaluation.thresholds_m), "protocol": "surface",
                                 "object_density_per_m2": evaluation.object_density_per_m2,
                                 "tau_object_m": evaluation.tau_object_m, "frame_stride": evaluation.frame_stride},
                  "scenes": {}, "runs": {}}
        for scene in scenes:
            sequence = ensure_scene(scene, args.data, frames=args.frames, width=args.width, height=args.height,
                                    seed=args.seed, log=log)
            result["scenes"][scene], result["runs"][scene] = {}, {}
            for method in methods:
                run_dir = args.out / scene / method
                log(f"{scene}: reconstructing with {method} -> {run_dir}")
                started = time.perf_counter()
                run = reconstruct(sequence, run_dir, config=config, method=method, frames=args.frames,
                                  progress=False, log=log)
                run_s = time.perf_counter() - started
                log(f"{scene}: evaluating {method}")
                metrics = evaluate_run(run_dir, sequence, evaluation)
                write_outputs(metrics, run_dir / "eval")
                result["scenes"][scene][method] = summary_row(metrics, run.timings, evaluation.thresholds_m)
                result["runs"][scene][method] = {"run": str(run_dir), "metrics": str(run_dir / "eval" / "metrics.json"),
                                                 "run_s": run_s, "evaluation_s": metrics["evaluation_time_s"],
                                                 "timings_mean_ms": run.timings["mean"]}
    except (ConfigError, DatasetError, RunError, EvaluationError, BackendUnavailable, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    table = markdown_table(result)
    write_json(args.out / "quality.json", result)
    write_text(args.out / "quality.md", table)
    print(table)
    log(f"wrote {args.out / 'quality.json'} and {args.out / 'quality.md'}")
    return 0
