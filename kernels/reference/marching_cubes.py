"""Marching cubes of an occupancy lattice, float64 reference, and the lattice conventions.

Conventions shared with `kernels.warp.marching_cubes`:

- occupancy [nx, ny, nz] is sampled at lattice nodes; a node is inside iff occupancy > level (0.5);
- by default the lattice is padded with one layer of empty nodes, so a shape touching the lattice
  border still gives a closed (watertight) surface;
- node (i, j, k) maps to world through the 4x4 affine `lattice_to_world` applied to (i, j, k, 1);
- an edge vertex sits where the linear interpolation of occupancy crosses the level;
- faces are wound counter-clockwise seen from outside (normals point out of the occupied region),
  also when `lattice_to_world` mirrors space.

The case tables are Warp's (`warp.geometry.IsoSurfaceMarchingCubes` class attributes) so this twin
checks the wrapper (padding, transform, orientation) and Warp's kernels, not the table itself; the
tests check the geometry independently (analytic sphere area and radius, watertightness).
"""
from __future__ import annotations

import numpy as np

from kernels.host.marching_cubes import OCCUPANCY_LEVEL, check_lattice, prepare_field, to_world


def _edge_table():
    from warp.geometry import IsoSurfaceMarchingCubes as tables

    corners = np.array(tables.CUBE_CORNER_OFFSETS)
    edges = []
    for a, b in tables.EDGE_TO_CORNERS:
        start = np.minimum(corners[a], corners[b])
        axis = int(np.flatnonzero(corners[a] != corners[b])[0])
        edges.append((*start, axis))
    return corners, np.array(edges), np.array(tables.CASE_TO_TRI_RANGE), np.array(tables.TRI_LOCAL_INDICES)


def marching_cubes_reference(occupancy, lattice_to_world, level: float = OCCUPANCY_LEVEL, pad: bool = True):
    """Vertices [N, 3] float64 (world) and faces [M, 3] int32 of the surface occupancy = level."""
    occupancy, transform = check_lattice(occupancy, lattice_to_world)
    field, shift = prepare_field(occupancy, pad)
    # Warp's tables wind faces CCW from the side where the field is >= threshold; negating makes that
    # side the empty one, so normals point out of the occupied region.
    values = -field.astype(np.float64)
    threshold = -float(level)
    above = values >= threshold
    corners, edges, case_range, tri_local = _edge_table()
    shape = np.array(values.shape)
    vertex_ids = -np.ones(tuple(shape) + (3,), np.int64)
    positions = []
    for axis in range(3):
        step = np.eye(3, dtype=int)[axis]
        end = shape - step
        near = values[: end[0], : end[1], : end[2]]
        far = values[step[0]:, step[1]:, step[2]:]
        crossing = above[: end[0], : end[1], : end[2]] != above[step[0]:, step[1]:, step[2]:]
        nodes = np.argwhere(crossing)
        a, b = near[crossing], far[crossing]
        t = np.clip((threshold - a) / (b - a), 0.0, 1.0)
        vertex_ids[nodes[:, 0], nodes[:, 1], nodes[:, 2], axis] = np.arange(len(nodes)) + sum(map(len, positions))
        positions.append(nodes + t[:, None] * step)
    index_vertices = np.concatenate(positions) if positions else np.zeros((0, 3))
    cells = shape - 1
    case = np.zeros(tuple(cells), np.int64)
    for bit, (di, dj, dk) in enumerate(corners):
        case += above[di: di + cells[0], dj: dj + cells[1], dk: dk + cells[2]].astype(np.int64) << bit
    faces = []
    for code in np.unique(case):
        local = tri_local[case_range[code]: case_range[code + 1]]
        if len(local) == 0:
            continue
        origin = np.argwhere(case == code)
        corner_edges = edges[local]
        ids = vertex_ids[
            origin[:, None, 0] + corner_edges[None, :, 0],
            origin[:, None, 1] + corner_edges[None, :, 1],
            origin[:, None, 2] + corner_edges[None, :, 2],
            corner_edges[None, :, 3],
        ]
        faces.append(ids.reshape(-1, 3))
    faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    return to_world(index_vertices, faces, shift, transform)
