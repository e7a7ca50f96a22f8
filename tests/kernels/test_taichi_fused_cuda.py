"""The fused training pass built for CUDA shared memory (opt-in there; the CPU default, which every
other kernel test covers) against the float64 reference. Runs only with PRIORMAP_TEST_BACKEND=gpu,
in a pytest process of its own (tools/device_checks.sh): a fault in an unvalidated CUDA build must
not take the other CUDA tests down with it."""
import numpy as np
import pytest
import taichi as ti

from neural_field_cases import GRAD_ORDER, SPEC, make_case, relative_error, rounded, run_train_step
from kernels.reference import training
from kernels.reference.losses import LossConfig
from kernels.taichi import runtime
from kernels.taichi.field import build_kernels

pytestmark = pytest.mark.skipif(runtime.current_backend() != "gpu",
                                reason="the shared-memory build of the fused pass needs CUDA")


@pytest.mark.parametrize("dtype,tolerance", [pytest.param(ti.f32, 1e-3, id="f32"),
                                             pytest.param(ti.f64, 1e-5, id="f64")])
def test_fused_cuda_training_step_matches_reference(dtype, tolerance):
    params, slots, rays = make_case(seed=14, capacity=3, slots=[2, 0], rays=200)
    params, rays = rounded(params, dtype), rounded(rays, dtype)
    kernels = build_kernels(SPEC, dtype, fused_training=True)
    assert kernels.shared_memory
    terms, rendered, grads, _ = run_train_step(kernels, params, slots, rays, LossConfig())
    expected_terms, expected_rendered, expected = training.training_step(SPEC, params, slots, rays, LossConfig())
    assert relative_error(terms, expected_terms) < tolerance
    weighted = rays["ray_weight"] > 0
    assert relative_error(rendered["depth"][weighted], expected_rendered["depth"][weighted]) < tolerance
    for group in GRAD_ORDER:
        assert np.all(grads[group][1] == 0.0), group  # row 1 has no rays
        for row in (0, 2):
            assert relative_error(grads[group][row], expected[group][row]) < tolerance, (group, row)
