"""Grid resampling after object boxes change, batched over objects in two launches.

Twin of `kernels.reference.resample` (its docstring is the specification). For the slots given:
one launch gathers the old grids and their AdamW moments into a scratch array, one launch writes
every vertex of the new grids (interpolated from the old grid; outside the old box, the old
border's value plus a fresh one). The new-cube -> old-cube maps are computed on the host in float64 and
positions are mapped in float64 in the kernel, so inside/outside decisions match the reference.
Fresh values are drawn in the kernel, only for the outside vertices, from the counter-based hash
specified by `kernels.reference.init.fresh_grid_values` (seeded per slot): nothing of grid size
crosses the host. The per-slot maps travel in one small upload into cached scratch arrays, so a
growth costs one host->device copy and two launches whatever the number of objects. The old grids
may come from another container whose layout has other resolutions (as many levels): an object
moving to another size class (`transfer_objects`, engine/size_classes.py); the kernels are then
built for the (new layout, old layout) pair.

A frequency-encoded model has no grid to resample: its encoding frame (the "grid" rows, see
kernels/spec.py) is re-expressed on the host (`kernels.host.resample.reframe`), so each world
point keeps its encoding and the field is unchanged; only a larger part of it is now inside the box.
"""
import functools

import numpy as np
import taichi as ti

from kernels.host.init import FRESH_SCALE, fresh_seed
from kernels.host.resample import GRID_CHANNELS, INSIDE_TOLERANCE_CELLS, MOMENT_CHANNELS, reframe, relative_transform
from kernels.spec import ModelSpec
from kernels.taichi import runtime
from kernels.taichi.params import ObjectModels, validate_transforms
from kernels.taichi.sampler import pcg_hash

CHANNELS = GRID_CHANNELS + MOMENT_CHANNELS
"""Arrays resampled, in scratch order: the two grids, then their first and second moments."""

PARAMETER_COLUMNS = 14
"""Columns of the per-slot parameter rows: source slot (exact in float64), M (3x3 row-major), t (3),
destination slot."""
SOURCE_SLOT, DESTINATION_SLOT = 0, 13


@ti.func
def fresh_value(key: ti.u32, grid: ti.u32, vertex: ti.u32) -> ti.f64:
    """`kernels.reference.init.fresh_grid_values` of one vertex; key = pcg(slot + pcg(seed))."""
    h = pcg_hash(vertex + pcg_hash(grid + key))
    # ti.f64(constant) keeps the float64 constant (a bare Python float would be default_fp, f32).
    return ti.cast(ti.cast(h >> ti.u32(8), ti.i32) - 8388608, ti.f64) * ti.f64(FRESH_SCALE)


@functools.lru_cache(maxsize=None)
def build_resample(spec: ModelSpec, dtype=ti.f32, source_spec: ModelSpec | None = None):
    """(gather, resample) kernels writing grids of layout `spec` and float type `dtype` from grids
    of layout `source_spec` (default `spec`; same number of levels, other resolutions: a size-class
    change)."""
    source_spec = spec if source_spec is None else source_spec
    if len(source_spec.resolutions) != len(spec.resolutions):
        raise ValueError(f"build_resample: the layouts must have as many levels, got {source_spec.resolutions} "
                         f"and {spec.resolutions}")
    resolutions, offsets = spec.resolutions, spec.level_offsets
    source_resolutions, source_offsets = source_spec.resolutions, source_spec.level_offsets
    # (N_old - 1) / (N_new - 1) per level: new index units -> old index units (exactly 1 for one layout).
    scales = tuple((m - 1) / (n - 1) for m, n in zip(source_resolutions, resolutions))
    levels = len(resolutions)
    channels = len(CHANNELS)
    grid = ti.types.ndarray(dtype=dtype, ndim=2)
    tol = INSIDE_TOLERANCE_CELLS

    rows = ti.types.ndarray(dtype=ti.f64, ndim=2)

    @ti.kernel
    def gather(count: ti.i32, params: rows, c0: grid, c1: grid, c2: grid, c3: grid, c4: grid,
               c5: grid, old: ti.types.ndarray(dtype=dtype, ndim=3)):
        for s, i in ti.ndrange(count, old.shape[2]):
            k = ti.cast(params[s, SOURCE_SLOT], ti.i32)
            old[s, 0, i] = c0[k, i]
            old[s, 1, i] = c1[k, i]
            old[s, 2, i] = c2[k, i]
            old[s, 3, i] = c3[k, i]
            old[s, 4, i] = c4[k, i]
            old[s, 5, i] = c5[k, i]

    @ti.kernel
    def resample(count: ti.i32, params: rows, old: ti.types.ndarray(dtype=dtype, ndim=3), seed: ti.u32,
                 reinitialise: ti.i32, carry_moments: ti.i32,
                 c0: grid, c1: grid, c2: grid, c3: grid, c4: grid, c5: grid):
        for s, i in ti.ndrange(count, c0.shape[1]):
            n = resolutions[0]
            base = 0
            m = source_resolutions[0]
            source_base = 0
            scale = ti.f64(scales[0])
            for level in ti.static(range(1, levels)):
                if i >= offsets[level]:
                    n = resolutions[level]
                    base = offsets[level]
                    m = source_resolutions[level]
                    source_base = source_offsets[level]
                    scale = ti.f64(scales[level])
            local = i - base
            index = ti.Vector([local % n, (local // n) % n, local // (n * n)], dt=ti.f64)
            u = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
            inside = reinitialise == 0
            for a in ti.static(range(3)):
                u[a] = (scale * (params[s, 1 + 3 * a] * index[0] + params[s, 2 + 3 * a] * index[1]
                                 + params[s, 3 + 3 * a] * index[2]) + (m - 1) * params[s, 10 + a])
                if u[a] < -tol or u[a] > m - 1 + tol:
                    inside = False
            value = ti.Vector.zero(dtype, channels)
            if reinitialise == 0:
                corner = ti.Vector([0, 0, 0])
                frac = ti.Vector.zero(dtype, 3)
                for a in ti.static(range(3)):
                    clamped = ti.min(ti.max(u[a], 0.0), m - 1.0)
                    corner[a] = ti.min(ti.cast(ti.floor(clamped), ti.i32), m - 2)
                    frac[a] = ti.cast(clamped - corner[a], dtype)
                for c in ti.static(range(8)):
                    dx, dy, dz = ti.static(c & 1, (c >> 1) & 1, (c >> 2) & 1)
                    weight = ((frac[0] if dx else 1 - frac[0]) * (frac[1] if dy else 1 - frac[1])
                              * (frac[2] if dz else 1 - frac[2]))
                    j = source_base + ((corner[2] + dz) * m + corner[1] + dy) * m + corner[0] + dx
                    for ch in ti.static(range(channels)):
                        value[ch] += weight * old[s, ch, j]
            k = ti.cast(params[s, DESTINATION_SLOT], ti.i32)
            if not inside:
                # Continue the old border (clamped interpolation) plus the seeded fresh draw;
                # moments restart at zero there. See kernels.reference.resample.
                key = pcg_hash(ti.cast(k, ti.u32) + pcg_hash(seed))
                value[0] += ti.cast(fresh_value(key, ti.u32(0), ti.cast(i, ti.u32)), dtype)
                value[1] += ti.cast(fresh_value(key, ti.u32(1), ti.cast(i, ti.u32)), dtype)
                for ch in ti.static(range(2, channels)):
                    value[ch] = 0
            if carry_moments == 0:
                for ch in ti.static(range(2, channels)):
                    value[ch] = 0
            c0[k, i] = value[0]
            c1[k, i] = value[1]
            c2[k, i] = value[2]
            c3[k, i] = value[3]
            c4[k, i] = value[4]
            c5[k, i] = value[5]

    return gather, resample


def resample_grids(models: ObjectModels, slots, new_world_to_cube: np.ndarray, seed: int, *,
                   reinitialise: bool = False, carry_moments: bool = True, source: ObjectModels | None = None,
                   source_slots=None) -> None:
    """Resample the grids of `slots` from their current boxes to `new_world_to_cube` [S, 3, 4], in place.

    Vertices outside the old box (all vertices with `reinitialise`) take fresh values seeded by
    (seed, slot). Grid moments are interpolated alongside (zero outside) unless `carry_moments` is
    off or the grids are reinitialised; MLPs, MLP moments and step counters are untouched. The
    slots' transforms become `new_world_to_cube`.

    source, source_slots: resample the grids of rows `source_slots` of another container (a size
    class of other grid resolutions, as many levels, the same float type) into rows `slots` of
    `models`, instead of rows `slots` of `models` themselves; the source is left as it was.
    """
    source = models if source is None else source
    slots = models.check_slots(slots, "resample_grids")
    source_slots = slots if source_slots is None else source.check_slots(source_slots, "resample_grids (source)")
    if len(source_slots) != len(slots):
        raise ValueError(f"resample_grids: {len(source_slots)} source slots for {len(slots)} slots")
    if source is not models and (source.dtype != models.dtype or "grid" != source.spec.encoding
                                 or "grid" != models.spec.encoding):
        raise ValueError("resample_grids: a source container must hold grid models of the same float type")
    new = validate_transforms(new_world_to_cube, len(slots), "resample_grids: new_world_to_cube")
    # Map with the transforms as stored (rounded to the model dtype), so an unchanged box is exact.
    new = new.astype(models.np_dtype).astype(np.float64)
    if len(slots) == 0:
        return
    old = source.transforms(source_slots)
    if models.spec.encoding == "frequency":
        _reframe(models, slots, old, new)
        return
    count, size = len(slots), source.spec.grid_size
    # Scratch with at least `count` rows, kept between calls (rows beyond `count` are ignored).
    params_array = models.scratch_rows("resample_params", ti.f64, count, (PARAMETER_COLUMNS,))
    scratch = models.scratch_rows("resample_old", models.dtype, count, (len(CHANNELS), size))
    params = np.zeros(params_array.shape)
    params[:count, SOURCE_SLOT] = source_slots
    params[:count, DESTINATION_SLOT] = slots
    for s in range(count):
        linear, offset = relative_transform(old[s], new[s])
        params[s, 1:10], params[s, 10:13] = linear.ravel(), offset
    runtime.upload(params_array, params)
    if source.spec == models.spec:
        gather, resample = build_resample(models.spec, models.dtype)
    else:
        gather, resample = build_resample(models.spec, models.dtype, source.spec)
    gather(count, params_array, *[source.array(name) for name in CHANNELS], scratch)
    resample(count, params_array, scratch, fresh_seed(seed), int(bool(reinitialise)),
             int(bool(carry_moments) and not reinitialise), *[models.array(name) for name in CHANNELS])
    models.set_transforms(slots, new)


def transfer_objects(source: ObjectModels, source_slots, models: ObjectModels, slots, new_world_to_cube: np.ndarray,
                     seed: int, *, carry_grid_moments: bool = False) -> None:
    """Move objects from rows `source_slots` of `source` into rows `slots` of `models`, two containers
    whose layouts differ in grid resolutions only (size classes, `engine.size_classes`): the grids
    are resampled into the new layout and box (`resample_grids`, fresh values seeded by (seed,
    slot) outside the old box); the MLPs, their AdamW moments, the step counters and the frozen
    flags are copied (`ObjectModels.take_mlps`). The grid moments restart at zero unless
    `carry_grid_moments`. The source rows are left as they were."""
    models.take_mlps(source, source_slots, slots)
    resample_grids(models, slots, new_world_to_cube, seed, carry_moments=carry_grid_moments, source=source,
                   source_slots=source_slots)


def _reframe(models: ObjectModels, slots: np.ndarray, old: np.ndarray, new: np.ndarray) -> None:
    """Frequency models: keep each world point's encoding across the box change (the MLPs, and
    their moments, stay valid as they are; the frame takes no moments, it is frozen)."""
    for name in GRID_CHANNELS:
        frames = models.read_rows(name, slots).astype(np.float64)
        models.write_rows(name, slots, np.stack([reframe(frame, old[s], new[s]) for s, frame in enumerate(frames)]))
    models.set_transforms(slots, new)
