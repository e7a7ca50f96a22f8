"""`tools/benchmark.py mapper`: ms per frame of the whole mapper, by phase, at a chosen scale.

Input is either a sequence folder (`--dataset`) or a synthetic stream (`--synthetic-objects K`):
K textured spheres on a floor seen by a slowly orbiting camera, ray-cast analytically in numpy
before timing starts, so the benchmark needs neither MuJoCo nor stored data (the GPU machine has
neither). The first `--warmup` frames (kernel compiles, object creation) are excluded from the
statistics.

A second table splits the phases by where the host spends its wall time (calls wrapped with a
timer for the run; on the GPU a call that waits for the device includes the wait, so the table
shows what blocks the host as well as what it computes).
"""
import argparse
import collections
import contextlib
import time

import numpy as np

from kernels.common.atomic_io import write_json
from engine.backend import select
from kernels.common.camera import Intrinsics, image_rays, look_at
from engine.config import load_config, to_dict
from engine.datasets import Frame, open_sequence
from engine.mapper import Mapper


def synthetic_frames(objects: int, frames: int, width: int, height: int, seed: int = 0):
    """Frames of `objects` spheres (radius 4-8 cm, a colour pattern each) on the plane z = 0."""
    rng = np.random.default_rng(seed)
    columns = int(np.ceil(np.sqrt(objects * 2)))
    rows = int(np.ceil(objects / columns))
    spacing = 0.22
    centres, radii = [], []
    for k in range(objects):
        r = rng.uniform(0.04, 0.08)
        x = (k % columns - (columns - 1) / 2) * spacing
        y = (k // columns - (rows - 1) / 2) * spacing
        centres.append((x, y, r))
        radii.append(r)
    centres, radii = np.array(centres), np.array(radii)
    colours = rng.uniform(0.2, 0.9, (objects, 2, 3))
    fx = fy = 0.5 * height / np.tan(np.radians(30.0))
    intrinsics = Intrinsics(fx, fy, width / 2 - 0.5, height / 2 - 0.5, width, height)
    pixel_rays = image_rays(intrinsics, height, width)
    extent = max(columns, rows) * spacing
    result = []
    for index in range(frames):
        angle = 0.6 * index / max(frames - 1, 1)
        eye = np.array([np.cos(angle) * 0.9 * extent, np.sin(angle) * 0.9 * extent, 0.7 * extent])
        pose = look_at(eye, np.zeros(3))
        directions = pixel_rays.reshape(-1, 3) @ pose[:3, :3].T
        depth = np.full(len(directions), np.inf)
        instance = np.zeros(len(directions), np.int32)
        hit_point = np.zeros_like(directions)
        # floor z = 0
        t_floor = -eye[2] / directions[:, 2]
        floor = t_floor > 0
        depth[floor] = t_floor[floor]
        for k in range(objects):
            offset = eye - centres[k]
            b = directions @ offset
            a = np.einsum("ij,ij->i", directions, directions)
            c = offset @ offset - radii[k] ** 2
            disc = b * b - a * c
            hit = disc > 0
            t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
            closer = hit & (t > 0) & (t < depth)
            depth[closer] = t[closer]
            instance[closer] = k + 1
        valid = np.isfinite(depth)
        hit_point[valid] = eye + directions[valid] * depth[valid, None]
        rgb = np.full((len(directions), 3), 0.5)
        checker = (np.floor(hit_point[:, 0] * 10) + np.floor(hit_point[:, 1] * 10)) % 2
        rgb[instance == 0] = (0.35 + 0.3 * checker[instance == 0])[:, None]
        for k in range(objects):
            mask = instance == k + 1
            stripe = (np.floor((hit_point[mask, 2]) / radii[k] * 4) % 2).astype(int)
            rgb[mask] = colours[k][stripe]
        result.append(Frame(index=index, rgb=rgb.reshape(height, width, 3).astype(np.float32),
                            depth=np.where(valid, depth, 0.0).reshape(height, width).astype(np.float32),
                            instance=instance.reshape(height, width), semantic=None, T_wc=pose,
                            intrinsics=intrinsics))
    return result, intrinsics


HOST_CALLS = (
    # (label, module, attribute path) of the calls timed for the host table
    ("warp: ObjectClouds.integrate", "kernels.warp.pointcloud", "ObjectClouds.integrate"),
    ("warp:   clouds read back for growing boxes", "kernels.warp.pointcloud", "ObjectClouds._read_clouds"),
    ("warp: Mapper._update_boxes", "engine.mapper", "Mapper._update_boxes"),
    ("warp:   resample_grids (box growth)", "engine.mapper", "resample_grids"),
    ("optimisation: FrameStore.add", "engine.keyframes", "FrameStore.add"),
    ("optimisation: KeyframeBuffers.schedule", "engine.keyframes", "KeyframeBuffers.schedule"),
    ("optimisation: train_step", "kernels.taichi.field", "NeuralFieldKernels.train_step"),
    ("optimisation: adamw_step", "engine.training", "adamw_step"),
)


@contextlib.contextmanager
def host_timers(frames_timed: list):
    """Wrap HOST_CALLS with wall-clock timers; yields {label: [ms per frame, ...]} filled per frame.

    `frames_timed` is a one-element list the caller sets to the current frame's row index (or
    None during warm-up)."""
    import importlib

    totals = collections.defaultdict(lambda: collections.defaultdict(float))
    restore = []
    for label, module_name, path in HOST_CALLS:
        owner = importlib.import_module(module_name)
        *parents, name = path.split(".")
        for parent in parents:
            owner = getattr(owner, parent, None)
        if owner is None or not hasattr(owner, name):
            continue
        original = getattr(owner, name)

        def timed(*args, _original=original, _label=label, **kwargs):
            start = time.perf_counter()
            try:
                return _original(*args, **kwargs)
            finally:
                if frames_timed[0] is not None:
                    totals[_label][frames_timed[0]] += (time.perf_counter() - start) * 1e3

        setattr(owner, name, timed)
        restore.append((owner, name, original))
    try:
        yield totals
    finally:
        for owner, name, original in reversed(restore):
            setattr(owner, name, original)


def main(argv) -> int:
    parser = argparse.ArgumentParser(prog="tools/benchmark.py mapper", description=__doc__)
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu", help="compute backend")
    parser.add_argument("--dataset", default=None, help="sequence folder to map instead of the synthetic stream")
    parser.add_argument("--synthetic-objects", type=int, default=50, help="objects of the synthetic stream (count)")
    parser.add_argument("--frames", type=int, default=20, help="frames to map (count)")
    parser.add_argument("--warmup", type=int, default=5, help="first frames excluded from the statistics (count)")
    parser.add_argument("--width", type=int, default=640, help="synthetic image width (pixels)")
    parser.add_argument("--height", type=int, default=480, help="synthetic image height (pixels)")
    parser.add_argument("--preset", choices=("paper", "fast"), default="paper", help="mapper settings")
    parser.add_argument("--config", default=None, help="JSON overrides of MapperConfig")
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    backend = select(args.backend)
    config = load_config(args.config, preset=None if args.preset == "paper" else args.preset, backend=args.backend)
    if args.dataset:
        sequence = open_sequence(args.dataset)
        frames = [sequence[i] for i in range(min(args.frames, len(sequence)))]
        intrinsics = sequence.intrinsics
    else:
        frames, intrinsics = synthetic_frames(args.synthetic_objects, args.frames, args.width, args.height)
    rows = []
    current = [None]
    with host_timers(current) as host:
        mapper = Mapper(config, intrinsics, intrinsics.height, intrinsics.width, warp_device=backend.warp_device)
        for index, frame in enumerate(frames):
            current[0] = index if index >= args.warmup or args.warmup >= len(frames) else None
            start = time.perf_counter()
            report = mapper.step(frame)
            total = (time.perf_counter() - start) * 1e3
            rows.append({**report.timings_ms, "total": total, "objects": len(mapper.records)})
    steady = rows[args.warmup:] or rows
    steady_indices = range(len(rows))[args.warmup:] or range(len(rows))
    host_median = {label: float(np.median([per_frame.get(i, 0.0) for i in steady_indices]))
                   for label, per_frame in host.items()}
    phases = ("data", "warp", "optimisation", "total")
    median = {phase: float(np.median([row[phase] for row in steady])) for phase in phases}
    objects = steady[-1]["objects"] + (1 if mapper.background_record is not None else 0)
    rays = config.sampling.rays_per_object * len(mapper.records) + (
        config.background.rays if mapper.background_record is not None else 0)
    samples = rays * config.sampling.samples_per_ray * config.optim.steps_per_frame
    samples_per_s = samples / (median["optimisation"] / 1e3)
    print(f"mapper benchmark, backend {args.backend}, {len(frames)} frames ({len(steady)} timed), "
          f"{objects} models incl. background, {rays} rays/step, {config.optim.steps_per_frame} steps/frame")
    print("| phase | median ms/frame |")
    print("|---|---|")
    for phase in phases:
        print(f"| {phase} | {median[phase]:.1f} |")
    print(f"samples/s (optimisation): {samples_per_s / 1e6:.2f} M")
    print("| host wall time inside (includes device waits) | median ms/frame |")
    print("|---|---|")
    for label, _, _ in HOST_CALLS:
        if label in host_median:
            print(f"| {label} | {host_median[label]:.1f} |")
    if args.json:
        write_json(args.json, {"median_ms": median, "rows": rows, "models": objects, "rays_per_step": rays,
                               "samples_per_s": samples_per_s, "host_median_ms": host_median, "backend": args.backend, "config": to_dict(config)})
    return 0
