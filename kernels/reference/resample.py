"""Reference trilinear grid sampling and grid resampling after an object's box changes.

Trilinear sampling of one level with N vertices per side: a cube point p in [0, 1]^3 (clamped to
it) has index coordinates u = p * (N - 1); its cell corner is i0 = min(floor(u), N - 2) and its
weights come from f = u - i0, so u = N - 1 on the far face uses the last cell with f = 1.

Resampling (paper §3, "Updating feature grids with new views"): when object k's world->cube map
changes from S_old to S_new, vertex v of the new grid (level l, cube position i / (N_l - 1)) is
mapped new cube -> world -> old cube and takes the trilinearly interpolated value of the OLD grid
of the same level there. In index units the map is u = M i + (N_l - 1) t with (M, t) the
new-cube -> old-cube affine map (`relative_transform`). A vertex is inside the old grid when every
coordinate of u lies in [-INSIDE_TOLERANCE_CELLS, N_l - 1 + INSIDE_TOLERANCE_CELLS] (u is then
clamped to the grid); a vertex outside takes the old grid's value at the nearest point of the old
cube (u clamped to the grid) plus a fresh seeded value from
`kernels.reference.init.fresh_grid_values(spec, seed, slot)`. The paper draws outside vertices
at random; continuing the boundary value makes the grown region start as what the old box's
border was — in practice the empty margin around the object — so the rendered object is unchanged
by the growth (with purely random values the new shell decodes to ~0.5 occupancy and the
rendered depth of a trained mug jumped by 5 cm). With `reinitialise` every vertex is purely
fresh (the "reinitialise grids" ablation). AdamW moments of the grids are resampled with the same
weights (zero outside), or zeroed when `carry_moments` is off or the grid is reinitialised.

Across layouts (an object moving to another size class, `engine.size_classes`): the new grid may
have other resolutions than the old one, with the same number of levels. Vertex i of level l of
the new grid (N'_l per side) then lies at cube position i / (N'_l - 1), so in the old level's
index units u = (N_l - 1) / (N'_l - 1) M i + (N_l - 1) t, and everything else above holds with
the inside test and the interpolation on the old level (N_l) and the fresh values drawn for the
new layout's vertices. With equal layouts the factor is exactly 1.
"""
from __future__ import annotations

import numpy as np

from kernels.host.resample import GRID_CHANNELS, INSIDE_TOLERANCE_CELLS, MOMENT_CHANNELS, relative_transform
from kernels.spec import ModelSpec


def level_vertex_indices(n: int) -> np.ndarray:
    """[n^3, 3] integer (ix, iy, iz) of a level's vertices in flat order (x fastest)."""
    iz, iy, ix = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    return np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)


def interpolate_level_at_indices(level_values: np.ndarray, n: int, u: np.ndarray) -> np.ndarray:
    """Trilinear value of a flat level (n^3 values) at index coordinates u [P, 3] (clamped to the grid)."""
    level_values = np.asarray(level_values, np.float64)
    u = np.clip(np.asarray(u, np.float64), 0.0, n - 1.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), n - 2)
    f = u - i0
    result = np.zeros(len(u))
    for corner in range(8):
        offset = np.array([(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1])
        weight = np.prod(np.where(offset == 1, f, 1.0 - f), axis=1)
        ix, iy, iz = (i0 + offset).T
        result += weight * level_values[(iz * n + iy) * n + ix]
    return result


def trilinear_sample_level(level_values: np.ndarray, n: int, points_cube: np.ndarray) -> np.ndarray:
    """Trilinear value of a flat level (n^3 values, x fastest) at cube points [P, 3] in [0, 1]^3."""
    return interpolate_level_at_indices(level_values, n, np.asarray(points_cube, np.float64) * (n - 1))


def encode_grid(grid: np.ndarray, spec: ModelSpec, points_cube: np.ndarray) -> np.ndarray:
    """[P, L] embedding of cube points: one trilinear sample per level of a flat grid [G]."""
    return np.stack([trilinear_sample_level(grid[offset:offset + n**3], n, points_cube)
                     for n, offset in zip(spec.resolutions, spec.level_offsets)], axis=1)


def resample_level(level_values: np.ndarray, n: int, linear: np.ndarray, offset: np.ndarray,
                   fresh: np.ndarray | None, new_n: int | None = None):
    """(new level values, inside mask) for one level of `n` vertices per side resampled onto a
    level of `new_n` (default n) vertices per side.

    Outside vertices: the clamped old value plus `fresh` [new_n^3]; with `fresh` None (moments) zero.
    """
    new_n = n if new_n is None else int(new_n)
    scale = (n - 1) / (new_n - 1)
    u = scale * (level_vertex_indices(new_n) @ np.asarray(linear).T) + (n - 1) * np.asarray(offset)
    tol = INSIDE_TOLERANCE_CELLS
    inside = np.all((u >= -tol) & (u <= n - 1 + tol), axis=1)
    values = interpolate_level_at_indices(level_values, n, u)
    if fresh is None:
        values[~inside] = 0.0
    else:
        values[~inside] += np.asarray(fresh, np.float64)[~inside]
    return values, inside


def resample_object(values: dict, spec: ModelSpec, old_world_to_cube: np.ndarray, new_world_to_cube: np.ndarray,
                    fresh: np.ndarray, reinitialise: bool = False, carry_moments: bool = True,
                    new_spec: ModelSpec | None = None) -> dict:
    """New grid channels of one object, laid out with `new_spec` (default `spec`, the old layout).

    values: GRID_CHANNELS and MOMENT_CHANNELS -> [G] arrays of layout `spec`; fresh: [2, G'] (shape,
    colour) from `fresh_grid_values(new_spec, ...)`. Returns the same keys, float64 [G'].
    """
    new_spec = spec if new_spec is None else new_spec
    if len(new_spec.resolutions) != len(spec.resolutions):
        raise ValueError(f"resample_object: the layouts must have as many levels, got {spec.resolutions} "
                         f"and {new_spec.resolutions}")
    linear, offset = relative_transform(old_world_to_cube, new_world_to_cube)
    out = {}
    for channel in GRID_CHANNELS + MOMENT_CHANNELS:
        is_grid = channel in GRID_CHANNELS
        fresh_row = fresh[GRID_CHANNELS.index(channel)] if is_grid else None
        if not is_grid and (reinitialise or not carry_moments):
            out[channel] = np.zeros(new_spec.grid_size)
            continue
        if reinitialise:
            out[channel] = np.array(fresh_row, np.float64)
            continue
        levels = []
        for n, start, new_n, new_start in zip(spec.resolutions, spec.level_offsets, new_spec.resolutions,
                                              new_spec.level_offsets):
            level_fresh = None if fresh_row is None else fresh_row[new_start:new_start + new_n**3]
            levels.append(resample_level(values[channel][start:start + n**3], n, linear, offset, level_fresh,
                                         new_n)[0])
        out[channel] = np.concatenate(levels)
    return out
