"""Benchmark of the per-frame Warp geometry kernels: `tools/benchmark.py warp --help`.

A synthetic frame: K spheres (radius 4-9 cm) floating 0.8-2.5 m in front of a wall, rendered
analytically (planar depth, instance ids) at W x H; the camera sways a little from frame to frame.
Timed per frame, after warm-up frames, with wp.synchronize: ObjectClouds.integrate (all objects),
one batched reprojection check (2000 surface points per object) and visibility culling of the GT
sphere meshes (642 vertices per object). The median over frames is printed.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh
import warp as wp
from rich.console import Console
from rich.table import Table

from kernels.common.camera import Intrinsics, image_rays
from kernels.common.errors import BackendUnavailable
from kernels.warp.culling import VisibilityAccumulator
from kernels.warp.pointcloud import ObjectCloudConfig, ObjectClouds
from kernels.warp.reprojection import reprojection_check_labels
from kernels.warp.runtime import device


def parse(argv):
    parser = argparse.ArgumentParser(prog="tools/benchmark.py warp", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu", help="Warp device (cpu or cuda:0)")
    parser.add_argument("--objects", type=int, default=50, help="objects in view (count)")
    parser.add_argument("--width", type=int, default=640, help="image width (pixels)")
    parser.add_argument("--height", type=int, default=480, help="image height (pixels)")
    parser.add_argument("--frames", type=int, default=12, help="timed frames after 3 warm-up frames (count)")
    parser.add_argument("--voxel-size", type=float, default=0.01, help="initial cloud voxel edge (metres)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sphere layout (integer)")
    return parser.parse_args(argv)


def sphere_scene(objects: int, rng: np.random.Generator):
    """Centres [K, 3] and radii [K] of spheres in a grid-like layout in front of the camera."""
    columns = int(np.ceil(np.sqrt(objects * 4 / 3)))
    index = np.arange(objects)
    z = rng.uniform(0.8, 2.5, objects)
    x = ((index % columns) / max(columns - 1, 1) - 0.5) * 0.9 * z
    y = ((index // columns) / max((objects - 1) // columns, 1) - 0.5) * 0.65 * z
    return np.stack([x, y, z], axis=1), rng.uniform(0.04, 0.09, objects)


def render(centres, radii, intrinsics, pose, width, height, wall=3.0):
    """Planar depth (metres) and instance ids (1..K) of spheres before a wall at z = wall (world)."""
    directions = image_rays(intrinsics, height, width).reshape(-1, 3) @ pose[:3, :3].T
    origin = pose[:3, 3]
    best = (wall - origin[2]) / directions[:, 2]
    instance = np.zeros(len(directions), np.int32)
    for k, (centre, radius) in enumerate(zip(centres, radii)):
        offset = origin - centre
        b = directions @ offset
        a = np.einsum("ij,ij->i", directions, directions)
        c = offset @ offset - radius ** 2
        disc = b * b - a * c
        hit = disc > 0
        t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        closer = hit & (t > 0) & (t < best)
        best = np.where(closer, t, best)
        instance[closer] = k + 1
    # Rays have unit camera z, so the ray parameter is the planar depth.
    return best.reshape(height, width).astype(np.float32), instance.reshape(height, width)


def sway(frame: int) -> np.ndarray:
    pose = np.eye(4)
    angle = 0.01 * np.sin(frame / 3.0)
    pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    pose[:3, 3] = [0.02 * np.sin(frame / 2.0), 0.01 * np.cos(frame / 4.0), 0.0]
    return pose


def main(argv) -> int:
    args = parse(argv)
    if args.objects < 1 or args.frames < 1:
        raise SystemExit("--objects and --frames must be >= 1")
    try:
        warp_device = device(args.backend)
    except BackendUnavailable as error:
        print(f"error: {error}")
        return 2
    rng = np.random.default_rng(args.seed)
    centres, radii = sphere_scene(args.objects, rng)
    focal = 0.5 * args.height / np.tan(np.radians(27.5))
    intrinsics = Intrinsics(fx=focal, fy=focal, cx=args.width / 2 - 0.5, cy=args.height / 2 - 0.5)
    warmup = 3
    frames = [render(centres, radii, intrinsics, sway(f), args.width, args.height)
              for f in range(warmup + args.frames)]
    sphere = trimesh.creation.icosphere(subdivisions=3)
    gt_vertices = np.concatenate([sphere.vertices * r + c for c, r in zip(centres, radii)])
    surface = np.concatenate([sphere.vertices[rng.integers(0, len(sphere.vertices), 2000)] * r + c
                              for c, r in zip(centres, radii)])
    labels = np.repeat(np.arange(1, args.objects + 1), 2000)

    clouds = ObjectClouds(ObjectCloudConfig(voxel_size=args.voxel_size), warp_device, initial_objects=args.objects)
    culling = VisibilityAccumulator(gt_vertices, intrinsics, device=warp_device)
    timings = {"integrate": [], "reprojection": [], "culling": []}
    for f, (depth, instance) in enumerate(frames):
        pose = sway(f)
        steps = {
            "integrate": lambda: clouds.integrate(depth, instance, intrinsics, pose),
            "reprojection": lambda: reprojection_check_labels(surface, labels, instance, depth, pose, intrinsics,
                                                              device=warp_device),
            "culling": lambda: culling.add_frame(depth, pose),
        }
        for name, step in steps.items():
            wp.synchronize()
            start = time.perf_counter()
            step()
            wp.synchronize()
            if f >= warmup:
                timings[name].append(time.perf_counter() - start)

    table = Table(title=f"Warp per-frame kernels: {args.objects} objects, {args.width}x{args.height}, "
                        f"device {warp_device}, median of {args.frames} frames")
    table.add_column("step")
    table.add_column("ms / frame", justify="right")
    table.add_column("work", justify="right")
    work = {"integrate": f"{args.width * args.height} px",
            "reprojection": f"{len(surface)} points",
            "culling": f"{len(gt_vertices)} vertices"}
    total = 0.0
    for name, values in timings.items():
        median = 1e3 * float(np.median(values))
        total += median
        table.add_row(name, f"{median:.2f}", work[name])
    table.add_row("total", f"{total:.2f}", "")
    Console().print(table)
    voxels = sum(len(clouds.cloud(i).keys) for i in clouds.instance_ids)
    print(f"objects with clouds: {len(clouds.instance_ids)}, voxels stored: {voxels}, "
          f"vertices seen: {culling.seen.mean():.1%}")
    return 0
