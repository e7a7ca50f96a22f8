"""The kernel-set cache of build_kernels: each kernel is built (and so compiled) once per what it
depends on; a render option never rebuilds a training pass. Uses the kernel sets other tests
compile anyway, so it adds no compile of its own."""
import dataclasses

import numpy as np
import taichi as ti

from neural_field_cases import CONFIG, SPEC, make_case, run_train_step
from kernels import spec as spec_module
from kernels.taichi.field import build_kernels
from kernels.taichi.field.encodings import ENCODINGS


def compiled_instances(kernel) -> int:
    """Compiled specialisations of a Taichi kernel (one per distinct argument signature)."""
    return len(kernel._primal.compiled_kernels)


def test_render_option_shares_the_training_kernel():
    default = build_kernels(SPEC, ti.f64)
    coarse = build_kernels(SPEC, ti.f64, render_samples=7)
    assert coarse is not default and coarse.render_samples == 7
    assert coarse.training is default.training and coarse.training.kernel is default.training.kernel
    assert coarse.query_kernel is default.query_kernel and coarse.embed_kernel is default.embed_kernel
    assert coarse.render_kernel is not default.render_kernel
    params, slots, rays = make_case(seed=31, capacity=2, slots=[1, 0], rays=8, faces=False)
    first, _, _, _ = run_train_step(default, params, slots, rays, CONFIG)
    second, _, _, _ = run_train_step(coarse, params, slots, rays, CONFIG)
    np.testing.assert_array_equal(first, second)
    assert compiled_instances(default.training.kernel) == 1  # both sets launched it; it compiled once


def test_pass_options_key_only_their_pass():
    fused = build_kernels(SPEC, ti.f64, fused_training=True)
    # reduction_tile is a staged-pass option: the fused pass is shared
    assert build_kernels(SPEC, ti.f64, fused_training=True, reduction_tile=1000).training is fused.training
    staged = build_kernels(SPEC, ti.f64, fused_training=False)
    assert staged.training is not fused.training and not staged.training.fused
    # block_threads is a fused-pass option: the staged pass, render and query are shared
    other = build_kernels(SPEC, ti.f64, fused_training=False, block_threads=32)
    assert other.training is staged.training and other.render_kernel is staged.render_kernel
    assert build_kernels(SPEC, ti.f64, fused_training=False, mlp_block=16).training is not staged.training


def test_every_encoding_of_the_spec_has_kernels():
    assert sorted(ENCODINGS) == sorted(spec_module.ENCODINGS)


H100_LIKE = dict(name="H100-like", multiprocessors=132, shared_per_block_optin=227 * 1024,
                 shared_per_multiprocessor=228 * 1024, reserved_shared_per_block=1024,
                 threads_per_multiprocessor=2048, blocks_per_multiprocessor=32)
NARROW_SPEC = dataclasses.replace(SPEC, geometry_hidden=(16,), color_hidden=(16, 16))
"""16-wide MLPs: a fused block plan of 20 KB (f32), within Taichi's 48 KB."""


def test_fused_plan_is_checked_against_the_card_and_taichi():
    from kernels.taichi.field.fused import (TAICHI_SHARED_LIMIT_BYTES, FusedOptions, block_plan,
                                            shared_memory_verdict)
    from kernels.taichi.runtime import CudaLimits

    h100 = CudaLimits(**H100_LIKE)
    plan_bytes = block_plan(SPEC, ti.f32, 64, 4).size * 4
    assert TAICHI_SHARED_LIMIT_BYTES < plan_bytes < h100.shared_per_block_optin  # the card could, Taichi cannot
    resident, reason = shared_memory_verdict(SPEC, ti.f32, FusedOptions(64, 4), h100)
    assert resident == 0 and f"{plan_bytes} B" in reason and f"at most {TAICHI_SHARED_LIMIT_BYTES} B" in reason
    narrow_bytes = block_plan(NARROW_SPEC, ti.f32, 64, 4).size * 4
    assert narrow_bytes <= TAICHI_SHARED_LIMIT_BYTES
    expected = h100.shared_per_multiprocessor // (narrow_bytes + h100.reserved_shared_per_block)
    assert shared_memory_verdict(NARROW_SPEC, ti.f32, FusedOptions(64, 4), h100) == (expected, None)
    assert h100.resident_blocks(1024, 1024) == 2  # the thread count decides
    small = h100._replace(name="16 KB card", shared_per_block_optin=16 * 1024)
    resident, reason = shared_memory_verdict(NARROW_SPEC, ti.f32, FusedOptions(64, 4), small)
    assert resident == 0 and f"{narrow_bytes} B" in reason and "16 KB card" in reason
    assert shared_memory_verdict(NARROW_SPEC, ti.f32, FusedOptions(64, 4), None)[0] == 0  # no driver, no fused pass


def test_vmap_size_mlp_defaults_to_the_staged_pass():
    from kernels.spec import ModelSpec
    from kernels.taichi.field.build import _default_pass
    from kernels.taichi.field.fused import FusedOptions

    wide = ModelSpec(encoding="frequency", geometry_hidden=(128, 128, 128, 128), color_hidden=(128, 128))
    assert _default_pass(wide, ti.f32, "cpu", FusedOptions(64, 4)) == (False, None)
    assert _default_pass(SPEC, ti.f32, "cpu", FusedOptions(64, 4)) == (True, None)


def test_cuda_takes_the_fused_pass_only_where_its_plan_fits(monkeypatch):
    """On CUDA the object model's plan exceeds Taichi's 48 KB: staged, with the reason, by default
    and when $PRIORMAP_TRAINING_PASS=fused asks; a plan that fits takes the fused pass."""
    from kernels.taichi import runtime
    from kernels.taichi.field.build import TRAINING_PASS_VARIABLE, _default_pass
    from kernels.taichi.field.fused import FusedOptions

    monkeypatch.setattr(runtime, "cuda_limits", lambda: runtime.CudaLimits(**H100_LIKE))
    monkeypatch.delenv(TRAINING_PASS_VARIABLE, raising=False)
    fused, reason = _default_pass(SPEC, ti.f32, "gpu", FusedOptions(64, 4))
    assert not fused and reason.startswith("the fused pass does not fit") and "Taichi" in reason
    assert _default_pass(NARROW_SPEC, ti.f32, "gpu", FusedOptions(64, 4)) == (True, None)
    monkeypatch.setenv(TRAINING_PASS_VARIABLE, "fused")
    assert _default_pass(SPEC, ti.f32, "gpu", FusedOptions(64, 4))[0] is False
    monkeypatch.setenv(TRAINING_PASS_VARIABLE, "staged")
    assert _default_pass(NARROW_SPEC, ti.f32, "gpu", FusedOptions(64, 4)) == (False, None)
