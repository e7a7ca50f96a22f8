"""Registration of a library entry to a partial view: accuracy, validation rule, failures, determinism."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from engine.library.build import MeshEntryConfig, mesh_entry
from engine.library.registration import ObjectView, RegistrationConfig, register, validate, visible_points
from engine.library.views import RaycastRenderer
from kernels.common.camera import look_at
from scenes.assets import make_asset
from tests.engine.test_library_views import INTRINSICS, random_entry

YAW = np.radians(40.0)
T_WORLD_OBJECT = np.array([[np.cos(YAW), -np.sin(YAW), 0.0, 0.5],
                           [np.sin(YAW), np.cos(YAW), 0.0, 0.2],
                           [0.0, 0.0, 1.0, 0.75],
                           [0.0, 0.0, 0.0, 1.0]])
BUILD = MeshEntryConfig(views=4, surface_samples=20_000)


def entry_for(category: str, seed: int, name: str):
    asset = make_asset(category, np.random.default_rng(seed))
    model = random_entry(np.random.default_rng(seed)).model
    return asset, mesh_entry(name, category, asset.mesh, asset.uv, asset.texture, model, f"/meshes/{name}.ply", BUILD)


@pytest.fixture(scope="module")
def mug():
    return entry_for("mug", 3, "mug_3")


def camera(azimuth_deg: float) -> np.ndarray:
    # Handle of the procedural mug points along object +x, i.e. world azimuth 40 deg: azimuths 0-80 see it.
    a = np.radians(azimuth_deg)
    centre = T_WORLD_OBJECT[:3, 3] + [0.0, 0.0, 0.05]
    return look_at(centre + [0.4 * np.cos(a), 0.4 * np.sin(a), 0.25], centre)


def scene_view(asset, T_wc, occluder: bool = False) -> ObjectView:
    renderer = RaycastRenderer()
    renderer.add(asset.mesh, 1, uv=asset.uv, texture=asset.texture, T_world_mesh=T_WORLD_OBJECT)
    table = np.eye(4)
    table[:3, 3] = [0.5, 0.2, 0.73]
    renderer.add(trimesh.creation.box(extents=[1.0, 1.0, 0.04]), 2, colour=(0.6, 0.5, 0.4), T_world_mesh=table)
    if occluder:
        # A thin panel between camera and mug hiding its left part.
        panel = np.eye(4)
        panel[:3, :3] = T_wc[:3, :3]
        panel[:3, 3] = T_wc[:3, 3] + T_wc[:3, :3] @ [-0.037, 0.0, 0.25]
        renderer.add(trimesh.creation.box(extents=[0.06, 0.3, 0.005]), 3, colour=(0.2, 0.8, 0.2), T_world_mesh=panel)
    view = renderer.render(T_wc, INTRINSICS)
    return ObjectView(depth=view.depth, mask=view.instance == 1, T_wc=T_wc, intrinsics=INTRINSICS)


def pose_error(T_estimate: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error degrees)."""
    delta = np.linalg.inv(T_true) @ T_estimate
    cosine = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(T_estimate[:3, 3] - T_true[:3, 3])), float(np.degrees(np.arccos(cosine)))


def test_registers_the_right_object_accurately_and_deterministically(mug):
    asset, entry = mug
    view = scene_view(asset, camera(30.0))
    result = register(entry, view)
    assert result.success, result.reasons
    translation, rotation = pose_error(result.T_world_object, T_WORLD_OBJECT)
    assert translation < 0.01 and rotation < 2.0, (translation, rotation)
    assert result.fitness >= 0.95 and result.in_mask >= 0.95 and result.not_in_front >= 0.95
    assert result.inlier_rmse < entry.voxel_size
    # Seeded: the same pose again, up to the last bits of open3d's parallel sums (~1e-16 measured).
    again = register(entry, view)
    np.testing.assert_allclose(again.T_world_object, result.T_world_object, rtol=0, atol=1e-9)


def test_perturbed_pose_fails_validation(mug):
    asset, entry = mug
    T_wc = camera(10.0)
    view = scene_view(asset, T_wc)
    assert validate(entry, view, T_WORLD_OBJECT).success
    for direction in (T_wc[:3, 0], T_wc[:3, 1], np.array([0.0, 0.0, 1.0])):
        shifted = T_WORLD_OBJECT.copy()
        shifted[:3, 3] += 0.05 * direction
        result = validate(entry, view, shifted)
        assert not result.success
        assert result.fitness < 0.8 and result.in_mask < 0.9, result


def test_other_shape_fails(mug):
    asset, _ = mug
    _, bowl = entry_for("bowl", 4, "bowl_4")
    result = register(bowl, scene_view(asset, camera(10.0)))
    assert not result.success and result.reasons


def test_visibility_rule_ignores_back_side_and_occluded_points(mug):
    asset, entry = mug
    T_wc = camera(60.0)
    clear = scene_view(asset, T_wc)
    seen = visible_points(entry, clear, T_WORLD_OBJECT)
    # Only the camera-facing side counts: well under the whole cloud, every point facing the camera.
    assert 0.2 * len(entry.points) < len(seen) < 0.6 * len(entry.points)
    occluded = scene_view(asset, T_wc, occluder=True)
    assert occluded.mask.sum() < 0.8 * clear.mask.sum()  # the panel hides a good part of the mug
    result = validate(entry, occluded, T_WORLD_OBJECT)
    assert result.success, result.reasons
    assert result.checked_points < 0.85 * len(seen)
    # Without the occlusion rule the hidden points would count against the mask.
    strict = validate(entry, occluded, T_WORLD_OBJECT, RegistrationConfig(depth_tolerance=10.0))
    assert strict.in_mask < result.in_mask


def test_too_small_view_is_not_attempted(mug):
    asset, entry = mug
    view = scene_view(asset, camera(10.0))
    tiny = ObjectView(depth=view.depth, mask=np.zeros_like(view.mask), T_wc=view.T_wc, intrinsics=INTRINSICS)
    result = register(entry, tiny)
    assert not result.success and "fewer than" in result.reasons[0] and result.view_points == 0


def test_mesh_entry_cloud_lies_on_the_surface_and_survives_the_store(mug, tmp_path):
    import open3d as o3d

    from engine.library.registration import library_cloud
    from engine.library.store import Library

    asset, entry = mug
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(asset.mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(asset.mesh.faces.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(entry.points.astype(np.float32))).numpy()
    assert np.percentile(distance, 99) < entry.voxel_size
    np.testing.assert_allclose(np.linalg.norm(entry.normals, axis=1), 1.0, atol=1e-9)
    assert entry.fpfh.shape == (33, len(entry.points)) and len(entry.keyframe_poses) == BUILD.views
    assert np.isclose(entry.voxel_size, np.max(entry.extent) / 40)
    # Normals estimated without the mesh's point outwards for a convex object.
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    estimated = library_cloud(sphere.vertices, 0.005)
    outward = estimated.points / np.linalg.norm(estimated.points, axis=1, keepdims=True)
    assert np.min(np.sum(estimated.normals * outward, axis=1)) > 0.9
    # Stored and reloaded, the entry validates the true pose exactly as before.
    library = Library(tmp_path)
    library.add(entry)
    reloaded = Library(tmp_path).get(entry.name)
    view = scene_view(asset, camera(10.0))
    before, after = validate(entry, view, T_WORLD_OBJECT), validate(reloaded, view, T_WORLD_OBJECT)
    assert after.success and (after.fitness, after.in_mask, after.checked_points) == (
        before.fitness, before.in_mask, before.checked_points)


def test_cloud_from_depth_views_has_outward_normals(mug):
    import open3d as o3d

    from engine.library.build import cloud_from_views, render_mesh_views

    asset, entry = mug
    cloud = cloud_from_views(render_mesh_views(asset.mesh, asset.uv, asset.texture, BUILD), entry.voxel_size)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(asset.mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(asset.mesh.faces.astype(np.uint32)))
    closest = scene.compute_closest_points(o3d.core.Tensor(cloud.points.astype(np.float32)))
    assert np.percentile(np.linalg.norm(closest["points"].numpy() - cloud.points, axis=1), 99) < entry.voxel_size
    mesh_normals = asset.mesh.face_normals[closest["primitive_ids"].numpy()]
    agreement = np.sum(mesh_normals * cloud.normals, axis=1)
    assert np.mean(agreement > 0.7) > 0.95, np.mean(agreement > 0.7)


def test_object_view_from_frame_and_bad_shapes():
    from engine.datasets.frame import Frame

    shape = INTRINSICS.shape
    instance = np.zeros(shape, np.int32)
    instance[10:20, 30:50] = 4
    frame = Frame(index=3, rgb=np.zeros(shape + (3,), np.float32), depth=np.ones(shape, np.float32),
                  instance=instance, semantic=None, T_wc=np.eye(4), intrinsics=INTRINSICS)
    view = ObjectView.from_frame(frame, 4)
    assert view.mask.sum() == 200 and len(view.points()) == 200
    with pytest.raises(ValueError, match="must match"):
        ObjectView(depth=frame.depth[1:], mask=view.mask, T_wc=np.eye(4), intrinsics=INTRINSICS)


def test_registers_generator_objects_in_a_rendered_scene(smoke_scene):
    """End to end on MuJoCo frames: canonical GT mesh -> entry, registered to the view with the
    largest mask; placed points must lie on the world GT mesh (symmetric objects may turn freely)."""
    import json

    import open3d as o3d

    from engine.datasets.layouts import open_sequence

    sequence_dir = smoke_scene / "seq0"
    sequence = open_sequence(sequence_dir)
    manifest = json.loads((sequence_dir / "scene.json").read_text())
    frames = [sequence[i] for i in range(0, len(sequence), 8)]
    for obj in manifest["objects"]:
        if obj["category"] not in ("mug", "bowl"):
            continue
        canonical = trimesh.load(sequence_dir / obj["canonical_mesh"], process=False)
        world = trimesh.load(sequence_dir / obj["mesh"], process=False)
        model = random_entry(np.random.default_rng(0)).model
        entry = mesh_entry(obj["name"], obj["category"], canonical, None, None, model, obj["canonical_mesh"],
                           MeshEntryConfig(views=2, surface_samples=20_000))
        frame = max(frames, key=lambda f: int((f.instance == obj["instance_id"]).sum()))
        view = ObjectView.from_frame(frame, obj["instance_id"])
        assert validate(entry, view, np.array(obj["T_world_object"])).success
        result = register(entry, view)
        assert result.success, (obj["name"], result.reasons)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(world.vertices.astype(np.float32)),
                            o3d.core.Tensor(world.faces.astype(np.uint32)))
        placed = entry.points @ result.T_world_object[:3, :3].T + result.T_world_object[:3, 3]
        distance = scene.compute_distance(o3d.core.Tensor(placed.astype(np.float32))).numpy()
        assert np.median(distance) < 0.002 and np.percentile(distance, 90) < 0.006, (obj["name"], distance)
