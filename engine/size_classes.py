"""Size classes: an object's grid resolution chosen from its box (issue 13, direction 2).

The paper gives every object the same grids (16, 24, 36 vertices per side over its bounding
cube), so a 0.9 m table gets 2.6 cm cells at the finest level and a mug 3.5 mm. Here the objects
are split into a few classes (`ModelConfig.larger_base_resolutions`) that differ only in the base
resolution N0. Each class is one `ModelGroup` of the mapper, trained in one launch per phase per
step, so the launch count depends on the number of classes in use, not on the number of objects.
Every class has the same levels and MLPs, so an object that changes class keeps its MLPs and their
optimiser state, and only its grids are resampled (`kernels.taichi.resample.transfer_objects`).

An object takes the smallest class whose finest cell over its bounding cube is at most
`ModelConfig.finest_cell_m`, or the largest class if none is. It moves up when its box grows past
its class, and never down (a box never shrinks by growth; a class kept once reached avoids
resampling back and forth).

On a class change the grid moments of AdamW restart at zero (the MLP moments and the step counter
are kept): a vertex of a finer grid gathers the gradients of smaller cells, so moments
interpolated from the coarser grid overstate its second moment, and with beta2 = 0.999 that
would damp its steps for about a thousand steps, longer than a whole demo run.
"""
import numpy as np

from kernels.spec import ModelSpec


def finest_cell(spec: ModelSpec, lower, upper) -> float:
    """Side of the finest grid cell of a model of layout `spec` over the box [lower, upper]'s
    bounding cube (the box's longest side, `engine.objects.cube_transform`), metres."""
    side = float(np.max(np.asarray(upper, np.float64) - np.asarray(lower, np.float64)))
    return side / (max(spec.resolutions) - 1)


def size_class_for(specs: tuple[ModelSpec, ...], lower, upper, finest_cell_m: float, current: int = 0) -> int:
    """The size class (index into `specs`, smallest grids first) of an object with box
    [lower, upper]: the smallest whose finest cell is at most `finest_cell_m`, the largest if none
    is, and never below `current` (an object moves up only)."""
    for size_class in range(current, len(specs)):
        if finest_cell(specs[size_class], lower, upper) <= finest_cell_m:
            return size_class
    return max(current, len(specs) - 1)


def class_state_key(size_class: int) -> str:
    """Checkpoint key of a size class's models: 'objects' for the smallest (the paper's one group,
    so a checkpoint of one class reads as before), 'objects_class<c>' above."""
    return "objects" if size_class == 0 else f"objects_class{size_class}"
