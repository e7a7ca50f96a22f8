"""Grid resampling after object boxes change, batched over objects in two launches.

Twin of `kernels.reference.resample` (its docstring is the specification). For the slots given:
one launch gathers the old grids and their AdamW moments into a scratch array, one launch writes
every vertex of the new grids (interpolated from the old grid; outside the old box, the old
border's value plus a fresh host-drawn one). The new-cube -> old-cube maps are computed on the host in float64 and
positions are mapped in float64 in the kernel, so inside/outside decisions match the reference.
Fresh values come from `kernels.reference.init.fresh_grid_values` (numpy, seeded per slot), and
are drawn only for objects whose new box is not contained in the old one.
"""
import functools

import numpy as np
import taichi as ti

from kernels.reference.init import fresh_grid_values
from kernels.reference.resample import GRID_CHANNELS, INSIDE_TOLERANCE_CELLS, MOMENT_CHANNELS, relative_transform
from kernels.spec import ModelSpec
from kernels.taichi.params import ObjectModels, validate_transforms

CHANNELS = GRID_CHANNELS + MOMENT_CHANNELS
"""Arrays resampled, in scratch order: the two grids, then their first and second moments."""

_UNIT_CUBE_CORNERS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.float64)


@functools.lru_cache(maxsize=None)
def build_resample(spec: ModelSpec, dtype=ti.f32):
    """(gather, resample) kernels for grids of layout `spec` and float type `dtype`."""
    resolutions, offsets = spec.resolutions, spec.level_offsets
    levels = len(resolutions)
    channels = len(CHANNELS)
    grid = ti.types.ndarray(dtype=dtype, ndim=2)
    tol = INSIDE_TOLERANCE_CELLS

    @ti.kernel
    def gather(slots: ti.types.ndarray(dtype=ti.i32, ndim=1), c0: grid, c1: grid, c2: grid, c3: grid, c4: grid,
               c5: grid, old: ti.types.ndarray(dtype=dtype, ndim=3)):
        for s, i in ti.ndrange(old.shape[0], old.shape[2]):
            k = slots[s]
            old[s, 0, i] = c0[k, i]
            old[s, 1, i] = c1[k, i]
            old[s, 2, i] = c2[k, i]
            old[s, 3, i] = c3[k, i]
            old[s, 4, i] = c4[k, i]
            old[s, 5, i] = c5[k, i]

    @ti.kernel
    def resample(slots: ti.types.ndarray(dtype=ti.i32, ndim=1), linear: ti.types.ndarray(dtype=ti.f64, ndim=3),
                 offset: ti.types.ndarray(dtype=ti.f64, ndim=2), old: ti.types.ndarray(dtype=dtype, ndim=3),
                 fresh: ti.types.ndarray(dtype=dtype, ndim=3), reinitialise: ti.i32, carry_moments: ti.i32,
                 c0: grid, c1: grid, c2: grid, c3: grid, c4: grid, c5: grid):
        for s, i in ti.ndrange(old.shape[0], old.shape[2]):
            n = resolutions[0]
            base = 0
            for level in ti.static(range(1, levels)):
                if i >= offsets[level]:
                    n = resolutions[level]
                    base = offsets[level]
            local = i - base
            index = ti.Vector([local % n, (local // n) % n, local // (n * n)], dt=ti.f64)
            u = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
            inside = reinitialise == 0
            for a in ti.static(range(3)):
                u[a] = (linear[s, a, 0] * index[0] + linear[s, a, 1] * index[1] + linear[s, a, 2] * index[2]
                        + (n - 1) * offset[s, a])
                if u[a] < -tol or u[a] > n - 1 + tol:
                    inside = False
            value = ti.Vector.zero(dtype, channels)
            if reinitialise == 0:
                corner = ti.Vector([0, 0, 0])
                frac = ti.Vector.zero(dtype, 3)
                for a in ti.static(range(3)):
                    clamped = ti.min(ti.max(u[a], 0.0), n - 1.0)
                    corner[a] = ti.min(ti.cast(ti.floor(clamped), ti.i32), n - 2)
                    frac[a] = ti.cast(clamped - corner[a], dtype)
                for c in ti.static(range(8)):
                    dx, dy, dz = ti.static(c & 1, (c >> 1) & 1, (c >> 2) & 1)
                    weight = ((frac[0] if dx else 1 - frac[0]) * (frac[1] if dy else 1 - frac[1])
                              * (frac[2] if dz else 1 - frac[2]))
                    j = base + ((corner[2] + dz) * n + corner[1] + dy) * n + corner[0] + dx
                    for ch in ti.static(range(channels)):
                        value[ch] += weight * old[s, ch, j]
            if not inside:
                # Continue the old border (clamped interpolation) plus the seeded fresh draw;
                # moments restart at zero there. See kernels.reference.resample.
                value[0] += fresh[s, 0, i]
                value[1] += fresh[s, 1, i]
                for ch in ti.static(range(2, channels)):
                    value[ch] = 0
            if carry_moments == 0:
                for ch in ti.static(range(2, channels)):
                    value[ch] = 0
            k = slots[s]
            c0[k, i] = value[0]
            c1[k, i] = value[1]
            c2[k, i] = value[2]
            c3[k, i] = value[3]
            c4[k, i] = value[4]
            c5[k, i] = value[5]

    return gather, resample


def _box_contained(linear: np.ndarray, offset: np.ndarray) -> bool:
    # The old cube is convex: if the 8 new-cube corners map into it, every new vertex does.
    corners = _UNIT_CUBE_CORNERS @ linear.T + offset
    return bool(np.all((corners >= 0.0) & (corners <= 1.0)))


def resample_grids(models: ObjectModels, slots, new_world_to_cube: np.ndarray, seed: int, *,
                   reinitialise: bool = False, carry_moments: bool = True) -> None:
    """Resample the grids of `slots` from their current boxes to `new_world_to_cube` [S, 3, 4], in place.

    Vertices outside the old box (all vertices with `reinitialise`) take fresh values seeded by
    (seed, slot). Grid moments are interpolated alongside (zero outside) unless `carry_moments` is
    off or the grids are reinitialised; MLPs, MLP moments and step counters are untouched. The
    slots' transforms become `new_world_to_cube`.
    """
    slots = models.check_slots(slots, "resample_grids")
    new = validate_transforms(new_world_to_cube, len(slots), "resample_grids: new_world_to_cube")
    # Map with the transforms as stored (rounded to the model dtype), so an unchanged box is exact.
    new = new.astype(models.np_dtype).astype(np.float64)
    if len(slots) == 0:
        return
    old = models.transforms(slots)
    count, size = len(slots), models.spec.grid_size
    linear = np.empty((count, 3, 3))
    offset = np.empty((count, 3))
    fresh = np.zeros((count, 2, size), models.np_dtype)
    for s, slot in enumerate(slots):
        linear[s], offset[s] = relative_transform(old[s], new[s])
        if reinitialise or not _box_contained(linear[s], offset[s]):
            fresh[s] = fresh_grid_values(models.spec, seed, int(slot))

    def upload(host, dtype):
        array = ti.ndarray(dtype, host.shape)
        array.from_numpy(np.ascontiguousarray(host))
        return array

    gather, resample = build_resample(models.spec, models.dtype)
    arrays = [models.array(name) for name in CHANNELS]
    slots_array = upload(slots, ti.i32)
    scratch = ti.ndarray(models.dtype, (count, len(CHANNELS), size))
    gather(slots_array, *arrays, scratch)
    resample(slots_array, upload(linear, ti.f64), upload(offset, ti.f64), scratch, upload(fresh, models.dtype),
             int(bool(reinitialise)), int(bool(carry_moments) and not reinitialise), *arrays)
    models.set_transforms(slots, new)
