"""Visibility culling (Warp) against its numpy twin and on the smoke scene."""
from __future__ import annotations

import numpy as np
import pytest

from kernels.reference.culling import seen_vertices as reference_seen
from kernels.warp.culling import OBJECT_TAU, VisibilityAccumulator, seen_vertices
from kernels.warp.runtime import device
from tests.kernels.warp_scene import backends, load_mesh, load_smoke

INTRINSICS = dict(fx=40.0, fy=41.0, cx=19.5, cy=14.5)


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("stride", [1, 2])
def test_matches_reference_on_random_data(backend, stride):
    rng = np.random.default_rng(stride)
    shape, frames = (30, 40), 5
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    depths = np.stack([1.0 + 0.3 * np.sin(u / 4.0 + f) * np.cos(v / 3.0) for f in range(frames)]).astype(np.float32)
    depths[rng.random(depths.shape) < 0.1] = 0.0
    poses = np.repeat(np.eye(4)[None], frames, axis=0)
    poses[:, :3, 3] = rng.normal(size=(frames, 3)) * 0.05
    vertices = rng.normal(size=(3000, 3)) * [0.5, 0.4, 0.4] + [0.0, 0.0, 1.0]
    ours = seen_vertices(vertices, depths, poses, INTRINSICS, OBJECT_TAU, stride, device(backend))
    expected = reference_seen(vertices, depths, poses, INTRINSICS, OBJECT_TAU, stride)
    np.testing.assert_array_equal(ours, expected)
    assert 0.05 < ours.mean() < 0.95
    # Streaming the frames one by one gives the same flags.
    accumulator = VisibilityAccumulator(vertices, INTRINSICS, OBJECT_TAU, device(backend))
    for depth, pose in list(zip(depths, poses))[::stride]:
        accumulator.add_frame(depth, pose)
    np.testing.assert_array_equal(accumulator.seen, expected)


def test_bad_input_names_the_frame():
    depths = np.ones((3, 8, 8), np.float32)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[2, 3, 3] = 2.0
    with pytest.raises(ValueError, match="frame 2"):
        seen_vertices(np.zeros((5, 3)), depths, poses, INTRINSICS)
    with pytest.raises(ValueError, match="poses ended"):
        seen_vertices(np.zeros((5, 3)), depths, poses[:2], INTRINSICS)
    with pytest.raises(ValueError, match="stride"):
        seen_vertices(np.zeros((5, 3)), depths, poses, INTRINSICS, stride=0)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return load_smoke(tmp_path_factory)


@pytest.mark.parametrize("backend", backends())
def test_underside_of_object_on_table_is_unseen(smoke, backend):
    frames, objects = smoke
    (mug,) = [o for o in objects if o.category == "mug"]
    vertices = np.asarray(load_mesh(mug.mesh).vertices)
    seen = seen_vertices(vertices, [f.depth for f in frames], [f.T_wc for f in frames], frames[0].intrinsics,
                         OBJECT_TAU, 1, device(backend))
    # The resting face (world z up), away from its rim, which the camera sees from the side. (A
    # bowl is no test case: its thin floor lies within tau of the visible inside, so its underside
    # counts as seen, as it does in ESLAM's culling.)
    low = vertices[:, 2] - vertices[:, 2].min() < 0.003
    radius = np.linalg.norm(vertices[:, :2] - np.median(vertices[low, :2], axis=0), axis=1)
    underside = low & (radius < 0.7 * radius[low].max())
    assert underside.sum() >= 3
    assert not seen[underside].any()
    # Meanwhile the upper half is seen from the walking camera above the table.
    top = vertices[:, 2] > np.median(vertices[:, 2])
    assert seen[top].mean() > 0.3
    # And with a huge tau everything in view counts as seen, underside included: the depth test matters.
    loose = seen_vertices(vertices, [f.depth for f in frames], [f.T_wc for f in frames], frames[0].intrinsics,
                          1.0, 1, device(backend))
    assert loose[underside].all()
