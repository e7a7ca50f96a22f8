"""The fused training pass built for CUDA shared memory (there only for plans within Taichi's 48 KB,
`fused.TAICHI_SHARED_LIMIT_BYTES`; the CPU default, which every other kernel test covers) against
the float64 reference, on a model with narrower MLPs whose plan fits in f32 and f64. Runs only with
PRIORMAP_TEST_BACKEND=gpu, in a pytest process of its own (tools/device_checks.sh): a fault in a
CUDA build must not take the other CUDA tests down with it."""
import dataclasses

import numpy as np
import pytest
import taichi as ti

from neural_field_cases import GRAD_ORDER, SPEC, make_case, relative_error, rounded, run_train_step
from kernels.reference import training
from kernels.reference.losses import LossConfig
from kernels.taichi import runtime
from kernels.taichi.field import build_kernels
from kernels.taichi.field.build import TRAINING_PASS_VARIABLE
from kernels.taichi.field.fused import TAICHI_SHARED_LIMIT_BYTES, block_plan

pytestmark = pytest.mark.skipif(runtime.current_backend() != "gpu",
                                reason="the shared-memory build of the fused pass needs CUDA")
FITTING_SPEC = dataclasses.replace(SPEC, geometry_hidden=(16,), color_hidden=(16, 16))
"""The object model with 16-wide MLPs: a block plan of 20 KB (f32) and 41 KB (f64)."""


@pytest.mark.parametrize("dtype,tolerance", [pytest.param(ti.f32, 1e-3, id="f32"),
                                             pytest.param(ti.f64, 1e-5, id="f64")])
def test_fused_cuda_training_step_matches_reference(dtype, tolerance):
    params, slots, rays = make_case(seed=14, capacity=3, slots=[2, 0], rays=200, spec=FITTING_SPEC)
    params, rays = rounded(params, dtype), rounded(rays, dtype)
    kernels = build_kernels(FITTING_SPEC, dtype, fused_training=True)
    assert kernels.shared_memory and kernels.fused_training
    assert block_plan(FITTING_SPEC, dtype, 64, 4).size * (4 if dtype == ti.f32 else 8) <= TAICHI_SHARED_LIMIT_BYTES
    terms, rendered, grads, _ = run_train_step(kernels, params, slots, rays, LossConfig())
    expected_terms, expected_rendered, expected = training.training_step(FITTING_SPEC, params, slots, rays,
                                                                         LossConfig())
    assert relative_error(terms, expected_terms) < tolerance
    weighted = rays["ray_weight"] > 0
    assert relative_error(rendered["depth"][weighted], expected_rendered["depth"][weighted]) < tolerance
    for group in GRAD_ORDER:
        assert np.all(grads[group][1] == 0.0), group  # row 1 has no rays
        for row in (0, 2):
            assert relative_error(grads[group][row], expected[group][row]) < tolerance, (group, row)


def test_object_model_trains_with_the_staged_pass_on_cuda(monkeypatch):
    """The object model's 87 KB plan exceeds what Taichi gives a kernel: the default is the staged
    pass, with the reason, and asking for the fused pass is refused before anything launches."""
    monkeypatch.delenv(TRAINING_PASS_VARIABLE, raising=False)
    kernels = build_kernels(SPEC, ti.f32)
    assert not kernels.fused_training and "at most 49152 B" in kernels.fallback_reason
    with pytest.raises(ValueError, match="does not fit"):
        build_kernels(SPEC, ti.f32, fused_training=True)
