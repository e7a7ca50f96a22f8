"""Seen-part culling on a scene whose hidden parts are known: a cube standing on a plane."""
import numpy as np
import pytest
import trimesh

from engine.evaluation.metrics import mesh_metrics
from engine.evaluation.visibility import NEVER, SeenOracle
from kernels.common.camera import Intrinsics, look_at
from kernels.reference.culling import seen_vertices as reference_seen_vertices
from test_evaluation_synthetic import SceneObject, render

CAMERA = Intrinsics(fx=200.0, fy=200.0, cx=79.5, cy=59.5, width=160, height=120)
HALF = 0.05  # cube [-5, 5] cm x [-5, 5] cm x [0, 10] cm


def cube_on_plane():
    plane = trimesh.creation.box(extents=(2.0, 2.0, 0.02))
    plane.apply_translation((0, 0, -0.01))
    cube = trimesh.creation.box(extents=(2 * HALF, 2 * HALF, 2 * HALF))
    cube.apply_translation((0, 0, HALF))
    return [SceneObject(0, plane, (0.5, 0.5, 0.5), "plane", "plane"), SceneObject(1, cube, (1, 0, 0), "cube", "box")]


def frames_from(eyes):
    objects = cube_on_plane()
    return [render(objects, CAMERA, look_at(eye, (0.0, 0.0, HALF)), index=i) for i, eye in enumerate(eyes)]


ABOVE = [(0.0, 0.0, 0.8)]  # sees the top face only (the sides face away from the optical centre)
AROUND = [(0.5 * np.cos(a), 0.5 * np.sin(a), 0.4) for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]


def grid_on_face(axis: int, value: float, inset: float, n: int = 15) -> np.ndarray:
    """n x n points on the cube face {x_axis = value}, kept `inset` away from the face's edges.

    Points on a hidden face within tau of a visible one count as seen (that is what tau is for),
    so tests of hidden faces keep an inset larger than tau.
    """
    s = np.linspace(-HALF + inset, HALF - inset, n)
    a, b = np.meshgrid(s, s)
    points = np.zeros((a.size, 3))
    others = [i for i in range(3) if i != axis]
    points[:, others[0]], points[:, others[1]] = a.ravel(), b.ravel()
    points[:, 2] += HALF if axis != 2 else 0.0
    points[:, axis] = value
    return points


def test_top_is_seen_bottom_never_sides_only_from_around():
    oracle_above = SeenOracle(frames_from(ABOVE))
    oracle_around = SeenOracle(frames_from(AROUND))
    top = grid_on_face(2, 2 * HALF, 0.002)
    bottom = grid_on_face(2, 0.0, 0.025)  # farther than tau from every visible surface
    side = grid_on_face(0, HALF, 0.002)
    side_far_from_top = side[side[:, 2] < 2 * HALF - 0.025]
    assert oracle_above.seen(top, 0.02).all()
    assert not oracle_above.seen(side_far_from_top, 0.02).any()
    assert oracle_above.seen(side, 0.02).any()  # the tau band under the top edge
    assert oracle_around.seen(side, 0.02).all()
    for oracle in (oracle_above, oracle_around):
        assert not oracle.seen(bottom, 0.02).any()


def test_tolerance_tau_decides_points_just_behind_the_surface():
    oracle = SeenOracle(frames_from(ABOVE))
    below_top = np.array([[0.0, 0.0, 2 * HALF - 0.015]])  # 1.5 cm under the top face, inside the cube
    assert oracle.seen(below_top, 0.02)[0]
    assert not oracle.seen(below_top, 0.01)[0]


def test_invalid_depth_outside_image_and_behind_camera_are_unseen():
    frames = frames_from(ABOVE)
    top_centre = np.array([[0.0, 0.0, 2 * HALF]])
    behind_camera = np.array([[0.0, 0.0, 1.5]])
    outside_image = np.array([[1.5, 0.0, 0.0]])
    assert SeenOracle(frames).seen(top_centre, 0.02)[0]
    assert not SeenOracle(frames).seen(np.concatenate([behind_camera, outside_image]), 10.0).any()
    frames[0].depth[:] = 0.0
    assert not SeenOracle(frames).seen(top_centre, 0.02)[0]


def test_frame_stride_skips_frames():
    frames = frames_from([ABOVE[0], (0.6, 0.0, HALF)])  # frame 1 looks at the +x side
    side = grid_on_face(0, HALF, 0.002)
    side = side[side[:, 2] < 2 * HALF - 0.025]
    assert SeenOracle(frames, frame_stride=1).seen(side, 0.02).all()
    oracle = SeenOracle(frames, frame_stride=2)
    assert not oracle.seen(side, 0.02).any() and oracle.frames_used == 1


def test_streaming_many_sets_matches_the_reference_twin():
    frames = frames_from(AROUND)
    rng = np.random.default_rng(0)
    sets = [rng.uniform(-0.1, 0.15, size=(n, 3)) for n in (300, 0, 200)]
    masks = SeenOracle(frames, frame_stride=2).seen_many(sets, 0.02)
    depths = np.stack([f.depth for f in frames])
    poses = np.stack([f.T_wc for f in frames])
    for points, mask in zip(sets, masks):
        assert mask.shape == (len(points),)
        if len(points):
            np.testing.assert_array_equal(mask, reference_seen_vertices(points, depths, poses, CAMERA, 0.02, stride=2))
    assert 0 < masks[0].sum() < len(sets[0])  # the check is not vacuous


def test_seen_part_metrics_exclude_the_hidden_bottom():
    oracle = SeenOracle(frames_from(AROUND))
    cube = cube_on_plane()[1].mesh
    open_box = cube.submesh([np.flatnonzero(cube.face_normals[:, 2] > -0.5)], append=True)  # no bottom
    result = mesh_metrics(open_box, cube, seen=lambda points: oracle.seen(points, 0.02))
    surface = result["surface"]
    # whole: the bottom is 1/6 of the area and its inner 8 x 8 cm (64 %) is > 1 cm from the sides
    assert surface["whole"]["cr_1cm_pct"] == pytest.approx(100.0 - 100.0 / 6 * 0.64, abs=1.0)
    # seen: only the tau band of the bottom remains, and its outer centimetre is within 1 cm of the sides
    assert surface["seen"]["cr_1cm_pct"] > 95.0
    assert surface["seen"]["cr_1cm_pct"] > surface["whole"]["cr_1cm_pct"] + 5.0
    assert surface["seen"]["comp_cm"] < 0.5 * surface["whole"]["comp_cm"]
    assert surface["seen"]["n_gt_points"] < surface["whole"]["n_gt_points"]


def test_first_seen_frame_and_max_frames():
    frames = frames_from([ABOVE[0], (0.6, 0.0, HALF), ABOVE[0]])  # frame 1 looks at the +x side
    top = grid_on_face(2, 2 * HALF, 0.002)
    side = grid_on_face(0, HALF, 0.002)
    side = side[side[:, 2] < 2 * HALF - 0.025]
    bottom = grid_on_face(2, 0.0, 0.025)
    oracle = SeenOracle(frames)
    first_top, first_side, first_bottom = oracle.first_seen_groups([([top, side, bottom], 0.02)])[0]
    assert (first_top == 0).all() and (first_side == 1).all() and (first_bottom == NEVER).all()
    seen = oracle.seen_groups([([top, side, bottom], 0.02)])[0]
    for first, mask in zip((first_top, first_side, first_bottom), seen):
        np.testing.assert_array_equal(first != NEVER, mask)
    limited = SeenOracle(frames, max_frames=1)
    assert not limited.seen(side, 0.02).any() and limited.frames_used == 1
    assert (SeenOracle(frames, frame_stride=2).first_seen_groups([([top, side], 0.02)])[0][1] == NEVER).all()
    with pytest.raises(ValueError, match="max_frames"):
        SeenOracle(frames, max_frames=0)
