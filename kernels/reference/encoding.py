"""Float64 reference of the multi-resolution dense grid embedding (trilinear per level, levels concatenated).

A point x in the unit cube [0, 1]^3 reads, on level l with N vertices per side, the cell whose lower
corner is `clip(floor(x * (N - 1)), 0, N - 2)` (so x = 1 falls in the last cell with fraction 1);
its embedding component l is the trilinear blend of the cell's 8 vertex scalars. Points outside
the closed cube have no embedding (callers give them occupancy 0).

With `spec.encoding == "frequency"` the "grid" is the object's encoding frame [M | c] (kernels/spec.py):
u = M x + c, embedding = [u, sin(2^k pi u), cos(2^k pi u)] for k = 0 .. F-1 (axes x, y, z within
each block: u_xyz, sin_k xyz, cos_k xyz, ...), and the frame receives no gradient.
"""
from __future__ import annotations

import numpy as np

from kernels.host.init import identity_frame
from kernels.spec import ModelSpec

__all__ = ["inside_unit_cube", "cell_corners", "identity_frame", "frequency_embedding", "embedding",
           "embedding_backward"]


def inside_unit_cube(x_cube: np.ndarray) -> np.ndarray:
    """True where a point lies in the closed unit cube [0, 1]^3 (faces included)."""
    return np.all((x_cube >= 0.0) & (x_cube <= 1.0), axis=-1)


def cell_corners(spec: ModelSpec, x_cube: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat grid indices [P, L, 8] and trilinear weights [P, L, 8] of each point's cell corners.

    Corner c = (cx, cy, cz) bits (c & 1, c >> 1 & 1, c >> 2 & 1), matching the Taichi kernels.
    """
    x = np.asarray(x_cube, dtype=np.float64).reshape(-1, 3)
    indices = np.zeros((x.shape[0], spec.grid_levels, 8), dtype=np.int64)
    weights = np.zeros((x.shape[0], spec.grid_levels, 8), dtype=np.float64)
    for level, (n, offset) in enumerate(zip(spec.resolutions, spec.level_offsets)):
        scaled = x * (n - 1)
        lower = np.clip(np.floor(scaled), 0, n - 2).astype(np.int64)
        frac = scaled - lower
        for corner in range(8):
            bits = np.array([corner & 1, (corner >> 1) & 1, (corner >> 2) & 1])
            vertex = lower + bits
            indices[:, level, corner] = offset + (vertex[:, 2] * n + vertex[:, 1]) * n + vertex[:, 0]
            weights[:, level, corner] = np.prod(np.where(bits == 1, frac, 1.0 - frac), axis=1)
    return indices, weights


def frequency_embedding(spec: ModelSpec, frame: np.ndarray, x_cube: np.ndarray) -> np.ndarray:
    """[P, 3 + 6 F] positional encoding of cube points in the frame [12] (see the module docstring)."""
    affine = np.asarray(frame, dtype=np.float64).reshape(3, 4)
    u = np.asarray(x_cube, dtype=np.float64).reshape(-1, 3) @ affine[:, :3].T + affine[:, 3]
    blocks = [u]
    for k in range(spec.frequencies):
        angle = (2.0**k * np.pi) * u
        blocks += [np.sin(angle), np.cos(angle)]
    return np.concatenate(blocks, axis=1)


def embedding(spec: ModelSpec, grid: np.ndarray, x_cube: np.ndarray) -> np.ndarray:
    """[P, W] embedding of points inside the cube (the caller masks points outside);
    W = spec.embedding_width."""
    if spec.encoding == "frequency":
        return frequency_embedding(spec, grid, x_cube)
    indices, weights = cell_corners(spec, x_cube)
    return np.sum(np.asarray(grid, dtype=np.float64)[indices] * weights, axis=2)


def embedding_backward(spec: ModelSpec, x_cube: np.ndarray, d_embedding: np.ndarray) -> np.ndarray:
    """Gradient [G] of sum(d_embedding * embedding(grid, x)) with respect to the grid scalars
    (zero for a frequency model: its frame is a fixed transform, not a trained parameter)."""
    if spec.encoding == "frequency":
        return np.zeros(spec.grid_size, dtype=np.float64)
    indices, weights = cell_corners(spec, x_cube)
    d_grid = np.zeros(spec.grid_size, dtype=np.float64)
    np.add.at(d_grid, indices.ravel(), (weights * d_embedding[:, :, None]).ravel())
    return d_grid
