"""The surface an object rests on (engine.support) on ray-cast scenes: a cylinder standing on a
table top, the same with depth noise, floating above it, floating beside a wall it touches, and
the half-space cut that closes a mesh on the support."""
import numpy as np
import open3d as o3d
import pytest
import trimesh

from engine.support import SupportEvidence, cut_below, support_height
from kernels.common.camera import Intrinsics, image_rays

INTRINSICS = Intrinsics(fx=320.0, fy=320.0, cx=119.5, cy=89.5, width=240, height=180)
TABLE_TOP, OBJECT, TABLE, WALL = 0.7213, 7, 2, 3
UP = np.array([0.0, 0.0, 1.0])


def table_top():
    table = trimesh.creation.box(extents=(1.0, 1.0, 0.04))
    table.apply_translation((0.0, 0.0, TABLE_TOP - 0.02))
    return table


def cylinder(bottom_m, radius=0.04, height=0.12):
    solid = trimesh.creation.cylinder(radius=radius, height=height, sections=64)
    solid.apply_translation((0.0, 0.0, bottom_m + height / 2))
    return solid


def camera_looking_at(target, eye):
    """T_wc of a camera at `eye` looking at `target`, image x horizontal (world z up)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, UP)
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([right, np.cross(forward, right), forward], axis=1), eye
    return pose


def views(labelled_meshes, noise_m=0.0, count=4):
    """(planar depth, instance ids, T_wc) from `count` cameras 45 cm out and 35 cm up, around the
    object, ray-cast through `labelled_meshes` [(label, trimesh)]."""
    scene = o3d.t.geometry.RaycastingScene()
    labels = []
    for label, mesh in labelled_meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        labels.append(label)
    rng = np.random.default_rng(0)
    camera_rays = image_rays(INTRINSICS, INTRINSICS.height, INTRINSICS.width)
    target = np.array([0.0, 0.0, TABLE_TOP + 0.04])
    out = []
    for angle in np.linspace(0.0, 2 * np.pi, count, endpoint=False):
        pose = camera_looking_at(target, target + [0.45 * np.cos(angle), 0.45 * np.sin(angle), 0.35])
        directions = camera_rays @ pose[:3, :3].T
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], directions.shape), directions], axis=-1)
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t, geometry = hit["t_hit"].numpy(), hit["geometry_ids"].numpy()
        valid = np.isfinite(t)
        depth = np.where(valid, t, 0.0) + valid * rng.normal(0.0, noise_m, t.shape)
        instance = np.where(valid, np.asarray(labels + [0])[np.minimum(geometry, len(labels))], 0)
        out.append((depth.astype(np.float32), instance.astype(np.int32), pose))
    return out


def evidence(frames):
    return SupportEvidence(frames, INTRINSICS, OBJECT, UP, band_m=0.02, contact_m=0.02, min_points=20,
                           min_peak_frac=0.5)


def object_box(solid):
    return solid.bounds[0] - 0.01, solid.bounds[1] + 0.01


def test_the_support_is_the_table_top_the_object_stands_on():
    solid = cylinder(TABLE_TOP)
    height = support_height(evidence(views([(OBJECT, solid), (TABLE, table_top())])), *object_box(solid))
    assert height == pytest.approx(TABLE_TOP, abs=2e-4)


def test_depth_noise_leaves_the_support_height_unbiased():
    solid = cylinder(TABLE_TOP)
    height = support_height(evidence(views([(OBJECT, solid), (TABLE, table_top())], noise_m=0.003)),
                            *object_box(solid))
    assert height == pytest.approx(TABLE_TOP, abs=1e-3)


def test_an_object_floating_above_the_table_has_no_support():
    solid = cylinder(TABLE_TOP + 0.05)
    assert support_height(evidence(views([(OBJECT, solid), (TABLE, table_top())])), *object_box(solid)) is None


def test_a_surface_at_the_objects_foot_that_it_does_not_touch_is_no_support():
    """A shelf whose top is level with the object's foot, ending 3 cm beside it: the object does
    not rest on it (its foot is hidden behind the shelf in some views, but no shelf point lies
    within contact_m of it)."""
    solid = cylinder(TABLE_TOP)
    shelf = table_top()
    shelf.apply_translation((0.5 + 0.04 + 0.03, 0.0, 0.0))
    frames = views([(OBJECT, solid), (TABLE, shelf)])
    assert sum(np.count_nonzero(instance == TABLE) for _, instance, _ in frames) > 1000
    assert support_height(evidence(frames), *object_box(solid)) is None


def test_a_wall_the_object_touches_beside_it_is_no_support():
    solid = cylinder(TABLE_TOP + 0.05)
    wall = trimesh.creation.box(extents=(0.02, 0.4, 0.4))
    wall.apply_translation((0.05, 0.0, TABLE_TOP + 0.2))  # its face 1 cm from the cylinder's side
    frames = views([(OBJECT, solid), (WALL, wall)], count=6)
    touching_wall = sum(np.count_nonzero(instance == WALL) for _, instance, _ in frames)
    assert touching_wall > 1000
    assert support_height(evidence(frames), *object_box(solid)) is None


def test_the_cut_closes_the_surface_on_the_support_plane():
    """An occupancy field solid from z = 0 to 0.09 (a model that reaches under its table top) cut
    at a height between lattice planes: marching cubes puts the cap on the plane and nothing below."""
    from kernels.warp.marching_cubes import marching_cubes

    spacing, support = 0.004, 0.0213
    axis = np.arange(0.0, 0.1 + 1e-9, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    radial = np.hypot(x - 0.05, y - 0.05)
    solid = (np.clip(0.5 + (0.03 - radial) / (2 * spacing), 0.0, 1.0) * (z < 0.09)).astype(np.float32)
    cut = cut_below(solid, z, support, spacing)
    lattice_to_world = np.diag([spacing] * 3 + [1.0])
    vertices, faces = marching_cubes(cut, lattice_to_world, pad=False, device="cpu")
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    assert vertices[:, 2].min() == pytest.approx(support, abs=1e-6)
    cap = mesh.face_normals[:, 2] < -0.99
    # the cap: flat on the plane where the model is solid; its rim rounds up into the side wall
    # within a spacing (where the model's own occupancy is below the half-space term's), and the
    # whole closes the cylinder's footprint
    assert np.abs(mesh.triangles_center[cap, 2] - support).max() < 0.05 * spacing
    assert mesh.area_faces[cap].sum() > np.pi * (0.03 - spacing) ** 2
    facing_down = np.clip(-mesh.face_normals[:, 2], 0.0, None)
    assert (mesh.area_faces * facing_down).sum() == pytest.approx(np.pi * 0.03 ** 2, rel=0.02)
    assert mesh.is_watertight, "closed on the support (the uncut field's surface stops open at z = 0)"
    above = z >= support + 2 * spacing
    assert np.array_equal(cut[above], solid[above]), "two lattice spacings above the plane the model is untouched"
    assert np.all(cut[z < support] < 0.5)
