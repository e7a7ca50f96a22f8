"""Lattice conventions of marching cubes, shared by `kernels.warp.marching_cubes` and its float64
twin `kernels.reference.marching_cubes` (whose docstring lists them): the occupancy level, input
checks, padding and the map of lattice indices to world coordinates."""
from __future__ import annotations

import numpy as np

OCCUPANCY_LEVEL = 0.5


def check_lattice(occupancy, lattice_to_world) -> tuple[np.ndarray, np.ndarray]:
    field = np.asarray(occupancy)
    if field.ndim != 3 or min(field.shape) < 1:
        raise ValueError(f"occupancy: expected a 3D lattice [nx, ny, nz], got shape {field.shape}")
    if not np.issubdtype(field.dtype, np.number) and field.dtype != bool:
        raise ValueError(f"occupancy: expected numbers, got dtype {field.dtype}")
    field = field.astype(np.float32)
    if not np.all(np.isfinite(field)):
        raise ValueError("occupancy: contains non-finite values")
    transform = np.asarray(lattice_to_world, dtype=np.float64)
    if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
        raise ValueError(f"lattice_to_world: expected a finite 4x4 matrix, got shape {transform.shape}")
    if not np.allclose(transform[3], (0, 0, 0, 1)) or abs(np.linalg.det(transform[:3, :3])) < 1e-12:
        raise ValueError("lattice_to_world: must be an invertible affine map with last row [0, 0, 0, 1]")
    return field, transform


def prepare_field(occupancy: np.ndarray, pad: bool) -> tuple[np.ndarray, int]:
    """The padded lattice and the index shift that undoes the padding."""
    if pad:
        return np.pad(occupancy, 1, constant_values=0.0), 1
    return occupancy, 0


def to_world(index_vertices: np.ndarray, faces: np.ndarray, shift: int, transform: np.ndarray):
    """Apply the padding shift and lattice_to_world; keep faces outward under mirroring maps."""
    vertices = (index_vertices.astype(np.float64) - shift) @ transform[:3, :3].T + transform[:3, 3]
    faces = faces.astype(np.int32).reshape(-1, 3)
    if np.linalg.det(transform[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return vertices, np.ascontiguousarray(faces)
