"""Reprojection check (Warp) against its numpy twin and on the smoke scene."""
from __future__ import annotations

import numpy as np
import pytest

from kernels.reference.reprojection import reprojection_check as reference_check
from kernels.reference.reprojection import reprojection_check_labels as reference_check_labels
from kernels.reference.reprojection import seen_through_counts as reference_seen_through
from kernels.warp.reprojection import reprojection_check, reprojection_check_labels, seen_through_counts
from kernels.warp.runtime import device
from tests.kernels.warp_scene import backends, load_mesh, load_smoke

INTRINSICS = dict(fx=50.0, fy=52.0, cx=23.5, cy=17.5)


def random_case(rng, shape=(36, 48), count=4000):
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    depth = (1.2 + 0.3 * np.sin(u / 5.0) * np.cos(v / 4.0) + 0.01 * rng.random(shape)).astype(np.float32)
    depth[rng.random(shape) < 0.1] = 0.0
    instance = rng.integers(0, 4, shape).astype(np.int32)
    # Points around the view frustum, some behind the camera and outside the image.
    points = rng.normal(size=(count, 3)) * [0.6, 0.5, 0.7] + [0.0, 0.0, 1.0]
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3) * 0.01
    return depth, instance, points, pose


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("window", [0, 1, 2])
def test_matches_reference_on_random_data(backend, window):
    rng = np.random.default_rng(window)
    depth, instance, points, pose = random_case(rng)
    mask = instance == 2
    ours = reprojection_check(points, mask, depth, pose, INTRINSICS, 0.02, window, device(backend))
    expected = reference_check(points, mask, depth, pose, INTRINSICS, 0.02, window)
    assert ours == expected
    assert 0.05 < ours.in_mask < 0.95 and 0.05 < ours.not_in_front < 0.95  # both outcomes occur
    labels = rng.integers(1, 4, len(points))
    ours = reprojection_check_labels(points, labels, instance, depth, pose, INTRINSICS, 0.03, window,
                                     device(backend))
    assert ours == reference_check_labels(points, labels, instance, depth, pose, INTRINSICS, 0.03, window)
    assert sorted(ours) == [1, 2, 3]


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("window", [0, 1])
def test_seen_through_counts_match_reference(backend, window):
    rng = np.random.default_rng(10 + window)
    views, points = [], None
    for _ in range(3):
        depth, _, case_points, pose = random_case(rng)
        views.append((depth, pose))
        points = case_points if points is None else points
    ours = seen_through_counts(points, views, INTRINSICS, 0.05, window, device(backend))
    expected = reference_seen_through(points, views, INTRINSICS, 0.05, window)
    np.testing.assert_array_equal(ours, expected)
    assert set(np.unique(ours)) == {0, 1, 2, 3}  # every count occurs
    # one view's count is the complement of that view's 'not in front' flag, per point
    single = seen_through_counts(points, views[:1], INTRINSICS, 0.05, window, device(backend))
    check = reprojection_check(points, np.ones_like(views[0][0], bool), views[0][0], views[0][1], INTRINSICS,
                               0.05, window, device(backend))
    assert single.sum() == round((1.0 - check.not_in_front) * len(points))


def test_seen_through_counts_bad_view_is_named():
    depth = np.ones((8, 8), np.float32)
    with pytest.raises(ValueError, match="view 1"):
        seen_through_counts(np.zeros((4, 3)), [(depth, np.eye(4)), (depth, np.eye(3))], INTRINSICS)
    assert seen_through_counts(np.zeros((0, 3)), [(depth, np.eye(4))], INTRINSICS).shape == (0,)


def test_empty_and_bad_input():
    depth = np.ones((8, 8), np.float32)
    result = reprojection_check(np.zeros((0, 3)), depth > 0, depth, np.eye(4), INTRINSICS, device=device("cpu"))
    assert result.points == 0 and np.isnan(result.in_mask)
    with pytest.raises(ValueError, match="points"):
        reprojection_check(np.zeros((4, 2)), depth > 0, depth, np.eye(4), INTRINSICS)
    with pytest.raises(ValueError, match="mask"):
        reprojection_check(np.zeros((4, 3)), np.ones((8, 7), bool), depth, np.eye(4), INTRINSICS)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return load_smoke(tmp_path_factory)


def best_view(frames, instance_id):
    """The frame where the object has the most mask pixels and does not touch the image border."""
    def score(frame):
        mask = frame.instance == instance_id
        border = mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
        return -1 if border else int(mask.sum())
    return max(frames, key=score)


@pytest.mark.parametrize("backend", backends())
def test_gt_pose_passes_and_perturbed_pose_fails(smoke, backend):
    frames, objects = smoke
    for obj in [o for o in objects if o.category != "table"]:
        frame = best_view(frames, obj.instance_id)
        mesh = load_mesh(obj.mesh)
        points = mesh.sample(5000, seed=0)
        mask = frame.instance == obj.instance_id
        check = lambda pose: reprojection_check(points, mask, frame.depth, pose, frame.intrinsics,
                                                device=device(backend))
        good = check(frame.T_wc)
        assert good.in_mask >= 0.99 and good.not_in_front >= 0.99, (obj.category, good)
        camera = frame.T_wc[:3, :3]
        for shift in (camera[:, 0], camera[:, 1], -camera[:, 2]):  # right, down, towards the camera
            moved = frame.T_wc.copy()
            moved[:3, 3] -= 0.05 * shift  # moving the camera by -d moves the object by +d in view
            bad = check(moved)
            assert min(bad.in_mask, bad.not_in_front) < 0.9, (obj.category, shift, bad)
