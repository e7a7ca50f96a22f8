"""Compile-time sizes and the flat parameter layout of one object model.

Every kernel, reference and state container reads sizes and offsets from a `ModelSpec`, so the
layout is written down once. Object count, ray count and point count are runtime shapes; every
number in a `ModelSpec` is a compile-time constant of the kernels built from it.

Layout of one object's parameters (each group is a row of a `[K, n]` array, K = object axis):

* grid (shape or colour): levels concatenated; level l has `resolutions[l]**3` scalars, vertex
  (ix, iy, iz) of level l at flat index `level_offsets[l] + (iz * N + iy) * N + ix`
  (x fastest), located at cube coordinates `(ix, iy, iz) / (N - 1)` in the unit cube [0, 1]^3.
* MLP: for each layer in order, the weight matrix `[out, in]` row-major, then the bias `[out]`.
  `mlp_layer_offsets(widths)` gives `(weight_offset, bias_offset, in, out)` per layer.
"""
from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Sizes of one object model; defaults are the paper's (supplementary, implementation details)."""

    grid_levels: int = 3
    """L: number of grid levels; the embedding of a point has L scalars."""
    grid_base_resolution: int = 16
    """N0: vertices per side of the coarsest level."""
    grid_scale: float = 1.5
    """gamma: level l has floor(N0 * gamma**l) vertices per side (16, 24, 36 by default)."""
    geometry_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the geometry MLP (L -> 64 -> 1, ReLU, sigmoid occupancy)."""
    color_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the colour MLP (L -> 64 -> 64 -> 3, ReLU, sigmoid RGB)."""
    samples_per_ray: int = 14
    """Samples per training ray (13 near the surface + 1 in front of it)."""

    @property
    def resolutions(self) -> tuple[int, ...]:
        return tuple(int(math.floor(self.grid_base_resolution * self.grid_scale**level + 1e-9))
                     for level in range(self.grid_levels))

    @property
    def level_offsets(self) -> tuple[int, ...]:
        offsets, total = [], 0
        for n in self.resolutions:
            offsets.append(total)
            total += n**3
        return tuple(offsets)

    @property
    def grid_size(self) -> int:
        """Scalars in one grid of one object (64 576 by default)."""
        return sum(n**3 for n in self.resolutions)

    @property
    def geometry_widths(self) -> tuple[int, ...]:
        return (self.grid_levels, *self.geometry_hidden, 1)

    @property
    def color_widths(self) -> tuple[int, ...]:
        return (self.grid_levels, *self.color_hidden, 3)

    @property
    def geometry_mlp_size(self) -> int:
        return mlp_size(self.geometry_widths)

    @property
    def color_mlp_size(self) -> int:
        return mlp_size(self.color_widths)


def mlp_layer_offsets(widths: tuple[int, ...]) -> tuple[tuple[int, int, int, int], ...]:
    """(weight_offset, bias_offset, fan_in, fan_out) of each layer in a flat MLP vector."""
    layers, offset = [], 0
    for fan_in, fan_out in zip(widths[:-1], widths[1:]):
        layers.append((offset, offset + fan_in * fan_out, fan_in, fan_out))
        offset += fan_in * fan_out + fan_out
    return tuple(layers)


def mlp_size(widths: tuple[int, ...]) -> int:
    weight_offset, bias_offset, fan_in, fan_out = mlp_layer_offsets(widths)[-1]
    return bias_offset + fan_out
