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
from pathlib import Path

from engine.benchmarks import growth_ablation
from engine.benchmarks.batch import Pair, run_pairs
from engine.benchmarks.scene_data import Generation
from engine.benchmarks.summary import columns, format_cell, mapper_config
from engine.cluster import ClusterError, add_arguments
from engine.config import ConfigError
from engine.evaluation.config import EvaluationConfig
from engine.methods.base import METHODS
from kernels.common.atomic_io import write_json, write_text


def markdown_table(result: dict) -> str:
    thresholds = result["evaluation"]["thresholds_m"]
    cols = columns(thresholds)
    lines = ["| scene | method | " + " | ".join(header for _, header in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for scene, methods in result["scenes"].items():
        for method, row in methods.items():
            cells = [format_cell(key, row) for key, _ in cols]
            lines.append(f"| {scene} | {method} | " + " | ".join(cells) + " |")
    failed = [(scene, method, error) for scene, methods in result.get("failed", {}).items()
              for method, error in methods.items()]
    lines += [f"| {scene} | {method} | " + " | ".join("—" for _ in cols) + " |" for scene, method, _ in failed]
    lines += [""] * bool(failed) + [f"Failed: {scene} / {method}: {error}" for scene, method, error in failed]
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
    add_arguments(parser, "runs")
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
    if not scenes or unknown or not methods or args.workers < 1:
        print(f"error: --scenes must name presets, --methods a subset of {METHODS} (got {args.methods!r}) and "
              f"--workers be >= 1", file=sys.stderr)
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
                  "scenes": {}, "runs": {}, "failed": {}}
        generations = {scene: Generation(scene, args.data, args.frames, args.seed, args.width, args.height)
                       for scene in scenes}
        pairs = [Pair(scene, method, method, config, args.out / scene / method, evaluation, frames=args.frames)
                 for scene in scenes for method in methods]
        outcomes = run_pairs(pairs, generations, workers=args.workers, address=args.ray_address, log=log,
                             progress=sys.stderr.isatty())
    except (ClusterError, ConfigError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for pair in pairs:
        outcome = outcomes[pair.key]
        for part in ("scenes", "runs", "failed"):
            result[part].setdefault(pair.scene, {})
        if outcome.ok:
            result["scenes"][pair.scene][pair.method] = outcome.value["row"]
            result["runs"][pair.scene][pair.method] = {key: outcome.value[key] for key in (
                "run", "metrics", "run_s", "evaluation_s", "timings_mean_ms")}
        else:
            result["failed"][pair.scene][pair.method] = outcome.error
            log(f"error: {pair.key}: {outcome.error} (log: {pair.log_file})")
    table = markdown_table(result)
    write_json(args.out / "quality.json", result)
    write_text(args.out / "quality.md", table)
    print(table)
    log(f"wrote {args.out / 'quality.json'} and {args.out / 'quality.md'}")
    return 2 if any(result["failed"].values()) else 0
