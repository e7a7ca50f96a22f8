"""Mirror symmetry (engine.symmetry): planes found from the visible faces of a box, rejected where
their mirror image contradicts free space, and the lattice completed only at unobserved nodes from
observed images."""
import numpy as np
import pytest
import trimesh

from engine.meshing import extract
from engine.symmetry import (MirrorEvidence, MirrorPlane, ObservedSpace, SymmetrySearch, find_mirror_planes,
                             mirror_maps, mirrored_occupancy)
from kernels.common.camera import Intrinsics

UP = np.array([0.0, 0.0, 1.0])
SEARCH = SymmetrySearch(up=UP, support_m=0.015, min_support=0.5, max_contradiction=0.05, max_planes=2,
                        angle_step_deg=5.0, min_points=50)


def never_free(points):
    return np.zeros(len(points), bool)


def visible_surface_points(boxes, towards, spacing=0.01):
    """Points about `spacing` apart on the faces of the union of `boxes` ((lower, upper) pairs) that
    face one of the directions `towards` and lie on the union's outside."""
    meshes = []
    for lower, upper in boxes:
        box = trimesh.creation.box(extents=np.subtract(upper, lower))
        box.apply_translation(np.add(lower, upper) / 2)
        meshes.append(box)
    union = trimesh.util.concatenate(meshes)
    count = int(union.area / spacing ** 2)
    points, faces = trimesh.sample.sample_surface_even(union, count, seed=0)
    normals = union.face_normals[faces]
    facing = np.any(normals @ np.asarray(towards, np.float64).T > 0.9, axis=1)
    outside = np.ones(len(points), bool)
    for lower, upper in boxes:  # a face buried in another box is not surface
        outside &= ~np.all((points > np.add(lower, 1e-6)) & (points < np.subtract(upper, 1e-6)), axis=1)
    return points[facing & outside]


def yawed(points, degrees, shift):
    angle = np.radians(degrees)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    return points @ rotation.T + shift, rotation


def test_a_boxs_two_planes_are_found_from_its_three_visible_faces():
    # 0.4 x 0.3 x 0.3 m, seen from above, the front (-y) and the right (+x) only, turned 30 degrees
    local = visible_surface_points([((-0.2, -0.15, 0.0), (0.2, 0.15, 0.3))], [UP, (0, -1, 0), (1, 0, 0)])
    shift = np.array([0.5, -0.2, 0.0])
    points, rotation = yawed(local, 30.0, shift)

    def seen_free(world):  # the cameras saw the space around the box empty (the far faces' place too)
        box = (world - shift) @ rotation
        return ~np.all(np.abs(box - (0.0, 0.0, 0.15)) < (0.21, 0.16, 0.16), axis=1)

    # Without free space the diagonal plane through the corner the views face wins: it maps the
    # front onto the right face, but the top's image then juts out over the right face.
    assert abs(find_mirror_planes(points, never_free, SEARCH)[0].normal @ rotation[:, 0]) < 0.9
    planes = find_mirror_planes(points, seen_free, SEARCH)
    assert len(planes) == 2
    for plane in planes:
        # each normal is one of the box's horizontal axes, and the plane passes through its centre
        assert max(abs(plane.normal @ rotation[:, 0]), abs(plane.normal @ rotation[:, 1])) > np.cos(np.radians(2.6))
        assert abs(plane.normal @ UP) < 1e-9
        # (the support tolerance is 1.5 cm: the faces' edges place the plane, to a few mm)
        assert abs(plane.normal @ shift - plane.offset_m) < 0.006
        assert plane.support >= SEARCH.min_support and plane.contradiction == 0.0
    assert abs(planes[0].normal @ planes[1].normal) < 0.1
    # the front maps to the back, which no view shows: the plane between front and back has less
    # support than the one between left and right, and comes second
    assert abs(planes[0].normal @ rotation[:, 0]) > abs(planes[1].normal @ rotation[:, 0])


def test_a_plane_that_puts_surface_where_cameras_saw_free_space_is_rejected():
    """A box with a block on its right front: left-right, the box alone matches its mirror image,
    but the block's image lands in space the cameras saw empty."""
    main, block = ((-0.2, -0.15, 0.0), (0.2, 0.15, 0.3)), ((0.2, -0.15, 0.0), (0.4, -0.05, 0.3))
    points = visible_surface_points([main, block], [UP, (0, -1, 0), (1, 0, 0)])

    def inside(points, margin):
        return np.any([np.all((points > np.add(lower, -margin)) & (points < np.add(upper, margin)), axis=1)
                       for lower, upper in (main, block)], axis=0)

    def seen_free(points):  # every camera saw the space around the object empty
        return ~inside(points, 0.01)

    unchecked = find_mirror_planes(points, never_free, SEARCH)
    assert unchecked and abs(unchecked[0].normal[0]) > 0.99, "without free space the left-right plane passes"
    checked = find_mirror_planes(points, seen_free, SEARCH)
    assert all(abs(plane.normal[0]) < 0.9 for plane in checked)
    for plane in checked:
        assert plane.contradiction <= SEARCH.max_contradiction


def test_contradiction_is_measured_above_the_rate_at_which_the_points_themselves_are_contradicted():
    """Noisy depth contradicts a share of any surface points, the object's own included: the box's
    two planes pass with every point, image or not, also seen through at random 20 % of the time."""
    local = visible_surface_points([((-0.2, -0.15, 0.0), (0.2, 0.15, 0.3))], [UP, (0, -1, 0), (1, 0, 0)])
    rng = np.random.default_rng(0)

    def noisy_free(points):  # the space around the box seen empty, and 20 % of anything at random
        around = ~np.all(np.abs(points - (0.0, 0.0, 0.15)) < (0.21, 0.16, 0.16), axis=1)
        return around | (rng.random(len(points)) < 0.2)

    planes = find_mirror_planes(local, noisy_free, SEARCH)
    assert planes, "the noise floor is subtracted"
    assert all(0.15 < plane.contradiction_floor < 0.25 and plane.contradiction > SEARCH.max_contradiction
               for plane in planes)
    assert len(planes) == 2 and all(max(abs(plane.normal[:2])) > np.cos(np.radians(2.6)) for plane in planes)


def test_too_few_points_or_no_planes_asked_give_none():
    points = visible_surface_points([((-0.2, -0.15, 0.0), (0.2, 0.15, 0.3))], [UP])
    assert find_mirror_planes(points[:10], never_free, SEARCH) == []
    import dataclasses
    assert find_mirror_planes(points, never_free, dataclasses.replace(SEARCH, max_planes=0)) == []
    assert len(find_mirror_planes(points, never_free, dataclasses.replace(SEARCH, max_planes=1))) == 1


def test_two_planes_generate_their_reflections_and_the_half_turn():
    planes = [MirrorPlane(np.array([1.0, 0.0, 0.0]), 0.1, 1.0, 0.0), MirrorPlane(np.array([0.0, 1.0, 0.0]), -0.2, 1.0, 0.0)]
    point = np.array([[0.3, 0.1, 0.5]])
    images = [mirror(point)[0] for mirror in mirror_maps(planes)]
    np.testing.assert_allclose(images, [[-0.1, 0.1, 0.5], [0.3, -0.5, 0.5], [-0.1, -0.5, 0.5]], atol=1e-12)
    assert len(mirror_maps(planes[:1])) == 1


class LeftHalfObserved:
    """Observed space stub: the keyframes observe x < 0 only."""

    def observed(self, points, warp_device):
        return np.asarray(points)[:, 0] < 0.0


def test_unobserved_nodes_take_their_observed_images_occupancy_and_nothing_else_changes():
    plane = MirrorPlane(np.array([1.0, 0.0, 0.0]), 0.0, 1.0, 0.0)
    evidence = MirrorEvidence([plane], LeftHalfObserved())
    nodes = np.array([[-0.1, 0.0, 0.0],   # observed: keeps its own
                      [0.1, 0.0, 0.0],    # hidden, image (-0.1) observed: takes 0.9
                      [0.2, 0.0, 0.0],    # hidden, image (-0.2) outside the region: keeps its own
                      [0.05, 0.0, 0.0]])  # hidden, its own occupancy is above the image's: keeps it
    own = np.array([0.9, 0.1, 0.2, 0.8])

    def query(points):  # the model: 0.9 at x = -0.1, 0.3 at x = -0.05
        return np.interp(points[:, 0], [-0.1, -0.05], [0.9, 0.3])

    def inside(points):
        return points[:, 0] > -0.15

    completed, raised = mirrored_occupancy(own, nodes, evidence, query, inside, "cpu")
    np.testing.assert_allclose(completed, [0.9, 0.9, 0.2, 0.8])
    assert raised == 1


def test_unobserved_images_are_not_copied():
    """The model's guess in space no keyframe observes stays where it is: a hidden node's hidden
    image does not lend it occupancy."""
    plane = MirrorPlane(np.array([1.0, 0.0, 0.0]), 0.0, 1.0, 0.0)

    class NothingObserved:
        def observed(self, points, warp_device):
            return np.zeros(len(points), bool)

    completed, raised = mirrored_occupancy(np.array([0.1, 0.9]), np.array([[0.1, 0, 0], [-0.1, 0, 0]]),
                                           MirrorEvidence([plane], NothingObserved()), lambda p: np.full(len(p), 0.9),
                                           lambda p: np.ones(len(p), bool), "cpu")
    np.testing.assert_allclose(completed, [0.1, 0.9])
    assert raised == 0


def test_observed_space_is_in_front_of_the_depth_or_just_behind_it():
    intrinsics = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)
    depth = np.full((48, 64), 1.0, np.float32)  # a wall 1 m in front of a camera at the origin, looking +z
    space = ObservedSpace([(depth, np.eye(4))], intrinsics, tau_m=0.02)
    points = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 1.015], [0.0, 0.0, 1.05], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert space.observed(points, "cpu").tolist() == [True, True, False, False, False]
    assert ObservedSpace([], intrinsics, 0.02).observed(points, "cpu").tolist() == [False] * 5


def test_extract_completes_the_hidden_half_of_a_sphere_from_its_mirror_image():
    from tests.engine.test_meshing import CENTRE, RADIUS, box_region, stub_group

    def half_sphere(points):  # the model learned the observed half (x < centre) and a sliver beyond
        return ((np.linalg.norm(points - CENTRE, axis=1) < RADIUS) & (points[:, 0] < CENTRE[0] + 0.004)).astype(np.float32)

    class ObservedBelowCentre:
        def observed(self, points, warp_device):
            return np.asarray(points)[:, 0] < CENTRE[0]

    plane = MirrorPlane(np.array([1.0, 0.0, 0.0]), float(CENTRE[0]), 1.0, 0.0)
    group = stub_group(half_sphere)
    plain = extract(group, 0, 0.002, region=box_region())
    mirrored = extract(group, 0, 0.002, region=box_region(), mirror=MirrorEvidence([plane], ObservedBelowCentre()))
    whole = extract(stub_group(lambda p: (np.linalg.norm(p - CENTRE, axis=1) < RADIUS).astype(np.float32)), 0,
                    0.002, region=box_region())
    sphere_area = whole.mesh.area  # marching cubes' on this lattice
    assert np.asarray(plain.mesh.vertices)[:, 0].max() < CENTRE[0] + 0.01
    assert plain.nodes_mirrored == 0 and plain.mirror_planes == []
    assert mirrored.mesh.area == pytest.approx(sphere_area, rel=0.01)
    assert mirrored.nodes_mirrored > 0 and mirrored.mirror_planes == [plane]
    assert np.asarray(mirrored.mesh.vertices)[:, 0].max() == pytest.approx(CENTRE[0] + RADIUS, abs=0.003)
