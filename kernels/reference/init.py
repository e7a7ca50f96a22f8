"""Float64 reference of the fresh grid values box growth gives vertices outside the old box.

Initial values themselves have one implementation, `kernels.host.init` (host-side numpy, both the
production code and the specification); the resampling kernel draws fresh values on the device
(`kernels.taichi.resample.fresh_value`), and this is its specification.
"""
from __future__ import annotations

import numpy as np

from kernels.host.init import FRESH_SCALE, fresh_seed
from kernels.reference.sampler import pcg_hash
from kernels.spec import ModelSpec


def fresh_grid_values(spec: ModelSpec, seed: int, slot: int) -> np.ndarray:
    """[2, G] float64 replacement features (row 0 shape grid, row 1 colour grid) for resampling.

    A vertex's value depends only on (seed, slot, grid, vertex), not on which vertices end up
    outside the old box, so kernels and references can pick the outside ones independently. It is
    a counter-based hash (PCG, as the ray sampler's) so the Taichi kernel draws it on the device:
    h = pcg(vertex + pcg(grid + pcg(slot + pcg(fresh_seed(seed))))) (uint32 arithmetic), value =
    ((h >> 8) - 2^23) * FRESH_SCALE, uniform on 2^24 levels of [-GRID_INIT_BOUND, GRID_INIT_BOUND)
    (one exact integer-to-float conversion and one rounded product, so every backend agrees).
    """
    if int(slot) < 0:
        raise ValueError(f"seed and slot must be non-negative integers, got seed={seed}, slot={slot}")
    key = pcg_hash(np.uint64(slot) + pcg_hash(np.uint64(fresh_seed(seed))).astype(np.uint64)).astype(np.uint64)
    vertex = np.arange(spec.grid_size, dtype=np.uint64)
    rows = []
    for grid in range(2):
        base = pcg_hash(np.uint64(grid) + key).astype(np.uint64)
        h = pcg_hash(vertex + base)
        rows.append(((h >> np.uint32(8)).astype(np.int64) - (1 << 23)).astype(np.float64) * FRESH_SCALE)
    return np.stack(rows)

