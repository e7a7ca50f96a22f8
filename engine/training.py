"""One optimisation step of a group of models: draw rays -> training pass -> AdamW.

Everything that trains object models goes through `ModelGroup.step`: the mapper (all objects at
once, then the background, at every step of every frame), the library fit (one object, views known
up front) and the kernel benchmark (fixed synthetic rays). A step is three launches whatever the
number of models in the group: the ray sampler (skipped when the caller brings its rays), the
training pass (forward, losses, backward) and one AdamW update of the models that had rays.

Nothing in a step waits on the device: slot lists and AdamW's active flags are device copies
uploaded again only when they change, and the loss terms come back as `StepLosses`, read from the
device only when asked (the mapper reads them once per frame, after every group's launches).

This module is the engine's one door to the Taichi runtime (dtype names, `sync`).
"""
import dataclasses
from typing import Mapping

import numpy as np

from kernels.spec import ModelSpec
from kernels.taichi import runtime
from kernels.taichi.adamw import adamw_step
from kernels.taichi.field import build_kernels
from kernels.taichi.params import ObjectModels
from kernels.taichi.sampler import RayBatch, build_sampler

KERNEL_DTYPES = ("f32", "f64")
"""The `MapperConfig.dtype` names the training kernels take."""


def kernel_dtype(name: str):
    """The kernels' float type called `name` ('f32' or 'f64')."""
    if name not in KERNEL_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(KERNEL_DTYPES)}, got {name!r}")
    return runtime.dtype(name)


def sync() -> None:
    """Wait for every queued kernel launch (wall-clock timings of a phase)."""
    runtime.sync()


def print_kernel_profile() -> None:
    """Print Taichi's per-kernel launch counts and times (runtime initialised with its profiler on)."""
    runtime.print_kernel_profile()


@dataclasses.dataclass(frozen=True)
class RayDraw:
    """Where one step's rays come from: keyframes of a `engine.keyframes.FrameStore`, per model."""

    frames: tuple
    """`FrameStore.arrays()`: the stored frames' colour, depth, instance masks and poses."""
    keyframe_slots: np.ndarray
    """int32 [K, F]: store slot of each of the F keyframes of each model (-1 = none)."""
    keyframe_boxes: np.ndarray
    """int32 [K, F, 4]: the model's 2D box (u0, v0, u1, v1) in each of those keyframes."""
    intrinsics: tuple[float, float, float, float]
    """fx, fy, cx, cy of the stored frames, pixels."""
    surface_sigma_m: float
    """Standard deviation of the samples around the measured depth, metres."""
    seed: int
    """Seed of the run's ray draws."""
    step: int
    """Index of this draw in the run (each step draws other rays)."""
    near_limit_m: float
    """No sample closer to the camera than this, metres."""
    other_object_margin_m: float = -1.0
    """Rays at another object's pixels sample only the space in front of its depth less this,
    metres (`kernels.reference.sampler`); negative: the paper's draw for every pixel."""


class StepLosses:
    """Loss terms (depth, colour, mask, total) of one step, one row per model, left on the device
    until read. The device buffer is reused by the group's next step with as many models, so read
    it before that step."""

    def __init__(self, ids: list[int], terms):
        self.ids = list(ids)
        self._terms = terms

    def numpy(self) -> np.ndarray:
        """[K, 4] terms of the step's models, in the order of `ids`."""
        return self._terms.to_numpy()

    def by_id(self) -> dict[int, tuple[float, float, float, float]]:
        """id -> (depth, colour, mask, total)."""
        values = self.numpy()
        return {instance_id: tuple(float(v) for v in values[row]) for row, instance_id in enumerate(self.ids)}


class ModelGroup:
    """One kind of model (the objects, or the background) with its kernels, rays and optimiser state."""

    def __init__(self, spec: ModelSpec, dtype: str = "f32", rays: int = 1024, capacity: int = 8,
                 kernel_options: Mapping | None = None):
        """dtype: 'f32' or 'f64'; rays: rays per model per step; capacity: initial model rows (grown
        on demand); kernel_options: keyword arguments of `build_kernels` (benchmarks)."""
        self.spec = spec
        self.dtype = kernel_dtype(dtype)
        self.rays = rays
        self.models = ObjectModels(spec, self.dtype, capacity=capacity)
        self.kernels = build_kernels(spec, self.dtype, **dict(kernel_options or {}))
        self.sampler = build_sampler(spec.samples_per_ray, self.dtype)
        self._batches: dict[int, RayBatch] = {}

    def batch(self, count: int) -> RayBatch:
        """The ray buffers of a step of `count` models (allocated once per count)."""
        if count not in self._batches:
            self._batches[count] = RayBatch(count, self.rays, self.spec.samples_per_ray, self.dtype)
        return self._batches[count]

    def step(self, slots, ids, loss, optimiser, draw: RayDraw | None = None, rays: tuple | None = None) -> StepLosses:
        """Train the models in rows `slots` (ids: their instance ids, as in the frames' masks) by one step.

        Rays: drawn by the sampler from `draw`, or `rays` given (the seven arrays of
        `RayBatch.arrays()`, filled by the caller). loss: the kernels' loss weights
        (`LossConfig.kernel()`); optimiser: `AdamWConfig` (`OptimConfig.adamw()`). AdamW updates the
        models that had keyframes to draw from (all of `slots` when `rays` are given).
        """
        slots = np.asarray(slots, np.int32)
        models = self.models
        slots_device = models.upload_cached("step_slots", slots, "i32")
        active = np.zeros(models.capacity, np.int32)
        if draw is not None:
            if rays is not None:
                raise ValueError("ModelGroup.step: give either a ray draw or rays, not both")
            rays = self.batch(len(slots)).arrays()
            ids_device = models.upload_cached("step_ids", np.asarray(ids, np.int32), "i32")
            fx, fy, cx, cy = draw.intrinsics
            self.sampler(*draw.frames, draw.keyframe_slots, draw.keyframe_boxes, ids_device, slots_device,
                         models.world_to_cube, fx, fy, cx, cy, draw.surface_sigma_m, draw.seed & 0xFFFFFFFF,
                         draw.step & 0xFFFFFFFF, draw.near_limit_m, draw.other_object_margin_m, *rays)
            active[slots] = (draw.keyframe_slots[:, 0] >= 0).astype(np.int32)
        elif rays is None:
            raise ValueError("ModelGroup.step: a ray draw or rays are needed")
        else:
            active[slots] = 1
        terms = self.kernels.train_step(
            models.grid_shape, models.grid_color, models.mlp_geometry, models.mlp_color, models.world_to_cube,
            models.grad_grid_shape, models.grad_grid_color, models.grad_mlp_geometry, models.grad_mlp_color,
            slots_device, *rays, config=loss)
        adamw_step(models, models.upload_cached("step_active", active, "i32"), optimiser)
        return StepLosses(ids, terms)
