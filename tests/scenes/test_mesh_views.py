"""MuJoCo views of one textured mesh (scenes.mesh_views): depth, mask, texture colours, intrinsics."""
import numpy as np
import pytest
import trimesh

from engine.library.views import RaycastRenderer
from kernels.common.camera import Intrinsics, backproject, look_at, mujoco_intrinsics
from scenes.mesh_views import MeshViewRenderer

# fx != fy and an off-centre principal point: the frustum must follow the intrinsics, not MuJoCo's fovy
SKEWED = Intrinsics(250.0, 270.0, 140.2, 130.7, 300, 220)


def _distance_to_mesh(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_depth_backprojects_onto_the_mesh_and_the_mask_matches_a_ray_cast():
    from scenes.assets import make_asset

    mug = make_asset("mug", np.random.default_rng(0))  # hollow cup + handle: self-occlusion matters
    truth = RaycastRenderer()
    truth.add(mug.mesh, 1)
    with MeshViewRenderer(mug.mesh.vertices, mug.mesh.faces, mug.uv, mug.texture, name="mug") as renderer:
        for eye in ([0.25, -0.2, 0.2], [-0.1, 0.3, -0.05], [0.02, 0.01, 0.35]):
            T_wc = look_at(eye, [0.0, 0.0, 0.05])
            view = renderer.render(T_wc, SKEWED)
            assert view.rgb.dtype == np.uint8 and view.rgb.shape == (220, 300, 3) and view.mask.dtype == bool
            assert view.mask.sum() > 2000 and np.all(view.depth[~view.mask] == 0) and np.all(view.rgb[~view.mask] == 0)
            distance = _distance_to_mesh(mug.mesh, backproject(view.depth, SKEWED, T_wc, view.mask))
            # measured: median 3e-8 m, max 3e-5 m (float32 depth buffer)
            assert np.median(distance) < 1e-3 and np.percentile(distance, 99) < 1e-3, np.percentile(distance, [50, 99])
            expected = truth.render(T_wc, SKEWED).instance == 1
            # silhouettes agree but for rasterisation vs ray-cast ties on edge pixels (measured 0-3 pixels)
            assert np.count_nonzero(view.mask != expected) <= 0.01 * expected.sum()


def test_colours_come_from_the_texture_not_mirrored():
    # a square facing +z, left half of the texture red, right half blue (OBJ uv: u along +x)
    square = trimesh.Trimesh([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]], [[0, 1, 2], [0, 2, 3]],
                             process=False)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:, :32] = (255, 0, 0)
    texture[:, 32:] = (0, 0, 255)
    K = Intrinsics(320.0, 320.0, 159.5, 119.5, 320, 240)
    with MeshViewRenderer(square.vertices, square.faces, uv, texture) as renderer:
        view = renderer.render(look_at([0, 0, 0.5], [0, 0, 0], up=(0, 1, 0)), K)
    columns = np.nonzero(view.mask[120])[0]
    assert len(columns) > 100
    row = view.rgb[120].astype(int)
    # texels are filtered (bilinear, wrapping at the borders): look inside each half, away from edges
    n = len(columns)
    left, right = row[columns[n // 10: 4 * n // 10]], row[columns[6 * n // 10: 9 * n // 10]]
    # seen from +z with +y up, world +x (u = 1, blue) is on the image's right; lit, so not 255
    assert np.all(left[:, 0] > 60) and np.all(left[:, 2] <= 5) and np.all(left[:, 1] <= 5)
    assert np.all(right[:, 2] > 60) and np.all(right[:, 0] <= 5) and np.all(right[:, 1] <= 5)


def test_flat_colour_without_texture_and_default_intrinsics_unchanged():
    box = trimesh.creation.box(extents=[0.1, 0.08, 0.06])
    K = mujoco_intrinsics(160, 120, 45.0)  # exactly MuJoCo's own projection of a 45 degree camera
    with MeshViewRenderer(box.vertices, box.faces, colour=(0.2, 0.8, 0.2)) as renderer:
        T_wc = look_at([0.2, -0.15, 0.12], [0, 0, 0])
        view = renderer.render(T_wc, K)
        # the frustum written from the intrinsics reproduces MuJoCo's own fovy frustum (float rounding)
        _, depth, geom_ids = renderer._renderer.render(T_wc)
        assert np.count_nonzero((geom_ids >= 0) != view.mask) <= 2
        both = (geom_ids >= 0) & view.mask
        np.testing.assert_allclose(depth[both], view.depth[both], atol=1e-6)
        green = view.rgb[view.mask].astype(int)
        assert np.all(green[:, 1] > green[:, 0] + 40) and np.all(green[:, 1] > green[:, 2] + 40)
        # another image size recompiles the offscreen buffer
        assert renderer.render(T_wc, Intrinsics(400.0, 400.0, 199.5, 149.5, 400, 300)).mask.shape == (300, 400)


def test_bad_inputs_fail_naming_the_mesh():
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="mug.obj: .*both uv and texture"):
        MeshViewRenderer(box.vertices, box.faces, uv=np.zeros((8, 2)), name="mug.obj")
    with pytest.raises(ValueError, match="mug.obj: .*faces"):
        MeshViewRenderer(box.vertices, box.faces + 100, name="mug.obj")
    with pytest.raises(ValueError, match="mug.obj: .*texture"):
        MeshViewRenderer(box.vertices, box.faces, np.zeros((8, 2)), np.zeros((4, 4)), name="mug.obj")
