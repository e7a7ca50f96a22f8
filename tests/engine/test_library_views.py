"""Ray-cast views of textured meshes (engine.library.views), and helpers shared by the library tests."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from engine.library.store import LibraryEntry, ModelParameters, Provenance
from engine.library.views import RaycastRenderer, orbit_poses
from kernels.common.camera import Intrinsics, backproject, check_rigid, look_at
from kernels.spec import ModelSpec

SMALL_SPEC = ModelSpec(grid_levels=2, grid_base_resolution=4, grid_scale=1.5, geometry_hidden=(8,),
                       color_hidden=(8, 8))
INTRINSICS = Intrinsics(320.0, 320.0, 159.5, 119.5, 320, 240)


def random_entry(rng: np.random.Generator, name: str = "mug_a", category: str = "mug", spec: ModelSpec = SMALL_SPEC,
                 descriptor: np.ndarray | None = None, points: int = 50, keyframes: int = 3,
                 dtype=np.float32) -> LibraryEntry:
    """A valid entry with random contents (every array a different dtype/shape to catch mix-ups)."""
    model = ModelParameters(
        spec=spec, grid_shape=rng.normal(size=spec.grid_size).astype(dtype),
        grid_color=rng.normal(size=spec.grid_size).astype(dtype),
        mlp_geometry=rng.normal(size=spec.geometry_mlp_size).astype(dtype),
        mlp_color=rng.normal(size=spec.color_mlp_size).astype(dtype),
        object_to_cube=np.hstack([np.eye(3) / 0.2, rng.uniform(0.2, 0.8, (3, 1))]))
    normals = rng.normal(size=(points, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    poses = np.stack([look_at(rng.uniform(-0.5, 0.5, 3) + [0, 0, 1.0], [0.0, 0.0, 0.0]) for _ in range(keyframes)])
    if descriptor is None:
        descriptor = rng.uniform(size=16)
        descriptor /= np.linalg.norm(descriptor)
    return LibraryEntry(
        name=name, category=category, model=model, box_lower=np.array([-0.05, -0.04, 0.0]),
        box_upper=np.array([0.05, 0.04, 0.1]) + rng.uniform(0, 1e-3, 3), points=rng.normal(size=(points, 3)) * 0.05,
        normals=normals, voxel_size=float(rng.uniform(0.002, 0.004)), fpfh=rng.uniform(0, 100, (33, points)),
        fpfh_radius=float(rng.uniform(0.01, 0.02)),
        keyframe_poses=poses, keyframe_intrinsics=tuple(INTRINSICS for _ in range(keyframes)),
        descriptor=descriptor, descriptor_kind="test-kind",
        provenance=Provenance(source="run", run_folder="/runs/a", instance_id=7, created_utc="2026-01-02T03:04:05Z",
                              priormap_version="0.1.0"))


def test_depth_is_planar_and_backprojects_onto_the_mesh():
    box = trimesh.creation.box(extents=[0.2, 0.3, 0.1])
    renderer = RaycastRenderer()
    renderer.add(box, 5, colour=(0.2, 0.4, 0.6))
    T_wc = look_at([0.5, -0.4, 0.3], [0.0, 0.0, 0.0])
    view = renderer.render(T_wc, INTRINSICS)
    hit = view.instance == 5
    assert hit.sum() > 1000 and np.all(view.depth[~hit] == 0) and np.all(view.depth[hit] > 0)
    points = backproject(view.depth, INTRINSICS, T_wc, hit)
    # Every back-projected point lies on the box surface: max |coordinate / half-extent| == 1.
    on_surface = np.max(np.abs(points) / np.array([0.1, 0.15, 0.05]), axis=1)
    np.testing.assert_allclose(on_surface, 1.0, atol=1e-4)
    # Flat colour times a shade in [AMBIENT, 1].
    ratio = view.rgb[hit] / np.array([0.2, 0.4, 0.6], np.float32)
    assert np.allclose(ratio, ratio[:, :1], atol=1e-5) and ratio.min() >= 0.55 - 1e-6 and ratio.max() <= 1 + 1e-6


def test_texture_lookup_follows_uv():
    # A square facing the camera, left half of the texture red, right half blue.
    square = trimesh.Trimesh([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]], [[0, 1, 2], [0, 2, 3]],
                             process=False)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    texture = np.zeros((4, 4, 3), np.uint8)
    texture[:, :2] = (255, 0, 0)
    texture[:, 2:] = (0, 0, 255)
    renderer = RaycastRenderer()
    renderer.add(square, 1, uv=uv, texture=texture)
    view = renderer.render(look_at([0, 0, 0.5], [0, 0, 0], up=(0, 1, 0)), INTRINSICS)
    row = view.rgb[120]
    hit = view.instance[120] == 1
    columns = np.nonzero(hit)[0]
    left, right = row[columns[: len(columns) // 2 - 2]], row[columns[len(columns) // 2 + 2:]]
    # Seen from +z with +y up, world +x (texture u = 1, blue) is on the image's right, not mirrored.
    assert np.all(left[:, 0] > 0.5) and np.all(left[:, 2] == 0)
    assert np.all(right[:, 2] > 0.5) and np.all(right[:, 0] == 0)


def test_look_at_and_orbit_poses_are_rigid_and_aim_at_the_target():
    poses = orbit_poses([0.1, 0.2, 0.3], 0.5, 6, np.random.default_rng(0))
    for pose in poses:
        check_rigid(pose, "orbit pose")
        to_target = np.array([0.1, 0.2, 0.3]) - pose[:3, 3]
        np.testing.assert_allclose(np.linalg.norm(to_target), 0.5)
        np.testing.assert_allclose(pose[:3, 2], to_target / 0.5, atol=1e-12)
        assert pose[2, 1] < 0  # image down points downwards in the world
    with pytest.raises(ValueError, match="instance_id"):
        RaycastRenderer().add(trimesh.creation.box(), 0)


def _hemisphere_bowl() -> trimesh.Trimesh:
    """The lower half of a sphere (radius 0.1 m, centre at the origin): an open surface whose normals
    point outwards (down and away), like an object cut out of a scene mesh."""
    sphere = trimesh.creation.uv_sphere(radius=0.1, count=[24, 24])
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] < 0
    bowl = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    bowl.remove_unreferenced_vertices()
    return bowl


def _mujoco_factory(mesh, uv=None, texture=None, colour=(0.7, 0.7, 0.7), one_sided=False):
    from engine.library.views import ImageRendererAdapter
    from scenes.mesh_views import mesh_view_renderer

    return ImageRendererAdapter(mesh_view_renderer(mesh, uv, texture, colour, one_sided))


@pytest.mark.parametrize("factory_name", ["raycast", "mujoco"])
def test_open_surfaces_are_seen_from_their_outside_only(factory_name):
    from engine.library.build import MeshEntryConfig, render_mesh_views
    from engine.library.views import is_open_surface, raycast_mesh_renderer

    factory = raycast_mesh_renderer if factory_name == "raycast" else _mujoco_factory
    bowl = _hemisphere_bowl()
    assert is_open_surface(bowl)
    K = INTRINSICS
    one_sided, two_sided = factory(bowl, one_sided=True), factory(bowl, one_sided=False)
    # from below the outside faces the camera: both renderings see the whole bowl
    below = look_at([0.05, 0.0, -0.5], [0.0, 0.0, 0.0])
    seen = one_sided.render(below, K)
    np.testing.assert_array_equal(seen.instance, two_sided.render(below, K).instance)
    assert (seen.instance == 1).sum() > 5000
    # from above only the inside is in view: a one-sided bowl is invisible, a two-sided one is not
    above = look_at([0.05, 0.0, 0.5], [0.0, 0.0, 0.0])
    hidden = one_sided.render(above, K)
    assert (hidden.instance == 1).sum() == 0 and np.all(hidden.depth == 0)
    assert (two_sided.render(above, K).instance == 1).sum() > 5000
    # from the side the near outer wall is kept and the inner far wall seen through the opening is
    # not: every kept pixel is a front face (its outward normal, the radius here, faces the camera)
    side = look_at([0.45, 0.0, 0.2], [0.0, 0.0, -0.03])
    view = one_sided.render(side, K)
    hit = view.instance == 1
    points = backproject(view.depth, K, side, hit)
    to_camera = side[:3, 3] - points
    assert hit.sum() > 2000 and np.all(np.sum(points * to_camera, axis=1) > -1e-4)
    assert hit.sum() < 0.9 * (two_sided.render(side, K).instance == 1).sum()
    for renderer in (one_sided, two_sided):
        getattr(renderer, "close", lambda: None)()

    # render_mesh_views makes the choice itself: an open mesh one-sided, a closed one two-sided
    asked = []

    def recording_factory(mesh, uv, texture, colour, one_sided):
        asked.append(one_sided)
        return factory(mesh, uv, texture, colour, one_sided)

    config = MeshEntryConfig(views=2, image_width=64, image_height=64)
    sphere = trimesh.creation.uv_sphere(radius=0.1)
    assert not is_open_surface(sphere)
    for mesh in (bowl, sphere):
        views = render_mesh_views(mesh, None, None, config, renderer_factory=recording_factory)
        assert len(views) == 2 and all((v.instance == 1).sum() > 50 for v in views)
    assert asked == [True, False]


def test_closed_meshes_with_uv_seams_are_not_open():
    from engine.library.views import is_open_surface
    from scenes.assets import make_asset

    mug = make_asset("mug", np.random.default_rng(0))
    assert not mug.mesh.is_watertight  # seam duplicates split the surface...
    assert not is_open_surface(mug.mesh)  # ...but merged by position it is closed


def test_image_renderer_adapter_checks_what_it_is_given():
    from engine.library.views import ImageRendererAdapter

    class Wrong:
        def render(self, T_wc, intrinsics):
            return np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2)), np.zeros((2, 2), bool)

    with pytest.raises(ValueError, match="fake renderer: render returned"):
        ImageRendererAdapter(Wrong(), "fake renderer").render(np.eye(4), INTRINSICS)
