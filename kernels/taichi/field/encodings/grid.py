"""The dense multi-resolution grid encoding (the paper's): L levels of N_l^3 vertex scalars each,
one trilinear sample per level. Float64 twin: `kernels.reference.encoding.embedding`."""
import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi.field.encodings.base import Encoding


class GridEncoding(Encoding):
    """Level l has `spec.resolutions[l]` vertices per side from `spec.level_offsets[l]` (x fastest);
    a point reads the 8 corners of its cell on every level (corner c = bits (x, y, z) of c)."""

    name = "grid"

    def __init__(self, spec: ModelSpec, dt):
        super().__init__(spec, dt)
        levels = spec.grid_levels
        resolutions = spec.resolutions
        level_offsets = spec.level_offsets
        zero = 0.0

        @ti.func
        def cell(x, level: ti.template()):
            """Lower-corner flat index, fractions and strides of x's cell on `level`."""
            n = ti.static(resolutions[level])
            scaled = x * ti.cast(n - 1, dt)
            lower = ti.Vector([0, 0, 0])
            for axis in ti.static(range(3)):
                lower[axis] = ti.min(ti.max(ti.cast(ti.floor(scaled[axis]), ti.i32), 0), n - 2)
            frac = scaled - ti.cast(lower, dt)
            base = ti.static(level_offsets[level]) + (lower[2] * n + lower[1]) * n + lower[0]
            return base, frac

        @ti.func
        def corner_offset(level: ti.template(), corner: ti.template()):
            n = ti.static(resolutions[level])
            return ti.static((corner & 1) + ((corner >> 1) & 1) * n + ((corner >> 2) & 1) * n * n)

        @ti.func
        def corner_weight(frac, corner: ti.template()):
            weight = ti.cast(1.0, dt)
            for axis in ti.static(range(3)):
                if ti.static((corner >> axis) & 1):
                    weight *= frac[axis]
                else:
                    weight *= 1.0 - frac[axis]
            return weight

        @ti.func
        def embed(grid: ti.template(), slot, x):
            emb = ti.Vector([zero] * levels, dt=dt)
            for level in ti.static(range(levels)):
                base, frac = cell(x, level)
                acc = ti.cast(zero, dt)
                for corner in ti.static(range(8)):
                    acc += corner_weight(frac, corner) * grid[slot, base + corner_offset(level, corner)]
                emb[level] = acc
            return emb

        @ti.func
        def backward(grad_grid: ti.template(), slot, x, d_emb):
            for level in ti.static(range(levels)):
                base, frac = cell(x, level)
                for corner in ti.static(range(8)):
                    ti.atomic_add(grad_grid[slot, base + corner_offset(level, corner)],
                                  corner_weight(frac, corner) * d_emb[level])

        self.embed, self.backward = embed, backward
