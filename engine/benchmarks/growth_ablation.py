"""`tools/benchmark.py quality --ablation-growth`: grid interpolation vs re-initialisation at box growth.

Runs the mapper twice on one sequence (grids interpolated into the grown box, or re-initialised:
`objects.reinitialise_on_growth`), with intermediate meshes every `--mesh-every` frames, and
plots the completion ratio at 1 cm on the parts seen so far around every box growth (paper §4.3,
figure "grid interpolation"); protocol and evaluation in `engine.evaluation.ablation`. Writes

    <out>/ablation.json   per-offset mean / median / 20th / 80th percentile of each variant,
                          the per-object curves and the growth events
    <out>/ablation.md     the table printed on the console
    <out>/ablation.png    median with the 20-80 % band (dashed: mean), growth at offset 0
    <out>/interpolate/, <out>/reinitialise/   the two run folders

The input is `--dataset SEQUENCE` or a generated preset (`--scene`, reused when present).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Callable

from engine.benchmarks.scene_data import ensure_scene
from engine.benchmarks.summary import mapper_config
from engine.config import ConfigError, MapperConfig
from engine.datasets import DatasetError, open_sequence
from engine.evaluation.ablation import GrowthAblationConfig, evaluate_ablation, markdown_table, write_outputs
from engine.evaluation.metrics import EvaluationError
from engine.run import RunError, reconstruct
from kernels.common.errors import BackendUnavailable

VARIANTS = {"interpolate": False, "reinitialise": True}
"""Variant name -> value of `objects.reinitialise_on_growth`."""


def run_growth_ablation(dataset: str | Path, out_dir: str | Path, base_config: MapperConfig, *,
                        config: GrowthAblationConfig = GrowthAblationConfig(), frames: int | None = None,
                        progress: bool = False, log: Callable[[str], None] = print) -> dict:
    """Run the mapper once per variant into `out_dir/<variant>`, evaluate (`engine.evaluation.ablation`),
    write the outputs into `out_dir`; returns the ablation dict. `base_config`'s
    `objects.reinitialise_on_growth` and `meshing.every_n_frames` are set here."""
    out_dir = Path(out_dir)
    runs = {}
    for name, reinitialise in VARIANTS.items():
        variant_config = dataclasses.replace(
            base_config, objects=dataclasses.replace(base_config.objects, reinitialise_on_growth=reinitialise),
            meshing=dataclasses.replace(base_config.meshing, every_n_frames=config.mesh_every))
        log(f"mapping with grids {'re-initialised' if reinitialise else 'interpolated'} at box growth")
        reconstruct(dataset, out_dir / name, config=variant_config, method="ours", frames=frames, progress=progress,
                    log=log, overwrite=True)  # the benchmark owns its run folders
        runs[name] = out_dir / name
    result = evaluate_ablation(runs, open_sequence(dataset).path, config, progress=log)
    result["paths"] = {k: str(v) for k, v in write_outputs(result, out_dir).items()}
    return result


def build_parser() -> argparse.ArgumentParser:
    defaults = GrowthAblationConfig()
    parser = argparse.ArgumentParser(prog="tools/benchmark.py quality --ablation-growth", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=None, help="sequence folder to map (default: generate --scene)")
    parser.add_argument("--scene", default="tabletop", help="scene preset generated when no --dataset "
                                                            "(default %(default)s)")
    parser.add_argument("--frames", type=int, default=60, help="frames to map, count (default %(default)d)")
    parser.add_argument("--width", type=int, default=320, help="generated image width, pixels (default %(default)d)")
    parser.add_argument("--height", type=int, default=240, help="generated image height, pixels (default %(default)d)")
    parser.add_argument("--data", type=Path, default=Path("data/benchmarks"),
                        help="folder holding (or receiving) generated scenes (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("runs/growth_ablation"),
                        help="output folder (default %(default)s)")
    parser.add_argument("--preset", choices=("fast", "paper"), default="fast", help="mapper settings "
                                                                                   "(default %(default)s)")
    parser.add_argument("--config", default=None, help="JSON file of MapperConfig overrides (over --preset)")
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu", help="compute backend "
                                                                                "(default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of generation and mapping (default %(default)d)")
    parser.add_argument("--mesh-every", type=int, default=defaults.mesh_every,
                        help="intermediate meshes every n frames, frames (default %(default)d)")
    parser.add_argument("--window-before", type=int, default=defaults.window_before,
                        help="frames before each growth in the curves, frames (default %(default)d)")
    parser.add_argument("--window-after", type=int, default=defaults.window_after,
                        help="frames after each growth in the curves, frames (default %(default)d)")
    parser.add_argument("--density", type=float, default=defaults.density_per_m2 / 1e4,
                        help="evaluation samples per cm^2 on GT and intermediate meshes (default %(default)g)")
    parser.add_argument("--frame-stride", type=int, default=defaults.frame_stride,
                        help="seen-part culling with every n-th frame, frames (default %(default)d)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = lambda message: print(message, file=sys.stderr)
    try:
        config = GrowthAblationConfig(window_before=args.window_before, window_after=args.window_after,
                                      mesh_every=args.mesh_every, density_per_m2=args.density * 1e4,
                                      frame_stride=args.frame_stride, backend=args.backend, seed=args.seed)
        mapper = mapper_config(args.preset, args.config, args.backend, args.seed)
        dataset = args.dataset or ensure_scene(args.scene, args.data, frames=args.frames, width=args.width,
                                               height=args.height, seed=args.seed, log=log)
        result = run_growth_ablation(dataset, args.out, mapper, config=config, frames=args.frames, log=log)
    except (ConfigError, DatasetError, RunError, EvaluationError, BackendUnavailable, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(markdown_table(result))
    log("wrote " + ", ".join(result["paths"].values()))
    return 0
