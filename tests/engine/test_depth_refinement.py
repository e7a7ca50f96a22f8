"""Vertices moved onto measured depth (engine.depth_refinement) on analytic scenes: a sphere seen
from two sides, a thin slab whose far face must stay, another object's label and the shift cap."""
import numpy as np
import trimesh

from engine.depth_refinement import DepthEvidence, refine_to_depth
from kernels.common.camera import Intrinsics, image_rays

INTRINSICS = Intrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5, width=160, height=120)
CENTRE, RADIUS, LABEL = np.array([0.0, 0.0, 0.6]), 0.1, 5


def camera_looking_at(centre, eye):
    """T_wc of a camera at `eye` whose optical axis (+z) points at `centre`."""
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0] if abs(forward[1]) < 0.9 else [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([right, down, forward], axis=1), eye
    return pose


def sphere_view(pose, label=LABEL):
    """(planar depth, instance ids, T_wc) of the sphere CENTRE, RADIUS seen from `pose`."""
    rays = image_rays(INTRINSICS, INTRINSICS.height, INTRINSICS.width) @ pose[:3, :3].T
    offset = pose[:3, 3] - CENTRE
    a, b = np.sum(rays * rays, axis=-1), rays @ offset
    disc = b * b - a * (offset @ offset - RADIUS ** 2)
    hit = disc > 0
    depth = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0.0))) / a, 0.0).astype(np.float32)
    return depth, np.where(hit, label, 0).astype(np.int32), pose


def evidence(views, max_shift_m=0.01, min_cos=0.2):
    return DepthEvidence(views, INTRINSICS, LABEL, max_shift_m, min_cos)


def radial_error(mesh):
    return np.linalg.norm(np.asarray(mesh.vertices) - CENTRE, axis=1) - RADIUS


def test_a_swollen_sphere_moves_onto_the_depth_where_it_is_seen_and_nowhere_else():
    swollen = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS + 0.003)
    swollen.apply_translation(CENTRE)
    front = camera_looking_at(CENTRE, np.array([0.0, 0.0, 0.0]))
    refined, report = refine_to_depth(swollen, evidence([sphere_view(front)]))
    error = radial_error(refined)
    to_camera = (front[:3, 3] - swollen.vertices) / np.linalg.norm(front[:3, 3] - swollen.vertices, axis=1)[:, None]
    facing = np.einsum("ij,ij->i", swollen.vertex_normals, to_camera)
    head_on = facing > 0.5
    assert np.abs(error[head_on]).max() < 3e-4  # was 3 mm out, now on the measured surface
    assert np.allclose(error[facing < 0], 0.003)  # the far side: no view shows it, it stays
    assert report.vertices_moved == np.count_nonzero(np.abs(error - 0.003) > 1e-9)
    assert abs(report.mean_shift_m - 0.003) < 3e-4
    side = camera_looking_at(CENTRE, CENTRE + [0.6, 0.0, 0.0])
    both, _ = refine_to_depth(swollen, evidence([sphere_view(front), sphere_view(side)]))
    assert np.count_nonzero(np.abs(radial_error(both)) < 3e-4) > np.count_nonzero(np.abs(error) < 3e-4)


def test_the_far_face_of_a_thin_slab_stays_behind_the_near_one():
    """A 4 mm plate facing the camera, modelled 2 mm too near: the near face moves onto the depth,
    the far face (whose normal faces away from the camera) keeps its place instead of collapsing
    onto the near face."""
    plate = trimesh.creation.box(extents=(0.2, 0.2, 0.004))
    plate = plate.subdivide().subdivide()
    plate.apply_translation([0.0, 0.0, 0.6])  # near face at 0.598 (true 0.600)
    pose = np.eye(4)
    depth = np.full((INTRINSICS.height, INTRINSICS.width), 0.6, np.float32)
    instance = np.full(depth.shape, LABEL, np.int32)
    refined, _ = refine_to_depth(plate, evidence([(depth, instance, pose)]))
    before, after = np.asarray(plate.vertices), np.asarray(refined.vertices)
    near = np.isclose(before[:, 2], 0.598) & (np.abs(before[:, :2]).max(axis=1) < 0.05)
    far = np.isclose(before[:, 2], 0.602)
    assert near.any() and far.any()
    assert np.allclose(after[near, 2], 0.6, atol=1e-6)
    assert np.array_equal(after[far], before[far])


def test_other_labels_and_residuals_past_the_cap_move_nothing():
    swollen = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS + 0.003)
    swollen.apply_translation(CENTRE)
    front = camera_looking_at(CENTRE, np.array([0.0, 0.0, 0.0]))
    other, report = refine_to_depth(swollen, evidence([sphere_view(front, label=LABEL + 1)]))
    assert report.vertices_moved == 0 and np.array_equal(other.vertices, swollen.vertices)
    capped, report = refine_to_depth(swollen, evidence([sphere_view(front)], max_shift_m=0.002))
    assert report.vertices_moved == 0 and np.array_equal(capped.vertices, swollen.vertices)
    _, report = refine_to_depth(swollen, evidence([]))
    assert report.vertices_moved == 0
