"""`priormap-generate --preset NAME --out DIR` (`tools/generate_scene.py`): render a synthetic scene."""
from __future__ import annotations

import argparse
import dataclasses
import sys

from scenes.generator import GenerationConfig, generate
from scenes.layout import PlacementError
from scenes.model import ModelConfig
from scenes.noise import NoiseConfig
from scenes.spec import SpecError
from scenes.trajectory import KINDS, TrajectoryConfig

NOISE_FLAGS = {
    "depth_sigma_a": ("--depth-sigma-a", float, "constant part of the depth noise std, metres"),
    "depth_sigma_b": ("--depth-sigma-b", float, "quadratic part of the depth noise std, 1/metre (sigma = a + b z^2)"),
    "edge_dropout": ("--edge-dropout", float, "probability [0-1] of losing depth in the band along depth edges"),
    "grazing_angle_deg": ("--grazing-angle", float, "drop depth where the surface is seen more obliquely than this, "
                                                     "degrees (90 = off)"),
    "mask_boundary_flip": ("--mask-boundary-flip", float, "probability [0-1] that an instance-boundary pixel takes "
                                                          "its neighbour's label"),
    "mask_morph_px": ("--mask-morph", int, "erode/dilate each object's mask by up to this radius per frame, pixels"),
    "blob_rate": ("--blob-rate", float, "mean number of spurious mask blobs per frame"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Render a synthetic RGB-D scene with MuJoCo: RGB, depth (uint16 mm), instance and class "
                    "masks, camera poses (traj_w_c.txt, OpenCV T_wc) and GT meshes, in the vMAP Replica layout "
                    "plus scene.json per sequence.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--preset", help="preset name from scenes/presets/ (smoke, tabletop, room)")
    source.add_argument("--spec", help="path to a scene spec JSON file (format: scenes/spec.py)")
    parser.add_argument("--out", required=True, help="output folder (created; a scene generated there before is replaced whole)")
    parser.add_argument("--frames", type=int, default=300, help="frames per sequence, count (default 300)")
    parser.add_argument("--seed", type=int, default=0, help="random seed, integer; same seed -> same bytes (default 0)")
    parser.add_argument("--width", type=int, default=640, help="image width, pixels (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height, pixels (default 480)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate, Hz (default 30)")
    parser.add_argument("--sequences", type=int, default=1,
                        help="sequences of the original arrangement seq0..seqN-1, each its own trajectory, count "
                             "(default 1)")
    parser.add_argument("--rearranged", action="store_true",
                        help="also render seq<N>_rearranged after some objects moved (GT in meshes_rearranged/)")
    parser.add_argument("--trajectory", choices=KINDS, default="walk",
                        help="camera path: orbit around the objects or a random smooth walk (default walk)")
    parser.add_argument("--speed", type=float, default=TrajectoryConfig.speed,
                        help=f"walk speed, metres per second (default {TrajectoryConfig.speed})")
    parser.add_argument("--settle", action="store_true", help="let MuJoCo physics settle the objects first")
    parser.add_argument("--no-shadows", action="store_true", help="render without shadows (faster)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    noise = parser.add_argument_group("sensor noise (all off by default)")
    noise.add_argument("--noise", action="store_true",
                       help="turn on every noise model with realistic values (NoiseConfig.realistic()); the flags "
                            "below override single values")
    for field, (flag, kind, text) in NOISE_FLAGS.items():
        noise.add_argument(flag, type=kind, default=None, dest=field, help=text)
    return parser


def noise_from_args(args: argparse.Namespace) -> NoiseConfig:
    base = NoiseConfig.realistic() if args.noise else NoiseConfig()
    overrides = {field: getattr(args, field) for field in NOISE_FLAGS if getattr(args, field) is not None}
    return dataclasses.replace(base, **overrides)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = GenerationConfig(
        frames=args.frames, seed=args.seed, width=args.width, height=args.height, fps=args.fps,
        sequences=args.sequences, rearranged=args.rearranged, settle=args.settle,
        trajectory=TrajectoryConfig(kind=args.trajectory, speed=args.speed), noise=noise_from_args(args),
        model=ModelConfig(shadows=not args.no_shadows))
    try:
        result = generate(args.preset or args.spec, args.out, config, progress=not args.no_progress)
    except (SpecError, PlacementError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {len(result.sequence_dirs)} sequence(s) to {result.scene_dir}: "
          + ", ".join(p.name for p in result.sequence_dirs))
    if result.moved:
        print(f"moved in the rearranged variant: {', '.join(result.moved)}")
    return 0
