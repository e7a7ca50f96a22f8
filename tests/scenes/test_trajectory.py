"""Camera paths: smooth, at the configured speed, inside the room, looking at objects that come and go."""
import math

import numpy as np
import pytest

from kernels.common.camera import mujoco_intrinsics
from scenes.generator import scene_extent
from scenes.layout import build_objects
from scenes.spec import load_spec
from scenes.trajectory import TrajectoryConfig, _point_free, make_trajectory


@pytest.fixture(scope="module")
def tabletop_extent():
    spec = load_spec("tabletop")
    return scene_extent(spec, build_objects(spec, seed=0))


def visible(poses, points, width=640, height=480, fovy=55.0):
    K = mujoco_intrinsics(width, height, fovy)
    result = []
    for T in poses:
        p = (points - T[:3, 3]) @ T[:3, :3]
        u = K.fx * p[:, 0] / p[:, 2] + K.cx
        v = K.fy * p[:, 1] / p[:, 2] + K.cy
        result.append((p[:, 2] > 0.1) & (u >= 0) & (u < width) & (v >= 0) & (v < height))
    return np.array(result)


def test_walk_is_smooth_at_speed_and_objects_enter_and_leave_view(tabletop_extent):
    fps, frames = 30.0, 600
    config = TrajectoryConfig(kind="walk", speed=0.3)
    poses = make_trajectory(tabletop_extent, frames, fps, config, np.random.default_rng(4))
    positions = poses[:, :3, 3]
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) * fps
    assert 0.5 * config.speed < speed.mean() < 1.5 * config.speed
    assert speed.max() < 4 * config.speed  # no jumps
    acceleration = np.linalg.norm(np.diff(positions, 2, axis=0), axis=1) * fps * fps
    assert np.percentile(acceleration, 95) < 3.0  # m/s^2: hand-held, not teleporting
    rotation_step = [math.degrees(math.acos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))
                     for a, b in zip(poses[:-1], poses[1:])]
    assert max(rotation_step) < 5.0
    seen = visible(poses, tabletop_extent.targets)
    assert seen.any(axis=1).mean() > 0.8  # mostly looking at objects
    comes_and_goes = [(col.any() and not col.all()) for col in seen.T]
    assert any(comes_and_goes)
    half = np.array(tabletop_extent.room_size) / 2
    assert np.all(np.abs(positions[:, :2]) < half)
    assert all(_point_free(tabletop_extent, p, 0.1) for p in positions[::10])


def test_orbit_circles_the_objects_and_looks_at_them(tabletop_extent):
    frames = 120
    poses = make_trajectory(tabletop_extent, frames, 30.0, TrajectoryConfig(kind="orbit"), np.random.default_rng(0))
    centre = tabletop_extent.focus.mean(axis=0)
    radius = np.linalg.norm(poses[:, :2, 3] - centre[:2], axis=1)
    assert radius.std() < 0.01
    to_centre = centre - poses[:, :3, 3]
    to_centre /= np.linalg.norm(to_centre, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip((to_centre * poses[:, :3, 2]).sum(1), -1, 1)))
    assert angle.max() < 6.0
    heading = np.unwrap(np.arctan2(poses[:, 1, 3] - centre[1], poses[:, 0, 3] - centre[0]))
    assert abs(heading[-1] - heading[0]) == pytest.approx(2 * math.pi * (frames - 1) / frames, rel=0.02)


def test_trajectories_are_deterministic_and_seeded(tabletop_extent):
    config = TrajectoryConfig()
    a = make_trajectory(tabletop_extent, 50, 30.0, config, np.random.default_rng(7))
    b = make_trajectory(tabletop_extent, 50, 30.0, config, np.random.default_rng(7))
    c = make_trajectory(tabletop_extent, 50, 30.0, config, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1
    with pytest.raises(ValueError, match="spiral"):
        make_trajectory(tabletop_extent, 5, 30.0, TrajectoryConfig(kind="spiral"), np.random.default_rng(0))
