"""Camera conventions: OpenCV <-> MuJoCo poses, intrinsics, pose file and depth PNG units."""
import math

import numpy as np
import pytest

from kernels.common.camera import (CV_TO_MJ, DEPTH_PNG_SCALE, look_at, mujoco_camera_from_opencv, mujoco_intrinsics,
                                   opencv_from_mujoco_camera)
from scenes.generator import depth_to_png, format_pose_line
from scenes.trajectory import rotation_vector_to_matrix
from tests.scenes.conftest import load_sequence


def random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = rotation_vector_to_matrix(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3)
    return T


def test_opencv_mujoco_round_trip_and_axes():
    rng = np.random.default_rng(3)
    for _ in range(20):
        T = random_pose(rng)
        position, R_mj = mujoco_camera_from_opencv(T)
        np.testing.assert_allclose(opencv_from_mujoco_camera(position, R_mj), T, atol=1e-12)
        # MuJoCo looks along its -z with y up; OpenCV along +z with y down
        np.testing.assert_allclose(-R_mj[:, 2], T[:3, 2], atol=1e-12)
        np.testing.assert_allclose(R_mj[:, 1], -T[:3, 1], atol=1e-12)
        np.testing.assert_allclose(R_mj[:, 0], T[:3, 0], atol=1e-12)
    assert np.allclose(CV_TO_MJ @ CV_TO_MJ, np.eye(3))


def test_mujoco_renders_a_known_point_where_the_intrinsics_project_it(tmp_path):
    """A small sphere at a known world point appears at (fx x/z + cx, fy y/z + cy) with depth z."""
    import mujoco

    from scenes.render import SceneRenderer

    width, height, fovy = 160, 120, 50.0
    point = np.array([0.31, -0.12, 0.93])
    xml = f"""<mujoco><visual><headlight active="0"/><global offwidth="{width}" offheight="{height}"/>
      <map znear="0.01" zfar="50"/></visual><statistic extent="1" center="0 0 0"/>
      <worldbody><light pos="0 0 3" dir="0 0 -1"/>
      <geom name="dot" type="sphere" size="0.04" pos="{point[0]} {point[1]} {point[2]}"/>
      <camera name="render" fovy="{fovy}"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    renderer = SceneRenderer(model, width, height)
    try:
        T_wc = look_at(np.array([1.0, -0.5, 1.3]), point + np.array([0.05, 0.03, -0.02]))
        _, depth, geom_ids = renderer.render(T_wc)
    finally:
        renderer.close()
    K = mujoco_intrinsics(width, height, fovy)
    p = np.linalg.inv(T_wc) @ np.append(point, 1.0)
    u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
    vs, us = np.nonzero(geom_ids == 0)
    assert len(us) > 30
    assert abs(us.mean() - u) < 0.2 and abs(vs.mean() - v) < 0.2  # a half-pixel error would fail
    assert abs(depth[geom_ids == 0].min() - (p[2] - 0.04)) < 0.003
    assert K.fx == pytest.approx((height / 2) / math.tan(math.radians(fovy) / 2))
    assert (K.cx, K.cy) == (width / 2 - 0.5, height / 2 - 0.5)


def test_pose_file_lines_parse_back_to_the_poses():
    rng = np.random.default_rng(0)
    for _ in range(10):
        T = random_pose(rng)
        line = format_pose_line(T)
        assert "  " not in line and len(line.split(" ")) == 16
        np.testing.assert_allclose(np.array([float(x) for x in line.split(" ")]).reshape(4, 4), T, rtol=0, atol=1e-11)


def test_written_pose_file_matches_scene_and_is_rigid(smoke_scene):
    seq = load_sequence(smoke_scene.sequence_dirs[0])
    assert seq["poses"].shape == (seq["manifest"]["num_frames"], 4, 4)
    for T in seq["poses"]:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_depth_png_is_millimetres():
    depth = np.array([[0.0, 0.0004, 0.0006, 1.2344], [1.2346, 10.0, 65.535, 80.0]], dtype=np.float32)
    mm = depth_to_png(depth)
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, [[0, 0, 1, 1234], [1235, 10000, 65535, 65535]])
    assert DEPTH_PNG_SCALE == 1000.0
    back = mm.astype(np.float64) / DEPTH_PNG_SCALE
    ok = depth < 65.5
    assert np.all(np.abs(back[ok] - depth[ok]) <= 0.0005 + 1e-6)


@pytest.mark.parametrize("from_below", [False, True])
def test_one_sided_triangles_render_from_both_sides(from_below):
    """Back-face culling is off: an open mesh seen from its back still gives depth and ids."""
    import mujoco

    from scenes.render import SceneRenderer

    xml = """<mujoco><visual><headlight active="0"/><global offwidth="64" offheight="48"/></visual>
      <statistic extent="2" center="0 0 0"/>
      <asset><mesh name="sheet" inertia="shell" vertex="-0.5 -0.5 0  0.5 -0.5 0  0.5 0.5 0  -0.5 0.5 0" face="0 1 2  0 2 3"/></asset>
      <worldbody><light directional="true" dir="0 0 -1" pos="0 0 3"/>
      <geom type="mesh" mesh="sheet" contype="0" conaffinity="0"/><camera name="render" fovy="45"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    renderer = SceneRenderer(model, 64, 48)
    try:
        z = -1.0 if from_below else 1.0
        _, depth, geom_ids = renderer.render(look_at(np.array([0.01, 0.02, z]), np.zeros(3)))
    finally:
        renderer.close()
    assert geom_ids[24, 32] == 0
    assert depth[24, 32] == pytest.approx(1.0, abs=0.005)
