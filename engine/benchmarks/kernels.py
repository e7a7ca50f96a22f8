"""Benchmark of one training step of the neural-field kernels: `tools/benchmark.py kernels --help`.

A step = train_step (forward, compositing, losses, backward, MLP weight-gradient reduction; one
launch) + AdamW (one launch), timed with ti.sync after warm-up; the median over repeats is shown.
FLOP per sample count the MLP multiply-adds of forward + backward (input and weight gradients,
x2 FLOP per MAC); the floor is that FLOP count at FP32_FLOOR_FLOPS (an H100's ~60 TFLOP/s of
non-tensor fp32).
"""
import argparse
import os
import time

import numpy as np

from engine.backend import select
from engine.config import BackgroundConfig, MapperConfig
from engine.training import ModelGroup, print_kernel_profile, sync
from kernels.host import synthetic_batch
from kernels.spec import ModelSpec, mlp_layer_offsets
from kernels.taichi.field import as_ndarray

FP32_FLOOR_FLOPS = 60e12
"""Peak non-tensor fp32 rate used for the floor (H100 SXM: ~67 TFLOP/s; 60 used here, rounded down)."""


def flop_per_sample(spec: ModelSpec) -> int:
    """2 x (forward + input-gradient + weight-gradient) MACs of both MLPs for one sample."""
    forward_macs = sum(fan_in * fan_out for widths in (spec.geometry_widths, spec.color_widths)
                       for _, _, fan_in, fan_out in mlp_layer_offsets(widths))
    return 2 * 3 * forward_macs


def parse(argv):
    parser = argparse.ArgumentParser(prog="tools/benchmark.py kernels", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=("cpu", "gpu"), default="cpu", help="Taichi backend (x64 or CUDA)")
    parser.add_argument("--objects", type=int, default=2, help="objects K trained in one step (count)")
    parser.add_argument("--rays", type=int, default=512, help="rays R per object per step (count)")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps after 2 warm-up steps (count)")
    parser.add_argument("--dtype", choices=("f32", "f64"), default="f32", help="float type of the kernels")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random models and rays")
    parser.add_argument("--mlp-block", type=int, default=None,
                        help="outputs per pass of a hidden layer (count; default: build_kernels' default)")
    parser.add_argument("--training", choices=("default", "fused", "staged"), default="default",
                        help="training pass: build_kernels' default (fused on CPU for object-size MLPs, "
                             "staged on CUDA) or either one")
    parser.add_argument("--model", choices=("object", "background"), default="object",
                        help="model spec: the paper's object model, or the mapper's default background model")
    parser.add_argument("--block-threads", type=int, default=None,
                        help="fused pass: threads per block (count; default: build_kernels' default)")
    parser.add_argument("--block-rays", type=int, default=None,
                        help="fused pass: rays one block trains per pass (count; default: build_kernels' default)")
    return parser.parse_args(argv)


def main(argv) -> int:
    args = parse(argv)
    if args.objects < 1 or args.rays < 1 or args.repeats < 1:
        raise SystemExit("--objects, --rays and --repeats must be >= 1")
    select(args.backend, warp=False)
    spec = ModelSpec()
    if args.model == "background":
        spec = BackgroundConfig().spec(spec)
    rng = np.random.default_rng(args.seed)
    fused = {"default": None, "fused": True, "staged": False}[args.training]
    try:
        group = ModelGroup(spec, args.dtype, args.rays, capacity=args.objects,
                           kernel_options={"mlp_block": args.mlp_block, "fused_training": fused,
                                           "block_threads": args.block_threads, "block_rays": args.block_rays})
    except ValueError as error:  # e.g. --training fused where its block plan does not fit
        raise SystemExit(f"tools/benchmark.py kernels: {error}") from None
    models, kernels = group.models, group.kernels
    slots = np.arange(args.objects)
    models.initialise(slots, seed=args.seed)
    host = synthetic_batch.random_params(spec, args.objects, rng)
    models.set_transforms(slots, host["world_to_cube"])
    rays = synthetic_batch.random_rays(spec, host, slots, args.rays, rng, padding_fraction=0.0)
    device_rays = tuple(as_ndarray(rays[name], group.dtype) for name in
                        ("ray_origin", "ray_dir", "sample_t", "target_rgb", "target_depth", "target_mask",
                         "ray_weight"))
    defaults = MapperConfig()  # the paper's loss weights and AdamW settings
    loss, adamw = defaults.loss.kernel(), defaults.optim.adamw()

    def step():
        group.step(slots, slots + 1, loss, adamw, rays=device_rays)

    start = time.perf_counter()
    step()
    sync()
    first = time.perf_counter() - start
    step()
    sync()
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    samples = args.objects * args.rays * spec.samples_per_ray
    flop = flop_per_sample(spec)
    floor = samples * flop / FP32_FLOOR_FLOPS
    print(f"backend {args.backend}  dtype {args.dtype}  objects {args.objects}  rays/object {args.rays}  "
          f"samples/ray {spec.samples_per_ray}  samples/step {samples}  "
          f"training pass {'fused' if kernels.fused_training else 'staged'}"
          + (f" (block {kernels.plan.threads} threads x {kernels.plan.rays} rays, {kernels.plan.size * (4 if args.dtype == 'f32' else 8)} B of block memory)"
             if kernels.fused_training else ""))
    print(f"first step (compile or cache load + run): {first:.2f} s")
    print(f"FLOP per sample (MLP fwd+bwd, 2/MAC): {flop}")
    print(f"ms per step (train_step + AdamW, median of {args.repeats}): {median * 1e3:.2f}  "
          f"[min {min(times) * 1e3:.2f}, max {max(times) * 1e3:.2f}]")
    print(f"samples/s: {samples / median / 1e6:.3f} M")
    print(f"fp32 floor at {FP32_FLOOR_FLOPS / 1e12:.0f} TFLOP/s: {floor * 1e3:.3f} ms per step; "
          f"ratio to floor: {median / floor:.1f}x")
    if os.environ.get("PRIORMAP_TAICHI_PROFILE") == "1":
        print_kernel_profile()
    return 0
