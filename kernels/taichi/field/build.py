"""`build_kernels`: the options of a kernel set, their per-backend defaults, and the caches.

Each kernel is built once per what it depends on (the training pass: spec, float type and its own
pass options; render: also the render samples; query; embed), so two kernel sets that differ only
in, say, `render_samples` share their training kernel and compile it once (Taichi compiles a
kernel on its first launch). Object, ray and point counts are runtime shapes.
"""
import dataclasses
import os
import warnings

import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi import runtime
from kernels.taichi.field.fused import FusedOptions, shared_memory_verdict
from kernels.taichi.field.interface import NeuralFieldKernels

TRAINING_PASS_VARIABLE = "PRIORMAP_TRAINING_PASS"
"""Environment variable ('fused' or 'staged') overriding the default training pass (benchmarks
and device checks compare the two without editing configs); an explicit fused_training wins."""

_KERNEL_SETS: dict = {}


@dataclasses.dataclass(frozen=True)
class KernelOptions:
    """Compile-time options of one kernel set, resolved (build_kernels documents each)."""

    render_samples: int
    feature_major: bool
    reduction_tile: int
    interleaved_reduction: bool
    mlp_block: int
    fused_training: bool
    block_threads: int
    block_rays: int


def build_kernels(spec: ModelSpec, dtype=ti.f32, render_samples: int = 24,
                  feature_major: bool | None = None, reduction_tile: int | None = None,
                  interleaved_reduction: bool | None = None, mlp_block: int | None = None,
                  fused_training: bool | None = None, block_threads: int | None = None,
                  block_rays: int | None = None) -> NeuralFieldKernels:
    """Kernels for `spec` in `dtype` (ti.f32 or ti.f64, or 'f32'/'f64'); cached, so equal arguments
    share one kernel set, and sets that differ share every kernel whose options agree.

    render_samples: compile-time samples per ray of `render` (24 for keyframe synthesis).
    fused_training: train with the fused pass instead of the staged one. Default: fused for MLPs
        up to 64 wide and 3 hidden layers in all (the object model: 1.2-1.6x faster on the CPU),
        staged otherwise (a vMAP-size background, 4 x 128 + 2 x 128 hidden, 1024 rays: 0.45 s per
        step fused vs 0.34-0.44 s staged on the CPU, and a 424 s cold compile); on CUDA fused only
        where its block plan fits the card's and Taichi's shared memory (48 KB,
        `fused.TAICHI_SHARED_LIMIT_BYTES`: the object model's 87 KB plan does not), else staged with
        the reason in `fallback_reason` (and a warning when $PRIORMAP_TRAINING_PASS = fused asked
        for the fused pass). $PRIORMAP_TRAINING_PASS = fused | staged overrides the default (fused
        still only where it fits). Explicit fused_training=True where
        it does not fit is an error.
    feature_major: per-sample scratch layout of the staged pass, render and query, default
        feature-major (consecutive samples of one feature contiguous: coalesced on CUDA).
        Sample-major (False) is kept and tested.
    reduction_tile: samples per MLP-gradient reduction tile of the staged pass (~N / tile atomics
        per weight and object; default 1024 on CUDA, 2048 on CPU).
    interleaved_reduction: staged pass: tile t holds samples t, t + tiles, ... instead of a
        contiguous range (default on CUDA: coalesced reads across a warp; contiguous on CPU).
    mlp_block: outputs per pass of a hidden layer in the per-sample forward of the staged pass,
        render and query (inputs per pass in the staged backward): each scratch input is read once
        per block, with `mlp_block` accumulators in registers (default 4; must divide the hidden
        widths to take effect).
    block_threads, block_rays: fused pass: threads of one block and rays it trains per pass
        (default 64 and 64 // samples_per_ray: 4 rays = 56 samples, one per thread).
    """
    backend = runtime.current_backend()
    if backend is None:
        raise RuntimeError("call kernels.taichi.runtime.init(backend) before build_kernels")
    dtype = runtime.dtype(dtype) if isinstance(dtype, str) else dtype
    if dtype not in (ti.f32, ti.f64):
        raise ValueError(f"dtype must be ti.f32 or ti.f64, got {dtype}")
    feature_major = True if feature_major is None else feature_major
    reduction_tile = (1024 if backend == "gpu" else 2048) if reduction_tile is None else reduction_tile
    interleaved_reduction = backend == "gpu" if interleaved_reduction is None else interleaved_reduction
    mlp_block = 4 if mlp_block is None else mlp_block
    block_threads = 64 if block_threads is None else block_threads
    block_rays = max(1, block_threads // spec.samples_per_ray) if block_rays is None else block_rays
    fallback_reason = None
    if fused_training is None:
        fused_training, fallback_reason = _default_pass(spec, dtype, backend, FusedOptions(int(block_threads),
                                                                                          int(block_rays)))
    if min(int(reduction_tile), int(render_samples), int(mlp_block), int(block_threads), int(block_rays)) < 1:
        raise ValueError(f"reduction_tile, render_samples, mlp_block, block_threads and block_rays must be >= 1, "
                         f"got {reduction_tile}, {render_samples}, {mlp_block}, {block_threads}, {block_rays}")
    if fused_training and (len(spec.geometry_widths) < 3 or len(spec.color_widths) < 3):
        raise ValueError("the fused training pass needs at least one hidden layer in each MLP")
    options = KernelOptions(int(render_samples), bool(feature_major), int(reduction_tile), bool(interleaved_reduction),
                            int(mlp_block), bool(fused_training), int(block_threads), int(block_rays))
    key = (spec, dtype, options)
    if key not in _KERNEL_SETS:
        kernels = NeuralFieldKernels(spec, dtype, options, shared_memory=backend == "gpu")
        kernels.fallback_reason = fallback_reason
        if fallback_reason and os.environ.get(TRAINING_PASS_VARIABLE) == "fused":  # asked for, not given
            warnings.warn(f"training with the staged pass: {fallback_reason}", stacklevel=2)
        _KERNEL_SETS[key] = kernels
    return _KERNEL_SETS[key]


def _default_pass(spec: ModelSpec, dtype, backend: str, fused_options: FusedOptions) -> tuple[bool, str | None]:
    """(fused?, why the fused pass was not taken where it would have been) for `build_kernels`'
    default: the environment override, else the measured rule for the MLP size, then on CUDA the
    block plan against the card's shared memory."""
    choice = os.environ.get(TRAINING_PASS_VARIABLE, "")
    if choice not in ("", "fused", "staged"):
        raise ValueError(f"${TRAINING_PASS_VARIABLE} must be 'fused' or 'staged', got {choice!r}")
    if choice == "staged" or (not choice and not _fused_pays(spec)):
        return False, None
    if backend == "gpu":
        _, reason = shared_memory_verdict(spec, dtype, fused_options, runtime.cuda_limits())
        if reason is not None:
            return False, f"the fused pass does not fit: {reason}"
    return True, None


def _fused_pays(spec: ModelSpec) -> bool:
    """Whether the fused pass is the faster one for `spec`: object-size MLPs (measured on the CPU,
    see build_kernels)."""
    hidden = (*spec.geometry_hidden, *spec.color_hidden)
    return bool(spec.geometry_hidden) and bool(spec.color_hidden) and max(hidden) <= 64 and len(hidden) <= 3
