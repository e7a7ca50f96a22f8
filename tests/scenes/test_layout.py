"""Object placement: no interpenetration (plain and physics-settled), supports, explicit poses."""
import json

import numpy as np
import open3d as o3d
import pytest
import trimesh

from scenes.layout import PlacementError, build_objects
from scenes.spec import load_spec


def load_objects(sequence_dir):
    manifest = json.loads((sequence_dir / "scene.json").read_text())
    meshes = {o["name"]: trimesh.load(sequence_dir / o["mesh"], process=False) for o in manifest["objects"]}
    supports = {o["name"]: o["support"] for o in manifest["objects"]}
    return manifest, meshes, supports


def _raycasting(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def deepest_penetration(meshes: dict[str, trimesh.Trimesh], supports: dict[str, str]) -> tuple[float, str]:
    """Deepest point (m, negative inside) of any object's surface samples inside another object.

    "Inside" is tested against the other object's convex hull (it contains the object, so being
    outside it proves no contact) except for an object and its support (a cushion on a sofa sits inside
    the sofa's hull by design): there the support's own closed surface is used (occupancy by ray votes).
    """
    names = list(meshes)
    worst, where = np.inf, ""
    for b in names:
        hull_scene, solid_scene = _raycasting(meshes[b].convex_hull), _raycasting(meshes[b])
        lo, hi = meshes[b].bounds
        for a in names:
            alo, ahi = meshes[a].bounds
            if a == b or np.any(ahi < lo - 0.01) or np.any(alo > hi + 0.01):
                continue
            points, _ = trimesh.sample.sample_surface(meshes[a], 3000, seed=0)
            points = o3d.core.Tensor(np.concatenate([points, meshes[a].vertices]).astype(np.float32))
            if supports.get(a) == b:
                inside = solid_scene.compute_occupancy(points, nsamples=5).numpy() > 0.5
                depth = -solid_scene.compute_distance(points).numpy()
                signed = np.where(inside, depth, 0.0)
            else:
                signed = hull_scene.compute_signed_distance(points).numpy()
            if signed.min() < worst:
                worst, where = float(signed.min()), f"{a} in {b}"
    return worst, where


PRESETS = ("smoke", "tabletop", "room", "cluster")


def test_the_render_test_covers_every_preset():
    from scenes.spec import PRESET_DIR

    assert sorted(PRESETS) == sorted(path.stem for path in PRESET_DIR.glob("*.json"))


@pytest.mark.slow  # renders every preset
@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_renders_and_objects_do_not_interpenetrate(preset_scenes, preset):
    result = preset_scenes[preset]
    sequence_dir = result.sequence_dirs[0]
    manifest, meshes, supports = load_objects(sequence_dir)
    assert (sequence_dir / "rgb" / "rgb_1.png").is_file() and (sequence_dir / "depth" / "depth_1.png").is_file()
    assert sorted(p.name for p in (sequence_dir / "depth").iterdir()) == ["depth_0.png", "depth_1.png"]
    assert (result.scene_dir / "meshes" / "scene.ply").is_file()
    assert len(manifest["objects"]) == len(load_spec(preset).objects)
    worst, where = deepest_penetration(meshes, supports)
    assert worst > -0.001, f"{preset}: {where} by {-worst * 1000:.1f} mm"
    half = np.array(manifest["room"]["size"]) / 2
    for name, mesh in meshes.items():
        assert np.all(np.abs(mesh.bounds[:, :2]) <= half + 1e-6), f"{name} pokes through a wall"
        assert mesh.bounds[0, 2] > -1e-6, f"{name} sinks into the floor"


def test_objects_on_a_table_stand_on_its_top(preset_scenes):
    manifest, meshes, supports = load_objects(preset_scenes["tabletop"].sequence_dirs[0])
    table_top = meshes["table_1"].bounds[1, 2]
    on_table = [o["name"] for o in manifest["objects"] if o["support"] == "table_1"]
    assert len(on_table) >= 8
    for name in on_table:
        assert meshes[name].bounds[0, 2] == pytest.approx(table_top, abs=0.003), name


CLUSTER_CLOSE_PAIRS = [("mug_1", "bottle_1"), ("bottle_1", "can_1"), ("bowl_1", "toy_1"), ("mug_2", "book_1")]
"""Neighbours of the cluster preset placed 1-2 mm apart, surface to surface, at seed 0."""


def surface_gap(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Smallest distance between two surfaces (dense samples and vertices of each against the other), metres."""
    def one_way(source, target):
        points, _ = trimesh.sample.sample_surface(source, 100_000, seed=0)
        points = np.concatenate([points, source.vertices]).astype(np.float32)
        return float(_raycasting(target).compute_distance(o3d.core.Tensor(points)).numpy().min())
    return min(one_way(a, b), one_way(b, a))


def test_cluster_preset_packs_objects_1_to_2_mm_apart_and_stacks_a_pair():
    from scenes.layout import object_box

    objects = {o.name: o for o in build_objects(load_spec("cluster"), seed=0)}
    meshes = {name: o.asset.mesh.copy().apply_transform(o.T_world_object) for name, o in objects.items()}
    for a, b in CLUSTER_CLOSE_PAIRS:
        assert 0.001 <= surface_gap(meshes[a], meshes[b]) <= 0.002, (a, b, surface_gap(meshes[a], meshes[b]))
    # Every tabletop object has a neighbour whose box is at most 2 mm away (the rows are packed).
    boxes = {name: object_box(o.asset.mesh.bounds, o.T_world_object) for name, o in objects.items()}
    on_table = [name for name, o in objects.items() if o.spec.on == "table_1"]
    assert len(on_table) == 8
    for a in on_table:
        gaps = []
        for b in on_table:
            if b != a:
                lo = np.maximum(boxes[b].centre - boxes[b].half - (boxes[a].centre + boxes[a].half), 0)
                hi = np.maximum(boxes[a].centre - boxes[a].half - (boxes[b].centre + boxes[b].half), 0)
                gaps.append(np.linalg.norm(np.maximum(lo, hi)))
        assert min(gaps) <= 0.002, (a, min(gaps))
    # The stacked pair: the can stands on the book's top, inside its footprint.
    can, book = meshes["can_2"], meshes["book_1"]
    assert objects["can_2"].spec.on == "book_1"
    assert can.bounds[0, 2] == pytest.approx(book.bounds[1, 2], abs=1e-6)
    assert np.all(can.bounds[0, :2] > book.bounds[0, :2]) and np.all(can.bounds[1, :2] < book.bounds[1, :2])
    assert book.bounds[0, 2] == pytest.approx(meshes["table_1"].bounds[1, 2], abs=1e-6)


def test_settled_objects_rest_without_interpenetration(tmp_path):
    from scenes.generator import generate_scene

    placed = build_objects(load_spec("smoke"), seed=0)
    result = generate_scene("smoke", tmp_path, frames=1, width=32, height=24, settle=True, progress=False)
    manifest, meshes, supports = load_objects(result.sequence_dirs[0])
    assert manifest["generator"]["settled"] is True
    worst, where = deepest_penetration(meshes, supports)
    assert worst > -0.003, f"{where} by {-worst * 1000:.1f} mm"
    for before, after in zip(placed, manifest["objects"]):
        T = np.array(after["T_world_object"])
        shift = np.linalg.norm(T[:3, 3] - before.T_world_object[:3, 3])
        assert shift < 0.02, f"{before.name} moved {shift:.3f} m while settling"
        assert T[2, 2] > 0.99, f"{before.name} tipped over"
    # something did move: physics ran (objects start 2 mm above their support)
    assert any(abs(np.array(a["T_world_object"])[2, 3] - b.T_world_object[2, 3]) > 1e-5
               for a, b in zip(manifest["objects"], placed))


def test_explicit_overlapping_poses_are_rejected_with_names():
    spec = load_spec({"objects": [{"name": "a", "category": "box", "position": [0, 0, 0]},
                                  {"name": "b", "category": "box", "position": [0.01, 0, 0]}]})
    with pytest.raises(PlacementError, match="'b'.*overlaps 'a'"):
        build_objects(spec, seed=0)


def test_overfull_support_fails_clearly():
    spec = load_spec({"objects": [{"name": "s", "category": "stool"}, {"category": "lamp", "count": 6, "on": "s"}]})
    with pytest.raises(PlacementError, match="cannot place object 'lamp_"):
        build_objects(spec, seed=0)
