"""Mesh extraction (engine.meshing) on analytic occupancy fields: box clipping, the small-component
rule and the reasons for an empty mesh. The model is a stub (no Taichi kernel is compiled)."""
import types

import numpy as np
import pytest

from engine.meshing import FreeSpaceEvidence, drop_small_components, extract, lattice_side
from engine.objects import box_in_cube, cube_to_world, cube_transform

LOWER, UPPER = np.array([0.0, 0.0, 0.0]), np.array([0.2, 0.1, 0.1])
"""Object box, metres: its bounding cube spans y and z from -0.05 to 0.15, room for parts outside the box."""
CENTRE, RADIUS = np.array([0.1, 0.05, 0.05]), 0.03
VOXEL = 0.004


def stub_group(occupancy_of_world_points):
    """A ModelGroup look-alike whose model is `occupancy_of_world_points` ([N, 3] -> [N]) over the box's cube."""
    world_to_cube = cube_transform(LOWER, UPPER)
    cube_to_world_map = cube_to_world(world_to_cube)

    def query_points(models, points, slot, points_are_world, with_color):
        points = np.asarray(points, np.float64)
        world = points if points_are_world else points @ cube_to_world_map[:3, :3].T + cube_to_world_map[:3, 3]
        return occupancy_of_world_points(world), np.full((len(points), 3), 0.5)

    models = types.SimpleNamespace(transforms=lambda slots: world_to_cube[None])
    return types.SimpleNamespace(models=models, kernels=types.SimpleNamespace(query_points=query_points))


def sphere(points, centre=CENTRE, radius=RADIUS):
    return np.linalg.norm(points - centre, axis=1) < radius


def object_with_spurious_parts(points):
    """A sphere inside the box, a rod from it through the box's y = 0 face, and a slab below the
    box (inside the cube) as a model leaves where it was never supervised."""
    rod = (np.abs(points[:, 0] - CENTRE[0]) < 0.01) & (np.abs(points[:, 2] - CENTRE[2]) < 0.01) & \
        (points[:, 1] > -0.03) & (points[:, 1] < CENTRE[1])
    slab = (points[:, 1] > -0.045) & (points[:, 1] < -0.035) & (points[:, 2] > 0.0) & (points[:, 2] < 0.1)
    return (sphere(points) | rod | slab).astype(np.float32)


def box_region():
    return box_in_cube(cube_transform(LOWER, UPPER), LOWER, UPPER)


def test_clipped_mesh_lies_in_the_box_and_is_cut_open_at_its_faces():
    group = stub_group(object_with_spurious_parts)
    clipped = extract(group, 0, VOXEL, region=box_region()).mesh
    whole = extract(group, 0, VOXEL).mesh
    spacing = (UPPER - LOWER).max() / (lattice_side(cube_transform(LOWER, UPPER), VOXEL, 256) - 1)
    vertices = np.asarray(clipped.vertices)
    # Cut at the whole-cube lattice's first node plane on or outside each box face.
    assert np.all(vertices >= LOWER - spacing - 1e-9) and np.all(vertices <= UPPER + spacing + 1e-9)
    assert np.asarray(whole.vertices)[:, 1].min() < -0.03, "unclipped, the slab below the box is meshed"
    # The rod crosses the y = 0 face: the surface ends at the cut plane, open (no face lies in it).
    cut = vertices[:, 1].min()
    assert -spacing - 1e-9 <= cut <= 0.0
    in_plane = np.all(np.abs(vertices[clipped.faces][:, :, 1] - cut) < 1e-9, axis=1)
    assert not in_plane.any(), "the cut is left open, not capped"
    assert not clipped.is_watertight and whole.is_watertight
    sphere_area = 4 * np.pi * RADIUS ** 2
    assert sphere_area < clipped.area < sphere_area + 2 * np.pi * 0.02 * CENTRE[1] + 0.1 * sphere_area
    # Inside the box the clipped mesh is the unclipped one (same lattice nodes): every clipped
    # vertex is a vertex of the whole mesh.
    distance = np.min(np.linalg.norm(vertices[:, None] - np.asarray(whole.vertices)[None, ::1], axis=2), axis=1)
    assert distance.max() < 1e-9


def test_small_disconnected_pieces_are_dropped_by_area_fraction():
    floater_centre, floater_radius = np.array([0.16, 0.08, 0.08]), 0.005  # (0.005 / 0.03)^2 = 2.8 % of the area
    group = stub_group(lambda p: (sphere(p) | sphere(p, floater_centre, floater_radius)).astype(np.float32))
    kept = extract(group, 0, 0.002, region=box_region(), min_component_area_frac=0.0)
    filtered = extract(group, 0, 0.002, region=box_region(), min_component_area_frac=0.05)
    assert len(kept.mesh.split(only_watertight=False)) == 2 and kept.components_dropped == 0
    assert filtered.components_dropped == 1 and len(filtered.mesh.split(only_watertight=False)) == 1
    assert np.linalg.norm(np.asarray(filtered.mesh.vertices) - floater_centre, axis=1).min() > 0.01
    assert filtered.area_dropped_m2 == pytest.approx(kept.mesh.area - filtered.mesh.area, rel=1e-9)
    # A threshold below the floater's share keeps it.
    assert extract(group, 0, 0.002, region=box_region(), min_component_area_frac=0.01).components_dropped == 0


def test_drop_small_components_keeps_a_single_piece_whole():
    group = stub_group(lambda p: sphere(p).astype(np.float32))
    mesh = extract(group, 0, VOXEL).mesh
    kept, dropped, area = drop_small_components(mesh, 0.5)
    assert kept is mesh and dropped == 0 and area == 0.0


@pytest.mark.parametrize("value, words", [(0.2, "below"), (0.9, "above")])
def test_an_empty_mesh_says_why(value, words):
    extraction = extract(stub_group(lambda p: np.full(len(p), value, np.float32)), 0, VOXEL, region=box_region())
    assert extraction.mesh is None
    assert words in extraction.why_empty() and f"{value:.2f}" in extraction.why_empty()


def test_closed_cuts_cap_the_clipped_mesh():
    group = stub_group(object_with_spurious_parts)
    closed = extract(group, 0, VOXEL, region=box_region(), close_cuts=True).mesh
    opened = extract(group, 0, VOXEL, region=box_region()).mesh
    assert closed.is_watertight and not opened.is_watertight
    assert np.asarray(closed.vertices)[:, 1].min() > -0.01, "still clipped: the slab stays out"
    assert closed.area > opened.area


def sphere_view(wall_distance_m: float = 1.0):
    """Depth (metres) of the analytic sphere in front of a wall, seen along world +y from 0.5 m,
    with the camera-to-world pose: the measurement a model's floater must be consistent with."""
    size, focal = 96, 120.0
    camera_centre = CENTRE - [0.0, 0.5, 0.0]
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # x right, y down = -z, z = +y
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, camera_centre
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    rays = np.stack([(u - (size - 1) / 2) / focal, (v - (size - 1) / 2) / focal, np.ones_like(u)], -1) @ rotation.T
    offset = camera_centre - CENTRE
    b, a = rays @ offset, np.sum(rays * rays, axis=-1)
    disc = b * b - a * (offset @ offset - RADIUS ** 2)
    t_hit = (-b - np.sqrt(np.maximum(disc, 0.0))) / a  # planar depth: the ray's z component is 1
    depth = np.where(disc > 0, t_hit, wall_distance_m).astype(np.float32)
    intrinsics = dict(fx=focal, fy=focal, cx=(size - 1) / 2, cy=(size - 1) / 2)
    return depth, pose, intrinsics


def test_free_space_evidence_empties_a_floater_and_keeps_the_observed_surface():
    floater_centre = CENTRE + [0.06, -0.02, 0.0]  # beside the sphere, the wall behind it in the view
    group = stub_group(lambda p: (sphere(p) | sphere(p, floater_centre, 0.01)).astype(np.float32))
    depth, pose, intrinsics = sphere_view()
    evidence = FreeSpaceEvidence([(depth, pose)], intrinsics, tolerance_m=0.02, window_px=1, min_views=1)
    plain = extract(group, 0, VOXEL, region=box_region())
    carved = extract(group, 0, VOXEL, region=box_region(), free_space=evidence)
    near_floater = lambda mesh: np.linalg.norm(np.asarray(mesh.vertices) - floater_centre, axis=1).min()  # noqa: E731
    assert near_floater(plain.mesh) < 0.011 and plain.nodes_carved == 0
    assert near_floater(carved.mesh) > 0.02 and carved.nodes_carved > 0
    # The sphere was seen, not seen through: its surface stays where it was, whole.
    radii = np.linalg.norm(np.asarray(carved.mesh.vertices) - CENTRE, axis=1)
    assert np.abs(radii - RADIUS).max() < VOXEL
    sphere_alone = extract(stub_group(lambda p: sphere(p).astype(np.float32)), 0, VOXEL, region=box_region())
    assert carved.mesh.area == pytest.approx(sphere_alone.mesh.area, rel=1e-9)
    # Evidence is counted per view: asking for two views when there is one empties nothing.
    strict = FreeSpaceEvidence([(depth, pose)], intrinsics, tolerance_m=0.02, window_px=1, min_views=2)
    assert extract(group, 0, VOXEL, region=box_region(), free_space=strict).nodes_carved == 0
    # Depth beyond the floater by less than the tolerance is no evidence (a wall 1.5 cm behind it).
    wall_depth, _, _ = sphere_view(wall_distance_m=0.5 - 0.02 + 0.01 + 0.015)
    close = FreeSpaceEvidence([(wall_depth, pose)], intrinsics, tolerance_m=0.02, window_px=1, min_views=1)
    assert near_floater(extract(group, 0, VOXEL, region=box_region(), free_space=close).mesh) < 0.011
