"""`python tools/benchmark.py scenes`: seconds per frame of the scene generator (render + write).

Times the tabletop preset at 640x480 by default: one warm-up run builds assets/model (reported
separately as set-up time), then the per-frame cost is the slope between a short and a long run,
so model compilation and asset generation do not count as frame time.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

from scenes.generator import GenerationConfig, generate
from scenes.model import ModelConfig
from scenes.noise import NoiseConfig


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="benchmark.py scenes", description=__doc__)
    parser.add_argument("--preset", default="tabletop", help="preset name (default tabletop)")
    parser.add_argument("--frames", type=int, default=40, help="frames of the long run, count (default 40)")
    parser.add_argument("--width", type=int, default=640, help="image width, pixels (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height, pixels (default 480)")
    parser.add_argument("--no-shadows", action="store_true", help="render without shadows")
    parser.add_argument("--noise", action="store_true", help="with realistic sensor noise")
    args = parser.parse_args(argv)
    def run(frames: int) -> float:
        config = GenerationConfig(frames=frames, width=args.width, height=args.height,
                                  noise=NoiseConfig.realistic() if args.noise else NoiseConfig(),
                                  model=ModelConfig(shadows=not args.no_shadows))
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            generate(args.preset, out, config, progress=False)
            return time.perf_counter() - start

    short_frames = max(2, args.frames // 8)
    short = run(short_frames)
    long = run(args.frames)
    per_frame = (long - short) / (args.frames - short_frames)
    setup = short - short_frames * per_frame
    print(f"scenes: preset={args.preset} {args.width}x{args.height} shadows={not args.no_shadows} "
          f"noise={args.noise} cores={os.cpu_count()}")
    print(f"  set-up (assets, layout, compile, GT meshes): {setup:.2f} s")
    print(f"  per frame (render RGB + depth/segmentation, write 4 PNGs): {per_frame:.3f} s "
          f"({1.0 / per_frame:.1f} frames/s; target <= 0.2 s)")
    return 0
