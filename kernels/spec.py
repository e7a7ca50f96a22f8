"""Compile-time sizes and the flat parameter layout of one object model.

Every kernel, reference and state container reads sizes and offsets from a `ModelSpec`, so the
layout is written down once. Object count, ray count and point count are runtime shapes; every
number in a `ModelSpec` is a compile-time constant of the kernels built from it.

Layout of one object's parameters (each group is a row of a `[K, n]` array, K = object axis):

* grid (shape or colour): levels concatenated; level l has `resolutions[l]**3` scalars, vertex
  (ix, iy, iz) of level l at flat index `level_offsets[l] + (iz * N + iy) * N + ix`
  (x fastest), located at cube coordinates `(ix, iy, iz) / (N - 1)` in the unit cube [0, 1]^3.
* encoding "frequency" (a vMAP-style positional-encoding MLP, no feature grid): each "grid" row
  holds the object's 12-scalar encoding frame `[M | c]` (3x4 row-major), u = M x_cube + c.
  The frame is not trained (backward writes no gradient to it; `ObjectModels` freezes the grid
  groups of such models for AdamW): it fixes the normalised coordinates the sines and cosines
  are taken of, and `resample_grids` re-expresses it when the box grows, so the field stays put
  in world space exactly as a resampled grid does. The embedding of x is
  `[u, sin(2^k pi u), cos(2^k pi u) for k < frequencies]` (per axis), `3 + 6 * frequencies` scalars.
* MLP: for each layer in order, the weight matrix `[out, in]` row-major, then the bias `[out]`.
  `mlp_layer_offsets(widths)` gives `(weight_offset, bias_offset, in, out)` per layer.
"""
from __future__ import annotations

import dataclasses
import math

ENCODINGS = ("grid", "frequency")
"""Point encodings of a model: multi-resolution dense grids, or sin/cos positional encoding."""
FREQUENCY_FRAME_SIZE = 12
"""Scalars of a frequency model's encoding frame [M | c] (3x4), stored as its "grid" row."""
RENDERED_DEPTHS = ("midpoint", "sample")
"""Where a sample's compositing weight sits in the rendered depth (`ModelSpec.rendered_depth`)."""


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
    """Hidden widths of the geometry MLP (embedding -> 64 -> 1, ReLU, sigmoid occupancy)."""
    color_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the colour MLP (embedding -> 64 -> 64 -> 3, ReLU, sigmoid RGB)."""
    samples_per_ray: int = 14
    """Samples per training ray (13 near the surface + 1 in front of it)."""
    encoding: str = "grid"
    """'grid' (the paper's dense grids; grid_* fields apply) or 'frequency' (vMAP's positional
    encoding of the point; `frequencies` applies, the grid_* fields are ignored)."""
    frequencies: int = 6
    """Frequency encoding only: octaves 2^0 .. 2^(frequencies-1) of pi (vMAP: 2^0 .. 2^5)."""
    rendered_depth: str = "sample"
    """The depth a sample's weight w_s stands for in D = sum w_s d_s (and in V): 'sample' (the
    paper) d_s = t_s; 'midpoint' d_s = (t_{s-1} + t_s) / 2 (d_0 = t_0; a render's uniform samples:
    the near face of the sample's cell). Occupancy that steps from 0 to 1 between two samples ends
    the ray at the second, so with 'sample' D overshoots the step by the distance to the next
    sample, and training moves the surface towards the camera by about that much; the midpoint is
    unbiased for samples spread evenly about the step."""

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        if self.rendered_depth not in RENDERED_DEPTHS:
            raise ValueError(f"rendered_depth must be one of {RENDERED_DEPTHS}, got {self.rendered_depth!r}")
        if self.encoding == "frequency" and int(self.frequencies) < 1:
            raise ValueError(f"frequencies must be >= 1, got {self.frequencies}")

    @property
    def embedding_width(self) -> int:
        """Scalars of a point's embedding, the fan-in of both MLPs: L grid levels, or 3 + 6 F."""
        return self.grid_levels if self.encoding == "grid" else 3 + 6 * self.frequencies

    @property
    def resolutions(self) -> tuple[int, ...]:
        """Vertices per side of each grid level (none for the frequency encoding)."""
        if self.encoding != "grid":
            return ()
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
        """Scalars in one grid of one object (64 576 by default; the 12-scalar frame of a frequency model)."""
        if self.encoding != "grid":
            return FREQUENCY_FRAME_SIZE
        return sum(n**3 for n in self.resolutions)

    @property
    def geometry_widths(self) -> tuple[int, ...]:
        return (self.embedding_width, *self.geometry_hidden, 1)

    @property
    def color_widths(self) -> tuple[int, ...]:
        return (self.embedding_width, *self.color_hidden, 3)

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
