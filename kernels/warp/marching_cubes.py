"""Marching cubes of an occupancy lattice with `warp.geometry.IsoSurfaceMarchingCubes`.

Conventions (inside = occupancy > level, padding, lattice -> world map, outward winding) are in
`kernels.reference.marching_cubes`.
"""
from __future__ import annotations

import numpy as np
import warp as wp
from warp.geometry import IsoSurfaceMarchingCubes

from kernels.host.marching_cubes import OCCUPANCY_LEVEL, check_lattice, prepare_field, to_world

__all__ = ["marching_cubes", "OCCUPANCY_LEVEL"]


def marching_cubes(occupancy, lattice_to_world, level: float = OCCUPANCY_LEVEL, pad: bool = True,
                   device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Surface occupancy = level of a lattice [nx, ny, nz]: vertices [N, 3] float64 world, faces [M, 3] int32.

    lattice_to_world: 4x4 affine map of node indices (i, j, k, 1) to world coordinates.
    An empty (or, without padding, completely full) lattice gives empty arrays.
    """
    occupancy, transform = check_lattice(occupancy, lattice_to_world)
    field, shift = prepare_field(occupancy, pad)
    inside = field > level
    if min(field.shape) < 2 or not inside.any() or inside.all():
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int32)
    # Warp winds faces CCW seen from where field >= threshold; negating puts the empty side there.
    values = wp.array(np.ascontiguousarray(-field), dtype=wp.float32, device=device)
    vertices, faces = IsoSurfaceMarchingCubes.extract(values, threshold=-float(level))
    return to_world(vertices.numpy(), faces.numpy(), shift, transform)
