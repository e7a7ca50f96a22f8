"""Shared specs, build options and inputs of the neural-field kernel tests (not a test module):
random batches with rotated, non-uniformly scaled boxes, plus rays whose samples sit exactly on box
faces.

Compiling kernels is most of these tests' time (a fused training pass takes minutes cold on 2
cores). `build_kernels` caches every kernel set for the whole process, and each kernel on what it
depends on, so tests share compiles by using these specs and option sets: every distinct
(spec, dtype, options) compiles once per session. Add an option set only for an option whose code
a test must exercise."""
import dataclasses
import os

import numpy as np
import taichi as ti

from kernels.host import synthetic_batch
from kernels.host.losses import LossConfig
from kernels.spec import ModelSpec
from kernels.taichi import runtime

# CI runs these on CPU; PRIORMAP_TEST_BACKEND=gpu runs the same checks on CUDA (only these files
# in that process: other test modules initialise the CPU runtime).
runtime.init(os.environ.get("PRIORMAP_TEST_BACKEND", "cpu"))

from kernels.taichi.field import as_ndarray  # noqa: E402

SPEC = ModelSpec()
"""The paper's object model (also the mapper's: engine tests share its compiles)."""
MIDPOINT_SPEC = dataclasses.replace(SPEC, rendered_depth="midpoint")
"""The paper's model with each sample's weight at the midpoint depth (model.rendered_depth)."""
FREQUENCY_SPEC = ModelSpec(encoding="frequency", frequencies=3, geometry_hidden=(16, 16), color_hidden=(12,))
"""Small frequency model with every code path of the MLP loops: fan-in 21 (> 4, runtime loop),
hidden widths divisible by the 4-output block, and a colour MLP of one hidden layer."""
CONFIG = LossConfig()

STAGED_VARIANT = {"fused_training": False, "feature_major": False, "interleaved_reduction": True,
                  "reduction_tile": 1000, "mlp_block": 16}
"""The staged pass with every non-default option at once: sample-major scratch, the CUDA reduction
order (interleaved tiles, a tile size that does not divide the samples) and 16-wide MLP blocks."""
FUSED_VARIANT = {"fused_training": True, "block_threads": 32, "block_rays": 3}
"""The fused pass with blocks of fewer threads than samples (several samples per thread), a partial
last pass and several tiles per thread."""
RAY_NAMES = ("ray_origin", "ray_dir", "sample_t", "target_rgb", "target_depth", "target_mask", "ray_weight")
PARAM_ORDER = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube")
GRAD_ORDER = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color")


def exact_face_object(params: dict, slot: int) -> None:
    """Box [-0.5, 1.5]^3 (A = I / 2, b = 1/4): dyadic, so cube coordinates 0 and 1 are exact."""
    params["world_to_cube"][slot] = np.concatenate([0.5 * np.eye(3), np.full((3, 1), 0.25)], axis=1)


def add_face_rays(rays: dict, batch_index: int) -> None:
    """Rays 0-1 of a batch entry: along the faces x_cube = 0 and x_cube = 1, with samples at
    z_cube = 0 and z_cube = 1 exactly (cube vertices = cell borders of every level)."""
    for ray, x_world in enumerate((-0.5, 1.5)):
        rays["ray_origin"][batch_index, ray] = (x_world, 0.7, -1.0)
        rays["ray_dir"][batch_index, ray] = (0.0, 0.0, 0.5)
        t = np.linspace(1.0, 5.0, SPEC.samples_per_ray)  # z_world -0.5 .. 1.5 -> z_cube 0 .. 1
        rays["sample_t"][batch_index, ray] = t
        rays["ray_weight"][batch_index, ray] = 1.0
        rays["target_mask"][batch_index, ray] = 1.0
        rays["target_depth"][batch_index, ray] = 2.0


def make_case(seed: int, capacity: int, slots, rays: int, faces: bool = True, spec=SPEC):
    """(params, slots, rays) float64 numpy; with faces, slot slots[0] gets the exact box and face rays."""
    rng = np.random.default_rng(seed)
    params = synthetic_batch.random_params(spec, capacity, rng)
    slots = np.asarray(slots, dtype=np.int32)
    if faces:
        exact_face_object(params, int(slots[0]))
    batch = synthetic_batch.random_rays(spec, params, slots, rays, rng)
    if faces:
        add_face_rays(batch, 0)
    return params, slots, batch


def rounded(arrays: dict, dtype) -> dict:
    """The float64 values the kernels of `dtype` actually see."""
    numpy_type = np.float32 if dtype == ti.f32 else np.float64
    return {name: np.asarray(value).astype(numpy_type).astype(np.float64) for name, value in arrays.items()}


def upload(arrays: dict, dtype) -> dict:
    return {name: as_ndarray(value, dtype) for name, value in arrays.items()}


def run_train_step(kernels, params: dict, slots, rays: dict, config, zero_gradients=True, grads=None):
    """Run one train step on uploaded copies; returns (terms, rendered, grads as numpy, grad ndarrays)."""
    dtype = kernels.dtype
    p = upload(params, dtype)
    r = upload(rays, dtype)
    if grads is None:
        grads = {name: as_ndarray(np.zeros_like(params[name]), dtype) for name in GRAD_ORDER}
    terms = kernels.train_step(*(p[name] for name in PARAM_ORDER), *(grads[name] for name in GRAD_ORDER),
                               as_ndarray(slots, ti.i32), *(r[name] for name in RAY_NAMES), config,
                               zero_gradients=zero_gradients)
    batch, num_rays = rays["ray_weight"].shape
    return (terms.to_numpy(), kernels.last_rendered(batch, num_rays),
            {name: grads[name].to_numpy() for name in GRAD_ORDER}, grads)


def relative_error(actual, expected) -> float:
    """max |actual - expected| / max |expected| (normwise: elementwise ratios blow up near 0)."""
    expected = np.asarray(expected, dtype=np.float64)
    scale = max(float(np.max(np.abs(expected))), 1e-30)
    return float(np.max(np.abs(np.asarray(actual, dtype=np.float64) - expected))) / scale
