"""Library building: fitting a model to known views, `priormap-build-library meshes` and `... run`.

Tiny settings throughout (6 views of 64x64, tens of steps, a few hundred rays): the tests check the
plumbing and the frames, not the paper's fit quality.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from engine.benchmarks.scene_data import mujoco_renderer_factory
from engine.cli.build_library import main as build_library_main
from engine.config import load_config
from engine.library.fit import FitConfig, FitView, fit_object, mesh_sources, views_from_rendered
from engine.library.store import Library
from engine.library.views import RaycastRenderer, orbit_poses
from engine.objects import cube_transform
from kernels.common.camera import Intrinsics

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

TINY_INTRINSICS = Intrinsics(60.0, 60.0, 31.5, 31.5, 64, 64)
# The fast preset's raised learning rates: a few dozen steps then move the model visibly.
FAST_LR = {"optim": {"grid_lr": 0.02, "mlp_lr": 0.002}}


def _box_views(count: int = 6):
    box = trimesh.creation.box(extents=[0.10, 0.08, 0.06])
    renderer = RaycastRenderer()
    renderer.add(box, 1, colour=(0.8, 0.3, 0.2))
    poses = orbit_poses([0, 0, 0], 0.3, count, np.random.default_rng(0), (-30.0, 60.0))
    return box, [renderer.render(pose, TINY_INTRINSICS) for pose in poses]


def test_fit_object_loss_falls():
    box, rendered = _box_views()
    lower, upper = box.bounds * 1.1
    config = FitConfig(steps=80, rays_per_step=512, seed=3, mapper=load_config(FAST_LR))
    fitted = fit_object(views_from_rendered(rendered), lower, upper, config)
    history = fitted["loss_history"]
    assert history.shape == (80, 4) and np.all(np.isfinite(history))
    # Measured: total 4.5 over the first five steps, 0.6 over the last ten (mask term 0.29 -> 0.04).
    assert history[-10:, 3].mean() < 0.5 * history[:5, 3].mean(), history[:, 3]
    assert fitted["loss"] == history[-1, 3]
    np.testing.assert_allclose(fitted["world_to_cube"], cube_transform(lower, upper), atol=1e-6)

    # The fitted model reproduces the box from poses it was not fitted on (a pose or frame
    # convention error would not). Measured IoU 0.83-0.93, median depth error 1-3 mm; bounds: IoU
    # 0.7, depth 1 cm (below the 1.7 cm sampling band, ~3 cells of the finest grid).
    import taichi as ti

    from kernels.taichi.field import build_kernels, render_image
    from kernels.taichi.params import ObjectModels

    models = ObjectModels(fitted["spec"], ti.f32, capacity=1)
    models.set_object(0, {k: fitted["object"][k] for k in ("grid_shape", "grid_color", "mlp_geometry", "mlp_color",
                                                          "world_to_cube")})
    kernels = build_kernels(fitted["spec"], ti.f32)
    renderer = RaycastRenderer()
    renderer.add(box, 1)
    K = TINY_INTRINSICS
    for pose in orbit_poses([0, 0, 0], 0.3, 2, np.random.default_rng(5), (-30.0, 60.0)):
        truth = renderer.render(pose, K)
        _, depth, opacity = render_image(kernels, models.grid_shape, models.grid_color, models.mlp_geometry,
                                         models.mlp_color, models.world_to_cube, 0, pose, K.fx, K.fy, K.cx, K.cy,
                                         K.width, K.height)
        predicted, actual = opacity > 0.5, truth.instance == 1
        both = predicted & actual
        assert both.sum() / (predicted | actual).sum() > 0.7
        assert np.median(np.abs(depth[both] / opacity[both] - truth.depth[both])) < 0.01


def test_fit_object_is_seeded():
    box, rendered = _box_views(3)
    views, lower, upper = views_from_rendered(rendered), box.bounds[0] * 1.1, box.bounds[1] * 1.1
    fits = [fit_object(views, lower, upper, FitConfig(steps=5, rays_per_step=256, seed=seed, views_per_step=2))
            for seed in (1, 1, 2)]
    # Same seed: same views, rays and initial model. Parameters agree to float32 rounding only (the
    # training kernels accumulate gradients with atomics whose order varies between threads);
    # measured 7e-7 vs values ~0.02. Another seed moves them by ~0.05.
    np.testing.assert_allclose(fits[0]["loss_history"], fits[1]["loss_history"], rtol=1e-5)
    np.testing.assert_allclose(fits[0]["object"]["grid_shape"], fits[1]["object"]["grid_shape"], atol=1e-5)
    assert np.abs(fits[0]["object"]["grid_shape"] - fits[2]["object"]["grid_shape"]).max() > 1e-3


def test_fit_object_rejects_bad_views():
    _, rendered = _box_views(2)
    views = views_from_rendered(rendered)
    other = FitView(*views[1])._replace(intrinsics=TINY_INTRINSICS.scaled(0.5))
    with pytest.raises(ValueError, match="view 1: intrinsics"):
        fit_object([views[0], other], [-0.1] * 3, [0.1] * 3, FitConfig(steps=1))
    empty = FitView(*views[0])._replace(mask=np.zeros((64, 64), bool))
    with pytest.raises(ValueError, match="every view's mask is empty"):
        fit_object([empty], [-0.1] * 3, [0.1] * 3, FitConfig(steps=1))


def test_mesh_sources_of_a_generated_scene(smoke_scene):
    scene = json.loads((smoke_scene / "seq0" / "scene.json").read_text())
    sources = mesh_sources([smoke_scene])
    assert [s.category for s in sources] == [o["category"] for o in scene["objects"]]
    assert all(s.mesh_path.is_file() and s.mesh_path.parent.name == "canonical" for s in sources)
    assert len({s.name for s in sources}) == len(sources)
    with pytest.raises(ValueError, match="needs --category"):
        mesh_sources([sources[0].mesh_path])


def test_meshes_tool_builds_a_verifiable_entry_near_the_mesh(tmp_path):
    import open3d as o3d
    from PIL import Image

    from scenes.assets import make_asset

    asset = make_asset("can", np.random.default_rng(0))
    textured = asset.mesh.copy()
    textured.visual = trimesh.visual.TextureVisuals(uv=asset.uv, image=Image.fromarray(asset.texture))
    mesh_path = tmp_path / "can_a.obj"
    textured.export(mesh_path)
    library_dir = tmp_path / "library"
    code = build_library_main(["meshes", str(mesh_path), "--category", "can", "--out", str(library_dir), "--views", "6",
                         "--size", "64", "--steps", "40", "--rays", "256", "--seed", "1", "--no-progress"])
    assert code == 0
    library = Library(library_dir, create=False)
    assert library.names() == ["can_a"] and library.verify() == []
    entry = library.get("can_a")
    assert entry.category == "can" and entry.provenance.source == "mesh"
    assert entry.provenance.mesh_path == str(mesh_path) and len(entry.keyframe_poses) == 6
    lower, upper = asset.mesh.bounds
    assert np.all(entry.box_lower < lower) and np.all(entry.box_upper > upper)
    np.testing.assert_allclose(entry.model.object_to_cube, cube_transform(entry.box_lower, entry.box_upper))
    # The cloud keeps input samples (library_cloud keeps the sample nearest each voxel centroid),
    # back-projected from the MuJoCo renders' depth: off the surface by depth-buffer rounding only
    # (float32; measured max 3e-5 m on a mug). Bound 0.1 mm; a pose or frame error of 1 mm fails.
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(asset.mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(asset.mesh.faces.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(entry.points.astype(np.float32))).numpy()
    assert distance.max() < 1e-4, distance.max()
    # The can is convex: outward normals point away from its centre (normals turned towards the
    # cameras that saw each point).
    centre = 0.5 * (lower + upper)
    assert np.mean(np.sum(entry.normals * (entry.points - centre), axis=1) > 0) > 0.95
    # Six orbit views see the can from all sides: the cloud spans its whole extent.
    assert np.all(np.ptp(entry.points, axis=0) > 0.8 * (upper - lower))
    # Entries exist: a second build must ask for --overwrite.
    assert build_library_main(["meshes", str(mesh_path), "--category", "can", "--out", str(library_dir),
                         "--no-progress"]) == 2


def test_run_tool_makes_one_entry_per_object(smoke_scene, tmp_path):
    from scipy.spatial import cKDTree

    from engine import checkpoint
    from kernels.common.camera import backproject
    from engine.datasets import open_sequence
    from engine.library.registration import voxel_size_for
    from engine.run import reconstruct
    from engine.size_classes import class_state_key

    tiny = {"sampling": {"rays_per_object": 256, "keyframes_per_step": 2}, "keyframes": {"object_interval": 3},
            "optim": {"steps_per_frame": 1, "finish_min_steps": 0}, "background": {"enabled": False},
            "meshing": {"voxel_size_m": 0.01}}  # a coarse lattice: the run's meshes are not looked at
    run_dir = tmp_path / "run_a"
    reconstruct(smoke_scene / "seq0", run_dir, config=load_config(tiny), frames=6, progress=False)
    library_dir = tmp_path / "library"
    # Half-size renders: a quarter of the pixels to render, through the intrinsics scaling and the mask
    # resampling that full-size renders skip.
    assert build_library_main(["run", str(run_dir), "--out", str(library_dir), "--views", "2", "--render-scale", "0.5",
                               "--no-progress"]) == 0

    arrays, header = checkpoint.load(run_dir / "checkpoint.npz")
    records = {r["instance_id"]: r for r in header["mapper"]["records"]}
    categories = {o["instance_id"]: o["category"]
                  for o in json.loads((smoke_scene / "seq0" / "scene.json").read_text())["objects"]}
    library = Library(library_dir, create=False)
    assert library.verify() == []
    assert library.names() == sorted(f"run_a_obj{i}" for i in records)
    intrinsics = open_sequence(smoke_scene / "seq0").intrinsics
    for instance_id, record in records.items():
        entry = library.get(f"run_a_obj{instance_id}")
        assert entry.category == categories[instance_id]
        assert entry.provenance.source == "run" and entry.provenance.instance_id == instance_id
        np.testing.assert_array_equal(entry.box_lower, record["lower"])
        np.testing.assert_array_equal(entry.box_upper, record["upper"])
        # The stored parameters are the run's, bit for bit, and placed at the record's pose (scratch
        # objects: object frame = world frame) they give back the run's world -> cube map.
        slot, models = record["slot"], arrays[class_state_key(record["size_class"])]  # its size class's models
        np.testing.assert_array_equal(entry.model.grid_shape, models["grid_shape"][slot])
        np.testing.assert_array_equal(entry.model.mlp_color, models["mlp_color"][slot])
        T_world_object = np.eye(4)
        T_world_object[:3, :3] = np.asarray(record["rotation"]).T
        T_world_object[:3, 3] = -np.asarray(record["rotation"]).T @ np.asarray(record["translation"])
        np.testing.assert_allclose(entry.world_to_cube(T_world_object), models["world_to_cube"][slot],
                                   atol=1e-5)
        # Keyframes are the object's own frames from the run's frame store, in the object frame.
        store_poses = np.asarray(arrays["store"]["pose"], np.float64)
        T_object_world = np.linalg.inv(T_world_object)
        assert 1 <= len(entry.keyframe_poses) <= 2 and len(entry.points) >= 3
        for pose in entry.keyframe_poses:
            assert np.min(np.abs(T_object_world @ store_poses - pose).max(axis=(1, 2))) < 1e-5
        # The cloud is the model's surface where the video saw the object: inside the box (the model's
        # cube around a flat table is mostly space no frame constrained) and on the observed surface
        # (a model trained on 6 frames bleeds past the object's edges).
        points_world = entry.points @ T_world_object[:3, :3].T + T_world_object[:3, 3]
        assert np.all(entry.points >= entry.box_lower - 1e-4) and np.all(entry.points <= entry.box_upper + 1e-4)
        observed = np.concatenate([backproject(depth, intrinsics, pose, instance == instance_id)
                                   for depth, instance, pose in zip(arrays["store"]["depth"],
                                                                    arrays["store"]["instance"], store_poses)
                                   if pose[3, 3] == 1.0])  # unused store slots hold zeros
        distance, _ = cKDTree(observed).query(points_world)
        assert np.max(distance) < 0.02 + voxel_size_for(entry.box_upper - entry.box_lower), instance_id


def test_run_tool_names_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert build_library_main(["run", str(tmp_path), "--out", str(tmp_path / "library"), "--no-progress"]) == 2
    assert f"{tmp_path / 'config.json'}: missing" in capsys.readouterr().err


def test_meshes_tool_on_a_generated_scene_uses_textured_mujoco_views(smoke_scene, tmp_path):
    library_dir = tmp_path / "library"
    assert build_library_main(["meshes", str(smoke_scene), "--out", str(library_dir), "--views", "4", "--size", "64",
                         "--steps", "2", "--rays", "128", "--no-progress"]) == 0
    library = Library(library_dir, create=False)
    scene = json.loads((smoke_scene / "seq0" / "scene.json").read_text())
    assert library.verify() == [] and len(library.names()) == len(scene["objects"])
    for name in library.names():
        entry = library.get(name)
        assert entry.provenance.mesh_path.endswith(".obj") and 1 <= len(entry.keyframe_poses) <= 4


def test_library_views_of_textured_canonical_meshes_match_the_objects_in_the_video(smoke_scene):
    """Retrieval works against the generator's videos: an entry's descriptor, from MuJoCo renders of the
    textured canonical mesh, scores above the retrieval threshold against the object's crops in the
    frames, and above the other objects of the scene."""
    from engine.datasets import open_sequence
    from engine.library.build import MeshEntryConfig, render_mesh_views
    from engine.library.descriptor import DEFAULT_THRESHOLD, HandcraftedDescriptor
    from engine.library.fit import MeshFitConfig, describable, load_textured_mesh
    from engine.library.retrieval_study import video_similarities

    sequence = open_sequence(smoke_scene / "seq0")
    descriptor = HandcraftedDescriptor()
    fit = MeshFitConfig()
    render = MeshEntryConfig(views=12, distance_factor=fit.distance_factor, elevation_deg=fit.elevation_deg,
                             image_width=128, image_height=128, fov_y_deg=fit.fov_y_deg)
    entries = {}
    for info in sequence.objects:
        mesh, uv, texture, colour = load_textured_mesh(info.canonical_mesh)
        assert texture is not None, info.canonical_mesh
        views = describable(render_mesh_views(mesh, uv, texture, render, colour=colour,
                                              renderer_factory=mujoco_renderer_factory), descriptor)
        entries[info.instance_id] = descriptor.describe_views([v.rgb for v in views], [v.instance == 1 for v in views])
    scores = video_similarities(entries, sequence, descriptor, frame_stride=2)
    names = {info.instance_id: info.name for info in sequence.objects}
    summary = {names[i]: {names[j]: (round(float(np.median(s)), 3), round(float(s.min()), 3)) for j, s in row.items()
                          if s.size} for i, row in scores.items()}
    queried = [i for i, row in scores.items() if row[i].size >= 5]
    assert len(queried) >= 2, summary  # the mug and the bowl are wholly in view in most frames
    for i in queried:
        assert scores[i][i].min() > DEFAULT_THRESHOLD, summary
        others = [j for j in scores[i] if j != i]
        assert all(np.median(scores[i][i]) > np.median(scores[i][j]) + 0.05 for j in others), summary
