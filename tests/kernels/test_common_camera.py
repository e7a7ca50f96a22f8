"""kernels.common.camera: the pinhole convention, projection round trips, rays, pose checks, resampling."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kernels.common.atomic_io import atomic_path, write_json
from kernels.common.camera import (Intrinsics, backproject, backproject_with_pixels, check_rigid, look_at,
                                   mujoco_intrinsics, pixel_rays, project, project_to_pixels, resample_to_intrinsics)
from kernels.common.inputs import as_intrinsics, as_pose

K = Intrinsics(fx=554.26, fy=540.5, cx=319.5, cy=239.5, width=640, height=480)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.uniform(-2, 2, size=3)
    return T


def test_matrix_and_validation():
    assert np.array_equal(K.matrix, [[554.26, 0, 319.5], [0, 540.5, 239.5], [0, 0, 1]])
    assert K.shape == (480, 640)
    assert Intrinsics.from_matrix(np.pad(K.matrix, ((0, 1), (0, 1))), 640, 480) == K
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=4, height=4)
    with pytest.raises(ValueError, match="width"):
        Intrinsics(fx=1, fy=1, cx=0, cy=0, width=4.5, height=4)
    with pytest.raises(ValueError, match="cy"):
        Intrinsics(fx=1, fy=1, cx=0, cy=float("nan"), width=4, height=4)


def test_project_matches_pinhole_formula_on_known_points():
    # Camera at (1, 2, 3), looking along world -y, OpenCV axes: x_c = x_w, y_c = z_w, z_c = -y_w.
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float)
    T_wc[:3, 3] = [1, 2, 3]
    camera_points = np.array([[0.0, 0.0, 2.0], [0.5, -0.25, 1.0], [-1.0, 0.7, 4.0]])
    world_points = camera_points @ T_wc[:3, :3].T + T_wc[:3, 3]
    uv, z = project(world_points, K, T_wc)
    expected_u = 554.26 * camera_points[:, 0] / camera_points[:, 2] + 319.5
    expected_v = 540.5 * camera_points[:, 1] / camera_points[:, 2] + 239.5
    assert np.abs(uv[:, 0] - expected_u).max() < 0.1 and np.abs(uv[:, 1] - expected_v).max() < 0.1
    assert np.abs(uv - np.stack([expected_u, expected_v], 1)).max() < 1e-9
    assert np.allclose(z, camera_points[:, 2])
    # The optical axis hits the principal point; a point behind the camera gets NaN pixels.
    uv_behind, z_behind = project(np.array([[1.0, 3.0, 3.0]]), K, T_wc)
    assert z_behind[0] == pytest.approx(-1.0) and np.isnan(uv_behind).all()


def test_backproject_then_project_is_identity():
    rng = np.random.default_rng(3)
    small = Intrinsics(fx=40.0, fy=42.0, cx=15.3, cy=11.7, width=32, height=24)
    depth = rng.uniform(0.3, 5.0, size=small.shape).astype(np.float32)
    depth[rng.random(small.shape) < 0.2] = 0.0
    T_wc = random_pose(rng)
    points = backproject(depth, small, T_wc)
    v, u = np.nonzero(depth > 0)
    uv, z = project(points, small, T_wc)
    assert points.shape == (len(u), 3)
    assert np.abs(uv - np.stack([u, v], 1)).max() < 1e-9
    assert np.abs(z - depth[v, u]).max() < 1e-6
    # Camera-frame back-projection puts pixel (u, v) on ((u-cx)/fx, (v-cy)/fy, 1) * depth.
    camera_points = backproject(depth, small)
    assert np.allclose(camera_points[:, 0], (u - 15.3) / 40.0 * depth[v, u])
    assert np.allclose(camera_points[:, 2], depth[v, u])


def test_backproject_mask_keeps_row_major_pixel_order():
    small = Intrinsics(fx=10.0, fy=10.0, cx=1.5, cy=1.0, width=4, height=3)
    depth = np.arange(1, 13, dtype=np.float32).reshape(3, 4)
    depth[0, 1] = 0.0
    depth[2, 3] = np.nan
    mask = np.ones((3, 4), bool)
    mask[1, 2] = False
    valid = (depth > 0) & mask
    points = backproject(depth, small, mask=mask)
    assert np.array_equal(points[:, 2], depth[valid])
    with pytest.raises(ValueError, match="mask"):
        backproject(depth, small, mask=np.ones((2, 2), bool))


def test_pixel_rays_parameter_is_planar_depth():
    rng = np.random.default_rng(5)
    small = Intrinsics(fx=30.0, fy=33.0, cx=9.5, cy=7.5, width=20, height=16)
    depth = rng.uniform(0.5, 3.0, size=small.shape)
    T_wc = random_pose(rng)
    v, u = np.nonzero(depth > 0)
    origins, directions = pixel_rays(small, T_wc, u, v)
    assert np.allclose(origins, T_wc[:3, 3])
    surface = origins + depth[v, u][:, None] * directions
    assert np.abs(surface - backproject(depth, small, T_wc)).max() < 1e-12
    # In the camera frame each direction has z = 1, so t really is z-depth, not range.
    camera_directions = directions @ T_wc[:3, :3]
    assert np.allclose(camera_directions[:, 2], 1.0)
    assert np.linalg.norm(directions, axis=1).min() > 1.0 - 1e-12


def test_scaled_keeps_pixel_centres_consistent():
    rng = np.random.default_rng(7)
    camera_points = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 4, 50)])
    half = K.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.cx == pytest.approx(159.5) and half.cy == pytest.approx(119.5)
    uv_full, _ = project(camera_points, K, np.eye(4))
    uv_half, _ = project(camera_points, half, np.eye(4))
    # Pixel edges scale: a full-resolution coordinate u lands at (u + 0.5) / 2 - 0.5.
    assert np.abs(uv_half - ((uv_full + 0.5) * 0.5 - 0.5)).max() < 1e-9


def test_check_rigid_accepts_rotations_and_rejects_everything_else():
    rng = np.random.default_rng(11)
    T = random_pose(rng)
    assert np.array_equal(check_rigid(T.astype(np.float32), "pose"), T.astype(np.float32).astype(np.float64))
    cases = {
        "non-finite": lambda A: A.__setitem__((0, 3), np.nan),
        "orthonormal": lambda A: A.__setitem__((slice(0, 3), slice(0, 3)), A[:3, :3] * 1.01),
        "determinant": lambda A: A.__setitem__((slice(0, 3), 0), -A[:3, 0]),
        "last row": lambda A: A.__setitem__((3, 0), 0.5),
    }
    for reason, corrupt in cases.items():
        A = T.copy()
        corrupt(A)
        with pytest.raises(ValueError, match=reason) as error:
            check_rigid(A, "frame 4 of traj")
        assert "frame 4 of traj" in str(error.value)
    with pytest.raises(ValueError, match="4x4"):
        check_rigid(np.eye(3), "pose")


def test_resample_to_intrinsics_follows_the_pixel_map():
    source = Intrinsics(fx=100.0, fy=90.0, cx=31.5, cy=20.0, width=64, height=48)
    target = Intrinsics(fx=50.0, fy=50.0, cx=15.5, cy=12.0, width=32, height=24)
    columns, rows = np.meshgrid(np.arange(64.0), np.arange(48.0))
    ramp = np.stack([columns, rows, columns + rows], axis=-1)  # bilinear reproduces linear images exactly
    out = resample_to_intrinsics(ramp, source, target)
    u, v = np.meshgrid(np.arange(32.0), np.arange(24.0))
    expected_u = np.clip(31.5 + 2.0 * (u - 15.5), 0, 63)
    expected_v = np.clip(20.0 + 1.8 * (v - 12.0), 0, 47)
    assert out.shape == (24, 32, 3) and out.dtype == np.float32
    assert np.abs(out[..., 0] - expected_u).max() < 1e-4
    assert np.abs(out[..., 1] - expected_v).max() < 1e-4
    labels = (columns.astype(np.int32) // 8) * 10 + rows.astype(np.int32) // 8
    nearest = resample_to_intrinsics(labels, source, target, nearest=True)
    assert nearest.dtype == np.int32
    assert np.array_equal(nearest, (np.floor(expected_u + 0.5).astype(int) // 8) * 10
                          + np.floor(expected_v + 0.5).astype(int) // 8)


def test_intrinsics_without_image_size_are_for_kernel_inputs_only():
    bare = as_intrinsics({"fx": 50.0, "fy": 52.0, "cx": 23.5, "cy": 17.5, "width": 999})
    assert bare == Intrinsics(50.0, 52.0, 23.5, 17.5) and bare.width is None
    assert as_intrinsics(K) is K  # an Intrinsics keeps its size
    assert as_intrinsics(K.matrix) == Intrinsics(K.fx, K.fy, K.cx, K.cy)
    with pytest.raises(ValueError, match="image size"):
        bare.shape
    with pytest.raises(ValueError, match="both width and height"):
        Intrinsics(fx=1, fy=1, cx=0, cy=0, width=4)
    with pytest.raises(ValueError, match="intrinsics"):
        as_intrinsics({"fx": 1.0, "fy": 1.0, "cx": 0.0})


def test_backproject_with_pixels_returns_row_major_indices_and_takes_the_image_size_of_the_depth():
    small = Intrinsics(fx=10.0, fy=11.0, cx=1.5, cy=1.0)
    depth = np.array([[0.0, 2.0, 0.0, 1.0], [3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 4.0, 0.0]], np.float32)
    points, flat = backproject_with_pixels(depth, small)
    assert flat.tolist() == [1, 3, 4, 10]
    v, u = np.divmod(flat, 4)
    assert np.array_equal(points[:, 2], depth.reshape(-1)[flat])
    assert np.allclose(points[:, 0], (u - 1.5) / 10.0 * points[:, 2])
    assert np.allclose(points[:, 1], (v - 1.0) / 11.0 * points[:, 2])


def test_project_to_pixels_rounds_to_the_nearest_centre_and_drops_points_at_the_camera_plane():
    small = Intrinsics(fx=10.0, fy=10.0, cx=1.5, cy=1.0, width=4, height=3)
    camera = np.array([[0.149, -0.051, 1.0],    # u = 2.99 -> 3, v = 0.49 -> 0
                       [-0.151, 0.149, 1.0],    # u = -0.01 -> 0, v = 2.49 -> 2
                       [-0.2, 0.0, 1.0],        # u = -0.5 -> 0 (half-pixel edge belongs to pixel 0)
                       [0.201, 0.0, 1.0],       # u = 3.51 -> 4: outside
                       [0.0, 0.0, 1e-7],        # on the camera plane
                       [0.0, 0.0, -1.0]])       # behind
    z, u, v, inside = project_to_pixels(camera, small, np.eye(4), small.shape)
    assert inside.tolist() == [True, True, True, False, False, False]
    assert u.tolist() == [3, 0, 0, 0, 0, 0] and v.tolist() == [0, 2, 1, 0, 0, 0]
    assert np.array_equal(z, camera[:, 2])


def test_look_at_has_no_roll_and_a_fixed_answer_looking_straight_down():
    T = look_at([1.0, -2.0, 1.5], [0.0, 0.0, 0.5])
    check_rigid(T, "look_at")
    assert abs(T[2, 0]) < 1e-12  # image x stays horizontal
    forward = np.array([-1.0, 2.0, -1.0]) / np.sqrt(6.0)
    assert np.allclose(T[:3, 2], forward) and np.allclose(T[:3, 3], [1.0, -2.0, 1.5])
    down = look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    assert np.allclose(down[:3, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]])
    with pytest.raises(ValueError, match="coincide"):
        look_at([1.0, 1.0, 1.0], [1.0, 1.0, 1.0])


def test_kernel_pose_checks_are_the_rigid_pose_rule():
    A = random_pose(np.random.default_rng(2))
    assert np.array_equal(as_pose(A), check_rigid(A, "T_wc"))
    A[3, 2] = 1e-9  # the last row must be exact
    with pytest.raises(ValueError, match="T_wc of frame 3"):
        as_pose(A, "T_wc of frame 3")


def test_mujoco_intrinsics_of_the_generated_camera():
    K55 = mujoco_intrinsics(640, 480, 55.0)
    assert K55.shape == (480, 640) and (K55.cx, K55.cy) == (319.5, 239.5)
    assert K55.fx == K55.fy == pytest.approx(461.0357, abs=1e-4)


def test_atomic_json_sorts_keys_unless_told_and_leaves_no_temporary_files(tmp_path):
    write_json(tmp_path / "sorted.json", {"b": 1, "a": 2})
    write_json(tmp_path / "kept.json", {"b": 1, "a": 2}, sort_keys=False)
    assert (tmp_path / "sorted.json").read_text() == '{\n  "a": 2,\n  "b": 1\n}\n'
    assert (tmp_path / "kept.json").read_text() == '{\n  "b": 1,\n  "a": 2\n}\n'
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "never.bin") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json", "sorted.json"]


def test_the_common_package_imports_nothing_heavy():
    code = ("import sys, kernels.common.camera, kernels.common.inputs, kernels.common.instances, "
            "kernels.common.atomic_io, kernels.common.errors; "
            "print(sorted(m for m in ('taichi', 'warp', 'open3d', 'mujoco', 'trimesh', 'engine', 'scenes') "
            "if m in sys.modules))")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
