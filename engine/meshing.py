"""Coloured meshes from object models: occupancy on a lattice -> marching cubes -> colour MLP."""
import numpy as np
import trimesh

from engine.objects import cube_to_world
from kernels.warp.marching_cubes import marching_cubes


def lattice_side(world_to_cube: np.ndarray, voxel_size_m: float, max_side: int) -> int:
    """Lattice vertices per side for a cube of the transform's size at `voxel_size_m` spacing."""
    cube_side_m = 1.0 / np.linalg.norm(world_to_cube[:, :3], axis=1).max()
    return int(np.clip(np.ceil(cube_side_m / voxel_size_m) + 1, 8, max_side))


def extract_mesh(group, slot: int, voxel_size_m: float, max_side: int = 256,
                 warp_device: str = "cpu") -> trimesh.Trimesh | None:
    """The 0.5-level set of one model's occupancy, in world coordinates, vertex-coloured.

    Returns None when the model holds no surface (every lattice value on one side of 0.5).
    """
    world_to_cube = group.models.transforms([slot])[0]
    n = lattice_side(world_to_cube, voxel_size_m, max_side)
    axis = np.linspace(0.0, 1.0, n)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    occupancy, _ = group.kernels.query_points(group.models, grid, slot, points_are_world=False, with_color=False)
    lattice_to_cube = np.diag([1.0 / (n - 1)] * 3 + [1.0])
    lattice_to_world = cube_to_world(world_to_cube) @ lattice_to_cube
    vertices, faces = marching_cubes(occupancy.reshape(n, n, n), lattice_to_world, device=warp_device)
    if len(faces) == 0:
        return None
    _, rgb = group.kernels.query_points(group.models, vertices, slot, points_are_world=True, with_color=True)
    colors = np.concatenate([np.clip(np.rint(rgb * 255), 0, 255), np.full((len(rgb), 1), 255)], axis=1)
    return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors.astype(np.uint8), process=False)


def scene_mesh(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    meshes = [mesh for mesh in meshes if mesh is not None and len(mesh.faces)]
    if not meshes:
        return trimesh.Trimesh()
    return trimesh.util.concatenate(meshes)
