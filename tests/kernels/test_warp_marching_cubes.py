"""Marching cubes (warp.geometry) against its numpy twin and analytic shapes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from kernels.reference.marching_cubes import marching_cubes_reference
from kernels.warp.marching_cubes import marching_cubes
from kernels.warp.runtime import device
from tests.kernels.warp_scene import backends


def sphere_lattice(n: int, radius: float, centre=(0.1, -0.05, 0.2)):
    """Occupancy ramp crossing 0.5 at the sphere, on n^3 nodes spanning [-0.5, 0.5]^3 + centre."""
    spacing = 1.0 / (n - 1)
    grid = np.arange(n) * spacing - 0.5
    x, y, z = np.meshgrid(grid, grid, grid, indexing="ij")
    distance = np.sqrt(x ** 2 + y ** 2 + z ** 2)
    occupancy = np.clip(0.5 - (distance - radius) / (2 * spacing), 0.0, 1.0).astype(np.float32)
    transform = np.eye(4)
    transform[:3, :3] *= spacing
    transform[:3, 3] = np.asarray(centre) - 0.5
    return occupancy, transform


def canonical_faces(faces: np.ndarray) -> set:
    """Faces as vertex cycles starting at their smallest index (keeps the winding)."""
    start = np.argmin(faces, axis=1)
    return {tuple(np.roll(face, -k)) for face, k in zip(faces.tolist(), start)}


def assert_same_mesh(ours, expected):
    (vertices, faces), (expected_vertices, expected_faces) = ours, expected
    assert vertices.dtype == np.float64 and faces.dtype == np.int32
    assert len(vertices) == len(expected_vertices) and len(faces) == len(expected_faces)
    distance, index = cKDTree(expected_vertices).query(vertices)
    assert distance.max() < 1e-5  # Warp interpolates in float32
    assert canonical_faces(index[faces]) == canonical_faces(expected_faces)


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("pad", [True, False])
def test_matches_reference_on_random_lattice(backend, pad):
    rng = np.random.default_rng(3)
    occupancy = rng.random((9, 7, 8)).astype(np.float32)
    transform = np.eye(4)
    transform[:3, :3] = rng.normal(size=(3, 3))
    transform[:3, 3] = rng.normal(size=3)
    ours = marching_cubes(occupancy, transform, pad=pad, device=device(backend))
    assert len(ours[1]) > 50
    assert_same_mesh(ours, marching_cubes_reference(occupancy, transform, pad=pad))


@pytest.mark.parametrize("backend", backends())
def test_sphere_area_radius_orientation(backend):
    radius = 0.3
    meshes = {}
    for n in (24, 48):
        occupancy, transform = sphere_lattice(n, radius)
        vertices, faces = marching_cubes(occupancy, transform, device=device(backend))
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        assert mesh.is_watertight
        assert mesh.volume > 0  # outward winding: positive signed volume
        normals_out = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - (0.1, -0.05, 0.2))
        assert np.all(normals_out > 0)
        measured_radius = np.linalg.norm(vertices - (0.1, -0.05, 0.2), axis=1)
        assert abs(measured_radius.mean() / radius - 1) < 0.01
        meshes[n] = abs(mesh.area / (4 * np.pi * radius ** 2) - 1)
        assert meshes[n] < 0.01
    assert meshes[48] < meshes[24]  # finer lattice, closer area


def test_border_touching_shape_is_closed_and_mirror_keeps_orientation():
    occupancy = np.ones((5, 5, 5), np.float32)  # full lattice: only padding closes it
    vertices, faces = marching_cubes(occupancy, np.eye(4))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert len(marching_cubes(occupancy, np.eye(4), pad=False)[1]) == 0
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    mirrored = trimesh.Trimesh(*marching_cubes(occupancy, mirror), process=False)
    assert mirrored.volume > 0
    np.testing.assert_allclose(mirrored.volume, mesh.volume)


def test_empty_lattice_and_bad_input():
    vertices, faces = marching_cubes(np.zeros((4, 4, 4), np.float32), np.eye(4))
    assert vertices.shape == (0, 3) and faces.shape == (0, 3) and faces.dtype == np.int32
    with pytest.raises(ValueError, match="occupancy"):
        marching_cubes(np.zeros((4, 4)), np.eye(4))
    with pytest.raises(ValueError, match="lattice_to_world"):
        marching_cubes(np.zeros((4, 4, 4)), np.eye(3))
